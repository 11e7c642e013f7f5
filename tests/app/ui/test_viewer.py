"""app.ui.viewer / gui / scene / slices without a browser: a real viser server, a real SharedState holding a
real FrameResult; handle values set from Python fire the same callbacks as the browser does."""

from __future__ import annotations

import dataclasses
import json
import math
import re
import threading
import time

import numpy as np
import pytest
from viser import _messages

from app.sim.snapshot import STILL
from app.ui import audio, colors, gui, page, scene, slices, targeting, workflow
from app.ui.guidance import GuidanceConfig, beep_interval_s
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


def _calls(client: FakeClient, fn: str) -> list[dict]:
    out = []
    for src in client.js():
        marker = f"window.breastnav.{fn}("
        if marker in src:
            out.append(json.loads(src.split(marker, 1)[1].rsplit(");", 1)[0]))
    return out


@pytest.fixture()
def control(viser_server, app_state):
    return Viewer(viser_server, app_state, controls=True)


def _in_case(state, *, done: bool = False) -> None:
    """Put the state in the middle of a case (or at its end)."""
    comp = workflow.Completion(10.0, 1.0, 0.5, 0.8, True, "lesion-1") if done else None
    state.update(
        procedure=workflow.ProcedureState(step="done" if done else "insert", t_start=1.0, completion=comp)
    )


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
    assert (s.labelled.colors == np.array(colors.LABELLED, np.uint8)).all()
    assert len(r.spurious) == STILL.n_distractors, "fixture precondition: the stray reflections are spurious"
    np.testing.assert_allclose(s.spurious.points, r.points.points_mm[list(r.spurious)] * MM, atol=1e-6)
    assert s.spurious.visible and not s.missing.visible
    np.testing.assert_allclose(s.tool_frame.position, r.tool.T_camera_tool[:3, 3] * MM, atol=1e-9)
    np.testing.assert_allclose(s.needle.points[0, 1], r.tool.tip_mm * MM, atol=1e-6)
    axis = r.tool.axis / np.linalg.norm(r.tool.axis)
    hub = r.tool.tip_mm - axis * app_parts.tool.needle_length_mm
    np.testing.assert_allclose(s.needle.points[0, 0], hub * MM, atol=1e-6)
    target = r.lesions[0]
    core, err = s.lesions[target.name]
    np.testing.assert_allclose(core.position, target.estimate_mm * MM, atol=1e-9)
    assert err.visible and err.opacity < 1.0
    # the sphere is the total expected error: marker noise, the model's own error and doubtful labels
    assert err.radius == pytest.approx(max(0.5, target.total_error_mm) * MM)
    assert target.total_error_mm >= target.expected_error_mm
    # The needle's path ahead: dashes from the tip along the axis to 15 mm past the lesion's depth.
    path = np.asarray(s.path.points, float).reshape(-1, 3) / MM
    assert s.path.visible
    np.testing.assert_allclose(path[0], r.tool.tip_mm, atol=1e-3)
    rel = path - r.tool.tip_mm
    assert np.max(np.linalg.norm(rel - np.outer(rel @ axis, axis), axis=1)) < 1e-3  # on the axis
    along = float((target.estimate_mm - r.tool.tip_mm) @ axis)
    assert float((rel @ axis).max()) == pytest.approx(along + scene.PATH_AHEAD_MM, abs=0.01)
    assert s.surface is not None and s.surface.visible
    np.testing.assert_allclose(s.surface.vertices, r.surface_camera_mm * MM, atol=1e-5)  # small mesh: as is
    assert "Tool** visible" in control.gui.status.content


def test_live_skin_is_decimated_and_sent_only_when_it_moves(viser_server, app_parts):
    from app.runtime.state import SharedState, default_params
    from app.sim.patient import breast_surface, phantom_patient

    fine = breast_surface(phantom_patient(0, n_markers=9, n_lesions=2, segment=False).body, n_vertices=20000)
    assert len(fine.faces) > scene.DISPLAY_FACES
    model = dataclasses.replace(app_parts.model, surface=fine)
    r = app_parts.result
    warped = r.registration.apply(fine.vertices_mm)
    state = SharedState(model=model, calib=app_parts.calib, tool=app_parts.tool, params=default_params())
    state.update(result=dataclasses.replace(r, surface_camera_mm=warped))
    v = Viewer(viser_server, state, controls=False)
    v.publish_once(heavy=True)
    shown = np.asarray(v.scene.surface.vertices, float) / MM
    assert len(shown) < len(fine.vertices_mm) / 2 and v.sent["mesh"] == 1
    # Each drawn vertex is the mean of the warped vertices it stands for (within float32 rounding).
    from mri.surface import decimate

    _, labels = decimate(fine, scene.DISPLAY_FACES)
    k = int(labels[0])
    np.testing.assert_allclose(shown[k], warped[labels == k].mean(axis=0), atol=1e-3)
    v.publish_once(heavy=True)  # the same result: nothing re-sent
    state.update(result=dataclasses.replace(r, surface_camera_mm=warped + [0.1, 0.0, 0.0]))
    v.publish_once(heavy=True)  # moved 0.1 mm (< MESH_MOVE_MM): not re-sent
    assert v.sent["mesh"] == 1
    state.update(result=dataclasses.replace(r, surface_camera_mm=warped + [1.0, 0.0, 0.0]))
    v.publish_once(heavy=True)
    assert v.sent["mesh"] == 2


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


