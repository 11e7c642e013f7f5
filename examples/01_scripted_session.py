"""01: a scripted session through the Python API, the way the tests drive the system.

Builds the simulated room on the built-in phantom, runs the scripted procedure headless, and prints what a
research user wants to know: tracking rate, latency, the cues in order and the final targeting error against the
simulator's ground truth. Run: `.venv/bin/python examples/01_scripted_session.py [--seed 3] [--seconds 40]`.
"""

from __future__ import annotations

import argparse
import json

from app.runtime.build import build_demo
from app.runtime.session import SessionOptions


def main(argv: list[str] | None = None) -> dict:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--seed", type=int, default=3, help="phantom and scenario seed")
    parser.add_argument("--seconds", type=float, default=40.0, help="stop after this long at most (s)")
    args = parser.parse_args(argv)

    session = build_demo(seed=args.seed, options=SessionOptions(headless=True))
    session.start()
    try:
        session.run_for(args.seconds)  # returns early when the scripted procedure is done
    finally:
        session.stop()
    s = session.summary()
    print(f"{s['frames']} frames at {s['tracking_rate_hz']:.1f} Hz; latency {json.dumps(s['latency_ms'])}")
    print("cues:", ", ".join(f"{c['t']:.1f}s {c['kind']}" for c in s["cues"] if c["kind"] != "beep"))
    print("final error (mm):", json.dumps(s["final_error_mm"]))
    return s


if __name__ == "__main__":
    main()
