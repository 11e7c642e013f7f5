"""The reference board's HAL (device/firmware/boards/pico_w.py) on the fake `machine`, under CPython:

- the whole protocol conformance suite (tests/device/mpy/firmware_checks.py) on the board rig, unchanged;
- the same again with the firmware's arithmetic in single precision, as on the RP2040 and ESP32 ports
  (MicroPython there has 32-bit floats; its WebAssembly port, which tests/device/mpy runs, has doubles);
- the board-only checks (PIO decoding, display frames, watchdog, every exit of main() stopping the motors).

The same checks also run under real MicroPython (tests/device/mpy/test_firmware_mpy.py).
"""

from __future__ import annotations

import importlib.util
import struct
import sys
from pathlib import Path

import pytest

MPY = Path(__file__).parent / "mpy"


def _module(name: str):
    spec = importlib.util.spec_from_file_location(name, MPY / f"{name}.py")
    module = importlib.util.module_from_spec(spec)
    sys.modules[name] = module
    spec.loader.exec_module(module)
    return module


fake_machine = _module("fake_machine")
board_rig = _module("board_rig")
board_rig.BoardRig.replace_time = False  # CPython keeps its time module
checks = _module("firmware_checks")


def _f32(x: float) -> float:
    return struct.unpack("f", struct.pack("f", x))[0]


class F32(float):
    """A float rounded to IEEE single precision after every operation (RP2040 / ESP32 MicroPython floats).

    Python hands an operation with a plain float to the subclass's reflected method first, so once a value is an
    F32 every result computed from it is one too."""

    def __new__(cls, value):
        return float.__new__(cls, _f32(float(value)))

    def _op(name):  # noqa: N805 - a class-body helper
        def f(self, other):
            return F32(getattr(float(self), name)(float(other)))

        return f

    __add__, __radd__ = _op("__add__"), _op("__radd__")
    __sub__, __rsub__ = _op("__sub__"), _op("__rsub__")
    __mul__, __rmul__ = _op("__mul__"), _op("__rmul__")
    __truediv__, __rtruediv__ = _op("__truediv__"), _op("__rtruediv__")
    __pow__, __rpow__ = _op("__pow__"), _op("__rpow__")
    __mod__, __rmod__ = _op("__mod__"), _op("__rmod__")
    __floordiv__, __rfloordiv__ = _op("__floordiv__"), _op("__rfloordiv__")

    def __neg__(self):
        return F32(-float(self))

    def __abs__(self):
        return F32(abs(float(self)))


class F32BoardRig(board_rig.BoardRig):
    """The board rig with every float parameter of the firmware in single precision."""

    def __init__(self, config, wrap=False, start=None):
        for name, _ in config._DEFAULTS:
            value = getattr(config, name)
            if isinstance(value, float):
                setattr(config, name, F32(value))
        super().__init__(config, wrap, start)


CHECKS = checks.all_checks()


@pytest.fixture
def rig():
    saved = checks.RIG
    yield
    checks.RIG = saved


@pytest.mark.parametrize(("name", "check"), CHECKS, ids=[n for n, _ in CHECKS])
def test_conformance_on_the_board_rig(rig, name, check):
    checks.RIG = board_rig.BoardRig
    check()


@pytest.mark.parametrize(("name", "check"), CHECKS, ids=[n for n, _ in CHECKS])
def test_conformance_on_the_board_rig_in_single_precision(rig, name, check):
    checks.RIG = F32BoardRig
    check()


def test_single_precision_really_is_single():
    a = F32(1.0)
    assert a + 2.0**-30 == 1.0 and type(a + 2.0**-30) is F32
    assert type(2.0 * a) is F32 and type(3 - a) is F32 and type(a**0.5) is F32
    assert (1.0 + 2.0**-30) != 1.0  # and plain floats are not


@pytest.mark.parametrize(
    ("name", "check"), board_rig.board_checks(), ids=[n for n, _ in board_rig.board_checks()]
)
def test_board_only_checks(name, check):
    check()


def test_board_loop_measurement_runs():
    import time

    m = board_rig.measure(ms=1500, real_time=_TicksClock(time))
    assert m["loops"] == 1500 and m["loop_hz"] > 0
    assert abs(m["az"] - 30.0) < 0.5 and abs(m["el"] - 10.0) < 0.5, m


class _TicksClock:
    """CPython stand-in for MicroPython's ticks_us / ticks_diff (for the measurement only)."""

    def __init__(self, time_module):
        self._t = time_module

    def ticks_us(self):
        return int(self._t.perf_counter() * 1e6)

    def ticks_diff(self, a, b):
        return a - b