def test_the_target_is_locked_during_a_case(control, app_state, app_parts):
    names = [les.name for les in app_parts.model.lesions]
    _in_case(app_state)
    control.gui.lesion.value = names[1]
    assert app_state.params().lesion == "" and "cannot change during a case" in control.gui.message.content
    assert control.gui.lesion.value == names[0]  # shown back as it is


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
    assert not (s.labelled.visible or s.tool_frame.visible or s.needle.visible or s.path.visible)
    assert s.surface is not None and not s.surface.visible
    assert "no tracking result yet" in v.gui.status.content


def test_camera_frusta_from_the_calibration(control, app_parts):
    c = app_parts.calib
    right = control.scene.frustum_right
    np.testing.assert_allclose(right.position, -(c.R.T @ np.asarray(c.T).reshape(3)) * MM, atol=1e-9)
    assert control.scene.frustum_left.fov == pytest.approx(scene.vertical_fov_rad(c))
    assert control.scene.frustum_left.aspect == pytest.approx(c.image_size[0] / c.image_size[1])


def _shown_points_mm(control) -> np.ndarray:
    t = control.scene.shown_T
    v = control.scene.model.surface.vertices_mm
    return v @ t[:3, :3].T + t[:3, 3]


def _overlap_in_view(a: np.ndarray, b: np.ndarray, view) -> bool:
    """Do the screen-space bounding boxes of two point sets overlap as seen from `view`?"""
    eye, look, up = (np.asarray(x, float) / MM for x in (view.position, view.look_at, view.up))
    f = (look - eye) / np.linalg.norm(look - eye)
    u = up - f * (up @ f)
    u /= np.linalg.norm(u)
    r = np.cross(f, u)

    def box(p):
        d = p - eye
        z = d @ f
        x, y = (d @ r) / z, (d @ u) / z
        return x.min(), x.max(), y.min(), y.max()

    ax0, ax1, ay0, ay1 = box(a)
    bx0, bx1, by0, by1 = box(b)
    return ax0 < bx1 and bx0 < ax1 and ay0 < by1 and by0 < ay1


def test_mri_model_beside_then_overlaid(control, app_state, app_parts):
    control.publish_once(heavy=True)
    r = app_parts.result
    live = r.surface_camera_mm
    shown = _shown_points_mm(control)
    # Beside: above the live breast, clear of it in every preset view (the side view included).
    for name in ("overview", "camera", "side"):
        view = scene.preset_view(name, r, app_parts.calib, app_parts.tool)
        assert not _overlap_in_view(shown, live, view), (
            f"the MRI copy covers the live breast in the {name} view"
        )
    beside = np.array(control.scene.mri_root.position)
    control.gui.mri_placement.value = "overlay"
    over = np.array(control.scene.mri_root.position)
    # Overlaid: the rigid fit puts the model markers onto the tracked ones, as close as the tissue's
    # deformation allows (the best rigid fit onto the TRUE marker positions, plus tracking noise).
    from tracking.registration import fit_rigid

    t = control.scene.T_camera_mri_display
    m = r.markers_camera_mm
    ok = np.all(np.isfinite(m), axis=1)
    fitted = app_parts.model.markers_mm[ok] @ t[:3, :3].T + t[:3, 3]
    best = fit_rigid(app_parts.truth.markers_mm[ok], app_parts.model.markers_mm[ok]).residuals_mm.max()
    assert np.max(np.linalg.norm(fitted - m[ok], axis=1)) < best + 0.5
    np.testing.assert_allclose(over, t[:3, 3] * MM, atol=1e-9)
    ev = [e for e in app_state.events_since(0) if e.kind == "mri_placement"]
    assert [e.detail for e in ev] == [{"mode": "overlay"}]
    assert beside[1] < over[1] - 0.05  # beside = at least 5 cm up (camera -y)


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


def test_preset_views(app_parts):
    r, c, tool = app_parts.result, app_parts.calib, app_parts.tool
    cam = scene.preset_view("camera", r, c, tool)
    np.testing.assert_allclose(cam.position, 0.0)
    assert cam.fov_rad == pytest.approx(scene.vertical_fov_rad(c))
    # The needle's-eye view looks down the needle from a point on its axis, ahead of the tool's markers.
    needle = scene.preset_view("needle", r, c, tool)
    axis = r.tool.axis / np.linalg.norm(r.tool.axis)
    eye, look = needle.position / MM, needle.look_at / MM
    d = (look - eye) / np.linalg.norm(look - eye)
    assert np.degrees(np.arccos(np.clip(d @ axis, -1, 1))) < 0.01
    off = eye - r.tool.tip_mm
    assert np.linalg.norm(off - (off @ axis) * axis) < 1e-6 and off @ axis == pytest.approx(-25.0)
    markers = r.tool.T_camera_tool[:3, :3] @ tool.markers_mm.T + r.tool.T_camera_tool[:3, 3:4]
    assert np.all((markers.T - eye) @ axis < -tool.marker_radius_mm), "a tool marker is in front of the eye"
    assert abs(np.dot(needle.up, axis)) < 1e-9 and needle.up[1] < 0  # screen-up is camera -y
    # The overview frames the live breast: every warped skin vertex is inside its 50-degree view.
    over = scene.preset_view("overview", r, c, tool)
    eye = over.position / MM
    f = (over.look_at / MM - eye) / np.linalg.norm(over.look_at / MM - eye)
    rel = r.surface_camera_mm - eye
    ang = np.degrees(np.arccos(np.clip((rel @ f) / np.linalg.norm(rel, axis=1), -1, 1)))
    assert ang.max() < 25.0 and over.fov_rad == pytest.approx(math.radians(50.0))
    assert over.position[1] < over.look_at[1] and over.position[2] < over.look_at[2]  # above, camera side
    side = scene.preset_view("side", r, c, tool)
    assert side.position[0] - side.look_at[0] == pytest.approx(0.35)
    no_tool = dataclasses.replace(r, tool=None)
    with pytest.raises(ValueError, match="needle tool is not visible"):
        scene.preset_view("needle", no_tool, c, tool)
    with pytest.raises(ValueError, match="expected 'overview', 'camera', 'needle' or 'side'"):
        scene.preset_view("top", r, c, tool)


