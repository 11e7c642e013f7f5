"""app/commands/progress.py: a bar on a terminal, nothing at all in a pipe or a log (checked in-process and through the CLI)."""

from __future__ import annotations

import fcntl
import io
import logging
import os
import re
import select
import struct
import subprocess
import sys
import termios
import time
import tty
from pathlib import Path

import pytest

from app.commands.progress import progress_bar

REPO = Path(__file__).resolve().parents[3]
SMALL = ["--shape", "160", "160", "112", "--spacing-mm", "1.25"]  # as in test_cmd_phantom_segment


def render(raw: str) -> list[str]:
    """The lines a terminal shows after `raw`: `\\r` returns to column 0 and what follows overwrites."""
    text = re.sub(r"\x1b\[[0-9;]*[A-Za-z]", "", raw)  # cursor codes (tqdm uses them for nested bars only)
    screen: list[list[str]] = [[]]
    col = 0
    for ch in text:
        if ch == "\n":
            screen.append([])
            col = 0
        elif ch == "\r":
            col = 0
        else:
            line = screen[-1]
            if col < len(line):
                line[col] = ch
            else:
                line.append(ch)
            col += 1
    return ["".join(line).rstrip() for line in screen]


def _pty() -> tuple[int, int]:
    master, slave = os.openpty()
    tty.setraw(slave)  # the bytes as written: no \n -> \r\n translation
    fcntl.ioctl(slave, termios.TIOCSWINSZ, struct.pack("HHHH", 24, 100, 0, 0))
    return master, slave


def _drain(master: int, deadline: float) -> bytes:
    chunks = []
    while time.monotonic() < deadline:
        ready, _, _ = select.select([master], [], [], 0.2)
        if not ready:
            continue
        try:
            data = os.read(master, 65536)
        except OSError:  # EIO: every writer closed the terminal
            break
        if not data:
            break
        chunks.append(data)
    return b"".join(chunks)


class Terminal:
    """A pseudo-terminal standing in for sys.stderr (attach it in the test body: pytest's output capture
    replaces sys.stderr again between fixture setup and the test)."""

    def __init__(self, monkeypatch) -> None:
        self.master, slave = _pty()
        self.stream = os.fdopen(slave, "w", buffering=1)
        self.monkeypatch = monkeypatch

    def attach(self) -> Terminal:
        self.monkeypatch.setattr(sys, "stderr", self.stream)
        return self

    def written(self) -> str:
        """Everything written to the terminal so far."""
        self.stream.flush()
        out = b""
        while select.select([self.master], [], [], 0.05)[0]:
            out += os.read(self.master, 65536)
        return out.decode()


@pytest.fixture()
def terminal(monkeypatch):
    term = Terminal(monkeypatch)
    yield term
    monkeypatch.undo()
    term.stream.close()
    os.close(term.master)


def test_a_bar_is_drawn_on_a_terminal_and_erased_at_the_end(terminal):
    terminal.attach()
    with progress_bar("loading") as cb:
        cb(0.5)
    raw = terminal.written()
    assert "loading:" in raw and "%|" in raw, repr(raw)
    assert [line for line in render(raw) if line] == [], repr(raw)  # leave no bar behind


def test_the_bar_is_erased_before_an_error_line(terminal):
    terminal.attach()
    with pytest.raises(ValueError), progress_bar("loading") as cb:
        cb(0.3)
        raise ValueError("scan.nii.gz: cut short")
    sys.stderr.write("breastnav: error: scan.nii.gz: cut short\n")
    raw = terminal.written()
    assert "loading:" in raw, repr(raw)
    assert [line for line in render(raw) if line] == ["breastnav: error: scan.nii.gz: cut short"], repr(raw)


def test_log_lines_during_a_bar_print_above_it_intact(terminal):
    terminal.attach()
    handler = logging.StreamHandler(sys.stderr)  # as logging.basicConfig(stream=sys.stderr) sets it up
    handler.setFormatter(logging.Formatter("%(levelname)s %(name)s: %(message)s"))
    logging.getLogger().addHandler(handler)
    try:
        with progress_bar("loading") as cb:
            cb(0.2)
            logging.getLogger("mri.volume").warning(
                "s: 256 files: UID not conformant (leading zero), ignored"
            )
            cb(0.9)
    finally:
        logging.getLogger().removeHandler(handler)
    screen = [line for line in render(terminal.written()) if line]
    assert screen == ["WARNING mri.volume: s: 256 files: UID not conformant (leading zero), ignored"], screen


def test_disabled_draws_nothing_even_on_a_terminal(terminal):
    terminal.attach()
    with progress_bar("sessions", enabled=False) as cb:
        cb(0.5)
    assert terminal.written() == ""


def test_nothing_is_written_when_stderr_is_not_a_terminal(monkeypatch):
    stream = io.StringIO()  # a pipe or a log file: isatty() is False
    monkeypatch.setattr(sys, "stderr", stream)
    seen = []
    with progress_bar("loading") as cb:
        for k in range(11):
            cb(k / 10)
            seen.append(k)
    with pytest.raises(RuntimeError), progress_bar("segmenting") as cb:
        cb(0.5)
        raise RuntimeError("boom")
    assert stream.getvalue() == "" and len(seen) == 11


def _cli(*args: str) -> list[str]:
    return [sys.executable, "-m", "app", *args]


def test_cli_stderr_in_a_pipe_holds_no_bar_fragments(tmp_path):
    """`breastnav phantom` and `segment` with stderr a pipe (as in CI or `2> log`): whole lines only."""
    for args in (
        ["phantom", str(tmp_path / "ph"), "--seed", "2", *SMALL],
        ["segment", str(tmp_path / "ph" / "scan.nii.gz"), "--out", str(tmp_path / "m.json"), "--no-surface"],
    ):
        proc = subprocess.run(_cli(*args), capture_output=True, text=True, timeout=300, cwd=REPO)
        assert proc.returncode == 0, proc.stderr
        assert "\r" not in proc.stderr and "%|" not in proc.stderr, repr(proc.stderr)
        assert proc.stderr.strip(), "expected the usual summary lines on stderr"


def test_cli_on_a_terminal_draws_the_bar_and_ends_with_a_clean_error_line(tmp_path):
    bad = tmp_path / "scan.nii.gz"
    bad.write_bytes(b"\x1f\x8b\x08\x00" + bytes(60))  # a gzip header and nothing after it
    master, slave = _pty()
    try:
        proc = subprocess.Popen(
            _cli("segment", str(bad), "--out", str(tmp_path / "m.json")),
            stdin=subprocess.DEVNULL,
            stdout=subprocess.DEVNULL,
            stderr=slave,
            cwd=REPO,
        )
        os.close(slave)
        raw = _drain(master, time.monotonic() + 120).decode()
        code = proc.wait(timeout=60)
    finally:
        os.close(master)
    assert code == 2, raw
    assert "loading:" in raw, repr(raw)  # a terminal: the bar was drawn
    screen = [line for line in render(raw) if line]
    assert len(screen) == 1 and screen[0].startswith(f"breastnav: error: {bad}: "), screen
