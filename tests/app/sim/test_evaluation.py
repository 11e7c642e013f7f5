"""app/sim/evaluation.py: labelling scored against the world's truth, the final error, the session's score."""

from __future__ import annotations

import numpy as np
import pytest

from app.sim.evaluation import (
    TruthScore,
    final_error,
    labelling_correct,
    labelling_errors,
    needle_frame_error,
)
from app.sim.snapshot import snapshot


@pytest.fixture(scope="module")
def scored():
    frame = snapshot(5)
    return frame, frame.process()


def test_labelling_correct_catches_a_swapped_label(scored):
    import dataclasses

    frame, result = scored
    assert labelling_correct(result, frame.truth)
    labels = result.labels.copy()
    labels[[0, 1]] = labels[[1, 0]]
    assert not labelling_correct(dataclasses.replace(result, labels=labels), frame.truth)
    missing = result.labels.copy()
    missing[2] = -1  # a visible marker whose point was there: labelling's miss
    assert not labelling_correct(dataclasses.replace(result, labels=missing), frame.truth)


def test_a_wrong_label_and_a_left_out_marker_are_told_apart_and_a_flagged_point_keeps_its_marker(scored):
    import dataclasses

    frame, result = scored
    assert labelling_errors(result, frame.truth) == (0, 0)
    labels = result.labels.copy()
    labels[[0, 1]] = labels[[1, 0]]
    labels[2] = -1
    assert labelling_errors(dataclasses.replace(result, labels=labels), frame.truth) == (2, 1)
    # marker 3's point 4 mm off (a blob biased by a neighbour): wrong unless the optics flagged it
    pts = result.points
    moved = np.asarray(pts.points_mm, float).copy()
    k = int(result.labels[3])
    moved[k, 2] += 4.0
    biased = dataclasses.replace(result, points=dataclasses.replace(pts, points_mm=moved))
    assert labelling_errors(biased, frame.truth) == (1, 0)
    flags = np.zeros(len(moved), bool)
    flags[k] = True
    flagged = dataclasses.replace(biased, points=dataclasses.replace(pts, points_mm=moved, flagged=flags))
    assert labelling_errors(flagged, frame.truth) == (0, 0)


def test_final_error_is_the_needle_frame_error(scored):
    from tracking.tool import T_tool_needle0

    frame, _ = scored
    fe = final_error(frame.truth)
    d = needle_frame_error(
        frame.truth.lesion_mm, frame.truth.tip_mm, frame.truth.T_camera_tool @ T_tool_needle0(frame.tool)
    )
    assert fe["along"] == pytest.approx(d[2]) and fe["normal"] == pytest.approx(np.hypot(d[0], d[1]))


def test_truth_score_keeps_the_truth_after_the_stop(scored):
    frame, result = scored
    score = TruthScore()
    assert score.summary()["labelling_correct_fraction"] is None
    score.observe(result, frame.truth, result.lesion())
    s = score.summary()
    assert s["labelling_correct_fraction"] == 1.0 and s["final_error_at"] == "end of run"
    score.mark_final()
    score.observe(result, frame.truth, result.lesion())
    s = score.summary()
    assert s["final_error_at"] == "operator stopped" and s["lesion_estimate_error_mm"]["n"] == 2
    assert s["lesion_displacement_mm"] == pytest.approx(frame.truth.lesion_displacement_mm)
