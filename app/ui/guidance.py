"""Audio guidance as pure functions: distance -> beep rate and pitch, and the cue state machine.

The browser plays what this module decides (Web Audio beeps, speech synthesis); the session log records it.
Keeping the decisions here, free of threads and I/O, makes them testable and identical in headless runs.

Cue rules:
- `aligned`: spoken once when, with the button held, the needle comes within the alignment tolerance of the
  aim during positioning; re-armed when alignment is lost.
- `beep`: during insertion, beeps whose interval shortens and whose pitch rises as the tip nears the lesion.
- `target_reached`: spoken once when the tip is within `reach_mm` of the lesion.
- `warning`: spoken when the tool, the breast markers or the device link have been lost for `warn_after_s`;
  an `info` cue says when they are back.
"""

from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass, field


@dataclass(frozen=True)
class GuidanceConfig:
    """Mapping and timing of the cues. Distances mm, times s, pitch Hz."""

    far_mm: float = 60.0
    near_mm: float = 2.0
    slowest_interval_s: float = 1.0
    fastest_interval_s: float = 0.08
    low_pitch_hz: float = 440.0
    high_pitch_hz: float = 1320.0
    reach_mm: float = 2.5
    warn_after_s: float = 0.4

    def __post_init__(self) -> None:
        for name in (
            "far_mm",
            "near_mm",
            "slowest_interval_s",
            "fastest_interval_s",
            "low_pitch_hz",
            "high_pitch_hz",
            "reach_mm",
            "warn_after_s",
        ):
            value = getattr(self, name)
            if not (math.isfinite(value) and value > 0):
                raise ValueError(f"{name}: expected a finite value > 0, got {value!r}")
        if self.near_mm >= self.far_mm:
            raise ValueError(f"near_mm must be < far_mm, got {self.near_mm} >= {self.far_mm}")
        if self.fastest_interval_s >= self.slowest_interval_s:
            raise ValueError(
                f"fastest_interval_s must be < slowest_interval_s, got {self.fastest_interval_s} >= "
                f"{self.slowest_interval_s}"
            )


def _closeness(distance_mm: float, config: GuidanceConfig) -> float:
    """0 at or beyond far_mm, 1 at or inside near_mm, logarithmic in between (equal steps feel equal)."""
    d = min(max(float(distance_mm), config.near_mm), config.far_mm)
    return math.log(config.far_mm / d) / math.log(config.far_mm / config.near_mm)


def beep_interval_s(distance_mm: float, config: GuidanceConfig = GuidanceConfig()) -> float:
    """Seconds between beeps at this tip-to-lesion distance: monotonically shorter as the tip gets closer."""
    if not math.isfinite(distance_mm) or distance_mm < 0:
        raise ValueError(f"distance_mm: expected a finite value >= 0, got {distance_mm!r}")
    c = _closeness(distance_mm, config)
    return config.slowest_interval_s * (config.fastest_interval_s / config.slowest_interval_s) ** c


def beep_pitch_hz(distance_mm: float, config: GuidanceConfig = GuidanceConfig()) -> float:
    """Beep pitch at this distance: rises (geometrically) from low_pitch_hz far away to high_pitch_hz close."""
    if not math.isfinite(distance_mm) or distance_mm < 0:
        raise ValueError(f"distance_mm: expected a finite value >= 0, got {distance_mm!r}")
    c = _closeness(distance_mm, config)
    return config.low_pitch_hz * (config.high_pitch_hz / config.low_pitch_hz) ** c


@dataclass(frozen=True)
class GuidanceInput:
    """What the cue logic looks at, once per tracking frame."""

    t: float
    button: bool
    phase: str  # "idle" | "positioning" | "insertion"
    aligned: bool
    distance_mm: float | None
    tool_visible: bool
    breast_tracked: bool
    link_up: bool
    device_ok: bool = True  # no fault on the device (a fault turns its motors off until reset)
    tracking_certain: bool = True  # the frame is not `uncertain` (a label may be wrong: steering withheld)


@dataclass(frozen=True)
class CueOut:
    kind: str
    text: str
    pitch_hz: float | None = None


WARNINGS = {
    "tool": ("Needle tool lost", "Needle tool tracked again"),
    "breast": ("Breast markers lost", "Breast markers tracked again"),
    "link": ("Device link down", "Device link restored"),
    "device": ("Device fault: motors off until reset", "Device fault cleared"),
    "certain": ("Tracking uncertain: steering withheld", "Tracking certain again"),
}


@dataclass(frozen=True)
class GuidanceState:
    aligned_said: bool = False
    reached_said: bool = False
    next_beep_t: float = -math.inf
    lost_since: dict = field(default_factory=dict)  # warning name -> time first seen lost
    warned: frozenset = frozenset()


def step(
    state: GuidanceState, inp: GuidanceInput, config: GuidanceConfig = GuidanceConfig()
) -> tuple[GuidanceState, list[CueOut]]:
    """Advance the cue state machine by one frame; returns the new state and the cues to play now."""
    cues: list[CueOut] = []
    aligned_said, reached_said, next_beep_t = state.aligned_said, state.reached_said, state.next_beep_t

    # Warnings: debounce so a single dropped frame is not announced.
    lost_since = dict(state.lost_since)
    warned = set(state.warned)
    checks = (
        ("tool", inp.tool_visible),
        ("breast", inp.breast_tracked),
        ("link", inp.link_up),
        ("device", inp.device_ok),
        ("certain", inp.tracking_certain),
    )
    for name, ok in checks:
        if ok:
            lost_since.pop(name, None)
            if name in warned:
                warned.discard(name)
                cues.append(CueOut("info", WARNINGS[name][1]))
        else:
            since = lost_since.setdefault(name, inp.t)
            if name not in warned and inp.t - since >= config.warn_after_s:
                warned.add(name)
                cues.append(CueOut("warning", WARNINGS[name][0]))

    distance = inp.distance_mm
    if inp.button and inp.phase == "positioning":
        if inp.aligned and not aligned_said:
            aligned_said = True
            text = "Aligned. Insert the needle."
            if distance is not None:
                text = f"Aligned. Target at {distance:.0f} millimetres. Insert the needle."
            cues.append(CueOut("aligned", text))
        elif not inp.aligned:
            aligned_said = False

    if inp.phase == "insertion" and distance is not None and math.isfinite(distance) and not reached_said:
        if distance <= config.reach_mm:
            reached_said = True
            cues.append(CueOut("target_reached", "Target reached."))
        elif inp.t >= next_beep_t:
            cues.append(CueOut("beep", f"{distance:.1f} mm", beep_pitch_hz(distance, config)))
            next_beep_t = inp.t + beep_interval_s(distance, config)
    if inp.phase != "insertion" and distance is not None and distance > 2 * config.reach_mm:
        reached_said = False  # the needle was withdrawn: a new approach may reach the target again

    new = dataclasses.replace(
        state,
        aligned_said=aligned_said,
        reached_said=reached_said,
        next_beep_t=next_beep_t,
        lost_since=lost_since,
        warned=frozenset(warned),
    )
    return new, cues
