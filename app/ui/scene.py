"""The 3-D scene one viser server shows: the MRI-space model beside (or over) the live camera-space view.

The scene world is the left-camera frame (OpenCV: x right, y down, z forward) in metres (viser's camera,
grid and line defaults are metre-sized); `-y` is up. Everything arrives in mm and is scaled by `MM`. The
MRI model (scanner RAS) hangs under its own node `/mri` whose pose is a rigid fit of the model markers onto
the labelled camera markers, lifted above the live breast ("beside": above, so that no preset view, the side
view included, puts it where the live breast is) or not ("overlay").

The live skin is drawn from a decimated copy of the model's mesh (`DISPLAY_FACES`): each drawn vertex is
the mean of the warped vertices it stands for, so the browser gets a few thousand triangles instead of the
full mesh, and only when the surface moved by more than `MESH_MOVE_MM`.

`SceneView` owns every scene handle and only ever updates existing handles (the publisher calls it inside
`server.atomic()`); nodes are re-created only when the model itself is replaced (re-segmentation).
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any, Literal

import numpy as np
import viser
import viser.transforms as vtf

from app.ui import colors
from app.ui.targeting import lesion_radius_mm, needle_axes
from tracking.geometry import homogeneous, kabsch

MM = 1e-3  # scene units per millimetre
UP = (0.0, -1.0, 0.0)  # camera -y is "up" on screen
DEFAULT_CENTRE_MM = np.array([0.0, 0.0, 400.0])
# RAS -> camera for display before any registration: superior -> up (-y), anterior -> towards the camera (-z),
# patient's right -> camera left (-x). Proper rotation (det +1).
R_CAMERA_RAS_DEFAULT = np.array([[-1.0, 0.0, 0.0], [0.0, 0.0, -1.0], [0.0, -1.0, 0.0]])

DISPLAY_FACES = 6000  # triangles of the drawn skin (live and MRI copy)
MESH_MOVE_MM = 0.3  # the live skin is re-sent when a drawn vertex moved more than this
PATH_AHEAD_MM = 15.0  # the needle's path is drawn this far past the lesion
OVERVIEW_FOV_RAD = math.radians(50.0)  # the overview's and the side view's vertical field of view
_NO_POINT = np.zeros((1, 3), dtype=np.float32)
_NO_COLOR = np.zeros((1, 3), dtype=np.uint8)

PresetName = Literal["overview", "camera", "needle", "side"]


@dataclass(frozen=True)
class View:
    """A viewport pose in scene units (m): where the eye is, what it looks at, its up vector, and fov (rad)."""

    position: np.ndarray
    look_at: np.ndarray
    up: np.ndarray
    fov_rad: float | None = None


def live_centre_mm(result: Any) -> np.ndarray | None:
    """Centre of the live breast in camera mm: mean of the found markers, else of the warped surface."""
    if result is None:
        return None
    m = np.asarray(result.markers_camera_mm, dtype=float)
    ok = np.all(np.isfinite(m), axis=1) if m.size else np.zeros(0, bool)
    if ok.any():
        return m[ok].mean(axis=0)
    s = result.surface_camera_mm
    if s is not None and len(s):
        return np.asarray(s, dtype=float).mean(axis=0)
    return None


def needle_segment_mm(result: Any, tool: Any) -> tuple[np.ndarray, np.ndarray] | None:
    """(hub, tip) of the needle in camera mm, or None when the tool is not visible."""
    if result is None or result.tool is None:
        return None
    tip = np.asarray(result.tool.tip_mm, dtype=float)
    axis = np.asarray(result.tool.axis, dtype=float)
    axis = axis / (np.linalg.norm(axis) or 1.0)
    return tip - axis * float(tool.needle_length_mm), tip


def camera_to_mri(registration: Any, points_camera: np.ndarray, *, iterations: int = 4) -> np.ndarray:
    """Invert the MRI -> camera map of a BreastRegistration at some points (fixed-point on its rigid part).

    The TPS is a small deformation on top of the rigid fit, so x <- x + R^T (p - f(x)) converges in a few
    steps. Args: points_camera (K, 3) mm. Returns (K, 3) MRI mm.
    """
    p = np.asarray(points_camera, dtype=float).reshape(-1, 3)
    t = np.asarray(registration.T_camera_mri, dtype=float)
    r = t[:3, :3]
    x = (p - t[:3, 3]) @ r  # rigid inverse: R^T (p - t)
    for _ in range(iterations):
        x = x + (p - registration.apply(x)) @ r
    return x


def vertical_fov_rad(calib: Any) -> float:
    """Vertical field of view of the left camera (rad) from its intrinsics."""
    _, h = calib.image_size
    return 2.0 * math.atan(0.5 * h / float(np.asarray(calib.K_left)[1, 1]))


def breast_bounds_mm(result: Any) -> tuple[np.ndarray, np.ndarray] | None:
    """(low, high) corners of the live breast in camera mm: its warped surface, else its markers."""
    if result is None:
        return None
    s = result.surface_camera_mm
    if s is not None and len(s):
        pts = np.asarray(s, dtype=float)
    else:
        m = np.asarray(result.markers_camera_mm, dtype=float).reshape(-1, 3)
        pts = m[np.all(np.isfinite(m), axis=1)] if m.size else np.zeros((0, 3))
    if len(pts) == 0:
        return None
    return pts.min(axis=0), pts.max(axis=0)


def preset_view(name: PresetName, result: Any, calib: Any, tool: Any) -> View:
    """Viewport for a named preset, from the latest FrameResult (None -> around the default centre).

    Args:
        name: "overview" (from above and behind the cameras, framing the live breast and the needle),
            "camera" (from the left camera's optical centre, its fov), "needle" (the needle's-eye view: the eye
            on the needle's axis just behind the tip, looking down the needle; the lesion is straight ahead
            when the needle is on target) or "side" (from the camera's +x side, 350 mm off the breast).
    Raises:
        ValueError: unknown name, or "needle" when the tool is not visible.
    """
    centre = live_centre_mm(result)
    centre = DEFAULT_CENTRE_MM if centre is None else centre
    up = np.array(UP)
    if name == "overview":
        # Frame the live breast (its surface) and the needle: what the radiologist works on.
        bounds = breast_bounds_mm(result)
        pts = [centre] if bounds is None else [bounds[0], bounds[1]]
        seg = needle_segment_mm(result, tool)
        if seg is not None:
            pts.extend(seg)
        lo, hi = np.min(pts, axis=0), np.max(pts, axis=0)
        mid = 0.5 * (lo + hi)
        span = max(float(np.max(hi - lo)), 80.0)
        back = np.array([0.0, -110.0, -240.0])
        # ~50 deg vertical fov: 1.4 x the span away shows it with a margin.
        back *= 1.4 * span / float(np.linalg.norm(back))
        return View((mid + back) * MM, mid * MM, up, OVERVIEW_FOV_RAD)
    if name == "camera":
        return View(np.zeros(3), centre * MM, up, vertical_fov_rad(calib))
    if name == "side":
        return View((centre + np.array([350.0, 0.0, 0.0])) * MM, centre * MM, up, OVERVIEW_FOV_RAD)
    if name == "needle":
        seg = needle_segment_mm(result, tool)
        if seg is None:
            raise ValueError("needle view: the needle tool is not visible")
        hub, tip = seg
        forward, u, _right = needle_axes(tip - hub)
        # On the axis, 25 mm behind the tip: ahead of the tool's markers (at the hub end), so nothing but the
        # shaft (a point from here) is between the eye and the tissue ahead.
        eye = tip - forward * 25.0
        return View(eye * MM, (tip + forward * 60.0) * MM, u, math.radians(40.0))
    raise ValueError(f"view: expected 'overview', 'camera', 'needle' or 'side', got {name!r}")


ENVIRONMENT_MAP = None  # viser's image-based lighting (an HDRI name such as "warehouse"), None = none
FILL_LIGHT = 1.5  # intensity of the hemisphere light that stands in for it
# The skin meshes are drawn from outside only (their faces point out of the breast): translucent and double-sided,
# three.js draws each twice, and in software WebGL the live skin cost 0.041 CPU-s a frame against 0.025.
SURFACE_SIDE = "front"


def _pose(t: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(wxyz, position in m) of a 4x4 transform in mm."""
    return vtf.SO3.from_matrix(t[:3, :3]).wxyz, t[:3, 3] * MM


class SceneView:
    """All scene handles of one viser server and how a snapshot maps onto them."""

    def __init__(self, scene: viser.SceneApi, *, calib: Any, tool: Any) -> None:
        self.scene = scene
        self.calib = calib
        self.tool = tool
        self.model: Any = None
        self.mri_mode: Literal["beside", "overlay"] = "beside"
        self.T_camera_mri_display: np.ndarray | None = None  # rigid fit of the model onto the camera (mm)
        self.shown_T: np.ndarray | None = None  # pose of the /mri node as shown (fit + sideways offset), mm
        scene.set_up_direction(UP)
        # No shadows: they cost a shadow-map pass per light per frame (a page rendering in software drew
        # 2-3 times fewer frames with them) and say nothing about where the needle is.
        scene.configure_default_lights(enabled=True, cast_shadow=False)
        # No environment map (viser's default image-based lighting): in software WebGL it made each frame of
        # the page about 3.5 times as costly for the browser's GPU process (0.38 against 0.11 CPU-seconds
        # a frame). A hemisphere light (a constant per pixel) gives the shapes the fill it gave.
        scene.configure_environment_map(hdri=ENVIRONMENT_MAP)
        if ENVIRONMENT_MAP is None:
            scene.add_light_hemisphere(
                "/fill_light", sky_color=(255, 255, 255), ground_color=(150, 140, 130), intensity=FILL_LIGHT
            )
        self._add_cameras(calib)
        self.grid = scene.add_grid(
            "/grid", 0.6, 0.6, plane="xz", cell_size=0.02, section_size=0.1, position=(0.0, 0.15, 0.4)
        )
        self.surface: viser.MeshHandle | None = None
        self.labelled = self._points("/live/markers/labelled", colors.LABELLED, 5.0)
        self.missing = self._points("/live/markers/missing", colors.MISSING, 5.0, shape="diamond")
        self.spurious = self._points("/live/markers/spurious", colors.SPURIOUS, 4.0)
        self.tool_points = self._points("/live/tool/markers", colors.TOOL_MARKER, 5.0)
        self.tool_frame = scene.add_frame(
            "/live/tool/frame", axes_length=0.025, axes_radius=0.0012, visible=False
        )
        self.needle = self._segments("/live/tool/needle", colors.NEEDLE, 2.0)
        self.tip_to_lesion = self._segments("/live/tip_to_lesion", colors.TIP_TO_LESION, 2.0)
        self.path = self._segments("/live/tool/path", colors.TIP_TO_LESION, 1.5)
        self._display_mean: Any = None  # (display vertices, model vertices) averaging matrix
        self._sent_surface: np.ndarray | None = None
        self.lesions: dict[str, tuple[viser.IcosphereHandle, viser.IcosphereHandle]] = {}
        self.mri_root = scene.add_frame("/mri", show_axes=False)
        self.mri_nodes: list[Any] = []

    # ------------------------------------------------------------------------------------------- building

    def _points(self, name: str, rgb: colors.RGB, size_mm: float, shape: str = "circle") -> Any:
        return self.scene.add_point_cloud(
            name,
            _NO_POINT,
            _NO_COLOR,
            point_size=size_mm * MM,
            point_shape=shape,  # type: ignore[arg-type]
            precision="float32",
            visible=False,
        )

    def _segments(self, name: str, rgb: colors.RGB, thickness_px: float) -> viser.LineSegmentsHandle:
        return self.scene.add_line_segments(
            name,
            np.zeros((1, 2, 3), np.float32),
            rgb,
            thickness=thickness_px,
            thickness_units="screen",
            visible=False,
        )

    def _add_cameras(self, calib: Any) -> None:
        w, h = calib.image_size
        fov = vertical_fov_rad(calib)
        # p_right = R p_left + T  =>  T_left_right = [R^T, -R^T T]
        T_left_right = homogeneous(np.asarray(calib.R, dtype=float).T, calib.right_centre_mm)
        self.frustum_left = self._frustum("/cameras/left", fov, w / h, np.eye(4))
        self.frustum_right = self._frustum("/cameras/right", fov, w / h, T_left_right)

    def _frustum(self, name: str, fov: float, aspect: float, T_left_camera: np.ndarray) -> Any:
        wxyz, position = _pose(T_left_camera)
        return self.scene.add_camera_frustum(
            name,
            fov,
            aspect,
            scale=0.04,
            thickness=1.5,
            thickness_units="screen",
            color=colors.CAMERA,
            wxyz=wxyz,
            position=position,
        )

    def set_model(self, model: Any) -> None:
        """(Re)build the model-dependent nodes: the /mri children and the live surface's faces."""
        for node in self.mri_nodes:
            node.remove()
        self.mri_nodes = []
        for a, b in self.lesions.values():
            a.remove()
            b.remove()
        self.lesions = {}
        if self.surface is not None:
            self.surface.remove()
            self.surface = None
        self.model = model
        self.T_camera_mri_display = None
        self._display_mean = None
        self._sent_surface = None
        if model.surface is not None and len(model.surface.faces):
            from scipy import sparse

            from mri.surface import decimate

            shown, labels = decimate(model.surface, DISPLAY_FACES)
            keep = np.flatnonzero(labels >= 0)
            counts = np.bincount(labels[keep], minlength=len(shown.vertices_mm)).astype(float)
            self._display_mean = sparse.csr_matrix(
                (1.0 / counts[labels[keep]], (labels[keep], keep)),
                shape=(len(shown.vertices_mm), len(model.surface.vertices_mm)),
            )
            v = shown.vertices_mm * MM
            f = shown.faces.astype(np.uint32)
            self.mri_nodes.append(
                self.scene.add_mesh_simple(
                    "/mri/surface", v, f, color=colors.MRI_SURFACE, opacity=0.45, side=SURFACE_SIDE
                )
            )
            self.surface = self.scene.add_mesh_simple(
                "/live/surface",
                v.astype(np.float32),
                f,
                color=colors.SURFACE,
                opacity=0.6,
                side=SURFACE_SIDE,
                visible=False,
            )
        if len(model.markers_mm):
            self.mri_nodes.append(
                self.scene.add_point_cloud(
                    "/mri/markers",
                    model.markers_mm * MM,
                    np.tile(np.array(colors.MRI_MARKER, np.uint8), (len(model.markers_mm), 1)),
                    point_size=5.0 * MM,
                    point_shape="circle",
                    precision="float32",
                )
            )
        for i, les in enumerate(model.lesions):
            self.mri_nodes.append(
                self.scene.add_icosphere(
                    f"/mri/lesions/{i}",
                    radius=lesion_radius_mm(les.volume_mm3) * MM,
                    color=colors.MRI_LESION,
                    position=les.centroid_mm * MM,
                    subdivisions=2,
                )
            )
        top = model.markers_mm.max(axis=0) if len(model.markers_mm) else np.zeros(3)
        self.mri_nodes.append(
            self.scene.add_label(
                "/mri/title", "MRI model (pre-op)", position=top * MM, anchor="bottom-center"
            )
        )
        self._place_mri(None)

    def _lesion_handles(self, name: str) -> tuple[viser.IcosphereHandle, viser.IcosphereHandle]:
        if name not in self.lesions:
            key = "".join(c if c.isalnum() else "_" for c in name) or "lesion"
            core = self.scene.add_icosphere(
                f"/live/lesions/{key}/core", radius=2.5 * MM, color=colors.LESION, subdivisions=2
            )
            err = self.scene.add_icosphere(
                f"/live/lesions/{key}/error",
                radius=1.0 * MM,
                color=colors.LESION,
                opacity=0.25,
                subdivisions=3,
                cast_shadow=False,
                receive_shadow=False,
            )
            self.lesions[name] = (core, err)
        return self.lesions[name]

    # ------------------------------------------------------------------------------------------- updating

    @staticmethod
    def _set_points(handle: Any, pts_mm: np.ndarray, rgb: colors.RGB) -> None:
        pts_mm = np.asarray(pts_mm, dtype=float).reshape(-1, 3)
        pts_mm = pts_mm[np.all(np.isfinite(pts_mm), axis=1)]
        if len(pts_mm) == 0:
            handle.visible = False
            return
        handle.points = (pts_mm * MM).astype(np.float32)
        handle.colors = np.tile(np.array(rgb, np.uint8), (len(pts_mm), 1))
        handle.visible = True

    def update_light(self, result: Any, lesion_name: str) -> None:
        """Per-frame updates (<= 30 Hz): points, tool, needle, lesions, tip-to-lesion line and label."""
        if result is None:
            for h in (self.labelled, self.missing, self.spurious, self.tool_points, self.tool_frame):
                h.visible = False
            self.needle.visible = self.tip_to_lesion.visible = self.path.visible = False
            return
        pts = np.asarray(result.points.points_mm, dtype=float).reshape(-1, 3)
        labels = np.asarray(result.labels, dtype=int)
        self._set_points(self.labelled, pts[labels[labels >= 0]], colors.LABELLED)
        missing = np.asarray(result.missing, dtype=int)
        predicted = np.zeros((0, 3))
        if missing.size and result.registration is not None and self.model is not None:
            try:
                predicted = result.registration.apply(self.model.markers_mm[missing])
            except (ValueError, IndexError):
                predicted = np.zeros((0, 3))
        self._set_points(self.missing, predicted, colors.MISSING)
        self._set_points(self.spurious, pts[np.asarray(result.spurious, dtype=int)], colors.SPURIOUS)
        seg = needle_segment_mm(result, self.tool)
        if seg is None:
            self.tool_points.visible = self.tool_frame.visible = self.needle.visible = False
        else:
            idx = np.asarray(result.tool.point_indices, dtype=int)
            # -1: a tool marker not seen (the pose was tracked from the other three); not pts[-1].
            self._set_points(self.tool_points, pts[idx[idx >= 0]], colors.TOOL_MARKER)
            wxyz, pos = _pose(np.asarray(result.tool.T_camera_tool, dtype=float))
            self.tool_frame.wxyz, self.tool_frame.position = wxyz, pos
            self.tool_frame.visible = True
            self.needle.points = (np.stack(seg)[None] * MM).astype(np.float32)
            self.needle.visible = True
        target = None if result is None else (result.lesion(lesion_name) or result.lesion())
        seen = set()
        for les in result.lesions:
            core, err = self._lesion_handles(les.name)
            seen.add(les.name)
            pos = np.asarray(les.estimate_mm, dtype=float) * MM
            is_target = target is not None and les.name == target.name
            core.position = err.position = pos
            core.color = colors.LESION if is_target else colors.LESION_OTHER
            e = float(les.total_error_mm)
            err.radius = max(0.5, e if math.isfinite(e) else 0.5) * MM
            err.visible = is_target
            core.visible = True
        for name, (core, err) in self.lesions.items():
            if name not in seen:
                core.visible = err.visible = False
        if seg is not None and target is not None:
            tip = seg[1]
            les_mm = np.asarray(target.estimate_mm, dtype=float)
            self.tip_to_lesion.points = (np.stack([tip, les_mm])[None] * MM).astype(np.float32)
            self.tip_to_lesion.visible = True
            # The needle's path ahead, dashed, to just past the lesion: where the needle goes if pushed on.
            axis = needle_axes(seg[1] - seg[0])[0]
            length = max(10.0, float((les_mm - tip) @ axis) + PATH_AHEAD_MM)
            n = max(2, int(length / 4.0))
            ends = tip + axis * np.linspace(0.0, length, 2 * n)[:, None]
            self.path.points = (ends.reshape(-1, 2, 3) * MM).astype(np.float32)
            self.path.visible = True
        else:
            self.tip_to_lesion.visible = self.path.visible = False

    def update_heavy(self, result: Any) -> bool:
        """Low-rate updates (~2 Hz): the warped skin (decimated; only when it moved more than MESH_MOVE_MM),
        the /mri node pose, the grid height. Returns True when the skin's vertices were sent."""
        sent = False
        if self.surface is not None:
            s = None if result is None else result.surface_camera_mm
            if s is not None and len(s) == len(self.model.surface.vertices_mm):
                shown = self._display_mean @ np.asarray(s, dtype=float)
                last = self._sent_surface
                if last is None or float(np.max(np.abs(shown - last))) > MESH_MOVE_MM:
                    self.surface.vertices = (shown * MM).astype(np.float32)
                    self._sent_surface = shown
                    sent = True
                self.surface.visible = True
            else:
                self.surface.visible = False
        self._place_mri(result)
        return sent

    def set_mri_mode(self, mode: Literal["beside", "overlay"], result: Any = None) -> None:
        if mode not in ("beside", "overlay"):
            raise ValueError(f"mri placement: expected 'beside' or 'overlay', got {mode!r}")
        self.mri_mode = mode
        self._place_mri(result)

    def _place_mri(self, result: Any) -> None:
        if self.model is None:
            return
        markers = self.model.markers_mm
        t = None
        if result is not None:
            m = np.asarray(result.markers_camera_mm, dtype=float)
            ok = np.all(np.isfinite(m), axis=1) if m.shape == markers.shape else np.zeros(0, bool)
            if ok.sum() >= 3:
                t = homogeneous(*kabsch(m[ok], markers[ok])[:2])
        if t is None:
            t = self.T_camera_mri_display
        if t is None:
            c = markers.mean(axis=0) if len(markers) else np.zeros(3)
            t = np.eye(4)
            t[:3, :3] = R_CAMERA_RAS_DEFAULT
            t[:3, 3] = DEFAULT_CENTRE_MM - R_CAMERA_RAS_DEFAULT @ c
        self.T_camera_mri_display = t
        shown = t.copy()
        if self.mri_mode == "beside":
            # Above the live breast (camera -y): clear of it in the overview, the camera and the side views.
            pts = self.model.surface.vertices_mm if self.model.surface is not None else markers
            extent = float(np.ptp((t[:3, :3] @ pts.T)[1])) if len(pts) else 100.0
            shown[1, 3] += -(extent + 40.0)
        self.shown_T = shown
        wxyz, pos = _pose(shown)
        self.mri_root.wxyz, self.mri_root.position = wxyz, pos
        centre = live_centre_mm(result)
        if centre is not None:
            self.grid.position = (centre[0] * MM, (centre[1] + 120.0) * MM, centre[2] * MM)
