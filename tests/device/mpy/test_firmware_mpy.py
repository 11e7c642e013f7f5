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


def test_firmware_checks_pass_under_micropython():
    node = shutil.which("node")
    if node is None:
        pytest.skip("Node.js is not installed: the MicroPython WebAssembly port needs it")
    out = subprocess.run([node, str(SCRIPT)], capture_output=True, text=True, timeout=900)
    if out.returncode == 3:
        pytest.skip(
            f"MicroPython npm package absent: run `npm ci --prefix {HERE.relative_to(HERE.parents[2])}`"
        )
    results = [line for line in out.stdout.splitlines() if line.startswith("RESULT ")]
    assert results, out.stdout + out.stderr
    result = json.loads(results[-1][len("RESULT ") :])
    failures = [line for line in out.stdout.splitlines() if line.startswith("FAIL ")]
    assert out.returncode == 0 and result["failed"] == 0, "\n".join(failures) + out.stderr
    assert result["implementation"].startswith("micropython ")
    assert sorted(result["names"]) == sorted(_check_names())  # every check ran there, none was lost
    heaps = [line for line in out.stdout.splitlines() if line.startswith("HEAP ")]
    assert heaps, out.stdout + out.stderr
    heap = json.loads(heaps[-1][len("HEAP ") :])
    # the control loop allocates nothing that stays alive: no growth between 1000 and 3000 ticks
    assert heap["ticks_3000"] <= heap["ticks_1000"] + 256, heap
    assert abs(heap["az"] - 30.0) < 0.2 and abs(heap["el"] - 10.0) < 0.2, heap
    print(f"\nMicroPython heap: {heap}")
    for label, expected in (("RESULT_BOARD ", _check_names()), ("RESULT_BOARDONLY ", _board_check_names())):
        lines = [line for line in out.stdout.splitlines() if line.startswith(label)]
        assert lines, out.stdout[-2000:] + out.stderr
        r = json.loads(lines[-1][len(label) :])
        assert r["failed"] == 0, "\n".join(f for f in failures if label.split()[0][7:] in f)
        assert sorted(r["names"]) == sorted(expected)
    board = [line for line in out.stdout.splitlines() if line.startswith("BOARD ")]
    assert board, out.stdout[-2000:]
    b = json.loads(board[-1][len("BOARD ") :])
    assert b["live_after_3000"] <= b["live_after_1000"] + 256, (
        b
    )  # the board loop allocates nothing that stays
    assert abs(b["az"] - 30.0) < 0.3 and abs(b["el"] - 10.0) < 0.3, b
    print(f"MicroPython board loop: {b['loop_hz']:.0f} Hz ({b['loop_us_mean']:.0f} us), live heap {b}")
