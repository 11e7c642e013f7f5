"""Shared argparse types and output helpers for the subcommands.

Argument types raise `argparse.ArgumentTypeError`, which the parser turns into the one-line
`breastnav: error: ...` form with the option's name.
"""

from __future__ import annotations

import argparse
import json
import math
import sys
from collections.abc import Callable
from pathlib import Path
from typing import Any

from app.report import jsonable


def _existing(text: str, kind: str) -> Path:
    path = Path(text)
    if not path.exists():
        raise argparse.ArgumentTypeError(f"{text}: no such {kind}")
    if kind == "file" and not path.is_file():
        raise argparse.ArgumentTypeError(f"{text}: is not a file")
    if kind == "directory" and not path.is_dir():
        raise argparse.ArgumentTypeError(f"{text}: is not a directory")
    return path


def existing_file(text: str) -> Path:
    return _existing(text, "file")


def existing_dir(text: str) -> Path:
    return _existing(text, "directory")


def existing_path(text: str) -> Path:
    return _existing(text, "file or directory")


def finite_float(text: str) -> float:
    try:
        value = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected a number, got {text!r}") from None
    if not math.isfinite(value):
        raise argparse.ArgumentTypeError(f"expected a finite number, got {text!r}")
    return value


def _integer(text: str) -> int:
    try:
        return int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected an integer, got {text!r}") from None


def _bounded(parse: Callable[[str], Any], accept: Callable[[Any], bool], expected: str, name: str):
    """An argument type: `parse`, then refuse a value `accept` rejects ("expected <expected>, got ...")."""

    def check(text: str):
        value = parse(text)
        if not accept(value):
            raise argparse.ArgumentTypeError(f"expected {expected}, got {text!r}")
        return value

    check.__name__ = check.__qualname__ = name
    return check


positive_float = _bounded(finite_float, lambda v: v > 0, "a positive number", "positive_float")
non_negative_float = _bounded(finite_float, lambda v: v >= 0, "a number >= 0", "non_negative_float")
positive_int = _bounded(_integer, lambda v: v > 0, "an integer > 0", "positive_int")
non_negative_int = _bounded(_integer, lambda v: v >= 0, "an integer >= 0", "non_negative_int")
port_number = _bounded(_integer, lambda v: 0 <= v <= 65535, "a TCP port 0-65535", "port_number")


def print_json(obj: Any, *, decimals: int | None = 4) -> None:
    """The command's result, on stdout, one JSON document."""
    json.dump(jsonable(obj, decimals=decimals), sys.stdout, indent=2)
    sys.stdout.write("\n")
    sys.stdout.flush()


def info(message: str) -> None:
    """Human-readable progress/summary text: stderr, never mixed into JSON on stdout."""
    print(message, file=sys.stderr, flush=True)


def add_world_model_arguments(parser: argparse.ArgumentParser) -> None:
    """--marker-appearance and --tissue: which models of the outside world the simulated room uses."""
    from app.sim.world import TISSUE_MODELS
    from tracking.sim.camera import MARKER_APPEARANCES

    parser.add_argument(
        "--marker-appearance",
        choices=sorted(MARKER_APPEARANCES),
        default="default",
        metavar="NAME",
        help=f"how the simulated camera draws the markers: {', '.join(MARKER_APPEARANCES)}",
    )
    parser.add_argument(
        "--tissue",
        choices=sorted(TISSUE_MODELS),
        default="analytic",
        help="the simulated breast tissue: analytic (small smooth deformation) or hyperelastic (large, "
        "heterogeneous; built once per set-up and cached, a minute or two the first time)",
    )