# ------------------------------------------------------------------------------------------------ the slices


def _colour_mask(img: np.ndarray, rgb) -> np.ndarray:
    return np.all(np.abs(img.astype(int) - np.array(rgb)) <= 40, axis=-1)


def test_sample_plane_reads_the_scan_in_ras(app_volume):
    vol = app_volume
    ijk = np.array([120.0, 130.0, 70.0])
    centre = vol.voxel_to_mm(ijk[None])[0]
    plane = slices.sample_plane(vol, centre, np.array([1.0, 0, 0]), np.array([0, 0, 1.0]), field_mm=4.0, px=4)
    # Pixel (row 1, col 2) is 0.5 mm right (+x) and 0.5 mm up (+z) of the centre: between voxels; compare the
    # trilinear value there with scipy's interpolation of the same point.
    from scipy import ndimage

    p = centre + np.array([0.5, 0.0, 0.5])
    expected = ndimage.map_coordinates(vol.data, vol.mm_to_voxel(p[None]).T, order=1)[0]
    assert plane[1, 2] == pytest.approx(expected, rel=1e-5)


def test_mri_views_show_the_needle_in_every_plane(app_parts, app_volume):
    vol, model = app_volume, app_parts.model
    les = model.lesions[0]
    r = app_parts.result
    hub, tip = scene.camera_to_mri(r.registration, np.stack(scene.needle_segment_mm(r, app_parts.tool)))
    lesions = [(x.centroid_mm, scene.lesion_radius_mm(x.volume_mm3)) for x in model.lesions]
    window = slices.intensity_window(vol)
    img = slices.mri_views(vol, les.centroid_mm, (hub, tip), lesions, window=window)
    n = slices.PANEL_PX
    assert img.shape == (2 * n, 2 * n, 3)
    tiles = [img[:n, :n], img[:n, n:], img[n:, :n], img[n:, n:]]
    for k, tile in enumerate(tiles):
        assert _colour_mask(tile, colors.LESION).sum() > 5, f"tile {k}: no lesion outline"
        assert (
            _colour_mask(tile, colors.NEEDLE_ON_MRI).sum() + _colour_mask(tile, colors.MISSING).sum() > 5
        ), f"tile {k}: no needle"
    # Along the needle: the shaft comes down the middle column of the image, above the lesion.
    along = tiles[3]
    ys, xs = np.nonzero(_colour_mask(along, colors.NEEDLE_ON_MRI))
    assert len(xs) > 10 and np.ptp(xs) <= 4 and abs(np.median(xs) - n / 2) <= 3
    les_ys, _ = np.nonzero(_colour_mask(along, colors.LESION))
    assert ys.max() < les_ys.min()
    # Axial, radiological: anterior (the air in front of the breast) at the top, tissue below.
    axial = slices.plane_image(
        vol,
        "axial",
        les.centroid_mm,
        np.array([-1.0, 0, 0]),
        np.array([0, 1.0, 0]),
        window=window,
        needle_mri=None,
        lesions_mri=[],
        field_mm=200.0,
    )
    col = n // 2 + 25  # beside the "A" label
    assert axial[3:10, col].mean() < 20 and axial[int(0.55 * n), col].mean() > 50
    no_needle = slices.mri_views(vol, les.centroid_mm, None, lesions, window=window)
    assert _colour_mask(no_needle, colors.NEEDLE_ON_MRI).sum() == 0


def test_mri_slices_follow_the_needle_and_can_be_hidden(viser_server, app_state, app_volume):
    v = Viewer(viser_server, app_state, controls=True, volume=app_volume)
    v.publish_once(heavy=True)
    assert v.sent["slices"] == 1
    v.publish_once(heavy=True)
    assert v.sent["slices"] == 1  # the needle did not move: not redrawn
    r = app_state.snapshot().result
    moved = dataclasses.replace(r.tool, tip_mm=r.tool.tip_mm + [0.0, 0.0, 3.0])
    app_state.update(result=dataclasses.replace(r, tool=moved))
    v.gui.show_slices.value = False
    v.publish_once(heavy=True)
    assert v.sent["slices"] == 1  # hidden: nothing sent
    v.gui.show_slices.value = True
    v.publish_once(heavy=True)
    assert v.sent["slices"] == 2


# --------------------------------------------------------------------------------------------- the controls


