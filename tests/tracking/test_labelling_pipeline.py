"""The labelling and confidence parts of tracking/pipeline.py on rendered stereo pairs: image signatures, per-marker
confidence, the uncertain flag, flagged (touching) blobs kept out of the tool and breast fits (issue 12, failure
6), and two of the issue's failures end to end through the optics."""

from __future__ import annotations

import numpy as np
import pytest

import tracking.pipeline as pipeline_module
from app.bench.pipeline import simulated_frame
from tracking.blobs import Blobs, detect_blobs
from tracking.pipeline import PipelineConfig, PipelineContext, point_signatures, process_frame, result_to_json
from tracking.sim.camera import RenderConfig, project_points, render_stereo
from tracking.stereo import StereoRig

SEED = 5


@pytest.fixture(scope="module")
def frame():
    return simulated_frame(SEED)


@pytest.fixture(scope="module")
def context(frame):
    return PipelineContext(rig=StereoRig.from_calibration(frame.calib), model=frame.model, tool=frame.tool)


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


def test_point_signatures_measure_the_sphere_radius(frame, context):
    result, _ = process_frame(frame.left, frame.right, context=context, config=PipelineConfig(), state=None)
    sig = point_signatures(result.points, result.blobs_left, result.blobs_right, context.rig)
    markers = sig[result.labels, 0]
    tool = sig[result.tool.point_indices, 0]
    # breast markers are 5 mm spheres, the tool's 6.5 mm: their signatures tell them apart
    assert np.all(np.abs(markers - 5.0) < 0.4) and np.all(np.abs(tool - 6.5) < 0.5)
    assert np.ptp(markers) < 0.3


def test_too_few_markers_make_the_frame_uncertain(frame, context):
    hidden = simulated_frame(SEED, hidden=(0, 2, 4, 6, 8, 9))
    result, _ = process_frame(hidden.left, hidden.right, context=context, config=PipelineConfig(), state=None)
    # four markers from scratch: not enough to check each against the others; nothing is guessed
    assert np.all(result.labels == -1) and result.uncertain and "no registration" in result.uncertain_reason


# ------------------------------------------------------------------------------ failure 6: a tool marker overlap


def _overlap_scene(frame, *, skin: int = 7, tool_marker: int = 2, gap_px: float = -14.0):
    """The tool moved (in depth as it was) so that `tool_marker`'s left disc overlaps skin marker `skin`'s by
    -gap_px px: in the right image they are apart (different depths, different disparities)."""
    T = frame.T_camera_tool
    tool_cam = frame.tool.markers_mm @ T[:3, :3].T + T[:3, 3]
    k = frame.calib.K_left
    uv_all = project_points(frame.calib, frame.markers_cam)
    uv_s = uv_all[skin]
    others = np.delete(uv_all, skin, axis=0)
    away = uv_s - others[np.argmin(np.linalg.norm(others - uv_s, axis=1))]
    away /= np.linalg.norm(away)
    z_t = tool_cam[tool_marker][2]
    r_s = k[0, 0] * 5.0 / frame.markers_cam[skin][2]
    r_t = k[0, 0] * frame.tool.marker_radius_mm / z_t
    uv_t = uv_s + (r_s + r_t + gap_px) * away
    target = np.array([(uv_t[0] - k[0, 2]) / k[0, 0] * z_t, (uv_t[1] - k[1, 2]) / k[1, 1] * z_t, z_t])
    moved = T.copy()
    moved[:3, 3] += target - tool_cam[tool_marker]
    tool_now = frame.tool.markers_mm @ moved[:3, :3].T + moved[:3, 3]
    centres = np.vstack([frame.markers_cam[frame.visible], tool_now])
    radii = np.concatenate([np.full(int(frame.visible.sum()), 5.0), np.full(4, frame.tool.marker_radius_mm)])
    left, right = render_stereo(frame.calib, centres, radii, rng=np.random.default_rng(1))
    tip = moved[:3, :3] @ frame.tool.tip_mm + moved[:3, 3]
    return left, right, tip, centres, radii


