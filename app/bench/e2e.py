"""Bench section `e2e`: a headless demo, end to end; frame timestamp -> SET written to the serial port.

Runs the whole system (simulated camera at 30 fps, real pipeline, steering, the device firmware behind a
real pty) for a fixed time and reports the latency from each frame's capture timestamp to the moment its
steering command was written to the port, plus the tracking rate actually achieved.
"""

from __future__ import annotations

from app.runtime.build import build_demo
from app.runtime.session import SessionOptions


def run(*, repeats: int, seed: int, seconds: float = 20.0) -> dict:
    session = build_demo(seed=seed, options=SessionOptions(headless=True))
    session.start()
    try:
        session.run_for(seconds)
    finally:
        session.stop()
    s = session.summary()
    lat = s["latency_ms"] or {"median": float("nan"), "p99": float("nan"), "n": 0}
    return {
        "stages_ms": {"e2e_frame_to_serial_command": {k: lat[k] for k in ("median", "p99", "n")}},
        "e2e": {
            "frames": s["frames"],
            "tracking_rate_hz": s["tracking_rate_hz"],
            "dropped_frames": s["dropped_frames"],
            "labelling_correct_fraction": s["labelling_correct_fraction"],
            "final_error_mm": s["final_error_mm"],
            "seconds": seconds,
        },
    }
