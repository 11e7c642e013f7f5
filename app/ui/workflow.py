"""The procedure as the bedside screen shows it: load/check -> register -> align -> insert -> done.

A pure state machine stepped once per tracking frame by the session (`step(state, inp)`), so every page (and
the session log) sees the same step. A step, once passed, stays passed: a marker hidden for a moment is an
alert (`app.ui.targeting.alerts`), not a jump back in the procedure. The case is done when the guide's button
is released after the insertion with the tip at the lesion (or the scripted operator says it has finished);
the completion card then stays until the procedure is started again.

Steps:
- check: the patient model has a target, the needle tool is seen and the device link is up.
- register: the breast is registered with labelling confidence at or above the steering threshold.
- align: the operator holds the guide's button; the guide turns the needle onto the lesion ("aligned").
- insert: the steering is in its insertion phase; the tip advances towards the lesion.
- done: button released at the target; a `Completion` with the final numbers.
"""

from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass
from typing import Literal

Step = Literal["check", "register", "align", "insert", "done"]
STEPS: tuple[Step, ...] = ("check", "register", "align", "insert", "done")
STEP_LABELS: dict[str, str] = {
    "check": "Load / check",
    "register": "Register",
    "align": "Align",
    "insert": "Insert",
    "done": "Done",
}
# Who runs the procedure: "manual" (the real button, or the demo's GUI toggle), or the demo's scripted operator
# "waiting" (for Start or the first bedside page), "running", "paused", "withdrawing" (Replay pulls the needle
# back before the next run).
RunState = Literal["manual", "waiting", "running", "paused", "withdrawing"]


@dataclass(frozen=True)
class Completion:
    """The end of a case: the navigation's own numbers at the last frame with the button held.

    Attributes:
        duration_s: from the start (Start, or the first button press) to the release.
        distance_mm: tracked tip to the estimated lesion, 3-D.
        normal_mm: the miss normal to the needle; along_mm: lesion minus tip along the needle (> 0: short of it).
        reached: within the reach distance of the lesion.
        lesion: the target's name.
        truth_mm: the simulator's ground-truth error {"norm", "normal", "along"} (demo only, else None).
    """

    duration_s: float
    distance_mm: float
    normal_mm: float
    along_mm: float
    reached: bool
    lesion: str
    truth_mm: dict | None = None


@dataclass(frozen=True)
class ProcedureInput:
    """What the workflow looks at, once per tracking frame (distances mm, time s)."""

    t: float
    run: RunState
    has_target: bool
    tool_visible: bool
    breast_tracked: bool
    link_up: bool
    button: bool
    phase: str
    aligned: bool
    distance_mm: float | None
    normal_mm: float | None
    along_mm: float | None
    lesion: str = ""
    operator_done: bool = False
    reach_mm: float = 2.5


@dataclass(frozen=True)
class ProcedureState:
    """Where the case is. `note` says, in words, what happens or what to do now."""

    step: Step = "check"
    passed: tuple[Step, ...] = ()
    note: str = "Waiting for the first camera frame"
    run: RunState = "manual"
    t_start: float | None = None
    completion: Completion | None = None
    last_held: tuple[float, float, float] | None = None  # (distance, normal, along) at the last held frame
    inserting: bool = False

    @property
    def done(self) -> bool:
        return self.completion is not None


def _fmt(x: float | None) -> str:
    return "–" if x is None or not math.isfinite(x) else f"{x:.0f}"


def step(state: ProcedureState, inp: ProcedureInput) -> ProcedureState:
    """Advance the procedure by one frame."""
    if state.completion is not None:
        return dataclasses.replace(state, run=inp.run)
    passed = list(state.passed)
    t_start = state.t_start
    if t_start is None and (inp.run == "running" or (inp.run == "manual" and inp.button)):
        t_start = inp.t
    last_held = state.last_held
    numbers = (inp.distance_mm, inp.normal_mm, inp.along_mm)
    if inp.button and all(x is not None and math.isfinite(x) for x in numbers):
        last_held = numbers  # type: ignore[assignment]
    inserting = state.inserting or (inp.button and inp.phase == "insertion")

    def advance(to: Step) -> None:
        for s in STEPS[: STEPS.index(to)]:
            if s not in passed:
                passed.append(s)

    current: Step = state.step
    note = state.note
    if current == "check":
        if not inp.has_target:
            note = "The patient model has no lesion to target"
        elif not inp.tool_visible:
            note = "Needle tool not visible: bring the guide into the cameras' view"
        elif not inp.link_up:
            note = "Waiting for the device link"
        else:
            current = "register"
            advance(current)
    if current == "register":
        if inp.breast_tracked:
            current = "align"
            advance(current)
        else:
            note = "Registering the breast: the skin markers must be seen"
    if current == "align":
        if inserting:
            current = "insert"
            advance(current)
        elif inp.run == "waiting":
            note = "Ready: press Start to begin"
        elif not inp.button:
            note = "Press and hold the guide's button"
        elif inp.aligned:
            note = "Aligned: insert the needle"
        else:
            note = "Aligning: the guide turns the needle onto the lesion"
    completion = None
    if current == "insert":
        along = inp.along_mm if inp.along_mm is not None else (last_held[2] if last_held else None)
        if not inp.button and last_held is not None:
            d, n, a = last_held
            at_target = d <= inp.reach_mm or a <= inp.reach_mm
            if at_target or inp.operator_done:
                completion = Completion(
                    duration_s=inp.t - (t_start if t_start is not None else inp.t),
                    distance_mm=float(d),
                    normal_mm=float(n),
                    along_mm=float(a),
                    reached=d <= inp.reach_mm,
                    lesion=inp.lesion,
                )
                current = "done"
                advance(current)
                passed.append("done")
                note = "Procedure complete"
            else:
                note = f"Paused: button released, {_fmt(along)} mm to go"
        elif inp.button:
            note = f"Inserting: {_fmt(along)} mm to go"
    if inp.run == "paused" and completion is None:
        note = "Paused: " + note[0].lower() + note[1:]
    elif inp.run == "withdrawing":
        note = "Replay: withdrawing the needle"
    return ProcedureState(
        step=current,
        passed=tuple(passed),
        note=note,
        run=inp.run,
        t_start=t_start,
        completion=completion,
        last_held=last_held,
        inserting=inserting,
    )
