"""What the targeting view shows, as numbers: distance to the target, the miss normal to the needle (the
bullseye: the paper's plot of the tip's error in the plane normal to the needle), the depth still to go along
the needle, alignment, and the alerts of the moment. Pure functions of a `Snapshot`; the viewer sends the
result to the pages, the tests compare the page with these numbers.

Bullseye axes: looking down the needle (hub to tip) with screen-up the camera's up (-y) made normal to the
needle, right = needle x up; the same orientation as the needle's-eye view (`app.ui.scene.preset_view`), so a
miss to the right on the bullseye is to the right in that view too.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any, Literal

import numpy as np

from tracking.geometry import unit

State = Literal["none", "far", "approach", "close", "reached", "overshoot"]
STATE_COLOURS: dict[str, str] = {
    "none": "#8a8f98",
    "far": "#e8eef6",
    "approach": "#ffb020",
    "close": "#b8f060",
    "reached": "#30d158",
    "overshoot": "#ff453a",
}
CAMERA_UP = np.array([0.0, -1.0, 0.0])  # the scene's up: camera -y


def lesion_radius_mm(volume_mm3: float) -> float:
    """Radius of a sphere of this volume (at least 1 mm)."""
    return max(1.0, (3.0 * max(float(volume_mm3), 0.0) / (4.0 * math.pi)) ** (1.0 / 3.0))


def needle_axes(axis: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(forward, up, right) unit vectors of the view down the needle (see the module docstring)."""
    f = unit(np.asarray(axis, dtype=float))
    up = CAMERA_UP - f * float(CAMERA_UP @ f)
    if np.linalg.norm(up) < 1e-6:  # the needle points straight up or down the screen: use the camera's depth
        alt = np.array([0.0, 0.0, -1.0])
        up = alt - f * float(alt @ f)
    up = unit(up)
    return f, up, np.cross(f, up)


@dataclass(frozen=True)
class Targeting:
    """The targeting numbers of one snapshot (mm, degrees). None where the tool or the lesion is not tracked.

    Attributes:
        distance_mm: needle tip to the estimated lesion, 3-D.
        along_mm: lesion minus tip along the needle (> 0: still to go; < 0: past it).
        normal_mm: the tip's miss normal to the needle (length of `miss_mm`).
        miss_mm: (right, up) of the tip relative to the lesion in the plane normal to the needle.
        aligned: the steering's "aligned" (None without a decision); error_deg: needle to aim, degrees.
        depth_mm: tip depth below the skin (NaN -> None: unknown).
        lesion_depth_mm: depth of the lesion along the needle below the skin (depth + along).
        target_radius_mm: the lesion's radius (from its volume); expected_error_mm: the estimate's expected error (marker noise, the model's leave-one-out error and
            doubtful labels combined: `LesionEstimate.total_error_mm`).
        state: "none" | "far" | "approach" | "close" | "reached" | "overshoot" (the number's colour).
        lesion: the target's name.
    """

    distance_mm: float | None = None
    along_mm: float | None = None
    normal_mm: float | None = None
    miss_mm: tuple[float, float] | None = None
    aligned: bool | None = None
    error_deg: float | None = None
    depth_mm: float | None = None
    lesion_depth_mm: float | None = None
    target_radius_mm: float = 1.0
    expected_error_mm: float | None = None
    state: State = "none"
    lesion: str = ""


def _finite(x: Any) -> float | None:
    try:
        v = float(x)
    except (TypeError, ValueError):
        return None
    return v if math.isfinite(v) else None


