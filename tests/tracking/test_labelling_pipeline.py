"""The labelling and confidence parts of tracking/pipeline.py on rendered stereo pairs: image signatures, per-marker
confidence, the uncertain flag, flagged (touching) blobs kept out of the tool and breast fits (issue 12, failure
6), and two of the issue's failures end to end through the optics."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest

import tracking.pipeline as pipeline_module
from app.recording.payloads import frame_result_payload as result_to_json
from tracking.pipeline import PipelineConfig, point_signatures, process_frame
from tracking.sim.camera import RenderConfig, project_points, render_stereo


def test_frame_result_carries_per_marker_confidence_and_is_certain_on_a_clean_frame(frame, context):
    result, _ = process_frame(frame.left, frame.right, context=context, config=PipelineConfig(), state=None)
    assert result.marker_confidence.shape == (10,)
    assert np.all(result.marker_confidence > 0.9)
    assert result.confidence > 0.9 and not result.uncertain and result.uncertain_reason == ""
    assert result.ambiguous == ()
    assert result.lesions[0].labelling_error_mm < 0.5
    doc = result_to_json(result)
    assert len(doc["marker_confidence"]) == 10 and doc["uncertain"] is False
    assert "labelling_error_mm" in doc["lesions"][0] and doc["tool"]["left_out"] == []


def test_point_signatures_are_steady_per_marker_and_tell_the_tool_apart(pipeline_frame, frame, context):
    sigs = []
    for frame_seed in (None, 1, 2):  # the same scene under fresh sensor noise
        f = frame if frame_seed is None else pipeline_frame(frame_seed=frame_seed)
        result, _ = process_frame(f.left, f.right, context=context, config=PipelineConfig(), state=None)
        sig = point_signatures(result.points, result.blobs_left, result.blobs_right, context.rig)[:, 0]
        assert np.all(result.labels >= 0)
        sigs.append((sig[result.labels], sig[result.tool.point_indices]))
    markers = np.array([m for m, _ in sigs])
    tool = np.array([t for _, t in sigs])
    # a sphere's apparent radius (mm) under the auto cut: about the 5 mm of the skin markers, and steady
    # frame to frame for each marker (what the labeller compares a point with)
    assert np.all(np.abs(markers - 5.0) < 1.5) and np.ptp(markers, axis=0).max() < 0.2
    # the tool's 6.5 mm spheres look larger than the skin markers on average
    assert tool.mean() > markers.mean() + 1.0 and np.ptp(tool, axis=0).max() < 0.2


def test_too_few_markers_make_the_frame_uncertain(pipeline_frame, frame, context):
    hidden = pipeline_frame(hidden=(0, 2, 4, 6, 8, 9))
    result, _ = process_frame(hidden.left, hidden.right, context=context, config=PipelineConfig(), state=None)
    # four markers from scratch: not enough to check each against the others; nothing is guessed
    assert np.all(result.labels == -1) and result.uncertain and "no registration" in result.uncertain_reason


# ------------------------------------------------------------------------------ failure 6: a tool marker overlap


def _overlap_scene(frame, *, skin: int = 7, tool_marker: int = 2, gap_px: float = -14.0):
    """The tool moved (in depth as it was) so that `tool_marker`'s left disc overlaps skin marker `skin`'s by
    -gap_px px: in the right image they are apart (different depths, different disparities)."""
    T = frame.truth.T_camera_tool
    tool_cam = frame.tool.markers_mm @ T[:3, :3].T + T[:3, 3]
    k = frame.calib.K_left
    uv_all = project_points(frame.calib, frame.truth.markers_mm)
    uv_s = uv_all[skin]
    others = np.delete(uv_all, skin, axis=0)
    away = uv_s - others[np.argmin(np.linalg.norm(others - uv_s, axis=1))]
    away /= np.linalg.norm(away)
    z_t = tool_cam[tool_marker][2]
    r_s = k[0, 0] * 5.0 / frame.truth.markers_mm[skin][2]
    r_t = k[0, 0] * frame.tool.marker_radius_mm / z_t
    uv_t = uv_s + (r_s + r_t + gap_px) * away
    target = np.array([(uv_t[0] - k[0, 2]) / k[0, 0] * z_t, (uv_t[1] - k[1, 2]) / k[1, 1] * z_t, z_t])
    moved = T.copy()
    moved[:3, 3] += target - tool_cam[tool_marker]
    tool_now = frame.tool.markers_mm @ moved[:3, :3].T + moved[:3, 3]
    centres = np.vstack([frame.truth.markers_mm[frame.truth.visible], tool_now])
    radii = np.concatenate(
        [np.full(int(frame.truth.visible.sum()), 5.0), np.full(4, frame.tool.marker_radius_mm)]
    )
    left, right = render_stereo(frame.calib, centres, radii, rng=np.random.default_rng(1))
    tip = moved[:3, :3] @ frame.tool.tip_mm + moved[:3, 3]
    return left, right, tip, centres, radii


def _with_flags(flags):
    """A track_stereo that ORs flags(points) into the points' flags."""
    real = pipeline_module.track_stereo

    def track(*args, **kwargs):
        out = real(*args, **kwargs)
        pts = out.points
        old = np.zeros(len(pts.points_mm), dtype=bool) if pts.flagged is None else np.asarray(pts.flagged)
        new = dataclasses.replace(pts, flagged=old | np.asarray(flags(pts), dtype=bool))
        return dataclasses.replace(out, points=new)

    return track


