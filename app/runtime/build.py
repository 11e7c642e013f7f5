"""Building a session: on the simulated room (`build_demo`) or on the hardware a CONFIG.toml names
(`build_session`). Both return a `Session` that is not started yet.
"""

from __future__ import annotations

import dataclasses
import tempfile
import threading
from pathlib import Path
from typing import Any

from app.runtime.session import Session, SessionOptions
from app.runtime.state import SharedState, default_params


def steering_for_camera(calib: Any, *, working_distance_mm: float) -> Any:
    """The steering settings whose smoothing follows the tracking noise at this camera's resolution, baseline and
    working distance (the paper: smoothing matched to the camera's noise)."""
    from device.steering import SteeringConfig, position_noise_from_camera

    noise = position_noise_from_camera(
        focal_px=float(calib.K_left[0, 0]), baseline_mm=calib.baseline_mm, depth_mm=working_distance_mm
    )
    return SteeringConfig(position_noise_mm=noise)


WORLD_PROCESS = False
"""Whether the demo's simulated world (camera rendering, tissue, the device firmware's simulator) runs in a child
process by default (`build_demo(world_process=...)`, `demo --[no-]world-process`), as a real camera and the
guide's microcontroller stand outside the computer. Off: in session 6's alternating runs on the 2-core machine
(see the closing note of issue 11) the child won only at 60 fps on a quieter machine (load 2.5-3.7: the world's
threads in this process held the GIL the loop needed); at load 4-6, and with Chromium pages drawing in software,
the CPU is short, and the child, which renders every camera frame whether the loop takes it or not, cost
tracking rate and latency (60 fps: 43-56 against 54-58 Hz; 4 pages: 15.5 / 18.5 against 20.5 / 22.5 Hz)."""


def world_in_child(world_process: bool | None) -> bool:
    """Whether `build_demo` puts the simulated world in a child process (None: `WORLD_PROCESS`)."""
    return bool(WORLD_PROCESS if world_process is None else world_process)


def _demo_room(
    patient: Any,
    tool: Any,
    calib: Any,
    config: Any,
    render: Any,
    link_path: str,
    seed: int,
    fps: float,
    realtime_priority: int = 0,
    in_child: bool = False,
) -> tuple[Any, dict[str, Any], dict[str, Any]]:
    """The room outside the computer: the device's firmware on a simulated device behind a pty at `link_path`,
    the world whose needle angles come from its motors, and the realtime simulated camera filming it. Returns
    (source, {"world", "device"}, info); run in this process or in a `ProcessSource`'s child (`in_child`: this
    thread is then the child's camera loop).

    The room stands in for hardware that keeps its own clock (a camera's sensor, the guide's microcontroller), so
    its threads get the navigation's real-time priority (`realtime_priority`, 0: none): the device simulator's
    thread and, in a child, the camera loop. In this process the camera renders inside the tracking thread's
    `read`, at that thread's priority. What they got is `info["scheduling"]` (`app.runtime.realtime`)."""
    from app.runtime import realtime
    from app.runtime.sources import SimulatedSource
    from app.sim.world import SimWorld
    from device.sim import DeviceSimulator

    sim = DeviceSimulator(link_path=link_path, button="released", seed=seed)
    before = set(threading.enumerate())
    port = sim.start()
    scheduling = realtime.promote([t for t in threading.enumerate() if t not in before], realtime_priority)
    if in_child:
        me = threading.current_thread()
        scheduling.append(realtime.request(0, f"{me.name} (the world's camera loop)", realtime_priority))
    try:
        world = SimWorld(patient, tool, calib, config=config, angles_fn=sim.true_angles, render=render)
        source = SimulatedSource(
            calib, world.scene, fps=fps, seed=seed, realtime=True, renderer=world.render_scene
        )
    except BaseException:
        sim.stop()
        raise
    info = {"port": port, "fps": source.fps, "readout_s": source.readout_s, "scheduling": scheduling}
    return source, {"world": world, "device": sim}, info