def targeting(snapshot: Any, lesion_name: str, model: Any, *, reach_mm: float = 2.5) -> Targeting:
    """The targeting numbers of a snapshot for the named lesion (the model's first when empty or unknown).

    Args:
        snapshot: app.runtime.state.Snapshot (result, decision).
        lesion_name: the selected lesion.
        model: the patient model (the lesion's volume gives the target radius).
        reach_mm: within this distance the target is reached (the guidance's reach distance).
    """
    r = snapshot.result
    dec = snapshot.decision
    aligned = None if dec is None else bool(dec.aligned)
    error_deg = None if dec is None else _finite(getattr(dec, "error_deg", None))
    depth = None if dec is None else _finite(getattr(dec, "depth_mm", None))
    radius = 1.0
    names = [les.name for les in getattr(model, "lesions", ())]
    name = lesion_name if lesion_name in names else (names[0] if names else "")
    for les in getattr(model, "lesions", ()):
        if les.name == name:
            radius = lesion_radius_mm(les.volume_mm3)
    if r is None or r.tool is None or not r.lesions:
        return Targeting(
            aligned=aligned, error_deg=error_deg, depth_mm=depth, target_radius_mm=radius, lesion=name
        )
    target = r.lesion(name) or r.lesion()
    lesion = np.asarray(target.estimate_mm, dtype=float)
    tip = np.asarray(r.tool.tip_mm, dtype=float)
    f, up, right = needle_axes(r.tool.axis)
    v = lesion - tip
    along = float(v @ f)
    miss = -(v - along * f)  # the tip relative to the lesion, normal to the needle
    distance = float(np.linalg.norm(v))
    if distance <= reach_mm:
        state: State = "reached"
    elif along < -reach_mm:
        state = "overshoot"
    elif distance <= 5.0:
        state = "close"
    elif distance <= 20.0:
        state = "approach"
    else:
        state = "far"
    return Targeting(
        distance_mm=distance,
        along_mm=along,
        normal_mm=float(np.linalg.norm(miss)),
        miss_mm=(float(miss @ right), float(miss @ up)),
        aligned=aligned,
        error_deg=error_deg,
        depth_mm=depth,
        lesion_depth_mm=None if depth is None else depth + along,
        target_radius_mm=radius,
        expected_error_mm=_finite(target.total_error_mm),
        state=state,
        lesion=target.name,
    )


# ---------------------------------------------------------------------------------------------------- alerts

Level = Literal["warning", "caution", "info"]


@dataclass(frozen=True)
class Alert:
    """One line for the alert slot: level ("warning" red, "caution" amber, "info"), a stable code, the text."""

    level: Level
    code: str
    text: str


def alerts(snapshot: Any, *, now: float, min_confidence: float, stale_s: float = 0.3) -> tuple[Alert, ...]:
    """What the operator must know right now, most severe first.

    Hooks for what other parts add later, read when present: `result.uncertain` (True: the labelling is in
    doubt) and `result.marker_confidence` ((N,) per model marker, 0..1) from the tracking; a device fault
    from the device status (`status.fault`, a non-empty text or code: the motors are off until reset).

    Args:
        snapshot: app.runtime.state.Snapshot.
        now: time.monotonic() (the result's age).
        min_confidence: the steering's labelling-confidence threshold.
        stale_s: a result older than this is stale.
    """
    out: list[Alert] = []
    dev = snapshot.device
    fault = getattr(dev, "fault", None) if dev is not None else None
    if fault:
        out.append(Alert("warning", "device-fault", f"Device fault: {fault}. Motors off until reset"))
    if snapshot.link_state != "up" and snapshot.link_stats is not None:
        out.append(Alert("warning", "link-down", "Device link down: the guide holds its position"))
    r = snapshot.result
    if r is not None:
        if now - float(getattr(r, "t_capture", now)) > stale_s:
            out.append(Alert("warning", "stale", "Tracking is stale: no new camera frame"))
        if bool(getattr(r, "uncertain", False)):
            out.append(Alert("warning", "tracking-uncertain", "Tracking uncertain: steering withheld"))
        conf = getattr(r, "marker_confidence", None)
        if conf is not None:
            low = int(np.sum(np.asarray(conf, dtype=float) < min_confidence))
            if low:
                out.append(Alert("caution", "markers-uncertain", f"{low} marker label(s) uncertain"))
        if r.tool is None:
            out.append(Alert("caution", "tool-lost", "Needle tool not visible"))
        if r.registration is None:
            out.append(Alert("caution", "breast-lost", "Breast markers not tracked"))
        elif float(r.confidence) < min_confidence:
            out.append(
                Alert("caution", "low-confidence", f"Marker labelling confidence low ({r.confidence:.2f})")
            )
    return tuple(out)
