"""The suite's confidently wrong frames (issue 12, measured with `tracking.labelling_suite`), each as the sequence
of the suite case that showed it: the labeller of db34786 labelled a stand-in at >= the steering threshold there.

Point-level sequences of the suite's own cases (`tracking.labelling_suite.CASES`), cut after the frames that went
wrong (the rest of the sequence does not change them).
"""

from __future__ import annotations

import numpy as np

from tracking.labelling_eval import evaluate, simulate_sequence
from tracking.labelling_suite import CASES, STEERING_THRESHOLD


def _case(name: str):
    return next(c for c in CASES if c.name == name)


def _confidently_wrong(res) -> np.ndarray:
    """Frames with a wrong label, the frame or that marker reported at >= the steering threshold."""
    wrong = (res.labels >= 0) & ~res.marker_right
    mc = np.nan_to_num(res.marker_confidence, nan=0.0)
    per_marker = (wrong & (mc >= STEERING_THRESHOLD)).any(axis=1)
    return np.flatnonzero(per_marker | (res.frame_wrong & (res.frame_confidence >= STEERING_THRESHOLD)))


def test_a_marker_like_point_beside_a_marker_just_hidden_is_not_taken_by_the_model_search() -> None:
    # seed 3: a reflection of a marker's size 2.3 mm from marker 0 when it is hidden (frame 30); stage 2 refused
    # it (0.84 under the marker's own recent configuration), the search by model distances then took it at 1.0 in
    # frames 31-33 because its own-configuration check asked only persist_probability (0.8) of it
    scenario = _case("marker-like point 1.5-3 mm").make(3, 200)
    model, frames = simulate_sequence(scenario, seed=3)
    res = evaluate(model, frames[:45])
    assert _confidently_wrong(res).size == 0, f"frames {_confidently_wrong(res).tolist()}"
    # the other markers are kept meanwhile
    assert res.marker_right[:, 1:].all()


def test_a_static_reflection_that_stood_beside_a_returned_marker_is_not_taken_when_the_marker_hides() -> None:
    # seed 0: marker 1 came back into view at frame 120 with a static reflection 8 -> 4.5 mm beside it (both
    # candidates, the marker the likelier, left ambiguous); hidden again at frame 160, the reflection alone was
    # taken for it (by the search by model distances) at 0.9987 for 7 frames
    scenario = _case("4 occluded").make(0, 200)
    model, frames = simulate_sequence(scenario, seed=0)
    res = evaluate(model, frames[:175])
    assert _confidently_wrong(res).size == 0, f"frames {_confidently_wrong(res).tolist()}"
    assert not res.frame_wrong.any()
