"""app.ui.viewer / app.ui.gui / app.ui.scene / app.ui.audio without a browser: a real viser server, a real SharedState
holding a real FrameResult; handle values set from Python fire the same callbacks as the browser does."""

from __future__ import annotations

import dataclasses
import json
import threading
import time

import numpy as np
import pytest
from viser import _messages

from app.sim.snapshot import STILL
from app.ui import audio, gui, scene
from app.ui.viewer import Viewer

MM = scene.MM


class RecordingConnection:
    """Stands in for one browser's websocket: records the messages the viewer queues for it."""

    def __init__(self) -> None:
        self.messages: list = []
        self.lock = threading.Lock()

    def queue_message(self, message) -> None:
        with self.lock:
            self.messages.append(message)


class FakeClient:
    def __init__(self, client_id: int) -> None:
        self.client_id = client_id
        self._websock_connection = RecordingConnection()

    def js(self) -> list[str]:
        return [
            m.source
            for m in self._websock_connection.messages
            if isinstance(m, _messages.RunJavascriptMessage)
        ]


def _cue_payloads(client: FakeClient) -> list[dict]:
    out = []
    for src in client.js():
        if "breastnav.cue(" in src:
            out.append(json.loads(src.split("breastnav.cue(", 1)[1].rsplit(");", 1)[0]))
    return out


@pytest.fixture()
def control(viser_server, app_state):
    return Viewer(viser_server, app_state, controls=True)


# ------------------------------------------------------------------------------------------------ the scene


def test_scene_shows_the_frame_result(control, app_state, app_parts):
    r = app_parts.result
    assert r.tool is not None, "fixture precondition: the tool is tracked"
    assert r.lesions, "fixture precondition: a lesion estimate"
    control.publish_once(heavy=True)
    s = control.scene
    labelled = r.points.points_mm[r.labels[r.labels >= 0]]
    assert s.labelled.visible
    np.testing.assert_allclose(s.labelled.points, labelled * MM, atol=1e-6)
    assert (s.labelled.colors == np.array(gui.colors.LABELLED, np.uint8)).all()
    assert len(r.spurious) == STILL.n_distractors, "fixture precondition: the stray reflections are spurious"
    np.testing.assert_allclose(s.spurious.points, r.points.points_mm[list(r.spurious)] * MM, atol=1e-6)
    assert s.spurious.visible and not s.missing.visible
    np.testing.assert_allclose(s.tool_frame.position, r.tool.T_camera_tool[:3, 3] * MM, atol=1e-9)
    np.testing.assert_allclose(s.needle.points[0, 1], r.tool.tip_mm * MM, atol=1e-6)
    hub = r.tool.tip_mm - r.tool.axis / np.linalg.norm(r.tool.axis) * app_parts.tool.needle_length_mm
    np.testing.assert_allclose(s.needle.points[0, 0], hub * MM, atol=1e-6)
    target = r.lesions[0]
    core, err = s.lesions[target.name]
    np.testing.assert_allclose(core.position, target.estimate_mm * MM, atol=1e-9)
    assert err.visible and err.opacity < 1.0
    assert err.radius == pytest.approx(max(0.5, target.expected_error_mm) * MM)
    d = np.linalg.norm(target.estimate_mm - r.tool.tip_mm)
    assert s.distance_label.visible and s.distance_label.text == f"{d:.1f} mm"
    assert s.surface is not None and s.surface.visible
    np.testing.assert_allclose(s.surface.vertices, r.surface_camera_mm * MM, atol=1e-5)
    assert "Tool** visible" in control.gui.status.content
    assert f"{len(app_parts.model.markers_mm) - len(r.missing)}/{len(app_parts.model.markers_mm)} seen" in (
        control.gui.status.content
    )


def test_tip_line_follows_the_selected_lesion(control, app_state, app_parts):
    r = app_parts.result
    names = [les.name for les in r.lesions]
    if len(names) < 2:
        pytest.fail(f"fixture precondition: two lesion estimates, got {names}")
    control.gui.lesion.value = names[1]
    assert app_state.params().lesion == names[1]
    control.publish_once(heavy=True)
    les = r.lesions[1]
    np.testing.assert_allclose(control.scene.tip_to_lesion.points[0, 1], les.estimate_mm * MM, atol=1e-6)
    assert control.scene.lesions[names[1]][1].visible and not control.scene.lesions[names[0]][1].visible


