"""Steering law of the hand-mounted needle guide: tracked tool pose + lesion estimate -> device angles.

Pure: no threads, no I/O. One call of `step` per tracking result (or per heartbeat: repeated results are
recognised by their capture time and do not update the filter).

Angles (BRIEF "device angles"): `direction(az, el) = (cos el sin az, -sin el, cos el cos az)` in the device base
frame, `R(az, el) = Ry(az) @ Rx(el)` so `R @ z = direction`. The tracked tool frame moves with the needle, so the
base frame is `T_camera_device = T_camera_tool @ T_tool_needle0(tool) @ inv(R4(az, el))` with the angles the
device reports. The aim is the direction from the gear centre (device origin) to the lesion in that frame.

Per step: aim -> noise-adaptive exponential smoothing (on the unit direction) -> clamp to the ranges -> in
insertion, projection into the cone around the insertion direction (captured when insertion starts; that step
holds on it) -> rate limit -> cone and ranges again -> gates (each gate refuses with its own reason). The smoothing follows the tracking noise: the angular noise of the
aim is the position noise over the lever arm (gear centre -> lesion) combined with the tool's rotation noise, and
the smoothing factor is the largest one that brings the residual jitter down to `jitter_target_deg`.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, replace
from typing import TYPE_CHECKING, Literal

import numpy as np
from scipy.spatial import cKDTree

from tracking.tool import T_tool_needle0

if TYPE_CHECKING:
    from tracking.tool import ToolDefinition

Phase = Literal["idle", "positioning", "insertion"]

# Gate reasons (SteeringDecision.reason); "" when the command is sent. REASON_TEXT is for the GUI and speech.
REASON_TEXT: dict[str, str] = {
    "": "",
    "disabled": "steering disabled",
    "link-down": "device link down",
    "no-device-status": "no status from the device",
    "no-tool": "needle tool not tracked",
    "no-lesion": "no lesion estimate",
    "stale": "tracking is stale",
    "low-confidence": "marker labelling confidence low",
    "button-released": "steering button not held",
}

_CONE_MARGIN_DEG = 0.01  # stay this far inside the cone so the 2-decimal SET is inside it too


# --------------------------------------------------------------------------------------------------- geometry
def direction(az_deg: float, el_deg: float) -> np.ndarray:
    """(3,) unit needle direction in the device base frame for azimuth/elevation in degrees."""
    az, el = math.radians(az_deg), math.radians(el_deg)
    return np.array([math.cos(el) * math.sin(az), -math.sin(el), math.cos(el) * math.cos(az)])


def angles_of(d: np.ndarray) -> tuple[float, float]:
    """(az_deg, el_deg) of a direction (any length > 0) in the device base frame; inverse of `direction`."""
    x, y, z = (float(v) for v in d)
    return math.degrees(math.atan2(x, z)), math.degrees(math.atan2(-y, math.hypot(x, z)))


def rotation(az_deg: float, el_deg: float) -> np.ndarray:
    """(3, 3) R(az, el) = Ry(az) @ Rx(el): needle frame -> device base frame."""
    a, e = math.radians(az_deg), math.radians(el_deg)
    ry = np.array([[math.cos(a), 0.0, math.sin(a)], [0.0, 1.0, 0.0], [-math.sin(a), 0.0, math.cos(a)]])
    rx = np.array([[1.0, 0.0, 0.0], [0.0, math.cos(e), -math.sin(e)], [0.0, math.sin(e), math.cos(e)]])
    return ry @ rx


def angle_between_deg(a: np.ndarray, b: np.ndarray) -> float:
    """Angle between two non-zero vectors, degrees (robust near 0 and 180)."""
    a = np.asarray(a, dtype=float)
    b = np.asarray(b, dtype=float)
    return math.degrees(math.atan2(float(np.linalg.norm(np.cross(a, b))), float(a @ b)))


def T_camera_device(
    T_camera_tool: np.ndarray, tool: ToolDefinition, az_deg: float, el_deg: float
) -> np.ndarray:  # noqa: N802
    """(4, 4) device base frame in the camera frame, from the tracked needle pose and the reported angles."""
    T_device_needle = np.eye(4)
    T_device_needle[:3, :3] = rotation(az_deg, el_deg)
    return np.asarray(T_camera_tool, dtype=float) @ T_tool_needle0(tool) @ np.linalg.inv(T_device_needle)


def aim_angles(
    T_camera_tool: np.ndarray, tool: ToolDefinition, lesion_mm: np.ndarray, az_deg: float, el_deg: float
) -> tuple[float, float, float]:
    """Angles that point the needle from the gear centre at the lesion, and the tip-to-lesion distance.

    Args:
        T_camera_tool: (4, 4) tracked tool pose (the needle pose), mm.
        tool: tool definition (pivot, tip, axis in the tool frame).
        lesion_mm: (3,) lesion estimate, camera frame, mm.
        az_deg, el_deg: the angles the device currently reports (define the base frame).
    Returns:
        (az_deg, el_deg, distance_mm): aim angles in the device base frame, unclamped (az in (-180, 180],
        el in [-90, 90]); Euclidean distance from the needle tip to the lesion, mm.
    """
    T = T_camera_device(T_camera_tool, tool, az_deg, el_deg)
    lesion = np.asarray(lesion_mm, dtype=float)
    p = np.linalg.solve(T, np.append(lesion, 1.0))[:3]
    az, el = angles_of(p)
    tip = (np.asarray(T_camera_tool, dtype=float) @ np.append(tool.tip_mm, 1.0))[:3]
    return az, el, float(np.linalg.norm(lesion - tip))


def _face_normals(v: np.ndarray, f: np.ndarray) -> np.ndarray:
    """(F, 3) face normals with length = 2 x face area (right-hand winding)."""
    a = v[f[:, 1]] - v[f[:, 0]]
    b = v[f[:, 2]] - v[f[:, 0]]
    # explicit components: several times faster than np.cross on (F, 3)
    return np.column_stack(
        [
            a[:, 1] * b[:, 2] - a[:, 2] * b[:, 1],
            a[:, 2] * b[:, 0] - a[:, 0] * b[:, 2],
            a[:, 0] * b[:, 1] - a[:, 1] * b[:, 0],
        ]
    )


_ORIENTATION_FACES = (
    4000  # faces sampled to decide the orientation (an average: a subsample decides it as well)
)


def _outward_sign(v: np.ndarray, f: np.ndarray, fn: np.ndarray, viewpoint_mm: np.ndarray) -> float:
    """+1 if the winding's normals point outwards, else -1 (see `vertex_normals`)."""
    centres = (v[f[:, 0]] + v[f[:, 1]] + v[f[:, 2]]) / 3.0
    area = np.linalg.norm(fn, axis=1)
    total = float(area.sum())
    if total == 0.0:
        return 1.0

    def mean_cos(towards: np.ndarray) -> float:
        d = np.linalg.norm(towards, axis=1)
        ok = d > 0
        return float(np.sum(np.einsum("ij,ij->i", fn[ok], towards[ok]) / d[ok]) / total)

    score = mean_cos(centres - v.mean(axis=0))
    if abs(score) < 0.2:  # nearly flat patch: away from the centroid is undecided
        score = mean_cos(np.asarray(viewpoint_mm, dtype=float) - centres)
    return -1.0 if score < 0 else 1.0


