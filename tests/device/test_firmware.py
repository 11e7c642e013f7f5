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
