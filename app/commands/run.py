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
    parser.add_argument("config", type=existing_file, metavar="CONFIG.toml", help="the session configuration")
    parser.add_argument(
        "--duration", type=positive_float, default=None, metavar="S", help="stop after S seconds"
    )
    parser.add_argument("--headless", action="store_true", help="no browser UI")
    parser.add_argument(
        "--summary", type=Path, default=None, metavar="FILE.json", help="write the run summary here"
    )
    parser.add_argument(
        "--igtl-port", type=port_number, default=None, help="stream to 3D Slicer over OpenIGTLink"
    )
    parser.add_argument("--check", action="store_true", help="validate the config and its files, then exit")


def build_session(config, *, headless: bool = False, igtl_port: int | None = None):
    """A Session on the hardware the config names (camera source, device link), not yet started."""
    import dataclasses

    from app.runtime.session import Session, SessionOptions
    from app.runtime.sources import FolderSource, LatestFrameSource, VideoCaptureSource
    from app.runtime.state import SharedState, default_params
    from device.link import HostLink
    from mri.model import load_model
    from tracking.calibration import load_calibration
    from tracking.pipeline import PipelineConfig
    from tracking.tool import DEFAULT_TOOL_PATH, load_tool

    calib = load_calibration(config.files.calib)
    model = load_model(config.files.model)
    tool = load_tool(config.files.tool or DEFAULT_TOOL_PATH)
    changes = {}
    if config.blobs is not None:
        changes["blobs"] = config.blobs
    if config.stereo is not None:
        changes["stereo"] = config.stereo
    changes["registration"] = config.tracking.registration
    changes["tps_smoothing"] = config.tracking.tps_smoothing
    params = default_params(**changes)
    cam = config.camera
    if cam.source == "folder":
        source = FolderSource(cam.folder, fps=cam.fps)
    else:
        # A live camera: always track the newest frame, never a queue of old ones.
        source = LatestFrameSource(
            VideoCaptureSource(
                cam.device,
                layout=cam.layout,
                device_right=cam.device_right,
                width=cam.width,
                height=cam.height,
            )
        )
    link = HostLink(config.serial.port, baud=config.serial.baud) if config.serial.port else None
    volume = None
    if config.files.scan is not None:
        from mri.volume import load_volume

        volume = load_volume(config.files.scan)
    pipeline = PipelineConfig(blobs=params.blobs, stereo=params.stereo)
    pipeline = dataclasses.replace(pipeline, labelling_method=config.tracking.labelling_method)
    options = SessionOptions(
        host=config.server.host,
        port=config.server.port,
        observe_port=config.server.observe_port,
        observe_host=config.server.observe_host,
        headless=headless,
        record=config.recording.path,
        record_frames=config.recording.frames,
        igtl_port=igtl_port if igtl_port is not None else config.igtl.port,
        igtl_host=config.igtl.host,
    )
    state = SharedState(model=model, calib=calib, tool=tool, params=params)
    return Session(
        state=state,
        source=source,
        link=link,
        options=options,
        steering_config=config.steering,
        guidance_config=config.guidance,
        pipeline_config=pipeline,
        volume=volume,
    )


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
    session = build_session(config, headless=args.headless, igtl_port=args.igtl_port)
    code, _summary = serve(
        session, name="run", duration=args.duration, stop_when_done=True, summary_path=args.summary
    )
    return code
