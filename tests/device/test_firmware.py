"""device/firmware/controller.py on a fake-time HAL: every safety and timing rule, exactly.

The checks themselves live in tests/device/mpy/firmware_checks.py so that the very same code also runs under
real MicroPython (tests/device/mpy/test_firmware_mpy.py); here they run under CPython with pytest.
"""

from __future__ import annotations

import importlib.util
from pathlib import Path

import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from device.firmware import nmea
from device.firmware.controller import Config, Firmware
from device.firmware.hal import RecordingHAL

_CHECKS_PATH = Path(__file__).parent / "mpy" / "firmware_checks.py"
_spec = importlib.util.spec_from_file_location("breastnav_firmware_checks", _CHECKS_PATH)
checks = importlib.util.module_from_spec(_spec)
_spec.loader.exec_module(checks)

CHECKS = checks.all_checks()


@pytest.mark.parametrize(("name", "check"), CHECKS, ids=[n for n, _ in CHECKS])
def test_firmware_check(name, check):
    check()


def test_heartbeat_hold_latency_is_just_over_500_ms(capsys):
    latency = checks.check_heartbeat_timeout_holds_at_500ms()
    print(f"\nheartbeat-loss hold latency (firmware clock): {latency} ms")
    assert 500 < latency <= 502


@pytest.mark.parametrize(
    ("kwargs", "match"),
    [
        ({"ratio_el": 0}, "Config.ratio_el: expected a non-zero gear ratio"),
        ({"status_period_ms": 0}, r"Config.status_period_ms: expected > 0"),
        ({"az_min": 10.0, "az_max": -10.0}, "expected az_min < az_max"),
        ({"nope": 1}, "Config: unknown parameter 'nope'"),
    ],
)
def test_config_validation(kwargs, match):
    with pytest.raises(ValueError, match=match):
        Config(**kwargs)


@settings(max_examples=150, deadline=None)
@given(st.lists(st.one_of(st.binary(max_size=64), st.sampled_from(nmea.HOST_TAGS)), max_size=30))
def test_fuzz_host_bytes_never_raise_and_never_move_without_button(items):
    """Random bytes and random (even well-formed) host sentences: no exception, no motion with the button up."""
    hal = RecordingHAL()
    fw = Firmware(hal, Config())
    t = 0
    for k, item in enumerate(items):
        if isinstance(item, str):
            fields = {"SET": [k, 50.0, 20.0], "DST": [k, 10.0], "MOD": [k, "positioning"]}.get(item, [k])
            data = nmea.encode(item, fields)
        else:
            data = item
        fw.feed(data)
        for _ in range(5):
            fw.tick(t)
            hal.step(0.001)
            t += 1
    assert hal.position_deg == [0.0, 0.0]
    out = nmea.Parser(nmea.DEVICE_TAGS)
    out.feed(hal.take_output())
    assert out.errors() == 0  # whatever came in, everything the device said is well-formed


@settings(max_examples=60, deadline=None)
@given(
    st.lists(
        st.tuples(st.floats(-1000, 1000), st.floats(-1000, 1000), st.integers(1, 400)),
        min_size=1,
        max_size=8,
    ),
    st.booleans(),
)
def test_fuzz_targets_never_leave_the_range(moves, insertion):
    """Button held, link alive, arbitrary SETs (and insertion mode): targets stay in range, so do the angles."""
    hal = RecordingHAL(counts_per_deg=10.0)
    c = Config()
    fw = Firmware(hal, c)
    hal.button_raw = True
    t = 0
    seq = 0

    def run(ms):
        nonlocal t, seq
        for _ in range(ms):
            if t % 100 == 0:
                seq += 1
                fw.feed(nmea.encode("HBT", [seq]))
            fw.tick(t)
            hal.step(0.001)
            t += 1
            az, el = fw.measured_angles()
            assert c.az_min - 0.5 <= az <= c.az_max + 0.5 and c.el_min - 0.5 <= el <= c.el_max + 0.5, (az, el)

    run(50)
    if insertion:
        seq += 1
        fw.feed(nmea.encode("MOD", [seq, "insertion"]))
    for az, el, ms in moves:
        az, el = float(nmea.format_float(az)), float(nmea.format_float(el))  # what goes over the wire
        seq += 1
        fw.feed(nmea.encode("SET", [seq, az, el]))
        taz, tel = fw.target_angles()
        assert c.az_min - 1e-9 <= taz <= c.az_max + 1e-9 and c.el_min - 1e-9 <= tel <= c.el_max + 1e-9
        if insertion:
            assert abs(taz) <= c.insertion_cone_deg + 1e-9 and abs(tel) <= c.insertion_cone_deg + 1e-9
        assert fw.clamped == (abs(taz - az) > 1e-9 or abs(tel - el) > 1e-9)
        run(ms)
