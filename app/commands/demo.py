"""`breastnav demo`: the whole system on the built-in phantom, in the browser or headless.

Simulated: the stereo camera's optics, the breast tissue, the operator's hand and the device's motors. Real:
everything of ours: segmentation of the phantom MRI, blob detection, stereo, labelling, registration, the
steering law, the serial protocol over a pseudo-terminal to the device firmware, the viser UI.
"""

from __future__ import annotations

import argparse
from pathlib import Path

from app.commands._args import (
    add_world_model_arguments,
    info,
    non_negative_int,
    port_number,
    positive_float,
    positive_int,
)
from app.commands._serve import serve


def add_arguments(parser: argparse.ArgumentParser) -> None:
    from tracking.registration import REGISTRATION_MODES

    arg = parser.add_argument
    arg("--headless", action="store_true", help="no browser UI (scripted runs, tests, CI)")
    arg(
        "--duration",
        type=positive_float,
        default=None,
        metavar="S",
        help="stop after S seconds (default: headless 40 s or when the scripted procedure ends; UI: until Ctrl-C)",
    )
    arg("--summary", type=Path, default=None, metavar="FILE.json", help="write the run summary here")
    arg("--seed", type=non_negative_int, default=0, help="phantom and scenario seed")
    arg("--host", default="127.0.0.1", help="control UI bind address (default loopback only)")
    arg(
        "--allow-remote-control",
        action="store_true",
        help="needed to bind the control UI to a non-loopback --host (anyone reaching it can steer)",
    )
    arg("--port", type=port_number, default=8080, help="control UI port (next free one if taken)")
    arg("--observe-port", type=port_number, default=None, help="serve a view-only observer UI here")
    arg("--observe-host", default="127.0.0.1", help="observer UI bind address (e.g. 0.0.0.0)")
    arg(
        "--realtime-priority",
        type=non_negative_int,
        default=10,
        metavar="N",
        help="SCHED_FIFO priority 1..99 of the tracking and device-link threads (0: normal priority; needs root, "
        "CAP_SYS_NICE or an rtprio limit, else they run at normal priority and the log says so)",
    )
    arg(
        "--fps", type=positive_float, default=30.0, help="simulated camera frame rate, Hz (e.g. 30, 60 or 90)"
    )
    arg("--width", type=positive_int, default=1280, help="simulated camera width (px)")
    arg("--height", type=positive_int, default=720, help="simulated camera height (px)")
    arg(
        "--no-operator",
        action="store_true",
        help="no scripted operator: the GUI's 'Hold the guide's button' toggle and needle speed stand in for "
        "the device's button and your hand",
    )
    start = parser.add_mutually_exclusive_group()
    start.add_argument(
        "--autostart",
        action="store_true",
        help="start the scripted operator with the server (headless runs always do); default: when the first "
        "bedside page is live",
    )
    start.add_argument(
        "--wait-for-start",
        action="store_true",
        help="start the scripted operator only on the page's Start button",
    )
    add_world_model_arguments(parser)
    arg(
        "--registration",
        choices=REGISTRATION_MODES,
        default="tps",
        help="breast registration to start with (fem, hybrid, select: the FE model is built in the background, TPS until then)",
    )
    arg("--record", type=Path, default=None, metavar="FILE.mcap", help="record the session (MCAP)")
    arg("--record-frames", action="store_true", help="also record the raw stereo images")
    arg("--igtl-port", type=port_number, default=None, help="stream to 3D Slicer over OpenIGTLink")
    arg("--link", default=None, metavar="PATH", help="stable symlink to the simulated device's pty")
    arg(
        "--world-process",
        action=argparse.BooleanOptionalAction,
        default=None,
        help="run the simulated world (camera rendering, tissue, device simulator) in a child process of its "
        "own, its frames through shared memory; --no-world-process: in this process; unset: "
        "app.runtime.build.WORLD_PROCESS (in this process)",
    )


def run(args: argparse.Namespace) -> int:
    from app.runtime.build import build_demo
    from app.runtime.config import LOOPBACK_HOSTS, IgtlConfig, RecordingConfig, ServerConfig
    from app.runtime.session import SessionOptions
    from app.sim.world import WorldConfig

    if args.host not in LOOPBACK_HOSTS and not args.allow_remote_control:
        raise ValueError(
            f"--host {args.host}: the control UI would be reachable from other computers; add "
            "--allow-remote-control to do so on purpose (observers: --observe-host)"
        )
    if args.summary is not None and not args.summary.parent.exists():
        raise FileNotFoundError(f"--summary: folder {args.summary.parent} does not exist")
    options = SessionOptions(
        server=ServerConfig(
            host=args.host,
            port=args.port,
            observe_port=args.observe_port,
            observe_host=args.observe_host,
            allow_remote_control=args.allow_remote_control,
            realtime_priority=args.realtime_priority,
        ),
        recording=RecordingConfig(path=args.record, frames=args.record_frames),
        igtl=IgtlConfig(port=args.igtl_port),
        headless=args.headless,
        operator_start="now"
        if (args.autostart or args.headless)
        else ("button" if args.wait_for_start else "page"),
    )
    info(f"demo: building the phantom (seed {args.seed}) and segmenting it ...")
    session = build_demo(
        seed=args.seed,
        options=options,
        fps=args.fps,
        width=args.width,
        height=args.height,
        operator=not args.no_operator,
        link_path=args.link,
        world_config=WorldConfig(seed=args.seed, appearance=args.marker_appearance, tissue=args.tissue),
        registration=args.registration,
        world_process=args.world_process,
    )
    duration = args.duration if args.duration is not None else (40.0 if args.headless else None)
    code, summary = serve(
        session,
        name="demo",
        duration=duration,
        stop_when_done=args.headless,
        summary_path=args.summary,
        on_done=lambda: info("demo: the scripted procedure is complete; the scene stays live until Ctrl-C"),
    )
    _print_summary(summary)
    return code


def _print_summary(s: dict) -> None:
    lat = s.get("latency_ms") or {}
    fe = s.get("final_error_mm") or {}
    info(
        f"demo: {s['frames']} frames at {s['tracking_rate_hz']:.1f} Hz, latency median "
        f"{lat.get('median', float('nan')):.1f} ms p99 {lat.get('p99', float('nan')):.1f} ms, labelling correct "
        f"{(s.get('labelling_correct_fraction') or 0) * 100:.1f}% (wrong "
        f"{(s.get('labelling_wrong_fraction') or 0) * 100:.1f}%, left out {(s.get('labelling_missed_fraction') or 0) * 100:.1f}%), final error {fe.get('norm', float('nan')):.2f} mm "
        f"(normal {fe.get('normal', float('nan')):.2f}, along {fe.get('along', float('nan')):.2f}), "
        f"{len(s.get('cues', []))} cues"
    )
