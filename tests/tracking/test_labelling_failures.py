"""The six ways issue 12 found the labeller confidently wrong, each as a sequence that the labeller of 2ebb838
gets wrong (checked on that code: see the commit that added this file).

Point-level sequences (tracking.labelling_eval) where the failure is in the labeller; the tool-overlap failure
(number 6), where the optics matter, is in test_labelling_pipeline.py on rendered stereo pairs.

"Confidently wrong" is measured against the steering threshold: the needle guide steers on a frame whose
labelling confidence is >= 0.5 (device.steering.SteeringConfig.min_confidence).
"""

from __future__ import annotations

import numpy as np
import pytest

from tracking.geometry import unit
from tracking.labelling_eval import Hide, Scenario, StandIn, evaluate, simulate_sequence

STEER = 0.5


def _stand_in_frames(res, frames, marker: int) -> np.ndarray:
    """(F,) bool: `marker` labelled with a point that is a stand-in (not the marker)."""
    out = np.zeros(len(frames), dtype=bool)
    for i, fr in enumerate(frames):
        j = res.labels[i, marker]
        out[i] = j >= 0 and fr.kinds[j] == -3
    return out


def _confident(res, frames: np.ndarray, marker: int) -> np.ndarray:
    """Of the given frames, those where the frame or the marker was reported at >= the steering threshold."""
    mc = np.nan_to_num(res.marker_confidence[:, marker], nan=0.0)
    return frames & ((res.frame_confidence >= STEER) | (mc >= STEER))


@pytest.mark.parametrize(
    ("size_mm", "offset_mm", "appears"),
    [
        (3.0, (1.0, 3.0), 0),  # a smaller round reflection, there from the moment the marker is hidden
        (3.0, (1.0, 3.0), 30),  # ... appearing when the marker has been hidden for 30 frames
        # looks exactly like a marker: told apart only by where it is, so it must be more than ~4 sigma of the
        # prediction off (3.5-4.5 mm; closer, it is as likely the marker itself: see the suite's ambiguous scenes)
        (None, (3.5, 4.5), 30),
    ],
)
@pytest.mark.parametrize("seed", range(6))
def test_1_a_stray_reflection_beside_a_long_hidden_marker_is_not_taken_for_it(
    seed, size_mm, offset_mm, appears
):
    rng = np.random.default_rng(100 + seed)
    m = int(rng.integers(10))
    offset = tuple(unit(rng.normal(size=3)) * rng.uniform(*offset_mm))
    events = (Hide((m,), 20, 90), StandIn(m, 20 + appears, 90, offset, "camera", size_mm))
    model, frames = simulate_sequence(
        Scenario(n_frames=120, n_occluded=0, n_distractors=4, events=events), seed=seed
    )
    res = evaluate(model, frames)
    taken = _stand_in_frames(res, frames, m)
    assert not _confident(res, taken, m).any(), (
        f"stand-in taken confidently in frames {np.flatnonzero(taken)}"
    )
    # the marker itself is found again when it comes back
    assert res.marker_right[95:, m].all()


@pytest.mark.parametrize("hidden_from", [0, 20])
@pytest.mark.parametrize("seed", range(6))
def test_2_two_equally_good_stand_ins_make_the_marker_ambiguous_not_guessed(seed, hidden_from) -> None:
    rng = np.random.default_rng(200 + seed)
    m = int(rng.integers(10))
    o = unit(rng.normal(size=3)) * 2.5
    events = (
        Hide((m,), hidden_from, 80),
        StandIn(m, hidden_from, 80, tuple(o), "skin"),
        StandIn(m, hidden_from, 80, tuple(-o), "skin"),
    )
    model, frames = simulate_sequence(
        Scenario(n_frames=100, n_occluded=0, n_distractors=4, events=events), seed=seed
    )
    res = evaluate(model, frames)
    taken = _stand_in_frames(res, frames, m)
    assert not _confident(res, taken, m).any(), (
        f"a stand-in guessed confidently in frames {np.flatnonzero(taken)}"
    )
    others = np.delete(res.marker_right, m, axis=1)
    assert others.all(axis=1).mean() >= 0.99


def test_3_a_skin_glint_near_a_marker_hidden_at_startup_is_not_adopted_for_good() -> None:
    # the old labeller adopted the glint at start-up in 5 of these 12 sequences and never labelled the marker;
    # now the glint is never taken with confidence, and the marker is labelled once it is visible, except where
    # the glint stays as likely as the marker under the model (then both are left out: ambiguous)
    found = 0
    for seed in range(12):
        rng = np.random.default_rng(300 + seed)
        m = int(rng.integers(10))
        offset = tuple(unit(rng.normal(size=3)) * rng.uniform(11.0, 13.0))
        events = (Hide((m,), 0, 60), StandIn(m, 0, 150, offset, "skin"))
        scenario = Scenario(n_frames=150, n_occluded=0, n_distractors=4, events=events)
        model, frames = simulate_sequence(scenario, seed=seed)
        res = evaluate(model, frames)
        taken = _stand_in_frames(res, frames, m)
        assert not _confident(res, taken, m).any(), (
            f"seed {seed}: glint taken confidently in {np.flatnonzero(taken)}"
        )
        # the real marker labelled once visible (a few frames to be sure)
        found += res.marker_right[70:, m].mean() >= 0.98
    assert found >= 11


def test_4_probation_keeps_true_markers_under_a_deformation_growing_to_three_times() -> None:
    # the old start-up probation reverted true markers as the deformation tripled and never found them again
    # (fully right 0.16-0.99 over these seeds, 0.80 on average); a marker that reappears under a deformation
    # three times the start-up one may still take a few frames to be sure of (missing, never wrong)
    fractions = []
    for seed in range(6):
        scenario = Scenario(n_frames=150, deform_knots=((0.0, 5.0), (0.4, 15.0), (1.0, 15.0)))
        model, frames = simulate_sequence(scenario, seed=seed)
        res = evaluate(model, frames)
        assert not (res.frame_wrong & (res.frame_confidence >= STEER)).any(), f"seed {seed}"
        assert res.correct_fraction >= 0.9, f"seed {seed}: {res.correct_fraction:.3f}"
        fractions.append(res.correct_fraction)
    assert np.mean(fractions) >= 0.96


@pytest.mark.parametrize("seed", range(8))
def test_5_markers_returning_after_the_deformation_changed_are_found_at_once(seed) -> None:
    # six of ten markers hidden while the deformation triples: the old labeller searched for them around their
    # old places only and kept tracking four (rigid registration); here the group is found again within three
    # frames (a search by the model distances with the four fixed), enough of it for the TPS (>= 8 of 10)
    rng = np.random.default_rng(500 + seed)
    hidden = tuple(int(i) for i in rng.choice(10, 6, replace=False))
    knots = ((0.0, 5.0), (40 / 149, 5.0), (100 / 149, 15.0), (1.0, 15.0))
    scenario = Scenario(n_frames=150, n_occluded=0, deform_knots=knots, events=(Hide(hidden, 40, 100),))
    model, frames = simulate_sequence(scenario, seed=seed)
    res = evaluate(model, frames)
    found = res.labelled[103:].sum(axis=1)
    assert found.min() >= 8, f"markers labelled after the return: {found.tolist()}"
    assert not (res.frame_wrong & (res.frame_confidence >= STEER)).any()
