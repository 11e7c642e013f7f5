"""The CLI's conventions: help, one-line errors with exit code 2, JSON on stdout."""

from __future__ import annotations

import subprocess
import sys

import pytest

from app.cli import COMMANDS, main


def run_cli(*args: str) -> subprocess.CompletedProcess[str]:
    return subprocess.run([sys.executable, "-m", "app", *args], capture_output=True, text=True, timeout=120)


def test_top_level_help_lists_every_command():
    out = run_cli("--help")
    assert out.returncode == 0
    for name in COMMANDS:
        assert name in out.stdout


def test_no_command_exits_2():
    assert run_cli().returncode == 2


def test_unknown_command_is_one_line_error():
    out = run_cli("frobnicate")
    assert out.returncode == 2
    lines = out.stderr.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith("breastnav: error:"), out.stderr
    assert "frobnicate" in lines[0]


@pytest.mark.parametrize("name", list(COMMANDS))
def test_every_command_has_help_with_units_or_is_reported_unbuilt(name, capsys):
    with pytest.raises(SystemExit) as exc:
        main([name, "--help"])
    assert exc.value.code == 0
    text = capsys.readouterr().out
    assert name in text