def test_missing_marker_drawn_at_its_predicted_position(viser_server, make_app_parts):
    from app.runtime.state import SharedState, default_params

    parts = make_app_parts(hide_marker=2)
    r = parts.result
    assert 2 in r.missing and r.registration is not None
    state = SharedState(model=parts.model, calib=parts.calib, tool=parts.tool, params=default_params())
    state.update(result=r)
    v = Viewer(viser_server, state, controls=False)
    v.publish_once(heavy=True)
    predicted = r.registration.apply(parts.model.markers_mm[list(r.missing)])
    assert v.scene.missing.visible
    np.testing.assert_allclose(v.scene.missing.points, predicted * MM, atol=1e-6)
    assert "missing 1" in v.gui.status.content


def test_no_result_hides_the_live_view(viser_server, app_parts):
    from app.runtime.state import SharedState, default_params

    state = SharedState(
        model=app_parts.model, calib=app_parts.calib, tool=app_parts.tool, params=default_params()
    )
    v = Viewer(viser_server, state, controls=True)
    v.publish_once(heavy=True)
    s = v.scene
    assert not (s.labelled.visible or s.tool_frame.visible or s.needle.visible or s.distance_label.visible)
    assert s.surface is not None and not s.surface.visible
    assert "no tracking result yet" in v.gui.status.content


def test_camera_frusta_from_the_calibration(control, app_parts):
    c = app_parts.calib
    right = control.scene.frustum_right
    np.testing.assert_allclose(right.position, -(c.R.T @ np.asarray(c.T).reshape(3)) * MM, atol=1e-9)
    assert control.scene.frustum_left.fov == pytest.approx(scene.vertical_fov_rad(c))
    assert control.scene.frustum_left.aspect == pytest.approx(c.image_size[0] / c.image_size[1])


def test_mri_model_beside_then_overlaid(control, app_state, app_parts):
    control.publish_once(heavy=True)
    beside = np.array(control.scene.mri_root.position)
    control.gui.mri_placement.value = "overlay"
    over = np.array(control.scene.mri_root.position)
    # Overlaid: the rigid fit puts the model markers onto the tracked ones, as close as the tissue's
    # deformation allows (the best rigid fit onto the TRUE marker positions, plus tracking noise).
    from tracking.registration import fit_rigid

    t = control.scene.T_camera_mri_display
    m = app_parts.result.markers_camera_mm
    ok = np.all(np.isfinite(m), axis=1)
    fitted = app_parts.model.markers_mm[ok] @ t[:3, :3].T + t[:3, 3]
    best = fit_rigid(app_parts.truth.markers_mm[ok], app_parts.model.markers_mm[ok]).residuals_mm.max()
    assert np.max(np.linalg.norm(fitted - m[ok], axis=1)) < best + 0.5
    np.testing.assert_allclose(over, t[:3, 3] * MM, atol=1e-9)
    ev = [e for e in app_state.events_since(0) if e.kind == "mri_placement"]
    assert [e.detail for e in ev] == [{"mode": "overlay"}]
    assert beside[0] < over[0] - 0.05  # beside = at least 5 cm to the camera's left


def test_model_replaced_rebuilds_nodes(control, app_state, app_parts):
    model2 = dataclasses.replace(app_parts.model, lesions=app_parts.model.lesions[:1])
    app_state.replace_model(model2)
    control.publish_once()
    assert control.scene.model is model2
    assert tuple(control.gui.lesion.options) == (app_parts.model.lesions[0].name,)


def test_camera_to_mri_inverts_the_registration(app_parts):
    reg = app_parts.result.registration
    p_mri = np.array([[10.0, 25.0, 5.0], [0.0, 60.0, 0.0], [-30.0, 20.0, 30.0]])
    back = scene.camera_to_mri(reg, reg.apply(p_mri))
    np.testing.assert_allclose(back, p_mri, atol=1e-3)


