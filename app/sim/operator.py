"""The scripted operator of the demo: a radiologist's hand, reduced to a few rules.

It watches what the real system shows (the snapshot: steering decision, tracked tip, lesion estimate), never
the simulator's ground truth, and acts through the simulated world: it presses the device's button once the
guide is at the skin, waits for the "aligned" state, pushes the needle in at a steady speed while tracking is
fresh, pauses when tracking is lost, stops when the estimated lesion is reached along the needle, then
releases the button. So the final error of a demo run measures the navigation system, not the script.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from app.runtime.state import Snapshot


@dataclass(frozen=True)
class OperatorConfig:
    """Timing (s), speed (mm/s) and stopping rule (mm) of the scripted operator."""

    press_at_s: float = 2.5
    aligned_hold_s: float = 0.6
    align_timeout_s: float = 10.0
    insertion_speed_mm_s: float = 6.0
    slow_within_mm: float = 8.0
    slow_speed_mm_s: float = 2.0
    stop_along_mm: float = 0.2
    stale_s: float = 0.25
    release_after_s: float = 1.0
    lost_wait_s: float = 1.0
    back_off_speed_mm_s: float = 2.0
    max_back_off_mm: float = 6.0
    max_insert_mm: float = 150.0


@dataclass(frozen=True)
class OperatorAction:
    button: bool
    speed_mm_s: float
    phase: str  # "approach" | "aiming" | "inserting" | "holding" | "done"


class ScriptedOperator:
    """State machine stepped by the session at ~30 Hz: `act(t, snapshot, now) -> OperatorAction`."""

    def __init__(self, config: OperatorConfig = OperatorConfig()) -> None:
        self.config = config
        self.phase = "approach"
        self._aligned_since: float | None = None
        self._aiming_since: float | None = None
        self._stopped_at: float | None = None
        self._inserted_mm = 0.0
        self._lost_since: float | None = None
        self._backed_mm = 0.0
        self._last_along = math.inf
        self._last_t: float | None = None

    def act(self, t: float, snapshot: Snapshot, now: float) -> OperatorAction:
        """t: seconds since the session started; now: time.monotonic() (to judge the snapshot's age)."""
        c = self.config
        dt = 0.0 if self._last_t is None else max(0.0, t - self._last_t)
        self._last_t = t
        decision = snapshot.decision
        result = snapshot.result
        fresh = result is not None and (now - result.t_capture) <= c.stale_s
        if self.phase == "approach":
            if t >= c.press_at_s:
                self.phase = "aiming"
                self._aiming_since = t
            return OperatorAction(self.phase != "approach", 0.0, self.phase)
        if self.phase == "aiming":
            aligned = bool(decision is not None and decision.aligned and fresh)
            if aligned:
                self._aligned_since = self._aligned_since if self._aligned_since is not None else t
            else:
                self._aligned_since = None
            held = self._aligned_since is not None and t - self._aligned_since >= c.aligned_hold_s
            if held or (self._aiming_since is not None and t - self._aiming_since >= c.align_timeout_s):
                self.phase = "inserting"
            return OperatorAction(True, 0.0, self.phase)
        if self.phase == "inserting":
            along = self._remaining_along(snapshot)
            if not fresh or along is None:
                # Tracking lost: hold still; if it does not come back, ease the needle back a little (the
                # guide's markers may be hidden in this position), as an operator watching the screen would.
                self._lost_since = t if self._lost_since is None else self._lost_since
                backing = t - self._lost_since > c.lost_wait_s and self._backed_mm < c.max_back_off_mm
                speed = -c.back_off_speed_mm_s if backing else 0.0
                self._backed_mm += -speed * dt
                return OperatorAction(True, speed, self.phase)
            self._lost_since = None
            self._backed_mm = 0.0 if along < self._last_along - 1.0 else self._backed_mm
            self._last_along = min(self._last_along, along)
            if along <= c.stop_along_mm or self._inserted_mm >= c.max_insert_mm:
                self.phase = "holding"
                self._stopped_at = t
                return OperatorAction(True, 0.0, self.phase)
            speed = c.insertion_speed_mm_s if along > c.slow_within_mm else c.slow_speed_mm_s
            speed = min(speed, along / max(dt, 1 / 30))  # do not overshoot in one step
            self._inserted_mm += speed * dt
            return OperatorAction(True, speed, self.phase)
        if self.phase == "holding":
            if self._stopped_at is not None and t - self._stopped_at >= c.release_after_s:
                self.phase = "done"
            return OperatorAction(self.phase == "holding", 0.0, self.phase)
        return OperatorAction(False, 0.0, "done")

    @staticmethod
    def _remaining_along(snapshot: Snapshot) -> float | None:
        """Estimated lesion minus tip, along the needle (what the display tells the operator), mm."""
        result = snapshot.result
        if result is None or result.tool is None or not result.lesions:
            return None
        les = result.lesion(snapshot.extra.get("lesion") or "") or result.lesion()
        lesion = np.asarray(les.estimate_mm, float)
        tip = np.asarray(result.tool.tip_mm, float)
        axis = np.asarray(result.tool.axis, float)
        value = float((lesion - tip) @ axis)
        return value if math.isfinite(value) else None
