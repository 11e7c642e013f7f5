"""Steering law of the hand-mounted needle guide: tracked tool pose + lesion estimate -> device angles.

Pure: no threads, no I/O. One call of `step` per tracking result (or per heartbeat: repeated results are
recognised by their capture time and do not update the filter).

Angles: the rotation the differential bevel gear really produces (device/firmware/kinematics.py, docs/protocol.md
"Angles and the differential gear"): in the reference build ("el-carrier") the carrier tilts the needle about the
base x axis and the output gear turns it about its own, carried axis, so `R(az, el) = Rx(el) @ Ry(az)` and
`direction(az, el) = R @ z = (sin az, -sin el cos az, cos el cos az)`; an "az-carrier" build has
`R = Ry(az) @ Rx(el)`. `SteeringConfig.gear` picks the layout, the device's own HEL overrides it
(`SteeringInput.device_gear`). The tracked tool frame moves with the needle, so the base frame is
`T_camera_device = T_camera_tool @ T_tool_needle0(tool) @ inv(R4(az, el))` with the angles the device reports. The
aim is the direction from the gear centre (device origin) to the lesion in that frame.

Per step: aim -> noise-adaptive exponential smoothing (on the unit direction) -> clamp to the ranges -> in
insertion, projection into the cone around the insertion direction (the device's measured angles when insertion
starts, or the cone the device itself reports; that step holds on it) -> rate limit -> cone and ranges again ->
gates (each gate refuses with its own reason; a faulted or read-only device is one of them).
Skin depth comes from `tracking.skin` with a per-mesh index kept in the state. The smoothing follows the tracking noise: the angular noise of the
aim is the position noise over the lever arm (gear centre -> lesion) combined with the tool's rotation noise, and
the smoothing factor is the largest one that brings the residual jitter down to `jitter_target_deg`.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field, replace
from typing import TYPE_CHECKING, Literal

import numpy as np

from device.firmware import kinematics, wire
from tracking.skin import (  # noqa: F401  (tip_depth_mm, vertex_normals: re-exported for old importers)
    SkinIndex,
    build_skin_index,
    tip_depth_indexed,
    tip_depth_mm,
    vertex_normals,
)
from tracking.tool import T_tool_needle0

if TYPE_CHECKING:
    from tracking.tool import ToolDefinition

Phase = Literal["idle", "positioning", "insertion"]  # wire.MODES, in that order
Gear = Literal["el-carrier", "az-carrier"]  # wire.GEARS

# Gate reasons (SteeringDecision.reason); "" when the command is sent. REASON_TEXT is for the GUI and speech.
REASON_TEXT: dict[str, str] = {
    "": "",
    "disabled": "steering disabled",
    "link-down": "device link down",
    "device-fault": "device fault",
    "device-refused": "device cannot be steered",
    "no-device-status": "no status from the device",
    "no-tool": "needle tool not tracked",
    "no-lesion": "no lesion estimate",
    "stale": "tracking is stale",
    "low-confidence": "marker labelling confidence low",
    "tracking-uncertain": "tracking uncertain",
    "button-released": "steering button not held",
}

_CONE_MARGIN_DEG = 0.01  # stay this far inside the cone so the 2-decimal SET is inside it too


# --------------------------------------------------------------------------------------------------- geometry
def direction(az_deg: float, el_deg: float, gear: str = wire.GEAR_EL_CARRIER) -> np.ndarray:
    """(3,) unit needle direction in the device base frame for azimuth/elevation in degrees (`rotation` @ z)."""
    return np.array(kinematics.direction(az_deg, el_deg, gear))


def angles_of(d: np.ndarray, gear: str = wire.GEAR_EL_CARRIER) -> tuple[float, float]:
    """(az_deg, el_deg) of a direction (any length > 0) in the device base frame; inverse of `direction`.

    "el-carrier": az in [-90, 90], el in (-180, 180]; "az-carrier": az in (-180, 180], el in [-90, 90]."""
    x, y, z = (float(v) for v in d)
    return kinematics.angles_of(x, y, z, gear)


def rotation(az_deg: float, el_deg: float, gear: str = wire.GEAR_EL_CARRIER) -> np.ndarray:
    """(3, 3) needle frame -> device base frame: Rx(el) @ Ry(az) ("el-carrier", the reference build) or
    Ry(az) @ Rx(el) ("az-carrier"); see device/firmware/kinematics.py."""
    return np.array(kinematics.rotation(az_deg, el_deg, gear))


def angle_between_deg(a: np.ndarray, b: np.ndarray) -> float:
    """Angle between two non-zero vectors, degrees (robust near 0 and 180)."""
    # on floats: np.cross and np.linalg.norm cost ~35 us of call overhead on 3-vectors, this ~2 us
    a0, a1, a2 = (float(v) for v in np.asarray(a, dtype=float).reshape(3))
    b0, b1, b2 = (float(v) for v in np.asarray(b, dtype=float).reshape(3))
    c0, c1, c2 = a1 * b2 - a2 * b1, a2 * b0 - a0 * b2, a0 * b1 - a1 * b0
    return math.degrees(math.atan2(math.sqrt(c0 * c0 + c1 * c1 + c2 * c2), a0 * b0 + a1 * b1 + a2 * b2))


def T_camera_device(
    T_camera_tool: np.ndarray,
    tool: ToolDefinition,
    az_deg: float,
    el_deg: float,
    gear: str = wire.GEAR_EL_CARRIER,
) -> np.ndarray:  # noqa: N802
    """(4, 4) device base frame in the camera frame, from the tracked needle pose and the reported angles."""
    T_needle_device = np.eye(4)
    T_needle_device[:3, :3] = rotation(az_deg, el_deg, gear).T  # a rotation's inverse is its transpose
    return np.asarray(T_camera_tool, dtype=float) @ _tool_terms(tool)[0] @ T_needle_device


def aim_angles(
    T_camera_tool: np.ndarray,
    tool: ToolDefinition,
    lesion_mm: np.ndarray,
    az_deg: float,
    el_deg: float,
    gear: str = wire.GEAR_EL_CARRIER,
) -> tuple[float, float, float]:
    """Angles that point the needle from the gear centre at the lesion, and the tip-to-lesion distance.

    Args:
        T_camera_tool: (4, 4) tracked tool pose (the needle pose), mm.
        tool: tool definition (pivot, tip, axis in the tool frame).
        lesion_mm: (3,) lesion estimate, camera frame, mm.
        az_deg, el_deg: the angles the device currently reports (define the base frame).
        gear: the device's gear layout (wire.GEARS).
    Returns:
        (az_deg, el_deg, distance_mm): aim angles in the device base frame, unclamped (see `angles_of` for
        their domains); Euclidean distance from the needle tip to the lesion, mm.
    """
    T = T_camera_device(T_camera_tool, tool, az_deg, el_deg, gear)
    lesion = np.asarray(lesion_mm, dtype=float)
    p = np.linalg.solve(T, np.append(lesion, 1.0))[:3]
    az, el = angles_of(p, gear)
    tip = (np.asarray(T_camera_tool, dtype=float) @ np.append(tool.tip_mm, 1.0))[:3]
    return az, el, float(np.linalg.norm(lesion - tip))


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
    return position_noise_mm / math.sqrt(max(_tool_terms(tool)[1], 1e-9))


_TOOL_TERMS: dict[int, tuple] = {}


def _tool_terms(tool: ToolDefinition) -> tuple[np.ndarray, float]:
    """(T_tool_needle0(tool), the smaller of the markers' summed squared distances from the needle frame's x and
    y axes through their centroid): constant per tool, kept per tool object (every step needs them twice)."""
    hit = _TOOL_TERMS.get(id(tool))
    if hit is not None and hit[0] is tool:
        return hit[1], hit[2]
    T = T_tool_needle0(tool)
    r = tool.markers_mm - tool.markers_mm.mean(axis=0)
    worst = math.inf
    for k in (0, 1):
        a = T[:3, k]
        perp2 = float(np.sum(r**2) - np.sum((r @ a) ** 2))
        worst = min(worst, perp2)
    T.setflags(write=False)
    if len(_TOOL_TERMS) > 8:
        _TOOL_TERMS.clear()
    _TOOL_TERMS[id(tool)] = (tool, T, worst)  # the tool itself is kept: its id is not reused while cached
    return T, worst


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
        gear: the guide's gear layout (wire.GEARS) when the device does not report its own.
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
    gear: Gear = "el-carrier"

    def __post_init__(self) -> None:
        if self.gear not in wire.GEARS:
            raise ValueError(f"SteeringConfig.gear: expected one of {wire.GEARS}, got {self.gear!r}")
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
        device_fault: the fault the device reports (`DeviceStatus.fault`), "" when none: never steer then.
        device_refusal: why the device must not be steered (`HostLink.refusal`: old protocol, fault, not
            homed), "" when it may; shown and spoken as the decision's `message`.
        device_cone_deg: (az, el) centre of the insertion cone the device reports (`DeviceStatus.cone`); in
            insertion the steering uses the device's own cone.
        device_gear: the gear layout the device reports (`Hello.gear`); None: `SteeringConfig.gear`.
        uncertain: why the tracking doubts this frame (`FrameResult.uncertain_reason`: a label that may be wrong,
            a marker fitted from a touching blob, too few markers), "" when it does not: never steer then.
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
    device_fault: str = ""
    device_refusal: str = ""
    device_cone_deg: tuple[float, float] | None = None
    device_gear: str | None = None
    uncertain: str = ""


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
        detail: what the device said when it refused (`SteeringInput.device_refusal`), else "".
        fault: the device's fault name when the reason is "device-fault", else "".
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
    detail: str = ""
    fault: str = ""

    @property
    def message(self) -> str:
        """One line for the GUI and speech: why no command was sent ("" when one was)."""
        text = REASON_TEXT.get(self.reason, self.reason)
        if self.detail:
            return (
                self.detail if self.reason in ("device-fault", "device-refused") else f"{text}: {self.detail}"
            )
        return text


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
    skin_index: SkinIndex | None = field(default=None, compare=False, repr=False)  # of the current mesh


# --------------------------------------------------------------------------------------------------- helpers
def _clamp_angles(az: float, el: float, config: SteeringConfig) -> tuple[float, float, bool]:
    (alo, ahi), (elo, ehi) = config.az_range_deg, config.el_range_deg
    caz, cel = min(max(az, alo), ahi), min(max(el, elo), ehi)
    return caz, cel, (caz != az or cel != el)


def project_into_cone(
    az: float, el: float, center: tuple[float, float], cone_deg: float, gear: str = wire.GEAR_EL_CARRIER
) -> tuple[float, float, bool]:
    """(az, el) limited to the insertion cone around `center`; flag if it had to move.

    The cone is the set of directions within `cone_deg` of direction(center) (moved along the great circle
    towards the centre) AND within +-cone_deg of the centre per axis (the firmware's own box check, so the device
    never has to re-clamp a host command). Falls back to the centre if both cannot be met at once.
    """
    c = direction(*center, gear)
    t = direction(az, el, gear)
    moved = False
    if angle_between_deg(c, t) > cone_deg:
        u = t - (c @ t) * c
        norm = float(np.linalg.norm(u))
        if norm < 1e-12:  # exactly opposite: any perpendicular will do
            u = np.cross(c, [1.0, 0.0, 0.0] if abs(c[0]) < 0.9 else [0.0, 1.0, 0.0])
            norm = float(np.linalg.norm(u))
        u /= norm
        r = math.radians(cone_deg)
        az, el = angles_of(math.cos(r) * c + math.sin(r) * u, gear)
        moved = True
    b_az = min(max(az, center[0] - cone_deg), center[0] + cone_deg)
    b_el = min(max(el, center[1] - cone_deg), center[1] + cone_deg)
    if (b_az, b_el) != (az, el):
        az, el, moved = b_az, b_el, True
        if angle_between_deg(c, direction(az, el, gear)) > cone_deg:
            az, el = center
    return az, el, moved


def in_cone(
    az: float, el: float, center: tuple[float, float], cone_deg: float, gear: str = wire.GEAR_EL_CARRIER
) -> bool:
    """(az, el) lies in the insertion cone of `project_into_cone` (angle and per-axis box)."""
    return (
        angle_between_deg(direction(*center, gear), direction(az, el, gear)) <= cone_deg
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
    if inp.device_fault:
        return "device-fault"
    if inp.device_refusal:
        return "device-refused"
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
    if inp.uncertain:
        return "tracking-uncertain"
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
    if reason == "device-fault":
        detail = inp.device_refusal or f"device fault: {inp.device_fault}"
    elif reason == "device-refused":
        detail = inp.device_refusal
    elif reason == "tracking-uncertain":
        detail = inp.uncertain
    else:
        detail = ""
    fault = inp.device_fault if reason == "device-fault" else ""
    if not have_tool or lesion is None or not inp.enabled:
        # the phase (needle in tissue or not) is physical and survives a tracking gap; the filter restarts
        state = replace(state, smoothed=None, last_raw=None, last_cmd=None, last_cmd_t=None, last_t=inp.t_now)
        return state, SteeringDecision(
            send=False, az_deg=nan, el_deg=nan, distance_mm=nan, phase="idle", aligned=False, reason=reason,
            clamped=False, detail=detail, fault=fault,
        )  # fmt: skip
    gear = inp.device_gear if inp.device_gear in wire.GEARS else config.gear

    dev_az = inp.device_az_deg if inp.device_az_deg is not None else 0.0
    dev_el = inp.device_el_deg if inp.device_el_deg is not None else 0.0
    raw_az, raw_el, distance = aim_angles(T, tool, lesion, dev_az, dev_el, gear)
    raw = direction(raw_az, raw_el, gear)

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
    s_az, s_el = angles_of(smoothed, gear)

    # phase from the tip depth below the skin and the travel along the needle since the skin entry
    depth = inp.skin_depth_mm
    skin_index = state.skin_index
    surf, fon = inp.surface_vertices_mm, inp.surface_faces_or_normals
    if depth is None and surf is not None and fon is not None:
        fon = np.asarray(fon)
        if np.issubdtype(fon.dtype, np.integer):
            # the mesh's faces stay while its vertices warp: index them once, not every frame
            surf = np.asarray(surf, dtype=float)
            if skin_index is None or not skin_index.matches(surf, fon):
                skin_index = build_skin_index(surf, fon)
            depth = tip_depth_indexed(tip, surf, skin_index)
        else:
            depth = tip_depth_mm(tip, surf, fon)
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
                # the firmware centres its cone on the angles it MEASURES when MOD insertion arrives (and holds
                # there): the angles of its latest status, rounded as it rounds them
                c_az, c_el, _ = _clamp_angles(round(dev_az, 2), round(dev_el, 2), config)
                cone_center = (c_az, c_el)
        else:
            entry_point, entry_axis = None, None
    if phase == "insertion" and inp.device_cone_deg is not None:
        cone_center = (float(inp.device_cone_deg[0]), float(inp.device_cone_deg[1]))  # the device's own cone

    # command: clamp -> cone -> rate limit -> cone + ranges again
    t_az, t_el, clamped = _clamp_angles(s_az, s_el, config)
    cone = config.cone_deg - _CONE_MARGIN_DEG
    if phase == "insertion" and cone_center is not None:
        t_az, t_el, coned = project_into_cone(t_az, t_el, cone_center, cone, gear)
        clamped = clamped or coned
    if entering:
        # hold on the step that enters insertion (the firmware holds there too when MOD insertion arrives)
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
            c_az, c_el, _ = project_into_cone(c_az, c_el, cone_center, cone, gear)
        c_az, c_el, _ = _clamp_angles(c_az, c_el, config)
        if (
            phase == "insertion"
            and cone_center is not None
            and not in_cone(c_az, c_el, cone_center, cone, gear)
        ):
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
        skin_index=skin_index,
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
        detail=detail,
        fault=fault,
    )
    return new_state, decision
