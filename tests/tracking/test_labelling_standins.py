"""Place probation must not let the others' residuals explain away a stand-in when all they show is the noise.

The "others' deformation" explanation of a marker's offset from its place (test_labelling_readmission.py) compared
the steady others' residual scale about their rigid map with the point noise estimate. That estimate comes from
norms and is low for a stereo point that scatters most along the line of sight: with 0.15 mm of depth scatter
over 0.05 mm of noise it is 0.08 mm, the others' residuals exceed it with no deformation, and 0253e9b kept a point
moved 0.6-0.8 mm off its marker's place among others that stayed rigid. The residual scale that the same kind of
map shows from frame to frame (`LabelState.rigid_scale_mm`) is what the noise explains.
"""

from __future__ import annotations

import numpy as np
import pytest

from tracking.labelling import LabelConfig, label_markers
from tracking.labelling_eval import Scenario, simulate_sequence

CHANGE = 40  # the frame marker 2's point moves off
FRAMES = 100
DIRECTION = np.array([0.48, -0.6, 0.64]) / np.linalg.norm([0.48, -0.6, 0.64])


def _own(seed: int, offset_mm: float, depth_sd_mm: float) -> np.ndarray:
    """Per frame whether marker 2 is labelled at its own point, its point moved offset_mm off from CHANGE on, every
    point scattered by depth_sd_mm along the line of sight (the camera's z) over 0.05 mm of noise per axis; no
    label wrong anywhere before CHANGE."""
    scenario = Scenario(n_frames=FRAMES, n_occluded=0, n_distractors=0, noise_mm=0.05, tool=False)
    model, frames = simulate_sequence(scenario, seed=seed)
    rng = np.random.default_rng([seed, 5])
    state = None
    own = np.zeros(FRAMES, dtype=bool)
    for f, fr in enumerate(frames):
        p = fr.points_mm.copy()
        p[:, 2] += rng.normal(scale=depth_sd_mm, size=len(p))
        if f >= CHANGE:
            p[fr.truth[2]] += offset_mm * DIRECTION
        res, state = label_markers(p, model, state, LabelConfig(), signatures=fr.signatures)
        lab = np.asarray(res.labels)
        own[f] = lab[2] == fr.truth[2]
        if f < CHANGE:
            assert ((lab < 0) | (lab == fr.truth)).all(), f"wrong label in frame {f}"
    return own


@pytest.mark.parametrize(("seed", "offset_mm"), [(0, 0.6), (1, 0.8), (0, 1.2), (1, 1.2)])
def test_a_point_moved_off_among_rigid_others_under_depth_scatter_is_judged_a_stand_in(
    seed, offset_mm
) -> None:
    # 0253e9b kept (0, 0.6) and (1, 0.8) in every frame: the depth scatter counted as the others' deformation
    own = _own(seed, offset_mm, 0.15)
    assert own[:CHANGE].all()
    assert own[CHANGE + 3 : CHANGE + 12].mean() <= 0.2, (
        f"kept in frames {(CHANGE + np.flatnonzero(own[CHANGE:])).tolist()}"
    )


@pytest.mark.parametrize("seed", [0, 1])
def test_the_same_depth_scatter_alone_leaves_every_marker_labelled(seed) -> None:
    own = _own(seed, 0.0, 0.15)
    assert own.mean() >= 0.95, f"left out in frames {np.flatnonzero(~own).tolist()}"
