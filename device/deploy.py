"""What goes onto the needle guide's microcontroller, and the `mpremote` commands that put it there.

Used by `breastnav device flash` (app/commands/device.py). The board gets the firmware as MicroPython source, laid
out as package `device.firmware` (the same layout tests/device/mpy gives the WebAssembly MicroPython), plus the
chosen board HAL and `main.py` at the root, which MicroPython runs after boot. No threads; `flash` runs mpremote as
a subprocess.
"""

from __future__ import annotations

import shutil
import subprocess
import sys
import tempfile
from pathlib import Path

FIRMWARE = Path(__file__).resolve().parent / "firmware"
BOARDS = tuple(sorted(p.stem for p in (FIRMWARE / "boards").glob("*.py") if p.stem != "__init__"))


def firmware_files(board: str = "pico_w") -> list[tuple[Path, str]]:
    """(local path, path on the board) of every file to copy, `main.py` last.

    Raises:
        ValueError: unknown board.
    """
    if board not in BOARDS:
        raise ValueError(f"board: expected one of {', '.join(BOARDS)}, got {board!r}")
    files = [(FIRMWARE.parent / "__init__.py", "device/__init__.py")]
    for p in sorted(FIRMWARE.glob("*.py")):
        if p.name != "main.py":
            files.append((p, f"device/firmware/{p.name}"))
    files.append((FIRMWARE / "boards" / "__init__.py", "device/firmware/boards/__init__.py"))
    files.append((FIRMWARE / "boards" / f"{board}.py", f"device/firmware/boards/{board}.py"))
    files.append((FIRMWARE / "main.py", "main.py"))
    return files


def flash(port: str, *, board: str = "pico_w", reset: bool = True, timeout_s: float = 120.0) -> None:
    """Copy the firmware to the board on `port` with mpremote (MicroPython's own tool), then reset it.

    Raises:
        ValueError: unknown board.
        RuntimeError: mpremote is missing or failed (its last error line is in the message).
    """
    files = firmware_files(board)
    with tempfile.TemporaryDirectory(prefix="breastnav-flash-") as tmp:
        stage = Path(tmp)
        for local, remote in files:
            dst = stage / remote
            dst.parent.mkdir(parents=True, exist_ok=True)
            shutil.copyfile(local, dst)
        cmd = [sys.executable, "-m", "mpremote", "connect", port, "fs", "cp", "-r", "device", ":", "+",
               "fs", "cp", "main.py", ":main.py"]  # fmt: skip
        if reset:
            cmd += ["+", "reset"]
        try:
            out = subprocess.run(cmd, cwd=stage, capture_output=True, text=True, timeout=timeout_s)
        except FileNotFoundError as exc:  # pragma: no cover - sys.executable always exists
            raise RuntimeError(f"mpremote: cannot run {exc}") from exc
        except subprocess.TimeoutExpired:
            raise RuntimeError(f"mpremote on {port}: no answer within {timeout_s:g} s") from None
    if out.returncode != 0:
        lines = [line for line in (out.stderr + out.stdout).splitlines() if line.strip()]
        last = lines[-1].strip() if lines else f"exit code {out.returncode}"
        if "No module named mpremote" in out.stderr:
            last = "mpremote is not installed (pip install mpremote)"
        raise RuntimeError(f"mpremote on {port} failed: {last}")