def _labels(handles) -> list[str]:
    return [h.label for h in handles]


def test_every_control_names_its_unit(viser_server, app_state):
    v = Viewer(viser_server, app_state, controls=True, demo="manual")
    numeric = [
        h
        for h in v.gui.inputs()
        if type(h).__name__ in ("GuiSliderHandle", "GuiMultiSliderHandle", "GuiNumberHandle")
    ]
    assert len(numeric) >= 7
    for label in _labels(numeric):
        assert re.search(r"\([^)]+\)", label), f"no unit in {label!r}"
    # Mute is on the first screen: in the first folder, before the views.
    assert v.gui.muted.order < v.gui.view_overview.order or v.gui.muted.label == "Mute"


def test_engineering_controls_are_hidden_and_need_apply(control, app_state):
    g = control.gui
    assert g.engineering.value is False and g.engineering_form.visible is False
    before = app_state.params()
    g.threshold.value = 150  # not in engineering mode: nothing stored, even via the form
    g.apply.value = True
    assert app_state.params() == before and "engineering mode is off" in g.message.content
    g.engineering.value = True
    assert g.engineering_form.visible is True
    g.threshold.value = 150
    g.area.value = (12.0, 900.0)
    g.circularity.value = (0.7, 1.2)
    g.fill.value = 0.6
    g.tps_smoothing.value = 2.5
    g.registration.value = "rigid"
    assert app_state.params() == before  # staged, not applied
    g.apply.value = True  # a click
    p = app_state.params()
    b = p.blobs
    assert (b.threshold, b.min_area_px, b.max_area_px, b.min_circularity, b.max_circularity, b.min_fill) == (
        150,
        12.0,
        900.0,
        0.7,
        1.2,
        0.6,
    )
    assert isinstance(b.threshold, int) and (p.tps_smoothing, p.registration) == (2.5, "rigid")
    assert "Applied" in g.message.content
    ev = [e for e in app_state.events_since(0) if e.kind == "params"]
    assert ev[-1].source == "gui" and ev[-1].detail["blobs"]["threshold"] == 150
    g.threshold.value = 99
    g.discard.value = True
    assert g.threshold.value == 150 and app_state.params().blobs.threshold == 150


def test_rejected_value_is_shown_not_raised(control, app_state):
    g = control.gui
    g.engineering.value = True
    before = app_state.params()
    g.area.value = (900.0, 12.0)  # min > max
    g.apply.value = True
    assert app_state.params() == before
    assert "Not applied" in g.message.content
    g.area.value = (10.0, 800.0)
    g.apply.value = True
    assert app_state.params().blobs.max_area_px == 800.0


def test_engineering_mode_is_locked_during_a_case(control, app_state):
    g = control.gui
    g.engineering.value = True
    g.threshold.value = 120
    _in_case(app_state)
    g.apply.value = True  # a case started meanwhile: the staged change is refused
    assert app_state.params().blobs.threshold == 200 and "locked during a case" in g.message.content
    control.publish_once(heavy=True)  # the viewer follows the case: engineering off and disabled
    assert (
        g.engineering.value is False
        and g.engineering.disabled is True
        and g.engineering_form.visible is False
    )
    g.engineering.value = True
    assert g.engineering.value is False and g.engineering_form.visible is False
    _in_case(app_state, done=True)
    control.publish_once(heavy=True)
    assert g.engineering.disabled is False


def test_clinical_controls_apply_at_once(control, app_state):
    control.gui.volume.value = 30.0
    control.gui.muted.value = True
    p = app_state.params()
    assert (p.volume, p.muted) == (pytest.approx(0.3), True)


def test_resegment_asks_for_a_second_click(control, app_state):
    g = control.gui
    g.engineering.value = True
    g.mri_auto.value = False
    assert g.mri_threshold.disabled is False
    g.mri_threshold.value = 0.42
    g.resegment.value = True  # first click: asks to confirm
    assert app_state.pop_requests() == [] and g.resegment.label == "Confirm re-segment"
    g.resegment.value = True  # confirmed
    assert app_state.params().marker_threshold == pytest.approx(0.42)
    assert app_state.pop_requests() == [("resegment", {"threshold": pytest.approx(0.42)})]
    assert [e.source for e in app_state.events_since(0) if e.kind == "request"] == ["gui"]
    g.mri_auto.value = True
    g.resegment.value = True
    g.resegment.value = True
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


def test_camera_images_only_while_shown(control, app_parts):
    g = control.gui
    control.publish_once(heavy=True)
    assert control.sent["images"] == 0 and g.images_folder.visible is False
    g.engineering.value = True
    g.show_images.value = True
    assert g.images_folder.visible is True
    control.publish_once(heavy=True)
    assert control.sent["images"] == 1
    img = g.image_left.image
    h, w = app_parts.images[0].shape
    # the scaled image, then the legend band below it
    assert img.shape[1:] == (gui.IMAGE_WIDTH_PX, 3) and img.shape[0] > round(h * gui.IMAGE_WIDTH_PX / w)
    assert np.any(np.all(img == np.array(colors.LABELLED, np.uint8), axis=-1))  # matched blobs circled
    assert g.histogram.image.shape == (gui.HIST_HEIGHT_PX, gui.IMAGE_WIDTH_PX, 3)
    control.publish_once(heavy=True)  # the same pair: not detected or sent again
    assert control.sent["images"] == 1
    g.show_images.value = False