def build_demo(
    *,
    seed: int = 0,
    options: SessionOptions | None = None,
    world_config: Any = None,
    fps: float = 30.0,
    width: int = 1280,
    height: int = 720,
    operator: bool = True,
    link_path: str | None = None,
    patient: Any = None,
    render: Any = None,
    registration: str = "tps",
    world_process: bool | None = None,
) -> Session:
    """The whole system on the built-in phantom: the simulated world (camera, tissue, operator) and the
    device's firmware on a simulated device behind a real pty.

    Args:
        seed: phantom and scenario seed.
        options: server/recording options.
        world_config: `app.sim.world.WorldConfig` (default: the demo's, with `seed`).
        fps, width, height: the simulated camera.
        operator: run the scripted operator (False: press the button yourself, or `session.press()`).
        link_path: a stable symlink to the device's pty (default: a fresh temporary folder).
        patient: an `app.sim.patient.Patient` (default: the phantom of `seed`, segmented for real).
        render: `tracking.sim.camera.RenderConfig`, the marker appearance (default: the renderer's).
        registration: the breast registration the session starts with (`tracking.registration.REGISTRATION_MODES`;
            "fem" builds its model in the background, TPS until then).
        world_process: run the world, its camera and the device simulator in a child process
            (`app.runtime.sources.ProcessSource`; `session.world` and `session.device_sim` are then proxies of
            them) or in this one (False); None: `WORLD_PROCESS`.
    """
    from app.runtime.sources import ProcessSource
    from app.sim.evaluation import TruthScore
    from app.sim.operator import ScriptedOperator
    from app.sim.patient import phantom_patient
    from app.sim.world import WorldConfig
    from device.link import HostLink
    from tracking.calibration import simulated_calibration
    from tracking.tool import load_tool

    patient = patient if patient is not None else phantom_patient(seed)
    calib = simulated_calibration(width=width, height=height)
    tool = load_tool()
    if link_path is None:
        # A stable symlink to the pty, so the host link finds the device again after a (simulated) drop.
        link_path = str(Path(tempfile.mkdtemp(prefix="breastnav-")) / "device")
    config = world_config or WorldConfig(seed=seed)
    options = options if options is not None else SessionOptions()
    in_child = world_in_child(world_process)
    if in_child:
        # The world never reads the MRI volume: the child gets the patient without it (45 MB less to pickle).
        room = (dataclasses.replace(patient, volume=None), tool, calib, config, render, link_path, seed, fps)
        source: Any = ProcessSource(
            _demo_room, (*room, options.server.realtime_priority, True), width=width, height=height
        )
        world, sim, info = source.remote("world"), source.remote("device"), source.info
    else:
        source, objects, info = _demo_room(
            patient, tool, calib, config, render, link_path, seed, fps, options.server.realtime_priority
        )
        world, sim = objects["world"], objects["device"]
    port = info["port"]
    try:
        working_distance_mm = world.working_distance_mm
        link = HostLink(port)
        state = SharedState(
            model=patient.model, calib=calib, tool=tool, params=default_params(registration=registration)
        )
    except BaseException:
        sim.stop()
        source.close()
        raise
    session = Session(
        state=state,
        source=source,
        link=link,
        options=options,
        steering_config=steering_for_camera(calib, working_distance_mm=working_distance_mm),
        world=world,
        device_sim=sim,
        operator=ScriptedOperator() if operator else None,
        volume=patient.volume,
        evaluation=TruthScore(),
    )
    session.world_scheduling = list(info.get("scheduling", ()))
    return session


def build_session(config: Any, *, headless: bool = False, igtl_port: int | None = None) -> Session:
    """A Session on the hardware a CONFIG.toml names (`app.runtime.config.RunConfig`): camera source, device
    link, files; not yet started."""
    from app.runtime.sources import FolderSource, LatestFrameSource, VideoCaptureSource
    from device.link import HostLink
    from mri.model import load_model
    from tracking.calibration import load_calibration
    from tracking.pipeline import PipelineConfig
    from tracking.tool import DEFAULT_TOOL_PATH, load_tool

    calib = load_calibration(config.files.calib)
    model = load_model(config.files.model)
    tool = load_tool(config.files.tool or DEFAULT_TOOL_PATH)
    changes: dict[str, Any] = {}
    if config.blobs is not None:
        changes["blobs"] = config.blobs
    if config.stereo is not None:
        changes["stereo"] = config.stereo
    changes["registration"] = config.tracking.registration
    changes["tps_smoothing"] = config.tracking.tps_smoothing
    params = default_params(**changes)
    cam = config.camera
    if cam.source == "folder":
        source: Any = FolderSource(cam.folder, fps=cam.fps)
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
        server=config.server,
        recording=config.recording,
        igtl=config.igtl if igtl_port is None else dataclasses.replace(config.igtl, port=igtl_port),
        headless=headless,
    )
    state = SharedState(model=model, calib=calib, tool=tool, params=params)
    steering = config.steering or steering_for_camera(calib, working_distance_mm=cam.working_distance_mm)
    return Session(
        state=state,
        source=source,
        link=link,
        options=options,
        steering_config=steering,
        guidance_config=config.guidance,
        pipeline_config=pipeline,
        volume=volume,
    )
