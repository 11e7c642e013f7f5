"""Fixtures of the command tests."""

from __future__ import annotations

import pytest

from app.cli import main


@pytest.fixture()
def cli(capsys):
    """`breastnav ARGS...` in this process: returns (exit code, stdout, stderr); argparse's exits are codes too."""

    def run(*args) -> tuple[int | str | None, str, str]:
        try:
            code = main([*map(str, args)])
        except SystemExit as exc:  # argparse rejects bad option values this way
            code = exc.code
        out = capsys.readouterr()
        return code, out.out, out.err

    return run
