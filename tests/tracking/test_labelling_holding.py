"""Frames the issue-12 suite lost where the scene was unambiguous (session 3), each as a sequence that the labeller
of 364cb37 gets wrong: a track ended when only 2-3 markers were in view (4 cannot be labelled from scratch), a
true marker dropped as "static" half-way between where it was and where the others put it under 0.6 mm noise,
a returning marker left ambiguous beside a reflection fixed in the room, and a tracked marker dropped after one
noisy measurement and re-found from it.
"""

from __future__ import annotations

import numpy as np
import pytest

from tracking.labelling_eval import Hide, Scenario, evaluate, simulate_sequence
from tracking.labelling_suite import CASES, STEERING_THRESHOLD, evaluate_rendered


def _case(name: str):
    return next(c for c in CASES if c.name == name)


@pytest.mark.parametrize("seed", range(3))
@pytest.mark.parametrize("in_view", [2, 3])
def test_an_established_track_is_held_while_only_two_or_three_markers_are_in_view(seed, in_view) -> None:
    # 364cb37: the track ended when fewer than 4 markers were left, and a start-up needs 5: every frame of the
    # 30-frame dip lost (and, in one sequence, 23 frames wrong after it)
    hidden = tuple(range(10 - in_view))
    scenario = Scenario(n_frames=90, n_occluded=0, events=(Hide(hidden, 30, 60),))
    model, frames = simulate_sequence(scenario, seed=seed)
    res = evaluate(model, frames)
    assert res.frame_right[30:60].all(), f"lost in frames {30 + np.flatnonzero(~res.frame_right[30:60])}"
    assert not res.frame_wrong.any()
    assert res.frame_right[60:80].all()  # the markers that return are found at once


def test_the_rendered_group_return_keeps_its_track_while_two_to_four_markers_are_triangulated() -> None:
    # rendered (sharp), seed 0: six markers hidden from frame 32; of the four left, 2-3 are triangulated until
    # frame 56 (one merges with a reflection in the images); 364cb37 lost all of frames 32-79
    scenario = _case("6 return after deformation").make(0, 120)
    model, frames = simulate_sequence(scenario, seed=0)
    res = evaluate_rendered(model, frames[:60], scenario, appearance="sharp", seed=0)
    assert res.frame_right[32:56].mean() >= 0.95, f"lost {32 + np.flatnonzero(~res.frame_right[32:56])}"
    assert not res.frame_wrong.any()
    assert not (res.frame_wrong & (res.frame_confidence >= STEERING_THRESHOLD)).any()


def test_a_true_marker_half_way_between_its_old_place_and_its_prediction_is_not_dropped_as_static() -> None:
    # "noise 0.6 mm", seed 0: at frame 97 the drift check took marker 2 for a reflection fixed in the room (its
    # block mean 2.02 mm off where the others put it, 1.98 mm from where it was 20 frames before, while the
    # breast carried it 3.97 mm): dropped and banned, it stayed missing for 8 frames
    scenario = _case("noise 0.6 mm").make(0, 200)
    model, frames = simulate_sequence(scenario, seed=0)
    res = evaluate(model, frames[:110])
    assert res.frame_right[95:110].all(), f"lost in frames {95 + np.flatnonzero(~res.frame_right[95:110])}"
    assert not res.frame_wrong.any()


def test_a_reflection_fixed_in_the_room_is_no_rival_of_a_marker_that_returns_beside_it() -> None:
    # "4 occluded", seed 0: marker 1 returned at frame 120 with a static reflection of a marker's size 7.5 mm
    # from it (the prediction from 80 frames before, 2.5-4 mm per axis, could not tell them apart): left
    # ambiguous for all 40 frames it was in view, while the breast carried its place away from the reflection
    scenario = _case("4 occluded").make(0, 200)
    model, frames = simulate_sequence(scenario, seed=0)
    res = evaluate(model, frames[:160])
    assert res.frame_right[120:160].mean() >= 0.9, f"lost {120 + np.flatnonzero(~res.frame_right[120:160])}"
    assert not res.frame_wrong.any()


def test_a_tracked_marker_after_one_noisy_measurement_is_followed_from_its_recent_mean_place() -> None:
    # "noise 0.6 mm", seed 1: marker 5 measured 2.24 mm off at frame 82 and 1.74 mm off the other way at 83: the
    # 3.9 mm jump restarted its track, it was dropped, and its re-finding predicted from the frame-82 outlier
    # (2.6 mm off) left it missing for 8 frames (and marker 9 for 5 frames at 74)
    scenario = _case("noise 0.6 mm").make(1, 200)
    model, frames = simulate_sequence(scenario, seed=1)
    res = evaluate(model, frames[:100])
    assert res.frame_right[70:80].sum() >= 9 and res.frame_right[81:100].all(), (
        f"lost {np.flatnonzero(~res.frame_right[70:100]) + 70}"
    )
    assert not res.frame_wrong.any()
