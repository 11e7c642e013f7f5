"""Place probation must not drop a true marker whose offset from its rigidly mapped place has another explanation
than a stand-in (c43573f dropped and banned them):

- its point is flagged (its blob touches another): the headless demo's seed 2, where the needle's blob touched
  marker 2 from frame 256 on and pulled its centre 1 mm off; the marker was dropped, banned and left out for 43
  frames (10 % of the run);
- the others deformed too: the phantom study, where one insertion step moves the markers near the needle's entry
  1-3 mm between two frames and the others off their rigid map by more than the noise; true markers were left
  out of the final frames (125 of 135 used in the small regime, seed 0).

And the guard: the same offsets on an unflagged point among others that stayed rigid are still a stand-in.
"""

from __future__ import annotations

import numpy as np
import pytest

from tracking.labelling import LabelConfig, label_markers
from tracking.labelling_eval import Scenario, simulate_sequence

CHANGE = 40  # the frame the point is pulled off or the breast is pushed
FRAMES = 100


def _run(model, frames, moved, *, flag_from: int | None = None, marker: int = 2):
    """Label the frames (positions moved by moved (F, N, 3) added to the true markers' points); the marker's point
    flagged from flag_from on. Returns per frame whether `marker` is labelled at its own point, and whether any
    label is wrong."""
    state = None
    own = np.zeros(len(frames), dtype=bool)
    wrong = np.zeros(len(frames), dtype=bool)
    for f, fr in enumerate(frames):
        p = fr.points_mm.copy()
        seen = fr.truth >= 0
        p[fr.truth[seen]] += moved[f][seen]
        flagged = np.zeros(len(p), dtype=bool)
        if flag_from is not None and f >= flag_from:
            flagged[fr.truth[marker]] = True
        res, state = label_markers(p, model, state, LabelConfig(), signatures=fr.signatures, flagged=flagged)
        lab = np.asarray(res.labels)
        own[f] = lab[marker] == fr.truth[marker]
        wrong[f] = bool(((lab >= 0) & (lab != fr.truth)).any())
    return own, wrong


def _scene(noise_mm: float, seed: int):
    scenario = Scenario(n_frames=FRAMES, n_occluded=0, n_distractors=0, noise_mm=noise_mm, tool=False)
    return simulate_sequence(scenario, seed=seed)


def _pull(model, frames) -> np.ndarray:
    """(F, N, 3) marker 2's point pulled 1 mm off from CHANGE on (a touching blob's centre in the demo)."""
    moved = np.zeros((FRAMES, len(model), 3))
    moved[CHANGE:, 2] = np.array([0.6, -0.5, 0.6])
    return moved


def _push(model, frames, amplitude_mm: float = 2.5, width_mm: float = 45.0, marker: int = 2) -> np.ndarray:
    """(F, N, 3) a push centred on `marker` from CHANGE on: amplitude_mm there, falling off as a Gaussian of
    width_mm with the distance between the true markers, along one direction (the needle's)."""
    x = frames[CHANGE].markers_mm
    d = np.linalg.norm(x - x[marker], axis=1)
    field = amplitude_mm * np.exp(-0.5 * (d / width_mm) ** 2)
    direction = np.array([0.48, -0.6, 0.64])
    moved = np.zeros((FRAMES, len(model), 3))
    moved[CHANGE:] = field[:, None] * direction
    return moved


def _alone(model, frames) -> np.ndarray:
    return _push(model, frames, width_mm=1.0)  # only marker 2 moves


def _labelled(noise_mm: float, seed: int, move, *, flagged: bool = False) -> np.ndarray:
    """Per frame whether marker 2 is labelled at its own point (no label wrong anywhere)."""
    model, frames = _scene(noise_mm, seed)
    own, wrong = _run(model, frames, move(model, frames), flag_from=CHANGE if flagged else None)
    assert not wrong.any(), f"wrong in frames {np.flatnonzero(wrong).tolist()}"
    return own


@pytest.mark.parametrize("noise_mm", [0.05, 0.1])
@pytest.mark.parametrize("seed", [0, 1])
def test_a_flagged_point_pulled_off_its_centre_keeps_its_label(noise_mm, seed) -> None:
    # c43573f: dropped in 2 frames and banned; left out of frames 42-99 (the ban, then its place was a stand-in's)
    own = _labelled(noise_mm, seed, _pull, flagged=True)
    assert own[CHANGE:].mean() >= 0.95, (
        f"left out in frames {(CHANGE + np.flatnonzero(~own[CHANGE:])).tolist()}"
    )


@pytest.mark.parametrize("noise_mm", [0.1, 0.3])
@pytest.mark.parametrize("seed", [0, 1])
def test_a_push_that_moves_the_markers_near_the_entry_together_keeps_them(noise_mm, seed) -> None:
    # a 2.5 mm push at marker 2, its neighbours moved 1-2 mm with it in the same frame: c43573f dropped marker 2
    # (and left out its neighbours for a frame) as points that are not their markers (under 0.1 mm noise)
    own = _labelled(noise_mm, seed, _push)
    assert own[CHANGE:].mean() >= 0.95, (
        f"left out in frames {(CHANGE + np.flatnonzero(~own[CHANGE:])).tolist()}"
    )


@pytest.mark.parametrize("seed", [0, 1])
@pytest.mark.parametrize(
    ("noise_mm", "move"), [(0.05, _pull), (0.1, _alone)], ids=["pull unflagged", "alone"]
)
def test_the_same_offsets_unflagged_or_alone_among_rigid_others_are_still_judged_a_stand_in(
    noise_mm, move, seed
) -> None:
    own = _labelled(noise_mm, seed, move)
    assert own[CHANGE + 3 : CHANGE + 12].mean() <= 0.2