def _flag_touching_from_geometry(calib, centres, radii):
    """detect_blobs, with Blobs.touching set from the rendered geometry: a blob is touching when it lies on a
    disc that overlaps or nearly touches another (the optics issue detects this from the image itself)."""
    discs = {}
    for camera in ("left", "right"):
        uv = project_points(calib, centres, camera=camera)
        k = calib.K_left if camera == "left" else calib.K_right
        pc = centres if camera == "left" else centres @ np.asarray(calib.R).T + np.asarray(calib.T).reshape(3)
        r = k[0, 0] * radii / pc[:, 2]
        d = np.linalg.norm(uv[:, None] - uv[None], axis=2)
        close = (d < r[:, None] + r[None] + 1.5) & ~np.eye(len(uv), dtype=bool)
        discs[camera] = (uv, r, close.any(axis=1))
    calls = {"n": 0}

    def detect(image, config):
        blobs = detect_blobs(image, config)
        uv, r, touching = discs["left" if calls["n"] % 2 == 0 else "right"]
        calls["n"] += 1
        near = np.linalg.norm(blobs.centroids_px[:, None] - uv[None], axis=2) <= r[None] + 2.0
        flag = (near & touching[None]).any(axis=1)
        return Blobs(blobs.centroids_px, blobs.area_px, blobs.circularity, blobs.fill, blobs.radius_px, flag)

    return detect


def test_6_a_tool_marker_overlapping_a_skin_marker_in_one_image_does_not_bias_the_tool_pose(frame, context):
    left, right, tip, _, _ = _overlap_scene(frame)
    first, state = process_frame(
        frame.left, frame.right, context=context, config=PipelineConfig(), state=None, t_capture=0.0
    )
    # no overlap flags from the detector (it does not detect overlaps yet): the leave-one-out check of the four
    # tool markers finds the biased one and fits the other three (on 2ebb838: tip 1.11 mm off, FRE 0.38 mm, kept)
    result, _ = process_frame(
        left, right, context=context, config=PipelineConfig(), state=state, t_capture=0.03
    )
    assert result.tool is not None
    assert result.tool.n_markers == 3 and result.tool.left_out == (2,)
    assert np.linalg.norm(result.tool.tip_mm - tip) < 0.5
    assert first.tool.left_out == ()


def test_6_flagged_points_are_left_out_of_the_tool_fit(frame, context, monkeypatch):
    left, right, tip, centres, radii = _overlap_scene(frame, gap_px=1.0)  # touching, not merged
    monkeypatch.setattr(
        pipeline_module, "detect_blobs", _flag_touching_from_geometry(frame.calib, centres, radii)
    )
    result, _ = process_frame(left, right, context=context, config=PipelineConfig(), state=None)
    assert result.points.flagged.any()
    assert result.tool is not None and 2 in result.tool.left_out and result.tool.n_markers == 3
    assert np.linalg.norm(result.tool.tip_mm - tip) < 0.5
    # the skin marker it touches is labelled but left out of the breast registration (enough others remain)
    touching = [a for a in range(10) if result.labels[a] >= 0 and result.points.flagged[result.labels[a]]]
    assert touching and not result.registration.used[touching].any()
    assert "touch another blob: not fitted" in result.uncertain_reason or not result.uncertain


def test_flagged_markers_are_fitted_only_when_too_few_others_remain(frame, context, monkeypatch):
    # every blob flagged: the registration needs them, uses them, and says the frame is uncertain
    def detect(image, config):
        b = detect_blobs(image, config)
        return Blobs(
            b.centroids_px, b.area_px, b.circularity, b.fill, b.radius_px, np.ones(len(b), dtype=bool)
        )

    monkeypatch.setattr(pipeline_module, "detect_blobs", detect)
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
