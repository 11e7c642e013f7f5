"""app.ui.workflow: the procedure's steps, frame by frame."""

from __future__ import annotations

import dataclasses

import pytest

from app.ui.workflow import STEPS, ProcedureInput, ProcedureState, step

BASE = ProcedureInput(
    t=0.0,
    run="manual",
    has_target=True,
    tool_visible=True,
    breast_tracked=True,
    link_up=True,
    button=False,
    phase="idle",
    aligned=False,
    distance_mm=40.0,
    normal_mm=3.0,
    along_mm=39.0,
    lesion="lesion-1",
)


def run(frames: list[dict], state: ProcedureState | None = None) -> list[ProcedureState]:
    state = state or ProcedureState()
    out = []
    for k, change in enumerate(frames):
        state = step(state, dataclasses.replace(BASE, t=float(k), **change))
        out.append(state)
    return out


def test_a_whole_case():
    states = run(
        [
            dict(tool_visible=False),  # 0: no tool yet
            dict(breast_tracked=False),  # 1: tool seen, markers not yet
            dict(),  # 2: registered, waiting for the button
            dict(button=True, phase="positioning"),  # 3: aligning
            dict(button=True, phase="positioning", aligned=True),  # 4
            dict(button=True, phase="insertion", aligned=True, distance_mm=12.0, along_mm=11.0),  # 5
            dict(
                button=True, phase="insertion", distance_mm=1.5, normal_mm=1.0, along_mm=1.1
            ),  # 6: at the target
            dict(button=False, phase="insertion", distance_mm=1.6, along_mm=1.2),  # 7: released -> done
            dict(tool_visible=False),  # 8: lasting
        ]
    )
    assert [s.step for s in states] == [
        "check",
        "register",
        "align",
        "align",
        "align",
        "insert",
        "insert",
        "done",
        "done",
    ]
    assert "Needle tool not visible" in states[0].note and "Registering" in states[1].note
    assert states[2].note == "Press and hold the guide's button" and states[4].note.startswith("Aligned")
    assert states[5].note == "Inserting: 11 mm to go"
    comp = states[7].completion
    assert comp is not None and states[8].completion is comp
    # The numbers of the last frame with the button held; the time from the first press.
    assert (comp.distance_mm, comp.normal_mm, comp.along_mm, comp.reached) == (1.5, 1.0, 1.1, True)
    assert comp.duration_s == pytest.approx(7.0 - 3.0) and comp.lesion == "lesion-1"
    assert states[7].passed == STEPS


def test_a_step_once_passed_stays_passed():
    states = run([dict(), dict(tool_visible=False, breast_tracked=False, link_up=False)])
    assert states[1].step == "align" and "register" in states[1].passed


def test_release_short_of_the_target_pauses_the_insertion():
    states = run(
        [
            dict(button=True, phase="insertion", distance_mm=9.0, along_mm=8.6),
            dict(button=False, phase="insertion", distance_mm=9.0, along_mm=8.6),
            dict(button=True, phase="insertion", distance_mm=2.0, along_mm=1.9),
            dict(button=False),
        ]
    )
    assert states[1].step == "insert" and states[1].note == "Paused: button released, 9 mm to go"
    assert states[3].step == "done" and states[3].completion.distance_mm == 2.0


def test_the_scripted_operator_ends_the_case():
    states = run(
        [
            dict(run="running", button=True, phase="insertion", distance_mm=4.0, along_mm=3.0),
            dict(run="running", button=False, operator_done=True),
        ]
    )
    assert states[1].done and states[1].completion.reached is False
    assert states[1].completion.duration_s == pytest.approx(1.0)  # from the operator's start


def test_waiting_paused_and_withdrawing_say_so():
    assert run([dict(run="waiting")])[0].note == "Ready: press Start to begin"
    assert run([dict(run="paused", button=True, phase="positioning")])[0].note.startswith("Paused: aligning")
    assert run([dict(run="withdrawing")])[0].note == "Replay: withdrawing the needle"


def test_no_target_stops_at_the_check():
    s = run([dict(has_target=False)])[0]
    assert s.step == "check" and "no lesion" in s.note
