"""The firmware checks under real MicroPython (the WebAssembly port from npm), not just CPython.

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


def test_firmware_checks_pass_under_micropython():
    node = shutil.which("node")
    if node is None:
        pytest.skip("Node.js is not installed: the MicroPython WebAssembly port needs it")
    out = subprocess.run([node, str(SCRIPT)], capture_output=True, text=True, timeout=120)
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