def vertex_normals(
    vertices_mm: np.ndarray, faces: np.ndarray, *, viewpoint_mm: np.ndarray | tuple = (0.0, 0.0, 0.0)
) -> np.ndarray:
    """(V, 3) unit area-weighted vertex normals, oriented outwards whatever the face winding.

    Outwards = pointing away from the vertex centroid on average (closed meshes, the dome of a breast); for a
    nearly flat patch, where that is undecided, towards `viewpoint_mm` (the camera, which is outside the body:
    the camera-frame origin by default).
    """
    v = np.asarray(vertices_mm, dtype=float)
    f = np.asarray(faces, dtype=np.int64)
    fn = _face_normals(v, f)
    n = np.empty_like(v)
    for c in range(3):
        n[:, c] = sum(np.bincount(f[:, k], weights=fn[:, c], minlength=len(v)) for k in range(3))
    length = np.linalg.norm(n, axis=1, keepdims=True)
    n = np.divide(n, length, out=np.zeros_like(n), where=length > 0)
    return n * _outward_sign(v, f, fn, np.asarray(viewpoint_mm, dtype=float))


def tip_depth_mm(
    tip_mm: np.ndarray,
    vertices_mm: np.ndarray,
    faces_or_normals: np.ndarray,
    *,
    tree: cKDTree | None = None,
    viewpoint_mm: np.ndarray | tuple = (0.0, 0.0, 0.0),
) -> float:
    """Signed depth of the needle tip below the skin: > 0 inside the body, < 0 outside, mm.

    Nearest surface vertex and its outward normal: depth = (vertex - tip) . normal. Good to about the mesh
    spacing times the local curvature; exact on a plane. The nearest vertex comes from `tree` (a cKDTree of the
    vertices) when given; without one a brute-force search is used, because the warped mesh changes every frame
    and one query does not pay for building a tree (10k vertices: ~0.1 ms against ~3 ms). With faces, only the
    faces around that vertex are used for its normal; the orientation comes from the whole mesh.

    Args:
        tip_mm: (3,) tip, same frame as the vertices.
        vertices_mm: (V, 3) skin surface (the warped mesh, camera frame).
        faces_or_normals: (F, 3) int faces (normal oriented outwards, see `vertex_normals`) or (V, 3) float
            outward unit normals.
        tree: optional prebuilt cKDTree of `vertices_mm`.
        viewpoint_mm: a point outside the body (the camera), used to orient a nearly flat mesh.
    Raises:
        ValueError: on wrong shapes.
    """
    v = np.asarray(vertices_mm, dtype=float)
    if v.ndim != 2 or v.shape[1] != 3 or len(v) == 0:
        raise ValueError(f"vertices_mm: expected (V, 3) with V >= 1, got {v.shape}")
    fon = np.asarray(faces_or_normals)
    if fon.ndim != 2 or fon.shape[1] != 3:
        raise ValueError(f"faces_or_normals: expected (F, 3) int faces or (V, 3) normals, got {fon.shape}")
    is_faces = np.issubdtype(fon.dtype, np.integer)
    if not is_faces and fon.shape != v.shape:
        raise ValueError(f"faces_or_normals: float normals must be {v.shape}, got {fon.shape}")
    tip = np.asarray(tip_mm, dtype=float).reshape(3)
    if tree is not None:
        _, i = tree.query(tip)
    else:
        i = int(np.argmin(np.einsum("ij,ij->i", v - tip, v - tip)))
    if is_faces:
        f = fon.astype(np.int64, copy=False)
        if f.size and (f.min() < 0 or f.max() >= len(v)):
            raise ValueError(
                f"faces_or_normals: face indices must be in [0, {len(v)}), got {f.min()}..{f.max()}"
            )
        n = _face_normals(v, f[(f[:, 0] == i) | (f[:, 1] == i) | (f[:, 2] == i)]).sum(axis=0)
        norm = float(np.linalg.norm(n))
        if norm == 0.0:
            return math.nan
        sample = f[:: max(1, len(f) // _ORIENTATION_FACES)]
        n = (
            n
            / norm
            * _outward_sign(v, sample, _face_normals(v, sample), np.asarray(viewpoint_mm, dtype=float))
        )
    else:
        n = fon[i].astype(float)
    return float((v[i] - tip) @ n)


def position_noise_from_camera(
    *, focal_px: float, baseline_mm: float, depth_mm: float, centroid_sigma_px: float = 0.1
) -> float:
    """1-sigma position noise of a triangulated marker, mm, dominated by depth: z^2 sqrt(2) sigma_px / (f b).

    Args:
        focal_px: focal length in pixels (camera resolution enters here).
        baseline_mm: stereo baseline.
        depth_mm: marker distance from the camera.
        centroid_sigma_px: blob-centroid noise per image, px.
    """
    for name, value in (("focal_px", focal_px), ("baseline_mm", baseline_mm), ("depth_mm", depth_mm)):
        if not value > 0:
            raise ValueError(f"{name}: expected > 0, got {value!r}")
    return depth_mm**2 * math.sqrt(2.0) * centroid_sigma_px / (focal_px * baseline_mm)


def tool_rotation_noise_rad(tool: ToolDefinition, position_noise_mm: float) -> float:
    """1-sigma rotation noise of the tool pose about the axes that tilt the needle, rad (rigid-fit estimate).

    sigma_rot^2 ~ sigma^2 / sum(|r_perp|^2), the markers' squared distances from the rotation axis through their
    centroid; the worse of the needle frame's x and y axes.
    """
    T = T_tool_needle0(tool)
    r = tool.markers_mm - tool.markers_mm.mean(axis=0)
    worst = math.inf
    for k in (0, 1):
        a = T[:3, k]
        perp2 = float(np.sum(r**2) - np.sum((r @ a) ** 2))
        worst = min(worst, perp2)
    return position_noise_mm / math.sqrt(max(worst, 1e-9))


# --------------------------------------------------------------------------------------------------- config
@dataclass(frozen=True)
class SteeringConfig:
    """Steering law parameters (one section of the app config).

    Attributes:
        max_age_ms: tracking older than this (t_now - result_t_capture) is never steered on.
        min_confidence: labelling confidence below this is never steered on (0..1).
        smoothing: "noise" = factor from the noise model / measured jitter, "fixed" = time constant
            `smoothing_tau_s`, "off" = raw aim.
        noise_source: "camera" = `position_noise_mm` (see `position_noise_from_camera`), "measured" = the jitter of
            the raw aim itself (exponentially weighted, starts from the camera value).
        position_noise_mm: 1-sigma marker position noise, mm.
        jitter_target_deg: residual 1-sigma jitter of the smoothed aim the "noise" smoothing aims for.
        max_smoothing_tau_s: upper bound of the smoothing time constant (bounds the lag).
        smoothing_tau_s: time constant of "fixed" smoothing.
        rate_limit_deg_s: largest change of the commanded direction, degrees per second (in (az, el)).
        az_range_deg, el_range_deg: device ranges; commands are clamped into them and flagged.
        cone_deg: in insertion, commands stay within this angle of the insertion direction.
        aligned_deg: the needle counts as aligned when within this angle of the aim.
        target_reached_mm: the tip counts as at the target within this distance of the lesion.
        entry_depth_mm: tip depth below the skin at which the skin entry point is recorded.
        insertion_travel_mm: travel along the needle past the entry point that switches to insertion.
        exit_margin_mm: insertion ends when the tip is this far outside the skin (hysteresis).
    """

    max_age_ms: float = 200.0
    min_confidence: float = 0.5
    smoothing: Literal["noise", "fixed", "off"] = "noise"
    noise_source: Literal["camera", "measured"] = "camera"
    position_noise_mm: float = 0.2
    jitter_target_deg: float = 0.05
    max_smoothing_tau_s: float = 0.5
    smoothing_tau_s: float = 0.1
    rate_limit_deg_s: float = 60.0
    az_range_deg: tuple[float, float] = (-90.0, 90.0)
    el_range_deg: tuple[float, float] = (-40.0, 45.0)
    cone_deg: float = 5.0
    aligned_deg: float = 2.0
    target_reached_mm: float = 2.0
    entry_depth_mm: float = 0.0
    insertion_travel_mm: float = 3.0
    exit_margin_mm: float = 1.0

    def __post_init__(self) -> None:
        positive = ("max_age_ms", "jitter_target_deg", "max_smoothing_tau_s", "smoothing_tau_s")
        positive += ("rate_limit_deg_s", "cone_deg", "aligned_deg", "target_reached_mm")
        for name in positive:
            value = getattr(self, name)
            if not (isinstance(value, int | float) and math.isfinite(value) and value > 0):
                raise ValueError(f"SteeringConfig.{name}: expected a finite number > 0, got {value!r}")
        for name in ("position_noise_mm", "insertion_travel_mm", "exit_margin_mm"):
            value = getattr(self, name)
            if not (isinstance(value, int | float) and math.isfinite(value) and value >= 0):
                raise ValueError(f"SteeringConfig.{name}: expected a finite number >= 0, got {value!r}")
        if not (isinstance(self.entry_depth_mm, int | float) and math.isfinite(self.entry_depth_mm)):
            raise ValueError(
                f"SteeringConfig.entry_depth_mm: expected a finite number, got {self.entry_depth_mm!r}"
            )
        if not (isinstance(self.min_confidence, int | float) and 0.0 <= self.min_confidence <= 1.0):
            raise ValueError(f"SteeringConfig.min_confidence: expected 0..1, got {self.min_confidence!r}")
        if self.smoothing not in ("noise", "fixed", "off"):
            raise ValueError(
                f"SteeringConfig.smoothing: expected 'noise', 'fixed' or 'off', got {self.smoothing!r}"
            )
        if self.noise_source not in ("camera", "measured"):
            raise ValueError(
                f"SteeringConfig.noise_source: expected 'camera' or 'measured', got {self.noise_source!r}"
            )
        for name, limit in (("az_range_deg", 90.0), ("el_range_deg", 90.0)):
            lo, hi = getattr(self, name)
            if not (-limit <= lo < hi <= limit):
                raise ValueError(
                    f"SteeringConfig.{name}: expected lo < hi within +-{limit:g}, got {(lo, hi)!r}"
                )
            if not (lo <= 0.0 <= hi):
                raise ValueError(f"SteeringConfig.{name}: expected the range to contain 0, got {(lo, hi)!r}")


@dataclass(frozen=True)
class SteeringInput:
    """Everything one steering step looks at (camera frame, mm; times time.monotonic() s).

    Attributes:
        t_now: now.
        result_t_capture: capture time of the tracking result the tool pose and lesion come from.
        T_camera_tool: (4, 4) tool pose, or None when the tool is not tracked.
        tool: the tool definition, or None (-> "no-tool").
        lesion_mm: (3,) lesion estimate, or None.
        confidence: labelling confidence 0..1.
        device_az_deg, device_el_deg: the angles in the device's latest status (None: no status yet).
        button: the device's button is held (latest status).
        link_up: the serial link is up.
        enabled: steering enabled by the user.
        tip_mm, axis: (3,) needle tip and unit axis; default: from T_camera_tool and the tool.
        skin_depth_mm: signed tip depth below the skin if already known; else computed from the surface.
        surface_vertices_mm: (V, 3) warped skin mesh, camera frame (or None: phase detection off).
        surface_faces_or_normals: (F, 3) int faces or (V, 3) outward unit normals of that mesh.
    """

    t_now: float
    result_t_capture: float
    T_camera_tool: np.ndarray | None
    tool: ToolDefinition | None
    lesion_mm: np.ndarray | None
    confidence: float
    device_az_deg: float | None = None
    device_el_deg: float | None = None
    button: bool = False
    link_up: bool = False
    enabled: bool = True
    tip_mm: np.ndarray | None = None
    axis: np.ndarray | None = None
    skin_depth_mm: float | None = None
    surface_vertices_mm: np.ndarray | None = None
    surface_faces_or_normals: np.ndarray | None = None


@dataclass(frozen=True)
class SteeringDecision:
    """What to do this step. `send` False -> send no SET (heartbeat only); `reason` names the gate.

    Attributes:
        send: send SET(az_deg, el_deg) now.
        az_deg, el_deg: the command (smoothed, clamped, cone-limited, rate-limited); when not sending, the
            smoothed clamped aim (for display); NaN without tool or lesion.
        distance_mm: needle tip -> lesion, mm (NaN without tool or lesion).
        phase: "idle" (disabled / no tool or lesion), "positioning" or "insertion".
        aligned: the needle is within aligned_deg of the aim (geometric, from the tracked needle axis).
        reason: "" when sending, else a key of REASON_TEXT.
        clamped: the aim lay outside the device ranges (or, in insertion, outside the cone).
        target_reached: the tip is within target_reached_mm of the lesion.
        aim_az_deg, aim_el_deg: raw (unsmoothed, unclamped) aim.
        error_deg: angle between the needle and the aim (NaN without tool or lesion).
        depth_mm: tip depth below the skin (NaN if unknown).
        noise_deg: angular noise of the aim used by the smoothing.
        alpha: smoothing factor applied this step (1 = none, NaN if no new measurement).
        cone_center: (az, el) of the insertion direction in insertion, else None.
    """

    send: bool
    az_deg: float
    el_deg: float
    distance_mm: float
    phase: Phase
    aligned: bool
    reason: str
    clamped: bool
    target_reached: bool = False
    aim_az_deg: float = math.nan
    aim_el_deg: float = math.nan
    error_deg: float = math.nan
    depth_mm: float = math.nan
    noise_deg: float = math.nan
    alpha: float = math.nan
    cone_center: tuple[float, float] | None = None


@dataclass(frozen=True)
class SteeringState:
    """Carried from step to step; start with `SteeringState()`."""

    last_capture_t: float | None = None  # capture time of the last measurement that updated the filter
    smoothed: tuple[float, float, float] | None = None  # smoothed unit aim, device frame
    last_raw: tuple[float, float, float] | None = None
    jitter_var_rad2: float | None = None  # measured per-axis angular variance of the raw aim
    last_cmd: tuple[float, float] | None = None  # last SENT (az, el)
    last_cmd_t: float | None = None
    last_t: float | None = None  # t_now of the previous step
    phase: Phase = "positioning"  # physical: is the needle in tissue (kept through tracking gaps)
    entry_point: tuple[float, float, float] | None = None  # tip where it crossed the skin, camera frame
    entry_axis: tuple[float, float, float] | None = None
    cone_center: tuple[float, float] | None = None  # (az, el) captured on entering insertion


# --------------------------------------------------------------------------------------------------- helpers
def _clamp_angles(az: float, el: float, config: SteeringConfig) -> tuple[float, float, bool]:
    (alo, ahi), (elo, ehi) = config.az_range_deg, config.el_range_deg
    caz, cel = min(max(az, alo), ahi), min(max(el, elo), ehi)
    return caz, cel, (caz != az or cel != el)


def project_into_cone(
    az: float, el: float, center: tuple[float, float], cone_deg: float
) -> tuple[float, float, bool]:
    """(az, el) limited to the insertion cone around `center`; flag if it had to move.

    The cone is the set of directions within `cone_deg` of direction(center) (moved along the great circle
    towards the centre) AND within +-cone_deg of the centre per axis (the firmware's own box check, so the device
    never has to re-clamp a host command). Falls back to the centre if both cannot be met at once.
    """
    c = direction(*center)
    t = direction(az, el)
    moved = False
    if angle_between_deg(c, t) > cone_deg:
        u = t - (c @ t) * c
        norm = float(np.linalg.norm(u))
        if norm < 1e-12:  # exactly opposite: any perpendicular will do
            u = np.cross(c, [1.0, 0.0, 0.0] if abs(c[0]) < 0.9 else [0.0, 1.0, 0.0])
            norm = float(np.linalg.norm(u))
        u /= norm
        r = math.radians(cone_deg)
        az, el = angles_of(math.cos(r) * c + math.sin(r) * u)
        moved = True
    b_az = min(max(az, center[0] - cone_deg), center[0] + cone_deg)
    b_el = min(max(el, center[1] - cone_deg), center[1] + cone_deg)
    if (b_az, b_el) != (az, el):
        az, el, moved = b_az, b_el, True
        if angle_between_deg(c, direction(az, el)) > cone_deg:
            az, el = center
    return az, el, moved


def in_cone(az: float, el: float, center: tuple[float, float], cone_deg: float) -> bool:
    """(az, el) lies in the insertion cone of `project_into_cone` (angle and per-axis box)."""
    return (
        angle_between_deg(direction(*center), direction(az, el)) <= cone_deg
        and abs(az - center[0]) <= cone_deg
        and abs(el - center[1]) <= cone_deg
    )


def _rate_limit(
    target: tuple[float, float], prev: tuple[float, float], max_step_deg: float
) -> tuple[float, float]:
    daz, delv = target[0] - prev[0], target[1] - prev[1]
    n = math.hypot(daz, delv)
    if n <= max_step_deg:
        return target
    s = max_step_deg / n
    return prev[0] + daz * s, prev[1] + delv * s


def _noise_rad(inp: SteeringInput, state: SteeringState, config: SteeringConfig, lever_mm: float) -> float:
    if config.noise_source == "measured" and state.jitter_var_rad2 is not None:
        return math.sqrt(state.jitter_var_rad2)
    sigma = config.position_noise_mm
    # the lesion estimate and the pivot both jitter by ~sigma; the tool orientation adds its own rotation noise
    rot = tool_rotation_noise_rad(inp.tool, sigma) if inp.tool is not None else 0.0
    return math.sqrt(2.0 * (sigma / max(lever_mm, 1.0)) ** 2 + rot**2)


def _alpha(noise_rad: float, dt: float, config: SteeringConfig) -> float:
    """Smoothing factor of one measurement (1 = take the measurement as is)."""
    if config.smoothing == "off":
        return 1.0
    dt = max(dt, 1e-3)
    if config.smoothing == "fixed":
        return 1.0 - math.exp(-dt / config.smoothing_tau_s)
    # EMA of white noise: output variance = alpha / (2 - alpha) * input variance; solve for the target jitter
    r = (math.radians(config.jitter_target_deg) / max(noise_rad, 1e-12)) ** 2
    alpha = min(1.0, 2.0 * r / (1.0 + r))
    return max(alpha, 1.0 - math.exp(-dt / config.max_smoothing_tau_s))


def _finite_array(x: np.ndarray | None, shape: tuple[int, ...]) -> np.ndarray | None:
    if x is None:
        return None
    a = np.asarray(x, dtype=float)
    if a.shape != shape or not np.all(np.isfinite(a)):
        return None
    return a


def _gate(inp: SteeringInput, config: SteeringConfig, *, have_tool: bool, have_lesion: bool) -> str:
    """The first gate that refuses a command ("" = none), in a fixed order."""
    age_ms = (inp.t_now - inp.result_t_capture) * 1e3
    if not inp.enabled:
        return "disabled"
    if not inp.link_up:
        return "link-down"
    if inp.device_az_deg is None or inp.device_el_deg is None:
        return "no-device-status"
    if not have_tool:
        return "no-tool"
    if not have_lesion:
        return "no-lesion"
    if not math.isfinite(age_ms) or abs(age_ms) > config.max_age_ms:  # from the future: a clock mix-up
        return "stale"
    if not (inp.confidence >= config.min_confidence):
        return "low-confidence"
    if not inp.button:
        return "button-released"
    return ""


# --------------------------------------------------------------------------------------------------- step
def step(
    state: SteeringState, inp: SteeringInput, config: SteeringConfig
) -> tuple[SteeringState, SteeringDecision]:
    """One steering step. Pure: returns the new state and the decision.

    Args:
        state: previous state (`SteeringState()` at start).
        inp: this step's input.
        config: parameters.
    Returns:
        (new state, decision).
    """
    nan = math.nan
    T = _finite_array(inp.T_camera_tool, (4, 4))
    lesion = _finite_array(inp.lesion_mm, (3,))
    tool = inp.tool
    have_tool = T is not None and tool is not None
    reason = _gate(inp, config, have_tool=have_tool, have_lesion=lesion is not None)
    if not have_tool or lesion is None or not inp.enabled:
        # the phase (needle in tissue or not) is physical and survives a tracking gap; the filter restarts
        state = replace(state, smoothed=None, last_raw=None, last_cmd=None, last_cmd_t=None, last_t=inp.t_now)
        return state, SteeringDecision(
            send=False, az_deg=nan, el_deg=nan, distance_mm=nan, phase="idle", aligned=False, reason=reason,
            clamped=False,
        )  # fmt: skip

    dev_az = inp.device_az_deg if inp.device_az_deg is not None else 0.0
    dev_el = inp.device_el_deg if inp.device_el_deg is not None else 0.0
    raw_az, raw_el, distance = aim_angles(T, tool, lesion, dev_az, dev_el)
    raw = direction(raw_az, raw_el)

    # needle geometry in the camera frame
    tip = _finite_array(inp.tip_mm, (3,))
    if tip is None:
        tip = (T @ np.append(tool.tip_mm, 1.0))[:3]
        distance_tip = distance
    else:
        distance_tip = float(np.linalg.norm(lesion - tip))
    axis = _finite_array(inp.axis, (3,))
    if axis is None:
        axis = T[:3, :3] @ tool.axis
    axis = axis / np.linalg.norm(axis)
    pivot = (T @ np.append(tool.pivot_mm, 1.0))[:3]
    to_lesion = lesion - pivot
    lever = float(np.linalg.norm(to_lesion))
    error = angle_between_deg(axis, to_lesion) if lever > 0 else nan
    aligned = bool(error <= config.aligned_deg)
    target_reached = bool(distance_tip <= config.target_reached_mm)

    # smoothing: only a new tracking result updates the filter
    new_measurement = state.last_capture_t is None or inp.result_t_capture != state.last_capture_t
    noise = _noise_rad(inp, state, config, lever)
    alpha = nan
    smoothed = np.asarray(state.smoothed) if state.smoothed is not None else None
    jitter = state.jitter_var_rad2
    last_raw = state.last_raw
    if new_measurement:
        if last_raw is not None:
            d2 = float(np.sum((raw - np.asarray(last_raw)) ** 2))
            sample = d2 / 4.0  # two axes, difference of two noisy samples
            prior = (noise if jitter is None else math.sqrt(jitter)) ** 2
            jitter = prior + 0.1 * (sample - prior)
        dt = inp.result_t_capture - state.last_capture_t if state.last_capture_t is not None else 1.0
        if smoothed is None:
            smoothed, alpha = raw.copy(), 1.0
        else:
            alpha = _alpha(noise, dt, config)
            smoothed = smoothed + alpha * (raw - smoothed)
            smoothed /= np.linalg.norm(smoothed)
        last_raw = tuple(raw)
    s_az, s_el = angles_of(smoothed)

    # phase from the tip depth below the skin and the travel along the needle since the skin entry
    depth = inp.skin_depth_mm
    if depth is None and inp.surface_vertices_mm is not None and inp.surface_faces_or_normals is not None:
        depth = tip_depth_mm(tip, inp.surface_vertices_mm, inp.surface_faces_or_normals)
    phase: Phase = state.phase
    entry_point, entry_axis, cone_center = state.entry_point, state.entry_axis, state.cone_center
    entering = False
    if depth is not None and math.isfinite(depth):
        if phase == "insertion":
            if depth < -config.exit_margin_mm:
                phase, entry_point, entry_axis, cone_center = "positioning", None, None, None
        elif depth > config.entry_depth_mm:
            if entry_point is None:
                entry_point, entry_axis = tuple(tip), tuple(axis)
            travel = float((tip - np.asarray(entry_point)) @ np.asarray(entry_axis))
            if travel >= config.insertion_travel_mm:
                phase, entering = "insertion", True
                # the firmware centres its cone on its motion target when MOD insertion arrives, i.e. on the
                # last SET; without one, on where the device is
                centre = state.last_cmd if state.last_cmd is not None else (dev_az, dev_el)
                c_az, c_el, _ = _clamp_angles(centre[0], centre[1], config)
                cone_center = (c_az, c_el)
        else:
            entry_point, entry_axis = None, None

    # command: clamp -> cone -> rate limit -> cone + ranges again
    t_az, t_el, clamped = _clamp_angles(s_az, s_el, config)
    cone = config.cone_deg - _CONE_MARGIN_DEG
    if phase == "insertion" and cone_center is not None:
        t_az, t_el, coned = project_into_cone(t_az, t_el, cone_center, cone)
        clamped = clamped or coned
    if entering:
        # hold on the step that enters insertion: whether the app sends this SET before or after MOD insertion,
        # the firmware's cone (centred on its motion target) is then centred where ours is
        t_az, t_el = cone_center
    target = (t_az, t_el)

    send = reason == ""

    if send:
        if state.last_cmd is not None:
            prev, dt = state.last_cmd, inp.t_now - state.last_cmd_t
        else:  # first command after a gate: from where the device is, one step's worth of motion
            prev = (dev_az, dev_el)
            dt = inp.t_now - state.last_t if state.last_t is not None else 0.0
        c_az, c_el = _rate_limit(target, prev, config.rate_limit_deg_s * max(dt, 0.0))
        if phase == "insertion" and cone_center is not None:
            c_az, c_el, _ = project_into_cone(c_az, c_el, cone_center, cone)
        c_az, c_el, _ = _clamp_angles(c_az, c_el, config)
        if phase == "insertion" and cone_center is not None and not in_cone(c_az, c_el, cone_center, cone):
            c_az, c_el = cone_center
        cmd = (c_az, c_el)
        last_cmd, last_cmd_t = cmd, inp.t_now
    else:
        cmd = target
        last_cmd, last_cmd_t = None, None

    new_state = SteeringState(
        last_capture_t=inp.result_t_capture,
        smoothed=tuple(float(x) for x in smoothed),
        last_raw=last_raw,
        jitter_var_rad2=jitter,
        last_cmd=last_cmd,
        last_cmd_t=last_cmd_t,
        last_t=inp.t_now,
        phase=phase,
        entry_point=entry_point,
        entry_axis=entry_axis,
        cone_center=cone_center if phase == "insertion" else None,
    )
    decision = SteeringDecision(
        send=send,
        az_deg=float(cmd[0]),
        el_deg=float(cmd[1]),
        distance_mm=distance_tip,
        phase=phase,
        aligned=aligned,
        reason=reason,
        clamped=bool(clamped),
        target_reached=target_reached,
        aim_az_deg=raw_az,
        aim_el_deg=raw_el,
        error_deg=error,
        depth_mm=float(depth) if depth is not None else nan,
        noise_deg=math.degrees(noise),
        alpha=alpha,
        cone_center=cone_center if phase == "insertion" else None,
    )
    return new_state, decision
