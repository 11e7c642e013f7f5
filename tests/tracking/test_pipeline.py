"""tracking/pipeline.py on stereo pairs of the simulated world (tissue-deformed phantom, needle tool, IR images)."""

from __future__ import annotations

import numpy as np
import pytest

from app.recording.payloads import frame_result_payload as result_to_json
from app.sim.snapshot import snapshot
from tracking.pipeline import PipelineConfig, PipelineContext, PipelineState, process_frame
from tracking.stereo import StereoRig

# `frame`, `context` and `pipeline_frame` (the standard scene of the one world) are in conftest.py.


def test_full_frame(frame, context):
    result, state = process_frame(
        frame.left, frame.right, context=context, config=PipelineConfig(), state=None, index=7
    )
    assert result.index == 7 and isinstance(state, PipelineState) and state.frames == 1
    assert len(result.points.points_mm) == 14 and result.missing == () and result.spurious == ()
    assert result.reacquired
    # every marker labelled, at its true position
    assert np.linalg.norm(result.markers_camera_mm - frame.truth.markers_mm, axis=1).max() < 0.5
    # tool pose from Kabsch on its 4 markers
    assert result.tool is not None
    assert np.linalg.norm(result.tool.tip_mm - frame.truth.tip_mm) < 0.5
    assert (
        np.degrees(
            np.arccos(
                np.clip(result.tool.axis @ (frame.truth.T_camera_tool[:3, :3] @ frame.tool.axis), -1, 1)
            )
        )
        < 0.5
    )
    assert set(result.tool.point_indices.tolist()).isdisjoint(result.labels.tolist())
    # TPS lesion estimate beats the undeformed (rigid-truth) position and comes with its expected error
    reg = result.registration
    assert reg is not None and reg.mode == "tps" and reg.n_markers == 10 and not reg.fell_back
    est = result.lesions[0]
    err = np.linalg.norm(est.estimate_mm - frame.truth.lesion_mm)
    assert err < 2.0 < np.linalg.norm(frame.truth.lesion_undeformed_mm - frame.truth.lesion_mm)
    assert 0.05 < est.expected_error_mm < 1.0
    # the surface is warped and passes close to the markers (7 mm off the skin)
    assert result.surface_camera_mm.shape == frame.model.surface.vertices_mm.shape
    d = np.linalg.norm(result.surface_camera_mm[:, None] - frame.truth.markers_mm[None], axis=-1).min(axis=0)
    assert np.all(d < 15.0)
    assert {"blobs", "stereo", "tool", "labelling", "registration", "lesions", "surface", "total"} <= set(
        result.stage_ms
    )
    assert all(v >= 0 for v in result.stage_ms.values())


def test_second_frame_tracks_without_reacquiring(frame, context):
    config = PipelineConfig()
    r1, s1 = process_frame(frame.left, frame.right, context=context, config=config, state=None)
    r2, s2 = process_frame(frame.left, frame.right, context=context, config=config, state=s1, index=1)
    assert r1.reacquired and not r2.reacquired and s2.frames == 2
    assert np.array_equal(r1.labels, r2.labels)


def test_hidden_markers_are_missing_and_rigid_mode(pipeline_frame, frame, context):
    hidden = pipeline_frame(hidden=(2, 5))
    config = PipelineConfig(registration="rigid")
    result, _ = process_frame(hidden.left, hidden.right, context=context, config=config, state=None)
    assert result.missing == (2, 5)
    assert np.all(np.isnan(result.markers_camera_mm[[2, 5]]))
    assert result.registration.mode == "rigid" and not result.registration.fell_back
    doc = result_to_json(result)
    assert doc["markers"][2] is None and doc["markers"][5] is None and doc["missing"] == [2, 5]
    assert doc["registration"]["mode"] == "rigid"


