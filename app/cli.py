"""The `breastnav` command line: one console script with subcommands.

Conventions (every subcommand):
- `--help` explains every option with its unit.
- Results that a script may read are JSON on stdout; human text (summaries, progress) goes to stderr.
- Bad input exits 2 with one line `breastnav: error: ...` naming the file or option and the value; no
  traceback unless `--debug`.

Subcommand modules live in `app/commands/<name>.py` and are imported only when chosen, so `breastnav --help`
and light commands start fast. Each module defines `add_arguments(parser)` and `run(args) -> int`.
"""

from __future__ import annotations

import argparse
import importlib
import logging
import sys
from collections.abc import Sequence

# name -> (module, one-line help). Order is the order shown in --help.
COMMANDS: dict[str, tuple[str, str]] = {
    "phantom": ("app.commands.phantom", "write a synthetic breast-phantom MRI (NIfTI) and its ground truth"),
    "segment": ("app.commands.segment", "segment an MRI (NIfTI file or DICOM folder) into MODEL.json"),
    "calibrate": ("app.commands.calibrate", "stereo-calibrate from chessboard image pairs into CALIB.json"),
    "capture-calib": (
        "app.commands.capture_calib",
        "capture chessboard pairs from a stereo camera for calibrate",
    ),
    "locate": ("app.commands.locate", "find 3-D markers (and tool, lesion) in one stereo image pair"),
    "track": ("app.commands.track", "run the per-frame pipeline over a recorded folder of stereo pairs"),
    "pivot": ("app.commands.pivot", "pivot-calibrate a tool tip from tracked 4x4 poses"),
    "tool-define": (
        "app.commands.tool_define",
        "build a tool file from a recording of the tool in several poses",
    ),
    "device-sim": (
        "app.commands.device_sim",
        "run the needle-guide firmware on a simulated device behind a pty",
    ),
    "device": ("app.commands.device", "deploy the needle-guide firmware to its board (flash, with mpremote)"),
    "demo": ("app.commands.demo", "run the whole system on the built-in simulated phantom"),
    "run": ("app.commands.run", "run the navigation system on real hardware from CONFIG.toml"),
    "replay": ("app.commands.replay", "replay a recorded session through the pipeline"),
    "experiment": ("app.commands.experiment", "rerun the paper's phantom evaluation in simulation"),
    "bench": ("app.commands.bench", "time every per-frame stage (median and p99 ms)"),
}


class UserError(Exception):
    """Bad input from the user: reported as one line, exit code 2."""


# Exceptions that mean "the input was wrong", not "breastnav is broken". Pure modules raise ValueError with a
# message naming the file/field and the value (see STYLE.md); file-system errors carry the path themselves.
_INPUT_ERRORS = (
    UserError,
    ValueError,
    FileNotFoundError,
    IsADirectoryError,
    NotADirectoryError,
    PermissionError,
)


class _Parser(argparse.ArgumentParser):
    """ArgumentParser whose usage errors are one line in the breastnav format."""

    def error(self, message: str) -> None:  # noqa: D401 - argparse API
        sub = self.prog.removeprefix("breastnav").strip()
        where = f"{sub}: " if sub else ""
        self.exit(2, f"breastnav: error: {where}{message} (see --help)\n")


def _one_line(exc: BaseException) -> str:
    text = str(exc) or exc.__class__.__name__
    if isinstance(exc, OSError) and exc.filename and str(exc.filename) not in text:
        text = f"{exc.filename}: {text}"
    return " ".join(text.split())


def build_parser(command: str | None = None) -> argparse.ArgumentParser:
    """The top-level parser; only `command`'s module is imported (all of them when None)."""
    parser = _Parser(
        prog="breastnav",
        description="Navigation for image-guided breast biopsy. Units: millimetres, degrees, seconds.",
    )
    parser.add_argument("--debug", action="store_true", help="show tracebacks and debug logging")
    parser.add_argument("-v", "--verbose", action="store_true", help="more detail on stderr")
    # The same two flags are accepted after the subcommand too; SUPPRESS keeps the top-level value otherwise.
    common = argparse.ArgumentParser(add_help=False)
    common.add_argument("--debug", action="store_true", default=argparse.SUPPRESS, help=argparse.SUPPRESS)
    common.add_argument(
        "-v", "--verbose", action="store_true", default=argparse.SUPPRESS, help="more detail on stderr"
    )
    sub = parser.add_subparsers(dest="command", metavar="COMMAND", parser_class=_Parser)
    for name, (module_name, help_text) in COMMANDS.items():
        p = sub.add_parser(
            name,
            help=help_text,
            description=help_text[0].upper() + help_text[1:] + ".",
            parents=[common],
            formatter_class=argparse.ArgumentDefaultsHelpFormatter,
        )
        if command is None or name == command:
            module = importlib.import_module(module_name)
            module.add_arguments(p)
            p.set_defaults(_run=module.run)
    return parser


def main(argv: Sequence[str] | None = None) -> int:
    argv = list(sys.argv[1:] if argv is None else argv)
    command = next((a for a in argv if a in COMMANDS), None)
    parser = build_parser(command)
    args = parser.parse_args(argv)
    logging.basicConfig(
        level=logging.DEBUG if args.debug else logging.INFO if args.verbose else logging.WARNING,
        format="%(asctime)s %(levelname)s %(name)s: %(message)s",
        stream=sys.stderr,
    )
    if args.command is None:
        parser.print_help(sys.stderr)
        return 2
    try:
        return int(args._run(args) or 0)
    except _INPUT_ERRORS as exc:
        if args.debug:
            raise
        print(f"breastnav: error: {_one_line(exc)}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print("breastnav: interrupted", file=sys.stderr)
        return 130
    except Exception as exc:  # an internal fault, not bad input: say so, keep the detail behind --debug
        if args.debug:
            raise
        print(
            f"breastnav: internal error: {exc.__class__.__name__}: {_one_line(exc)} (rerun with --debug for a traceback)",
            file=sys.stderr,
        )
        return 1


if __name__ == "__main__":
    sys.exit(main())