def test_6_a_tool_marker_overlapping_a_skin_marker_in_one_image_does_not_bias_the_tool_pose(frame, context):
    left, right, tip, _, _ = _overlap_scene(frame, skin=0, tool_marker=1, gap_px=-14.0)
    first, state = process_frame(
        frame.left, frame.right, context=context, config=PipelineConfig(), state=None, t_capture=0.0
    )
    # the merged blob is flagged or its tool marker disagrees with the other three (leave-one-out): the pose
    # comes from the other three (on 2ebb838: tip 1.11 mm off, FRE 0.38 mm, kept)
    result, _ = process_frame(
        left, right, context=context, config=PipelineConfig(), state=state, t_capture=0.03
    )
    assert result.tool is not None
    assert result.tool.n_markers == 3 and result.tool.left_out == (1,)
    assert np.linalg.norm(result.tool.tip_mm - tip) < 0.5
    assert first.tool.left_out == ()


def test_6_flagged_points_are_left_out_of_the_tool_fit(frame, context):
    # touching, not merged: the detector flags both blobs itself
    left, right, tip, _, _ = _overlap_scene(frame, skin=1, tool_marker=1, gap_px=1.0)
    result, _ = process_frame(left, right, context=context, config=PipelineConfig(), state=None)
    assert result.points.flagged.any()
    assert result.tool is not None and 1 in result.tool.left_out and result.tool.n_markers == 3
    assert np.linalg.norm(result.tool.tip_mm - tip) < 0.5
    # the skin marker it touches is labelled but left out of the breast registration (enough others remain)
    touching = [a for a in range(10) if result.labels[a] >= 0 and result.points.flagged[result.labels[a]]]
    assert touching and not result.registration.used[touching].any()
    assert "touch another blob: not fitted" in result.uncertain_reason or not result.uncertain


def test_6_no_overlap_of_the_tool_with_a_skin_marker_gives_a_biased_tool_pose(frame, context):
    """Every placement of a tool marker over a skin marker, merged to just apart: the tool is lost or right."""
    _, state = process_frame(frame.left, frame.right, context=context, config=PipelineConfig(), state=None)
    errors = []
    for skin in (0, 2, 9):
        for tool_marker in range(4):
            for gap in (-14.0, -6.0, 1.0):
                left, right, tip, _, _ = _overlap_scene(frame, skin=skin, tool_marker=tool_marker, gap_px=gap)
                res, _ = process_frame(left, right, context=context, config=PipelineConfig(), state=state)
                if res.tool is not None:
                    errors.append(float(np.linalg.norm(res.tool.tip_mm - tip)))
    assert len(errors) >= 6, errors  # some poses are found (the test is not vacuous)
    assert max(errors) < 0.75, errors