def test_mri_slice_at_the_tip(viser_server, app_state, app_parts, app_volume):
    vol = app_volume
    v = Viewer(viser_server, app_state, controls=False, volume=vol)
    assert v.gui.inputs() == [] and v.gui.mri_slice is not None
    v.publish_once(heavy=True)
    img = v.gui.mri_slice.image
    assert img.shape == (gui.SLICE_SIZE_PX, gui.SLICE_SIZE_PX, 3)
    assert np.any(np.all(img == np.array(gui.colors.MISSING, np.uint8), axis=-1)), (
        "tip cross (inside the scan)"
    )
    # The tip is outside the skin, aimed at the first lesion: slicing at the lesion itself shows its outline.
    les = app_parts.model.lesions[0]
    at_lesion = gui.mri_slice_image(vol, les.centroid_mm, [(les.centroid_mm, 4.0)], window=(0.0, 300.0))
    assert np.any(np.all(at_lesion == np.array(gui.colors.LESION, np.uint8), axis=-1))
    # Radiological orientation: anterior (+y RAS: the air in front of the breast) at the top, the chest-wall
    # slab (tissue; the phantom's y -97..-61 mm of -128..128) bright near the bottom.
    mid = gui.SLICE_SIZE_PX // 2
    assert at_lesion[8, mid].mean() < 20 and at_lesion[int(0.8 * gui.SLICE_SIZE_PX), mid].mean() > 50
    outside = gui.mri_slice_image(vol, np.array([0.0, 0.0, 500.0]), [], window=(0.0, 300.0))
    assert np.any(np.all(outside == np.array(gui.colors.SPURIOUS, np.uint8), axis=-1)), (
        "tip outside: red cross"
    )


def test_preset_views(app_parts):
    r, c, tool = app_parts.result, app_parts.calib, app_parts.tool
    cam = scene.preset_view("camera", r, c, tool)
    np.testing.assert_allclose(cam.position, 0.0)
    assert cam.fov_rad == pytest.approx(scene.vertical_fov_rad(c))
    needle = scene.preset_view("needle", r, c, tool)
    look = needle.look_at - needle.position
    axis = r.tool.axis / np.linalg.norm(r.tool.axis)
    assert np.degrees(np.arccos(np.dot(look / np.linalg.norm(look), axis))) < 20.0  # down the needle
    np.testing.assert_allclose(needle.look_at, r.tool.tip_mm * MM)
    assert abs(np.dot(needle.up, axis)) < 1e-9 and needle.up[1] < 0  # screen-up is camera -y
    mri_c = np.array([-150.0, 0.0, 400.0])
    over = scene.preset_view("overview", r, c, tool, mri_centre_mm=mri_c)
    hub, tip = scene.needle_segment_mm(r, tool)
    pts = np.array([scene.live_centre_mm(r), mri_c, hub, tip])
    lo, hi = pts.min(axis=0), pts.max(axis=0)
    np.testing.assert_allclose(over.look_at, (0.5 * (lo + hi) + [0.2 * (hi[0] - lo[0]), 0, 0]) * MM)
    assert over.position[1] < over.look_at[1] and over.position[2] < over.look_at[2]  # above, camera side
    side = scene.preset_view("side", r, c, tool)
    assert side.position[0] - side.look_at[0] == pytest.approx(0.35)
    no_tool = dataclasses.replace(r, tool=None)
    with pytest.raises(ValueError, match="needle tool is not visible"):
        scene.preset_view("needle", no_tool, c, tool)
    with pytest.raises(ValueError, match="expected 'overview', 'camera', 'needle' or 'side'"):
        scene.preset_view("top", r, c, tool)


# --------------------------------------------------------------------------------------------- the controls


def test_threshold_slider_sets_the_detector(control, app_state):
    control.gui.threshold.value = 150
    p = app_state.params()
    assert p.blobs.threshold == 150 and isinstance(p.blobs.threshold, int)
    ev = [e for e in app_state.events_since(0) if e.kind == "params"]
    assert ev and ev[-1].source == "gui" and ev[-1].detail["blobs"]["threshold"] == 150


def test_blob_ranges_and_fill(control, app_state):
    control.gui.area.value = (12.0, 900.0)
    control.gui.circularity.value = (0.7, 1.2)
    control.gui.fill.value = 0.6
    b = app_state.params().blobs
    assert (b.min_area_px, b.max_area_px, b.min_circularity, b.max_circularity, b.min_fill) == (
        12.0,
        900.0,
        0.7,
        1.2,
        0.6,
    )
    assert b.threshold == 200  # untouched fields keep their value


def test_rejected_value_is_shown_not_raised(control, app_state):
    before = app_state.params()
    control.gui.area.value = (900.0, 12.0)  # min > max
    assert app_state.params() == before
    assert "Not applied" in control.gui.message.content
    control.gui.area.value = (10.0, 800.0)
    assert control.gui.message.content == ""
    assert app_state.params().blobs.max_area_px == 800.0


