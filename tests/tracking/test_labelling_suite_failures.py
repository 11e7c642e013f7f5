"""Failures the issue-12 scenario suite (`tracking.labelling_suite`) measured on db34786, each as the sequence of
the suite case that showed it: a stand-in labelled at >= the steering threshold (two cases), and a wrong
few-marker start-up kept (under its 0.1 cap) after the evidence to revise it came into view.

Sequences of the suite's own cases (`tracking.labelling_suite.CASES`), cut after the frames that went wrong (the
rest of the sequence does not change them).
"""

from __future__ import annotations

import numpy as np
import pytest

from tracking.labelling_eval import Scenario, evaluate, simulate_sequence
from tracking.labelling_suite import CASES, STEERING_THRESHOLD, evaluate_rendered


def _case(name: str):
    return next(c for c in CASES if c.name == name)


def _run(name: str, seed: int, n_frames: int):
    """The suite case's sequence of that seed (200 frames), labelled over its first n_frames."""
    model, frames = simulate_sequence(_case(name).make(seed, 200), seed=seed)
    return evaluate(model, frames[:n_frames])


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


def test_a_few_marker_start_up_that_is_wrong_is_revised_when_the_other_markers_come_back() -> None:
    # rendered (sharp), seed 1: four markers in view (six hidden from frame 32 to 80), the track lost when a tool
    # blob hid one of them; at frame 78 a re-acquisition from scratch matched five points (the four markers in
    # the wrong places) and, held under the start-up cap (0.1), kept them wrong for 24 frames after the six came
    # back at frame 80, when a re-acquisition finds all ten
    scenario = _case("6 return after deformation").make(1, 120)
    model, frames = simulate_sequence(scenario, seed=1)
    res = evaluate_rendered(model, frames[:86], scenario, appearance="sharp", seed=1)
    assert _confidently_wrong(res).size == 0
    assert not res.frame_wrong[80:].any(), f"wrong in frames {80 + np.flatnonzero(res.frame_wrong[80:])}"
    assert res.labelled[81:].sum(axis=1).min() >= 8


def test_a_marker_like_point_that_takes_a_tracked_markers_place_as_it_hides_is_dropped_on_its_mean_offset() -> (
    None
):
    # seed 104 (unseen seeds of the suite's case): marker 2 hides at frame 30 and a reflection of a marker's size
    # 1.7 mm off its place takes its track in the same frame (one frame's offset within a true marker's tails);
    # on 3f4af17 it kept the label at 1.0 for 19 frames until the drift check dropped it. Place probation judges
    # the mean of its offsets from the place of the marker's last frames, with the place's own error modelled
    res = _run("marker-like point 1.5-3 mm", 104, 60)
    wrong = _confidently_wrong(res)
    assert wrong.size <= 2 and (wrong <= 31).all(), f"frames {wrong.tolist()}"
    assert not res.frame_wrong[32:].any()
    # the other markers are kept meanwhile
    assert res.marker_right[:, [0, 1, 3, 4, 5, 6, 7, 8, 9]].all()


@pytest.mark.parametrize("noise_mm", [0.3, 0.6])
def test_place_probation_leaves_true_markers_in_place_under_either_noise(noise_mm) -> None:
    # every marker in view, nothing else: the frames a true marker's point is far off its place by chance (one
    # in a few hundred) must not cost it its label for more than a frame now and then
    for seed in (0, 1):
        scenario = Scenario(n_frames=200, n_occluded=0, n_distractors=0, noise_mm=noise_mm)
        model, frames = simulate_sequence(scenario, seed=seed)
        res = evaluate(model, frames)
        assert not res.frame_wrong.any()
        assert res.frame_right.mean() >= 0.97, f"seed {seed}: {res.frame_right.mean():.3f}"


def test_a_smaller_reflection_taken_for_a_hidden_marker_does_not_teach_it_its_size() -> None:
    # seed 305 (unseen seeds of the suite's case): marker 1 hidden from frame 30, a reflection 30 % smaller than
    # it (3.5 mm against 5) appears 1.4 mm from its place at frame 60 and is taken at 4.9 signature spreads (the
    # veto is 5). On c43573f its sizes then updated the marker's running signature, which soon matched the
    # reflection: it kept the label at 1.0 for 21 frames. A young track does not update the marker's signature
    res = _run("reflection near hidden marker", 305, 90)
    wrong = _confidently_wrong(res)
    assert wrong.size <= 1 and (wrong <= 60).all(), f"frames {wrong.tolist()}"
    assert not res.frame_wrong[61:].any()
