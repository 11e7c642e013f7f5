"""`breastnav run CONFIG.toml`: the navigation system on real hardware (camera, device) from a config file.

See `examples/config.toml` for every key. The control UI binds to 127.0.0.1 unless the config says otherwise
on purpose (`server.allow_remote_control = true`); observers get their own view-only server.
"""

from __future__ import annotations

import argparse
from pathlib import Path

from app.commands._args import existing_file, info, port_number, positive_float
from app.commands._serve import serve


def add_arguments(parser: argparse.ArgumentParser) -> None:
    arg = parser.add_argument
    arg("config", type=existing_file, metavar="CONFIG.toml", help="the session configuration")
    arg("--duration", type=positive_float, default=None, metavar="S", help="stop after S seconds")
    arg("--headless", action="store_true", help="no browser UI")
    arg("--summary", type=Path, default=None, metavar="FILE.json", help="write the run summary here")
    arg("--igtl-port", type=port_number, default=None, help="stream to 3D Slicer over OpenIGTLink")
    arg("--check", action="store_true", help="validate the config and its files, then exit")


def run(args: argparse.Namespace) -> int:
    from app.runtime.config import load_config

    config = load_config(args.config)
    if args.check:
        from mri.model import load_model
        from tracking.calibration import load_calibration
        from tracking.tool import DEFAULT_TOOL_PATH, load_tool

        load_calibration(config.files.calib)
        load_model(config.files.model)
        load_tool(config.files.tool or DEFAULT_TOOL_PATH)
        info(f"run: {args.config} is valid")
        return 0
    from app.runtime.build import build_session

    session = build_session(config, headless=args.headless, igtl_port=args.igtl_port)
    code, _summary = serve(
        session, name="run", duration=args.duration, stop_when_done=True, summary_path=args.summary
    )
    return code