def test_guidance_controls(control, app_state):
    control.gui.registration.value = "rigid"
    control.gui.tps_smoothing.value = 2.5
    control.gui.steering.value = False
    control.gui.volume.value = 0.3
    control.gui.muted.value = True
    p = app_state.params()
    assert (p.registration, p.tps_smoothing, p.steering_enabled, p.volume, p.muted) == (
        "rigid",
        2.5,
        False,
        0.3,
        True,
    )


def test_resegment_button_requests_with_threshold(control, app_state):
    control.gui.mri_auto.value = False
    assert control.gui.mri_threshold.disabled is False
    control.gui.mri_threshold.value = 0.42
    control.gui.resegment.value = True  # a click
    assert app_state.params().marker_threshold == pytest.approx(0.42)
    assert app_state.pop_requests() == [("resegment", {"threshold": pytest.approx(0.42)})]
    assert [e.source for e in app_state.events_since(0) if e.kind == "request"] == ["gui"]
    control.gui.mri_auto.value = True
    control.gui.resegment.value = True
    assert app_state.pop_requests() == [("resegment", {"threshold": None})]
    assert app_state.params().marker_threshold is None


def test_controls_follow_changes_made_elsewhere(control, app_state, app_parts):
    second = app_parts.model.lesions[1].name
    b = dataclasses.replace(app_state.params().blobs, threshold=120, min_fill=0.3)
    app_state.set_params("session", blobs=b, registration="rigid", lesion=second, marker_threshold=0.25)
    control.publish_once(heavy=True)
    g = control.gui
    assert (g.threshold.value, g.fill.value, g.registration.value, g.lesion.value) == (
        120,
        0.3,
        "rigid",
        second,
    )
    assert g.mri_auto.value is False and g.mri_threshold.value == 0.25
    # Re-applying the same values through the callbacks logs nothing new.
    assert [e.source for e in app_state.events_since(0) if e.kind == "params"] == ["session"]


def test_camera_images_show_blobs(control, app_parts):
    control.publish_once(heavy=True)
    img = control.gui.image_left.image
    h, w = app_parts.images[0].shape
    assert img.shape == (round(h * gui.IMAGE_WIDTH_PX / w), gui.IMAGE_WIDTH_PX, 3)
    # Matched blobs are circled in the labelled colour.
    assert np.any(np.all(img == np.array(gui.colors.LABELLED, np.uint8), axis=-1))


def test_blob_image_rejects_colour_input():
    with pytest.raises(ValueError, match=r"camera image must be \(H, W\) grey"):
        gui.blob_image(np.zeros((10, 10, 3), np.uint8), None, None)


# ---------------------------------------------------------------------------------------------- observers


def test_observer_has_no_inputs(viser_server, app_state):
    v = Viewer(viser_server, app_state, controls=False)
    assert v.gui.inputs() == []
    # Nothing in the server's GUI state is an input (sliders, buttons, dropdowns, checkboxes, numbers, ...).
    assert {type(h).__name__ for h in viser_server.gui._gui_input_handle_from_uuid.values()} == set()
    v.publish_once(heavy=True)
    assert "Tool** visible" in v.gui.status.content


def test_control_panel_has_inputs(control, viser_server):
    assert len(viser_server.gui._gui_input_handle_from_uuid) == len(control.gui.inputs())
    names = {type(h).__name__ for h in control.gui.inputs()}
    assert {"GuiSliderHandle", "GuiMultiSliderHandle", "GuiButtonHandle", "GuiDropdownHandle"} <= names


# ------------------------------------------------------------------------------------------------- audio


def test_cues_go_to_each_client_with_volume_and_mute(control, app_state):
    app_state.add_cue("info", "before the viewer's clients")
    a, b = FakeClient(1), FakeClient(2)
    control._on_connect(a)
    control._on_connect(b)
    assert audio.BOOTSTRAP_JS in a.js() and audio.BOOTSTRAP_JS in b.js()
    control._last_cue_seq = app_state.cues_since(0)[-1].seq
    app_state.add_cue("aligned", "Needle aligned")
    control.publish_once()
    app_state.set_params("test", muted=True, volume=0.4)
    app_state.add_cue("beep", "", pitch_hz=1200.0)
    control.publish_once()
    control.publish_once()  # nothing new: nothing re-sent
    for c in (a, b):
        p = _cue_payloads(c)
        assert [(x["kind"], x["text"], x["muted"]) for x in p] == [
            ("aligned", "Needle aligned", False),
            ("beep", "", True),
        ]
        assert p[0]["volume"] == pytest.approx(0.7) and p[1]["volume"] == pytest.approx(0.4)
        assert p[1]["pitch_hz"] == 1200.0
    control._on_disconnect(b)
    app_state.add_cue("warning", "Tool lost")
    control.publish_once()
    assert len(_cue_payloads(a)) == 3 and len(_cue_payloads(b)) == 2