# ------------------------------------------------------------------------------------------ the camera check


@pytest.fixture(scope="module")
def soft_pair():
    """The fixtures' world (seed 0, 9 markers, 2 lesions) rendered with soft markers (peaks 100-250) and the
    standard nuisances (hot pixels, streaks, glare): regions rejected for several reasons."""
    from app.sim.snapshot import snapshot
    from tracking.sim.camera import MARKER_APPEARANCES, with_nuisances

    f = snapshot(0, n_markers=9, n_lesions=2, render=with_nuisances(MARKER_APPEARANCES["soft"]))
    return f.left, f.right


def _show_check(control, state, images):
    state.update(images=images)
    g = control.gui
    g.engineering.value = True
    g.show_images.value = True
    control.publish_once(heavy=True)
    return g


def test_camera_check_circles_rejected_regions_in_their_reasons_colour(control, app_state, soft_pair):
    from tracking.blobs import detect_frames

    g = _show_check(control, app_state, soft_pair)
    img = g.image_left.image
    blobs = detect_frames(soft_pair, app_state.params().blobs)[0]  # what the check detected (deterministic)
    rej = blobs.rejected
    assert len(rej) and len(blobs), "precondition: rejected regions and blobs in the frame"
    scale = gui.IMAGE_WIDTH_PX / soft_pair[0].shape[1]
    rings = [
        (c * scale, gui.ring_radius(float(r), float(a), scale))
        for c, r, a in zip(rej.centroids_px, rej.radius_px, rej.area_px, strict=True)
    ]
    rings += [
        (c * scale, gui.ring_radius(float(r), float(a), scale))
        for c, r, a in zip(blobs.centroids_px, blobs.radius_px, blobs.area_px, strict=True)
    ]
    h_img = round(soft_pair[0].shape[0] * scale)
    checked = set()
    for k, reason in enumerate(rej.reason):
        (u, v), rad = rings[k]
        # a ring clear of every other ring and of the image's edge
        if any(np.hypot(*(c - (u, v))) < rad + r + 3 for j, (c, r) in enumerate(rings) if j != k):
            continue
        if not (rad + 1 < u < gui.IMAGE_WIDTH_PX - rad - 1 and rad + 1 < v < h_img - rad - 1):
            continue
        cu, cv_ = int(round(u)), int(round(v))
        box = img[cv_ - rad - 1 : cv_ + rad + 2, cu - rad - 1 : cu + rad + 2]
        own = np.all(box == np.array(colors.REJECTED[reason], np.uint8), axis=-1)
        assert own.sum() >= 4 * rad, (reason, int(own.sum()), rad)  # the ring (~5.7 rad px) in its colour
        assert not own[rad - 1 : rad + 4, rad - 1 : rad + 4].all()  # a ring, not a filled disc
        for detected in (colors.LABELLED, colors.UNMATCHED_BLOB):
            assert not np.all(box == np.array(detected, np.uint8), axis=-1).any()
        checked.add(reason)
    assert len(checked) >= 2, checked  # e.g. hot pixels (small) and streaks (fill)
    # the detected blobs are still circled in the detected colours, and the legend names the reasons
    detected = np.all(img == np.array(colors.UNMATCHED_BLOB, np.uint8), axis=-1) | np.all(
        img == np.array(colors.LABELLED, np.uint8), axis=-1
    )
    assert detected[:h_img].any()
    band = img[h_img:]
    for reason in checked:  # each reason's count is written in its colour (anti-aliased text: near it)
        col = np.array(colors.REJECTED[reason], int)
        assert (np.abs(band.astype(int) - col).sum(axis=-1) < 60).sum() >= 5, reason


def test_camera_check_histogram_marks_background_and_threshold(control, app_state, soft_pair):
    from tracking.blobs import BlobConfig, cut_levels, detect_frames, frame_stats

    g = _show_check(control, app_state, soft_pair)
    hist = g.histogram.image

    def column_has(level, rgb, rows=slice(None)):
        x = gui.histogram_x(level)
        return int(np.all(hist[rows, x] == np.array(rgb, np.uint8), axis=-1).sum())

    cfg = app_state.params().blobs
    assert cfg.threshold_mode == "auto"
    st = frame_stats(soft_pair[0], cfg)[0]
    assert column_has(st.background, colors.HIST_BACKGROUND) > 0.5 * gui.HIST_HEIGHT_PX
    for rgb in (colors.HIST_LEFT, colors.HIST_RIGHT):  # both images' curves
        assert np.all(hist == np.array(rgb, np.uint8), axis=-1).sum() > 100
    # mode auto: a tick at the top for each blob's own cut, none at the fixed threshold (200)
    blobs = detect_frames(soft_pair, cfg)
    levels = np.concatenate([cut_levels(b, cfg) for b in blobs])
    assert len(levels) >= 9
    for level in levels:
        assert column_has(level, colors.HIST_THRESHOLD, slice(0, 40)) >= 8
    assert not any(abs(lv - 200) < 3 for lv in levels) and column_has(200, colors.HIST_THRESHOLD) == 0
    # mode fixed: one line at the threshold, the height of the plot
    app_state.set_params("session", blobs=BlobConfig(threshold_mode="fixed", threshold=150))
    control.publish_once(heavy=True)  # no new pair, but the settings changed: the check is drawn again
    hist = g.histogram.image
    assert column_has(150, colors.HIST_THRESHOLD) > 0.5 * gui.HIST_HEIGHT_PX


