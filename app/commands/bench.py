"""`breastnav bench`: per-stage timings (median, p99 ms) of the per-frame pipeline and the MRI segmentation."""

from __future__ import annotations

import argparse
import importlib
import platform

from app.bench import SECTIONS
from app.commands._args import info, non_negative_int, positive_int, print_json


def add_arguments(parser: argparse.ArgumentParser) -> None:
    arg = parser.add_argument
    arg("--json", action="store_true", help="print one JSON object on stdout instead of a table")
    arg("--repeats", type=positive_int, default=200, help="timed repetitions per stage")
    arg("--seed", type=non_negative_int, default=0, help="seed of the simulated scene")
    arg("--only", nargs="+", metavar="SECTION", default=None, help="run only these sections (default: all)")


def run(args: argparse.Namespace) -> int:
    names = SECTIONS if args.only is None else args.only
    unknown = [n for n in names if n not in SECTIONS]
    if unknown:
        raise ValueError(f"--only: unknown section(s) {unknown}; choose from {SECTIONS}")
    report: dict = {
        "machine": {"python": platform.python_version(), "cpu": platform.processor() or platform.machine()},
        "stages_ms": {},
    }
    for name in names:
        module = importlib.import_module(f"app.bench.{name}")
        info(f"bench: {name} ...")
        fragment = module.run(repeats=args.repeats, seed=args.seed)
        for key, value in fragment.items():
            if key in ("stages_ms", "tables"):
                report.setdefault(key, {}).update(value)
            else:
                report[key] = value
    if args.json:
        print_json(report, decimals=4)
    else:
        _print_table(report)
    return 0


def _print_table(report: dict) -> None:
    print(f"{'stage':<32} {'median ms':>10} {'p99 ms':>10}")
    for stage, s in report["stages_ms"].items():
        print(f"{stage:<32} {s['median']:>10.3f} {s['p99']:>10.3f}")
    for key, value in report.items():
        if key in ("stages_ms", "machine", "tables"):
            continue
        if isinstance(value, dict) and "median" in value:
            p99 = f"{value['p99']:>10.3f}" if "p99" in value else ""
            print(f"{key:<32} {value['median']:>10.3f} {p99}")
        else:
            print(f"{key:<32} {value}")
    for name, lines in report.get("tables", {}).items():  # sections' own tables, as they wrote them
        print(f"\n{name}")
        for line in lines:
            print(f"  {line}")