def test_cue_payload_validates_volume():
    from app.runtime.state import Cue

    cue = Cue(1, 0.0, 0.0, "info", "x")
    with pytest.raises(ValueError, match="volume: expected 0..1"):
        audio.cue_payload(cue, volume=1.5, muted=False)


def test_new_viewer_does_not_replay_old_cues(viser_server, app_state):
    app_state.add_cue("info", "old")
    v = Viewer(viser_server, app_state, controls=False)
    c = FakeClient(5)
    v._on_connect(c)
    v.publish_once()
    assert _cue_payloads(c) == []


# -------------------------------------------------------------------------------------------- status, thread


def test_status_reports_device_and_decision(app_state, app_parts):
    from device.steering import SteeringDecision

    fields = {f.name for f in dataclasses.fields(SteeringDecision)}
    values = dict(
        send=True,
        az_deg=12.34,
        el_deg=-5.0,
        distance_mm=23.4,
        phase="positioning",
        aligned=True,
        reason="",
        clamped=False,
    )
    dec = SteeringDecision(**{k: v for k, v in values.items() if k in fields})
    status = type("S", (), dict(button=True, battery_pct=87.0, az_deg=11.0, el_deg=-4.5))()
    from device.link import LinkStats

    app_state.update(
        decision=dec,
        device=status,
        link_state="up",
        link_stats=LinkStats(sent=10, received=20, reconnects=1, rtt_ms=4.0),
    )
    text = gui.status_markdown(
        app_state.snapshot(), app_state.params(), n_model_markers=len(app_parts.model.markers_mm)
    )
    for part in (
        "link up",
        "button held",
        "battery 87 %",
        "az/el 11.0° / -4.5°",
        "positioning",
        "12.3°",
        "23.4 mm",
        "aligned",
        "30.0 Hz",
        "14 ms",
    ):
        assert part in text, part
    assert text.startswith("### positioning: az 12.3° · el -5.0° · 23.4 mm ✔")  # button held: big, first
    app_state.update(device=type("S", (), dict(button=False, battery_pct=87.0, az_deg=11.0, el_deg=-4.5))())
    text = gui.status_markdown(app_state.snapshot(), app_state.params(), n_model_markers=9)
    assert not text.startswith("###") and "button released" in text


def test_publisher_thread_runs_and_stops(control, app_state):
    control.start()
    deadline = time.monotonic() + 10.0
    while control.publishes < 3 and time.monotonic() < deadline:
        app_state.stop_event.wait(0.02)
    assert control.publishes >= 3 and not control.failed.is_set()
    control.stop(timeout=1.0)
    assert control._thread is None
    n = control.publishes
    app_state.stop_event.wait(0.1)
    assert control.publishes == n


def test_rate_validation(viser_server, app_state):
    with pytest.raises(ValueError, match="rate_hz: expected 0 < rate_hz <= 30"):
        Viewer(viser_server, app_state, controls=False, rate_hz=60.0)


def test_tool_tracked_from_three_markers_draws_three(viser_server, app_parts):
    """point_indices holds -1 for a tool marker not seen: it must not draw the last point in its place."""
    import dataclasses

    from app.runtime.state import SharedState, default_params

    r = app_parts.result
    idx = np.asarray(r.tool.point_indices).copy()
    idx[1] = -1
    r3 = dataclasses.replace(r, tool=dataclasses.replace(r.tool, point_indices=idx, n_markers=3))
    state = SharedState(
        model=app_parts.model, calib=app_parts.calib, tool=app_parts.tool, params=default_params()
    )
    state.update(result=r3)
    v = Viewer(viser_server, state, controls=False)
    v.publish_once(heavy=True)
    np.testing.assert_allclose(v.scene.tool_points.points, r.points.points_mm[idx[idx >= 0]] * MM, atol=1e-6)
