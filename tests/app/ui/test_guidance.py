"""app.ui.guidance: the distance -> beep mapping and the cue state machine."""

from __future__ import annotations

import math

import pytest
from hypothesis import given
from hypothesis import strategies as st

from app.ui.guidance import (
    GuidanceConfig,
    GuidanceInput,
    GuidanceState,
    beep_interval_s,
    beep_pitch_hz,
    step,
)

CFG = GuidanceConfig()


def _inp(t, **kw):
    base = dict(
        t=t,
        button=True,
        phase="positioning",
        aligned=False,
        distance_mm=40.0,
        tool_visible=True,
        breast_tracked=True,
        link_up=True,
    )
    base.update(kw)
    return GuidanceInput(**base)


@given(st.floats(0, 200), st.floats(0, 200))
def test_beeps_quicken_and_rise_as_the_tip_gets_closer(a, b):
    near, far = sorted((a, b))
    assert beep_interval_s(near) <= beep_interval_s(far)
    assert beep_pitch_hz(near) >= beep_pitch_hz(far)


def test_mapping_end_points():
    assert beep_interval_s(1000.0) == pytest.approx(CFG.slowest_interval_s)
    assert beep_interval_s(0.0) == pytest.approx(CFG.fastest_interval_s)
    assert beep_pitch_hz(1000.0) == pytest.approx(CFG.low_pitch_hz)
    assert beep_pitch_hz(0.5) == pytest.approx(CFG.high_pitch_hz)
    # Strictly between the ends inside the range.
    assert CFG.fastest_interval_s < beep_interval_s(10.0) < CFG.slowest_interval_s


@pytest.mark.parametrize("bad", [-1.0, math.nan, math.inf])
def test_mapping_rejects_bad_distance(bad):
    with pytest.raises(ValueError, match="distance_mm"):
        beep_interval_s(bad)


def test_config_validation_names_the_field():
    with pytest.raises(ValueError, match="near_mm must be < far_mm"):
        GuidanceConfig(near_mm=80.0, far_mm=60.0)
    with pytest.raises(ValueError, match="reach_mm"):
        GuidanceConfig(reach_mm=-1.0)


def test_aligned_is_said_once_per_alignment_and_rearmed():
    s = GuidanceState()
    s, cues = step(s, _inp(0.0, aligned=True))
    assert [c.kind for c in cues] == ["aligned"]
    s, cues = step(s, _inp(0.1, aligned=True))
    assert cues == []
    s, cues = step(s, _inp(0.2, aligned=False))
    s, cues = step(s, _inp(0.3, aligned=True))
    assert [c.kind for c in cues] == ["aligned"]


def test_no_aligned_cue_without_the_button():
    s, cues = step(GuidanceState(), _inp(0.0, aligned=True, button=False))
    assert cues == []


def test_beeps_during_insertion_follow_the_interval_then_target_reached():
    s = GuidanceState()
    times = []
    t = 0.0
    distance = 30.0
    reached_at = None
    while t < 20.0:
        s, cues = step(s, _inp(t, phase="insertion", distance_mm=distance))
        for c in cues:
            if c.kind == "beep":
                times.append((t, distance, c.pitch_hz))
            if c.kind == "target_reached":
                reached_at = t
        t += 1 / 30
        distance = max(0.0, distance - 3.0 / 30)  # 3 mm/s
    gaps = [b[0] - a[0] for a, b in zip(times, times[1:], strict=False)]
    assert len(times) > 10
    assert gaps[0] > gaps[-1]  # quicker near the end
    assert times[0][2] < times[-1][2]  # higher pitch near the end
    assert reached_at is not None and reached_at == pytest.approx((30.0 - CFG.reach_mm) / 3.0, abs=0.1)
    # Nothing more after the target was reached.
    s, cues = step(s, _inp(t + 1, phase="insertion", distance_mm=0.5))
    assert cues == []


def test_warning_is_debounced_and_recovery_announced():
    s = GuidanceState()
    s, cues = step(s, _inp(0.0, tool_visible=False))
    assert cues == []  # one dropped frame is not announced
    s, cues = step(s, _inp(0.2, tool_visible=False))
    assert cues == []
    s, cues = step(s, _inp(0.5, tool_visible=False))
    assert [(c.kind, c.text) for c in cues] == [("warning", "Needle tool lost")]
    s, cues = step(s, _inp(0.6, tool_visible=False))
    assert cues == []
    s, cues = step(s, _inp(0.7))
    assert [(c.kind, c.text) for c in cues] == [("info", "Needle tool tracked again")]


def test_link_and_breast_warnings():
    s = GuidanceState()
    s, _ = step(s, _inp(0.0, link_up=False, breast_tracked=False))
    s, cues = step(s, _inp(1.0, link_up=False, breast_tracked=False))
    assert sorted(c.text for c in cues) == ["Breast markers lost", "Device link down"]


def test_device_fault_and_uncertain_tracking_are_announced_and_their_end_too():
    s = GuidanceState()
    s, _ = step(s, _inp(0.0, device_ok=False, tracking_certain=False))
    s, cues = step(s, _inp(1.0, device_ok=False, tracking_certain=False))
    assert sorted(c.text for c in cues) == [
        "Device fault: motors off until reset",
        "Tracking uncertain: steering withheld",
    ]
    assert all(c.kind == "warning" for c in cues)
    s, cues = step(s, _inp(1.1))
    assert sorted(c.text for c in cues) == ["Device fault cleared", "Tracking certain again"]
