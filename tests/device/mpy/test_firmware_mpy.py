"""The firmware checks under real MicroPython (the WebAssembly port from npm), not just CPython: the conformance
suite on the ideal RecordingHAL and again on the reference board's HAL (device/firmware/boards/pico_w.py) with the
fake `machine` (PIO encoders, UART, ADCs, display, watchdog), the board-only checks, and the board's loop rate and
live heap.

Needs Node.js and `npm ci --prefix tests/device/mpy` (installs @micropython/micropython-webassembly-pyscript,
pinned in tests/device/mpy/package.json); skips with that instruction when either is missing.
"""

from __future__ import annotations

import importlib.util
import json
import shutil
import subprocess
from pathlib import Path

import pytest

HERE = Path(__file__).resolve().parent
SCRIPT = HERE / "run_firmware_tests.mjs"


def _check_names() -> list[str]:
    spec = importlib.util.spec_from_file_location(
        "breastnav_firmware_checks_names", HERE / "firmware_checks.py"
    )
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return [name for name, _ in module.all_checks()]


def _board_check_names() -> list[str]:
    import sys

    sys.path.insert(0, str(HERE))
    try:
        spec = importlib.util.spec_from_file_location("breastnav_board_rig_names", HERE / "board_rig.py")
        module = importlib.util.module_from_spec(spec)
        spec.loader.exec_module(module)
    finally:
        sys.path.remove(str(HERE))
    return [name for name, _ in module.board_checks()]


def _run(part: str) -> tuple[subprocess.CompletedProcess, list[str]]:
    node = shutil.which("node")
    if node is None:
        pytest.skip("Node.js is not installed: the MicroPython WebAssembly port needs it")
    out = subprocess.run([node, str(SCRIPT), f"--part={part}"], capture_output=True, text=True, timeout=1500)
    if out.returncode == 3:
        pytest.skip(
            f"MicroPython npm package absent: run `npm ci --prefix {HERE.relative_to(HERE.parents[2])}`"
        )
    failures = [line for line in out.stdout.splitlines() if line.startswith("FAIL ")]
    return out, failures


def _last(out: subprocess.CompletedProcess, label: str) -> dict:
    lines = [line for line in out.stdout.splitlines() if line.startswith(label)]
    assert lines, out.stdout[-2000:] + out.stderr
    return json.loads(lines[-1][len(label) :])


@pytest.mark.timeout(1500)
def test_firmware_checks_pass_under_micropython():
    out, failures = _run("recording")
    result = _last(out, "RESULT ")
    assert out.returncode == 0 and result["failed"] == 0, "\n".join(failures) + out.stderr
    assert result["implementation"].startswith("micropython ")
    assert sorted(result["names"]) == sorted(_check_names())  # every check ran there, none was lost
    heap = _last(out, "HEAP ")
    # the control loop allocates nothing that stays alive: no growth between 1000 and 3000 ticks
    assert heap["ticks_3000"] <= heap["ticks_1000"] + 256, heap
    assert abs(heap["az"] - 30.0) < 0.2 and abs(heap["el"] - 10.0) < 0.2, heap
    print(f"\nMicroPython heap: {heap}")


@pytest.mark.slow
@pytest.mark.timeout(1500)
def test_board_hal_passes_the_conformance_suite_under_micropython():
    out, failures = _run("board")
    for label, expected in (("RESULT_BOARD ", _check_names()), ("RESULT_BOARDONLY ", _board_check_names())):
        r = _last(out, label)
        assert r["failed"] == 0, "\n".join(failures)
        assert sorted(r["names"]) == sorted(expected)
    b = _last(out, "BOARD ")
    assert out.returncode == 0, out.stderr
    assert b["live_after_3000"] <= b["live_after_1000"] + 256, (
        b
    )  # the board loop allocates nothing that stays
    assert abs(b["az"] - 30.0) < 0.3 and abs(b["el"] - 10.0) < 0.3, b
    print(f"\nMicroPython board loop: {b['loop_hz']:.0f} Hz ({b['loop_us_mean']:.0f} us), heap {b}")