def test_auto_tune_stages_a_detector_that_apply_applies(control, app_state, soft_pair):
    from tracking.blobs import detect_frames, tune_from_frame

    g = control.gui
    g.autotune.value = True  # engineering mode off: refused
    assert "engineering mode is off" in g.message.content
    g = _show_check(control, app_state, soft_pair)
    before = app_state.params()
    g.threshold_mode.value = "fixed"  # the form: fixed at 200, staged (not applied)
    g.threshold.value = 200
    g.autotune.value = True
    assert app_state.params() == before, "auto-tune only stages"
    assert "Auto-tune" in g.message.content and "threshold 200 -> " in g.message.content
    staged = gui.staged_params(g, app_state.params())["blobs"]
    fixed_200 = dataclasses.replace(before.blobs, threshold_mode="fixed", threshold=200)
    expected, _ = tune_from_frame(soft_pair, fixed_200)
    assert staged.threshold_mode == "fixed" and staged.threshold == expected.threshold < 100
    assert (staged.min_area_px, staged.max_area_px) == (expected.min_area_px, expected.max_area_px)
    assert staged.min_circularity <= expected.min_circularity and staged.min_fill <= expected.min_fill
    g.apply.value = True
    applied = app_state.params().blobs
    assert applied == staged and "Applied: blobs" in g.message.content
    # the applied detector finds every soft marker the default auto cut finds, the fixed 200 cut only a few
    auto = detect_frames(soft_pair)
    fixed200 = detect_frames(soft_pair, fixed_200)
    tuned = detect_frames(soft_pair, applied)
    for a, f, t in zip(auto, fixed200, tuned, strict=True):
        assert len(f) < len(a) and len(t) == len(a)
        d = np.linalg.norm(a.centroids_px[:, None] - t.centroids_px[None], axis=2)
        assert d.min(axis=1).max() < 0.5
    # with no camera images, nothing is staged
    app_state.update(images=None)
    g.autotune.value = True
    assert "no camera images" in g.message.content


def test_blob_image_rejects_colour_input():
    with pytest.raises(ValueError, match=r"camera image must be \(H, W\) grey"):
        gui.blob_image(np.zeros((10, 10, 3), np.uint8), None, None)


def test_demo_buttons_send_requests(viser_server, app_state):
    v = Viewer(viser_server, app_state, controls=True, demo="operator")
    app_state.update(procedure=workflow.ProcedureState(step="align", run="waiting"))
    v.publish_once(heavy=True)
    assert v.gui.start.disabled is False and v.gui.pause.disabled is True  # nothing to pause yet
    app_state.update(procedure=workflow.ProcedureState(step="align", run="running", t_start=0.0))
    v.publish_once(heavy=True)
    assert v.gui.start.disabled is True and v.gui.pause.disabled is False
    v.gui.start.value = True
    v.gui.pause.value = True
    app_state.update(procedure=workflow.ProcedureState(step="align", run="paused"))
    v.gui.pause.value = True
    v.gui.replay.value = True
    assert [a for a, _ in app_state.pop_requests()] == ["start", "pause", "resume", "replay"]
    assert v.gui.hold_button is None and v.gui.needle_speed is None


def test_manual_demo_has_the_button_toggle_and_the_hand(viser_server, app_state):
    v = Viewer(viser_server, app_state, controls=True, demo="manual")
    assert v.gui.start is None and v.gui.replay is not None
    v.gui.hold_button.value = True
    v.gui.needle_speed.value = 2.5
    v.gui.hold_button.value = False
    assert app_state.pop_requests() == [
        ("button", {"held": True}),
        ("needle_speed", {"mm_s": 2.5}),
        ("button", {"held": False}),
    ]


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


# ------------------------------------------------------------------------------------ the overlay and sound


def test_overlay_state_goes_to_each_client_when_it_changes(control, app_state, app_parts):
    a, b = FakeClient(1), FakeClient(2)
    control._on_connect(a)
    assert any("bn-root" in src for src in a.js()) and any("AudioContext" in src for src in a.js())
    control.publish_once(heavy=True)
    control._on_connect(b)  # a late client gets the latest state at once
    control.publish_once()  # unchanged, < KEEPALIVE_S later: not re-sent
    ua, ub = _calls(a, "update"), _calls(b, "update")
    assert len(ua) == 1 and len(ub) == 1 and ua[0]["note"] == ub[0]["note"]
    t = targeting.targeting(app_state.snapshot(), "", app_parts.model)
    assert ua[0]["target"]["distance_mm"] == pytest.approx(t.distance_mm)
    assert ua[0]["observer"] is False
    control.gui.muted.value = True
    control.publish_once(heavy=True)
    assert _calls(a, "update")[-1]["sound"]["muted"] is True


