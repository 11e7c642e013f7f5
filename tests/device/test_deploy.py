"""device/deploy.py and `breastnav device flash`: which files go onto the board, that MicroPython's own compiler
takes every one of them, and that a bad port is one line of error."""

from __future__ import annotations

import shutil
import subprocess
import sys
from pathlib import Path

import pytest

from device.deploy import BOARDS, firmware_files

ROOT = Path(__file__).resolve().parents[2]


def _cli(*args: str, timeout: float = 60.0) -> subprocess.CompletedProcess:
    return subprocess.run(
        [sys.executable, "-m", "app", *args], capture_output=True, text=True, timeout=timeout, cwd=ROOT
    )


def test_dry_run_lists_the_files_and_touches_no_port(tmp_path):
    port = tmp_path / "no-such-port"  # it does not exist: opening it would fail
    out = _cli("device", "flash", "--port", str(port), "--dry-run")
    assert out.returncode == 0, out.stderr
    lines = out.stdout.splitlines()
    assert lines == [remote for _, remote in firmware_files("pico_w")]
    assert "main.py" in lines and "device/firmware/boards/pico_w.py" in lines
    for name in ("controller.py", "nmea.py", "wire.py", "kinematics.py", "hal.py"):
        assert f"device/firmware/{name}" in lines
    assert not port.exists()


def test_every_firmware_file_compiles_with_mpy_cross(tmp_path):
    exe = shutil.which("mpy-cross") or str(Path(sys.executable).with_name("mpy-cross"))
    if not Path(exe).exists():
        pytest.skip("mpy-cross is not installed: pip install -e '.[test]'")
    version = subprocess.run([exe, "--version"], capture_output=True, text=True, timeout=30)
    assert "MicroPython" in version.stdout, version
    for k, (local, remote) in enumerate(firmware_files("pico_w")):
        out = tmp_path / f"{k}.mpy"
        r = subprocess.run([exe, "-o", str(out), str(local)], capture_output=True, text=True, timeout=60)
        assert r.returncode == 0, f"{remote}: {r.stderr}"
        assert out.stat().st_size > 0 and out.read_bytes()[:1] == b"M"  # an .mpy file


def test_mpy_cross_rejects_what_micropython_cannot_compile(tmp_path):
    """The compile test can fail: a file using syntax MicroPython lacks is refused."""
    exe = shutil.which("mpy-cross") or str(Path(sys.executable).with_name("mpy-cross"))
    if not Path(exe).exists():
        pytest.skip("mpy-cross is not installed")
    bad = tmp_path / "bad.py"
    bad.write_text("def f[T](x: T) -> T:\n    return x\n")  # PEP 695 generics
    r = subprocess.run([exe, "-o", str(tmp_path / "bad.mpy"), str(bad)], capture_output=True, text=True)
    assert r.returncode != 0


def test_flash_to_a_missing_port_is_one_line_of_error(tmp_path):
    out = _cli("device", "flash", "--port", str(tmp_path / "ttyACM9"))
    assert out.returncode == 2
    err = [line for line in out.stderr.splitlines() if line.startswith("breastnav: error:")]
    assert len(err) == 1 and "device flash: mpremote on" in err[0] and "Traceback" not in out.stderr


def test_unknown_board_is_refused():
    with pytest.raises(ValueError, match="board: expected one of pico_w, got 'esp99'"):
        firmware_files("esp99")
    out = _cli("device", "flash", "--port", "x", "--board", "esp99", "--dry-run")
    assert out.returncode == 2 and "argument --board" in out.stderr
    assert BOARDS == ("pico_w",)
