"""`breastnav device flash --port PORT`: deploy the needle-guide firmware to the board with mpremote.

`--dry-run` prints, one per line, the path on the board of every file it would copy (main.py and the board HAL
among them) and touches no port. The files are MicroPython source; `device/deploy.py` says where each goes.
"""

from __future__ import annotations

import argparse
import sys

from app.commands._args import info


def add_arguments(parser: argparse.ArgumentParser) -> None:
    from device.deploy import BOARDS

    arg = parser.add_argument
    arg("action", choices=("flash",), help="flash: copy the firmware to the board and reset it")
    arg("--port", required=True, help="the board's USB serial port (e.g. /dev/ttyACM0), as mpremote names it")
    arg("--board", choices=BOARDS, default="pico_w", help="board HAL to install")
    arg("--dry-run", action="store_true", help="list the files (paths on the board); copy nothing")
    arg("--no-reset", action="store_true", help="do not reset the board after copying")


def run(args: argparse.Namespace) -> int:
    from app.cli import UserError
    from device.deploy import firmware_files, flash

    files = firmware_files(args.board)
    if args.dry_run:
        for _, remote in files:
            sys.stdout.write(remote + "\n")
        return 0
    info(f"copying {len(files)} files to the {args.board} on {args.port} with mpremote")
    try:
        flash(args.port, board=args.board, reset=not args.no_reset)
    except RuntimeError as exc:
        raise UserError(f"device flash: {exc}") from None
    info("done: the board runs the firmware after its reset")
    return 0