def test_spoken_cues_go_to_each_client_beeps_do_not(control, app_state):
    app_state.add_cue("info", "before the viewer's clients")
    a, b = FakeClient(1), FakeClient(2)
    control._on_connect(a)
    control._on_connect(b)
    control._last_cue_seq = app_state.cues_since(0)[-1].seq
    app_state.add_cue("aligned", "Needle aligned")
    control.publish_once()
    app_state.set_params("test", muted=True, volume=0.4)
    app_state.add_cue("beep", "12.0 mm", pitch_hz=1200.0)  # the page schedules beeps itself
    app_state.add_cue("warning", "Tool lost")
    control.publish_once()
    control.publish_once()  # nothing new: nothing re-sent
    for c in (a, b):
        p = _calls(c, "cue")
        assert [(x["kind"], x["text"], x["muted"]) for x in p] == [
            ("aligned", "Needle aligned", False),
            ("warning", "Tool lost", True),
        ]
        assert p[0]["volume"] == pytest.approx(0.7) and p[1]["volume"] == pytest.approx(0.4)
        assert p[0]["sent_ms"] > 0
    control._on_disconnect(b)
    app_state.add_cue("info", "Tool back")
    control.publish_once()
    assert len(_calls(a, "cue")) == 3 and len(_calls(b, "cue")) == 2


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
    assert _calls(c, "cue") == []


def test_beep_plan_follows_the_insertion(app_state, make_decision, device_status):
    cfg = GuidanceConfig()
    params = app_state.params()
    app_state.update(decision=make_decision(distance_mm=20.0), device=device_status(True))
    plan = audio.beep_plan(app_state.snapshot(), params, cfg)
    assert plan["on"] and plan["interval_s"] == pytest.approx(beep_interval_s(20.0, cfg))
    closer = audio.beep_plan(app_state.update(decision=make_decision(distance_mm=5.0)), params, cfg)
    assert closer["interval_s"] < plan["interval_s"] and closer["pitch_hz"] > plan["pitch_hz"]
    for snap, why in (
        (app_state.update(device=device_status(False)), "button released"),
        (
            app_state.update(device=device_status(True), decision=make_decision(phase="positioning")),
            "positioning",
        ),
        (app_state.update(decision=make_decision(distance_mm=cfg.reach_mm / 2)), "target reached"),
        (app_state.update(decision=make_decision(distance_mm=math.nan)), "no distance"),
    ):
        assert audio.beep_plan(snap, params, cfg)["on"] is False, why
    assert audio.beep_plan(app_state.update(decision=make_decision()), params, cfg, done=True)["on"] is False
    plan = audio.beep_plan(
        app_state.update(decision=make_decision(distance_mm=20.0)), params, cfg, closing_mm_s=3.0
    )
    assert plan["distance_mm"] == 20.0 and plan["closing_mm_s"] == 3.0
    assert plan["mapping"] == {
        k: getattr(cfg, k) for k in plan["mapping"]
    }  # the page maps with the same numbers


def test_closing_speed_fits_the_recent_distances():
    c = audio.ClosingSpeed(window_s=0.6)
    assert c.update(0.0, 30.0) == 0.0  # too few samples yet
    for k in range(1, 8):
        speed = c.update(0.1 * k, 30.0 - 0.4 * k)  # 4 mm/s closer
    assert speed == pytest.approx(4.0)
    assert c.update(0.9, 35.0) == 0.0  # withdrawn: receding gives 0, never a negative speed
    assert c.update(1.0, None) == 0.0 and c.update(1.1, 20.0) == 0.0  # lost: the history starts again
    with pytest.raises(ValueError, match="window_s: expected > 0 s"):
        audio.ClosingSpeed(window_s=0.0)


def test_page_payload_matches_the_snapshot(app_state, app_parts, make_decision, device_status):
    app_state.update(
        decision=make_decision(aligned=False, error_deg=3.5, depth_mm=-6.0), device=device_status(True)
    )
    snap = app_state.snapshot()
    p = page.payload(
        snap,
        app_state.params(),
        app_parts.model,
        guidance=GuidanceConfig(),
        min_confidence=0.8,
        observer=True,
    )
    t = targeting.targeting(snap, "", app_parts.model)
    assert p["target"]["distance_mm"] == pytest.approx(t.distance_mm)
    assert p["target"]["miss_mm"] == pytest.approx(list(t.miss_mm))
    assert p["target"]["aligned"] is False and p["target"]["error_deg"] == 3.5
    assert p["target"]["lesion_depth_mm"] == pytest.approx(-6.0 + t.along_mm)
    assert [s["key"] for s in p["steps"]] == list(workflow.STEPS) and p["observer"] is True
    json.dumps(p)  # JSON-ready


# -------------------------------------------------------------------------------------------- status, thread