def test_too_few_markers_fall_back_to_rigid_with_message(pipeline_frame, frame, context):
    # four markers are tracked on from a frame with all ten (from scratch, four would be a guess: see
    # test_labelling_pipeline.py)
    hidden = pipeline_frame(hidden=(0, 2, 4, 6, 8, 9))
    config = PipelineConfig(labelling=PipelineConfig().labelling)
    _, state = process_frame(frame.left, frame.right, context=context, config=config, state=None)
    result, _ = process_frame(hidden.left, hidden.right, context=context, config=config, state=state)
    assert int(np.sum(result.labels >= 0)) == 4
    assert result.registration.mode == "rigid" and result.registration.fell_back
    assert "TPS needs >= 5 markers, 4 found" in result.registration.message


def test_no_tool_in_view(pipeline_frame, frame, context):
    notool = pipeline_frame(with_tool=False)
    result, _ = process_frame(notool.left, notool.right, context=context, config=PipelineConfig(), state=None)
    assert result.tool is None and result.tool_message == "tool not found"
    assert result.missing == () and result_to_json(result)["tool"] is None


def test_points_only_context(frame):
    ctx = PipelineContext(rig=StereoRig.from_calibration(frame.calib), model=None, tool=None)
    result, _ = process_frame(frame.left, frame.right, context=ctx, config=PipelineConfig(), state=None)
    assert len(result.points.points_mm) == 14 and result.registration is None and result.tool is None
    doc = result_to_json(result)
    assert len(doc["points_mm"]) == 14 and doc["lesions"] == []


def test_json_is_plain_and_complete(frame, context):
    import json

    result, _ = process_frame(frame.left, frame.right, context=context, config=PipelineConfig(), state=None)
    doc = result_to_json(result)
    text = json.dumps(doc)  # plain types only
    assert "NaN" not in text
    assert set(doc) >= {
        "points_mm",
        "markers",
        "missing",
        "tool",
        "lesions",
        "confidence",
        "reacquired",
        "stage_ms",
    }
    assert set(doc["tool"]) >= {"T_camera_tool", "tip_mm", "axis", "fre_mm"}
    assert doc["lesions"][0]["name"] == "lesion-1" and len(doc["lesions"][0]["estimate_mm"]) == 3


def test_config_validation():
    with pytest.raises(ValueError, match="labelling_method: expected one of"):
        PipelineConfig(labelling_method="guess")
    with pytest.raises(ValueError, match="registration: expected one of"):
        PipelineConfig(registration="affine")
    with pytest.raises(ValueError, match="fle_mm: expected a number >= 0"):
        PipelineConfig(fle_mm=-1.0)


def test_surface_precomputation_matches_direct_warp(pipeline_frame):
    from tracking.registration import fit_breast

    model = snapshot(3, surface_vertices=500).model
    frame = pipeline_frame()
    ctx = PipelineContext(rig=StereoRig.from_calibration(frame.calib), model=model, tool=None)
    assert ctx.surface_distances_mm.shape == (len(model.surface.vertices_mm), len(model.markers_mm))
    cam = frame.truth.markers_mm.copy()
    cam[4] = np.nan
    reg = fit_breast(model.markers_mm, cam)
    v = model.surface.vertices_mm
    assert np.allclose(reg.apply(v, distances_mm=ctx.surface_distances_mm), reg.apply(v), atol=1e-9)
    with pytest.raises(ValueError, match="distances_mm: expected shape"):
        reg.apply(v, distances_mm=ctx.surface_distances_mm[:, :5])
    # the per-frame warp (one product with the precomputed design) gives the same surface, TPS and rigid, with a
    # marker missing
    for mode in ("tps", "rigid"):
        r = fit_breast(model.markers_mm, cam, mode=mode)
        assert r.mode == mode and not r.used[4]
        assert np.abs(r.apply_design(ctx.surface_design) - r.apply(v)).max() < 1e-6
    with pytest.raises(ValueError, match="design: expected shape"):
        reg.apply_design(ctx.surface_design[:, :5])