def test_flagged_markers_are_fitted_only_when_too_few_others_remain(frame, context, monkeypatch):
    # every blob flagged: the registration needs them, uses them, and says the frame is uncertain
    monkeypatch.setattr(
        pipeline_module, "track_stereo", _with_flags(lambda pts: np.ones(len(pts.points_mm), bool))
    )
    result, _ = process_frame(frame.left, frame.right, context=context, config=PipelineConfig(), state=None)
    assert result.registration is not None and result.registration.n_markers == 10
    assert result.uncertain and "touch another blob and are fitted" in result.uncertain_reason


# ------------------------------------------------------------------------------ end to end, rendered


@pytest.mark.parametrize("appearance", ["sharp", "soft"])
def test_end_to_end_a_smaller_reflection_beside_a_hidden_marker_is_never_taken_confidently(appearance):
    from tracking.labelling_eval import Hide, Scenario, StandIn, simulate_sequence
    from tracking.labelling_suite import evaluate_rendered

    m = 3
    events = (Hide((m,), 10, 50), StandIn(m, 10, 50, (1.5, 1.0, 0.0), "camera", 3.0))
    scenario = Scenario(n_frames=60, n_occluded=0, n_distractors=2, events=events)
    model, frames = simulate_sequence(scenario, seed=2)
    res = evaluate_rendered(model, frames, scenario, appearance=appearance, seed=2)
    assert not (res.frame_wrong & (res.frame_confidence >= 0.5)).any()
    assert res.frame_right[:10].all() and res.frame_right[55:].all()


def test_end_to_end_a_glint_near_a_marker_hidden_at_start_up_is_not_adopted():
    from tracking.labelling_eval import Hide, Scenario, StandIn, simulate_sequence
    from tracking.labelling_suite import evaluate_rendered

    m = 6
    events = (Hide((m,), 0, 30), StandIn(m, 0, 60, (8.0, -8.0, 3.0), "skin"))
    scenario = Scenario(n_frames=60, n_occluded=0, n_distractors=2, events=events)
    model, frames = simulate_sequence(scenario, seed=4)
    res = evaluate_rendered(model, frames, scenario, appearance="sharp", seed=4)
    assert not (res.frame_wrong & (res.frame_confidence >= 0.5)).any()
    assert res.marker_right[40:, m].all()


def test_appearances_render_differently():
    from tracking.labelling_suite import APPEARANCES

    (a, _), (b, _) = APPEARANCES["sharp"], APPEARANCES["soft"]
    assert isinstance(a, RenderConfig) and a != b


def test_four_equally_noisy_tool_markers_are_all_fitted_and_a_lone_outlier_is_not(frame):
    from tracking.pipeline import _tool_markers_to_fit

    tool = frame.tool
    markers = np.asarray(tool.markers_mm, dtype=float)
    centre = markers.mean(axis=0)
    idx = np.arange(4)
    flagged = np.zeros(4, dtype=bool)
    # a 2 % scale error: every marker is about as far from where the other three put it (> tool_loo_mm), and no
    # three agree better than the four. Leaving one out would only make the pose (and the tip) worse.
    scaled = centre + 1.02 * (markers - centre)
    fitted, out = _tool_markers_to_fit(scaled, flagged, idx, tool, loo_mm=0.4)
    assert out == () and fitted.all()
    # one marker displaced 1.5 mm (a blob merged with a neighbour): the other three agree, and it is the one left
    # out, whichever marker and direction (it pulls every fit it is in, so another marker can lie farther from
    # its three's prediction than it does)
    for k in range(4):
        for axis in range(3):
            biased = markers.copy()
            biased[k, axis] += 1.5
            fitted, out = _tool_markers_to_fit(biased, flagged, idx, tool, loo_mm=0.4)
            assert out == (k,) and not fitted[k], (k, axis, out)