def test_status_reports_device_and_decision(app_state, app_parts, make_decision, device_status):
    from device.link import LinkStats

    dec = make_decision(az_deg=12.34, el_deg=-5.0, distance_mm=23.4, phase="positioning", aligned=True)
    app_state.update(
        decision=dec,
        device=device_status(True),
        link_state="up",
        link_stats=LinkStats(sent=10, received=20, reconnects=1, rtt_ms=4.0),
    )
    text = gui.status_markdown(
        app_state.snapshot(), app_state.params(), n_model_markers=len(app_parts.model.markers_mm)
    )
    for part in (
        "link up",
        "button held",
        "battery 90 %",
        "positioning",
        "12.3°",
        "23.4 mm",
        "aligned",
        "30.0 Hz",
    ):
        assert part in text, part
    assert text.startswith("### positioning: az 12.3° · el -5.0° · 23.4 mm ✔")  # button held: big, first
    # Released after the case: nothing says "insertion ... aligned", no raw reason code.
    app_state.update(
        device=device_status(False), decision=make_decision(phase="insertion", reason="button-released")
    )
    _in_case(app_state, done=True)
    text = gui.status_markdown(app_state.snapshot(), app_state.params(), n_model_markers=9)
    assert text.startswith("### Procedure complete") and "button released" in text
    assert "insertion" not in text and "aligned" not in text and "button-released" not in text
    assert "steering button not held" in text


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
    # by default poses go no faster than the pages draw (but never below the overlay's rate)
    assert Viewer(viser_server, app_state, controls=True).rate_hz == 20.0
    assert Viewer(viser_server, app_state, controls=False, max_fps=10.0).rate_hz == 10.0
    assert Viewer(viser_server, app_state, controls=False, max_fps=2.0).rate_hz == 5.0
    assert Viewer(viser_server, app_state, controls=False, max_fps=0).rate_hz == 20.0
    assert Viewer(viser_server, app_state, controls=False, max_fps=10.0, rate_hz=25.0).rate_hz == 25.0
    with pytest.raises(ValueError, match="mesh_hz: expected 0 < mesh_hz <= rate_hz"):
        Viewer(viser_server, app_state, controls=False, rate_hz=10.0, mesh_hz=20.0)


def test_tool_tracked_from_three_markers_draws_three(viser_server, app_parts):
    """point_indices holds -1 for a tool marker not seen: it must not draw the last point in its place."""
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


def test_the_scene_casts_no_shadows(control, viser_server):
    """Shadow maps cost a render pass per light per frame in a page rendering in software; none are used."""
    buffered = list(viser_server._websock_server._broadcast_buffer.message_from_id.values())
    lights = [m for m in buffered if isinstance(m, _messages.EnableLightsMessage)]
    assert lights and lights[-1].cast_shadow is False and lights[-1].enabled is True


def test_registration_choice_lists_every_model(control):
    from tracking.registration import REGISTRATION_MODES

    assert tuple(control.gui.registration.options) == tuple(REGISTRATION_MODES)
    assert {"tps", "rigid", "ebs", "fem"} <= set(control.gui.registration.options)


def test_reset_device_is_offered_only_on_a_fault_and_sends_a_request(control, app_state, device_status):
    control.publish_once(heavy=True)
    assert control.gui.reset_device.disabled is True
    app_state.update(device=device_status(False, fault="stall"))
    control.publish_once(heavy=True)
    assert control.gui.reset_device.disabled is False
    control.gui.reset_device.value = True
    assert [a for a, _ in app_state.pop_requests()] == ["reset_device"]
    app_state.update(device=device_status(False))
    control.publish_once(heavy=True)
    assert control.gui.reset_device.disabled is True


def test_status_line_says_why_steering_is_withheld(app_state, make_decision):
    dec = make_decision(send=False, reason="tracking-uncertain", detail="marker 3 may be a stray reflection")
    app_state.update(decision=dec)
    text = gui.status_markdown(app_state.snapshot(), app_state.params(), n_model_markers=10)
    assert "tracking uncertain: marker 3 may be a stray reflection" in text


def test_each_page_gets_its_viewers_render_cap(viser_server, app_state):
    from app.ui import page

    bedside = Viewer(viser_server, app_state, controls=True, max_fps=25, software_fps=3)
    client = FakeClient(9)
    bedside._on_connect(client)
    caps = [s for s in client.js() if "bn.renderCap" in s]
    assert len(caps) == 1 and caps[0].rstrip().endswith("(25.0, 3.0, 0.5);")
    assert page.render_cap_js(0).rstrip().endswith("(0.0, 0.0, 0.0);")  # 0: no cap, the browser's resolution
    sharp = Viewer(viser_server, app_state, controls=False, software_pixel_ratio=1)
    client = FakeClient(10)
    sharp._on_connect(client)
    assert [s for s in client.js() if "bn.renderCap" in s][0].rstrip().endswith("(20.0, 5.0, 1.0);")
    for bad in (-0.5, 5, float("nan"), "0.5", True):
        with pytest.raises(
            ValueError, match="software_pixel_ratio: expected 0 .the browser's own. or a pixel"
        ):
            Viewer(viser_server, app_state, controls=False, software_pixel_ratio=bad)
    for bad in (-1, 500, float("nan"), "20"):
        with pytest.raises(ValueError, match="max_fps: expected 0 .no cap. or a rate up to 240 Hz"):
            Viewer(viser_server, app_state, controls=False, max_fps=bad)
        with pytest.raises(ValueError, match="software_fps: expected 0 .no cap. or a rate up to 240 Hz"):
            Viewer(viser_server, app_state, controls=False, software_fps=bad)


def test_session_options_check_the_page_frame_rates():
    from app.runtime.config import ServerConfig
    from app.runtime.session import SessionOptions

    server = SessionOptions().server
    assert (server.page_fps, server.observer_page_fps) == (20.0, 10.0)
    assert (server.software_page_fps, server.software_observer_page_fps) == (5.0, 2.0)
    with pytest.raises(ValueError, match="observer_page_fps: expected 0 .no cap. or a rate up to 240 Hz"):
        SessionOptions(server=ServerConfig(observer_page_fps=-5))