def test_bench_sections_report_their_figures():
    """The bench sections run end to end and report what the closing note quotes (no timing assertions)."""
    from app.bench import pipeline as bench_pipeline
    from app.bench import registration as bench_registration

    reg = bench_registration.run(repeats=2, seed=0)
    assert {
        "registration_kabsch",
        "registration_tps_fit",
        "registration_tps_mesh",
        "registration_expected_error",
    } <= set(reg["stages_ms"])
    acc = reg["registration"]["accuracy"]
    assert acc["n_trials"] == 30 and acc["tps"]["mean"] < acc["rigid"]["mean"]
    assert 2.0 < acc["lesion_displacement_mm"]["mean"] < 6.0
    trials = bench_pipeline.image_accuracy_trials(3, seed=0)
    assert trials["n_trials"] == 3 and trials["marker_error_rms_mm"] < 0.5


def test_empty_frame_then_recovery(frame, context):
    blank = np.full_like(frame.left, 12)
    r0, s0 = process_frame(blank, blank, context=context, config=PipelineConfig(), state=None)
    assert len(r0.points.points_mm) == 0 and r0.registration is None and r0.lesions == () and r0.tool is None
    assert r0.missing == tuple(range(10)) and r0.confidence == 0.0
    r1, _ = process_frame(frame.left, frame.right, context=context, config=PipelineConfig(), state=s0)
    assert r1.missing == () and r1.reacquired and r1.lesions


def test_changing_labelling_method_restarts_labelling(frame, context):
    _, s1 = process_frame(frame.left, frame.right, context=context, config=PipelineConfig(), state=None)
    r2, s2 = process_frame(
        frame.left,
        frame.right,
        context=context,
        config=PipelineConfig(labelling_method="paper-permutation"),
        state=s1,
    )
    assert s2.method == "paper-permutation" and s2.frames == 1
    assert np.linalg.norm(r2.markers_camera_mm - frame.truth.markers_mm, axis=1).max() < 0.5


def _render_with_tool_marker_hidden(frame, hidden: int):
    from tracking.sim.camera import render_stereo

    T = frame.truth.T_camera_tool  # noqa: N806
    tool_cam = frame.tool.markers_mm @ T[:3, :3].T + T[:3, 3]
    keep = [k for k in range(4) if k != hidden]
    visible = frame.truth.visible
    centres = np.vstack([frame.truth.markers_mm[visible], tool_cam[keep]])
    radii = np.concatenate(
        [np.asarray(frame.model.marker_radii_mm)[visible], np.full(3, frame.tool.marker_radius_mm)]
    )
    return render_stereo(frame.calib, centres, radii, rng=np.random.default_rng(1))


def test_tool_tracked_from_three_markers_only_after_a_four_marker_pose(frame, context):
    """A tool marker hidden (or merged with a skin marker): the pose follows from the other three, near the
    last 4-marker pose only; from scratch three markers are not trusted."""
    left3, right3 = _render_with_tool_marker_hidden(frame, hidden=2)
    cold, _ = process_frame(
        left3, right3, context=context, config=PipelineConfig(), state=None, t_capture=0.0
    )
    assert cold.tool is None and cold.tool_message == "tool not found"

    first, state = process_frame(
        frame.left, frame.right, context=context, config=PipelineConfig(), state=None, t_capture=1.0
    )
    assert first.tool is not None and first.tool.n_markers == 4
    tracked, state = process_frame(
        left3, right3, context=context, config=PipelineConfig(), state=state, t_capture=1.1
    )
    assert tracked.tool is not None and tracked.tool.n_markers == 3
    assert tracked.tool.point_indices[2] == -1
    assert np.linalg.norm(tracked.tool.tip_mm - frame.truth.tip_mm) < 1.0
    # Too long since the tool was last seen with four markers: not trusted any more.
    late, _ = process_frame(
        left3, right3, context=context, config=PipelineConfig(), state=state, t_capture=5.0
    )
    assert late.tool is None
