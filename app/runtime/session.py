"""A navigation session: the threads of the running system, wired together, with a Python API.

    from app.runtime.build import build_demo
    session = build_demo(seed=0, options=SessionOptions(headless=True))
    session.start()
    session.run_for(20.0)          # or session.step() in a loop, or wait for session.done
    print(session.summary())
    session.stop()

Threads (see docs/architecture.md):
- tracking: reads the newest camera frame (the source drops stale ones), runs `tracking.pipeline`, steps the
  steering law and the cue logic, writes the device commands, and publishes an immutable snapshot;
- device I/O: inside `device.link.HostLink` (reader + heartbeat);
- viser: the bedside viewer and optional observer viewer, each with one publisher thread (`app.ui.viewer`);
  the tracking thread never sends anything to a browser, and these threads run at a lower CPU priority than it
  (`ServerConfig.display_nice`, `lower_priority`): on a busy machine the pages lag, not the navigation;
- scheduling (`app.runtime.realtime`, Linux): tracking, the link's reader and heartbeat and a live camera's
  capture thread ask for SCHED_FIFO at `ServerConfig.realtime_priority` (default 10); when granted, the display
  threads run at SCHED_FIFO `DISPLAY_PRIORITY` (1), below them and above ordinary programs (they share the GIL
  with tracking: preempted while holding it, they would stall it); refused, all keep their normal priority and
  one warning says how to grant it. `summary()["scheduling"]` says what each got;
- demo only: the device simulator (behind a real pty) and the scripted operator.
One stop event ends them all; `stop()` tells the device to hold, closes the port and joins within ~1 s.

The procedure (`app.ui.workflow`: check -> register -> align -> insert -> done) is stepped by the tracking
thread and published in the snapshot, so every page shows the same step. In the demo the scripted operator
starts at once (`operator_start="now"`, always when headless), when the first bedside page is live
(`"page"`) or on the Start button (`"button"`); Pause holds it, Replay withdraws the needle to where it
started and runs the case again. Without an operator (`build_demo(operator=False)`), the GUI's "Hold the
button" toggle and needle-speed slider stand in for the device's button and the operator's hand.

The control server admits only its own pages holding the session token (`app.ui.security`); `url` carries it.
"""

from __future__ import annotations

import contextlib
import dataclasses
import logging
import math
import os
import sys
import threading
import time
from collections import deque
from dataclasses import dataclass
from typing import Any

import numpy as np

from app.report import summary_stats
from app.runtime.config import LOOPBACK_HOSTS, IgtlConfig, RecordingConfig, ServerConfig
from app.runtime.state import Params, SharedState
from app.ui import workflow
from app.ui.guidance import GuidanceConfig, GuidanceInput, GuidanceState
from app.ui.guidance import step as guidance_step
from tracking.registration import FE_MODES  # registrations that need the FE model (built in the background)

log = logging.getLogger(__name__)

DISPLAY_PRIORITY = 1
"""The SCHED_FIFO priority of the display threads (viewers' publishers, viser's) when the latency-critical
threads got theirs (`ServerConfig.realtime_priority` > 1): below them, above every ordinary program."""


@dataclass(frozen=True)
class SessionOptions:
    """Everything about a session that is not hardware: the servers (and their pages' frame caps), recording,
    OpenIGTLink, the guidance rate and when the demo's operator starts. The first three are the CONFIG.toml
    sections themselves (`app.runtime.config`), so a setting and its check live in one place."""

    server: ServerConfig = ServerConfig()
    recording: RecordingConfig = RecordingConfig()
    igtl: IgtlConfig = IgtlConfig()
    headless: bool = False
    distance_rate_hz: float = 5.0
    operator_start: str = "page"  # demo: "now" | "page" (first bedside page live) | "button" (Start)

    def __post_init__(self) -> None:
        if self.operator_start not in ("now", "page", "button"):
            raise ValueError(
                f"operator_start: expected 'now', 'page' or 'button', got {self.operator_start!r}"
            )


class Session:
    """The running system. Built by `app.runtime.build`: `build_demo` (simulated room) or `build_session`
    (the hardware a CONFIG.toml names).

    Args:
        state: the shared state (model, calibration, tool, params).
        source: the camera frame source (`app.runtime.sources`).
        link: the device link (`device.link.HostLink`), or None to run without a device.
        options: `SessionOptions` (servers, recording, OpenIGTLink, guidance rate, operator start).
        steering_config: `device.steering.SteeringConfig` (`app.runtime.build.steering_for_camera` matches its
            smoothing to the camera's noise).
        guidance_config: cue mapping.
        world, device_sim, operator: the simulated room (demo only).
        volume: the MRI, for live re-segmentation.
        evaluation: scores the navigation against the world's ground truth (`app.sim.evaluation.TruthScore`;
            demo only).
    """

    def __init__(
        self,
        *,
        state: SharedState,
        source: Any,
        link: Any | None,
        options: SessionOptions = SessionOptions(),
        steering_config: Any = None,
        guidance_config: GuidanceConfig | None = None,
        pipeline_config: Any = None,
        world: Any = None,
        device_sim: Any = None,
        operator: Any = None,
        volume: Any = None,
        evaluation: Any = None,
    ) -> None:
        from app.runtime.tracker import Tracker
        from device.steering import SteeringConfig
        from tracking.pipeline import PipelineConfig, PipelineContext
        from tracking.stereo import StereoRig

        self.state = state
        self.source = source
        self.link = link
        self.options = options
        self.steering_config = steering_config if steering_config is not None else SteeringConfig()
        self.guidance_config = guidance_config or GuidanceConfig()
        self._pipeline_base = pipeline_config or PipelineConfig(
            blobs=state.params().blobs, stereo=state.params().stereo
        )
        self.rig = StereoRig.from_calibration(state.calib)
        self.tracker = Tracker(PipelineContext(rig=self.rig, model=state.model, tool=state.tool))
        self.world = world
        self.device_sim = device_sim
        self.operator = operator
        self.volume = volume
        self.evaluation = evaluation
        self.failed = threading.Event()
        self.done = threading.Event()
        self.error: str | None = None
        self._slice_images: Any = None  # app.ui.viewer.SliceImages, shared by the viewers
        self._fem_for: Any = None  # the patient model whose FE model is built or being built
        self._threads: list[threading.Thread] = []
        self._t0: float | None = None
        self._stopped = False
        self.viewers: list[Any] = []
        self.servers: list[Any] = []
        self.recorder = None
        self.igtl = None
        self.token: str | None = None  # the control server's session token (set when the viewers start)
        self.guards: list[Any] = []
        # Who runs the case (app.ui.workflow.RunState); written by the tracking thread's request handler.
        self._run: str = "manual" if operator is None else "waiting"
        self._operator_thread_started = False
        self._operator_finished = False
        self._reset_requested = threading.Event()
        self._truth: Any = None  # the latest frame's ground truth (demo): Replay withdraws the needle by it
        self._start_depth_mm: float | None = None
        self._withdraw_deadline = 0.0
        # Metrics (tracking thread writes; summary reads under the lock).
        self._mlock = threading.Lock()
        self._frame_times: deque[float] = deque(maxlen=90)
        self._latencies_ms: list[float] = []
        self._frames = 0
        self._tool_seen = 0
        self._phases: list[str] = []
        self._operator_phases: list[str] = []
        self._sent_set = 0
        self._decisions_refused: dict[str, int] = {}
        # What each latency-critical thread's scheduling request got (`app.runtime.realtime`), and the simulated
        # room's (set by `build_demo`: its camera and device simulator stand in for hardware with its own clock).
        self.scheduling: list[Any] = []
        self.world_scheduling: list[Any] = []
        self._display_threads: list[threading.Thread] = []  # the viewers' publishers and the viser servers'

    # -- lifecycle ----------------------------------------------------------------------------------------
    @property
    def base_url(self) -> str | None:
        """The control server's address without the token."""
        if not self.servers:
            return None
        return f"http://{_display_host(self.options.server.host)}:{self.servers[0].get_port()}"

    @property
    def url(self) -> str | None:
        """The control page's address, with the session token (the only way in)."""
        from app.ui.security import url_with_token

        base = self.base_url
        return None if base is None else url_with_token(base, self.token)

    @property
    def observer_url(self) -> str | None:
        if len(self.servers) < 2:
            return None
        return f"http://{_display_host(self.options.server.observe_host)}:{self.servers[1].get_port()}"

    def elapsed(self) -> float:
        return 0.0 if self._t0 is None else time.monotonic() - self._t0

    def start(self) -> Session:
        self._t0 = time.monotonic()
        if self.options.recording.path is not None:
            from app.recording import Recorder, session_metadata

            # Self-contained: calibration, model and tool go into the file, so `breastnav replay` needs nothing else.
            self.recorder = Recorder(
                self.options.recording.path,
                metadata=session_metadata(
                    calib=self.state.calib,
                    model=self.state.model,
                    tool=self.state.tool,
                    kind="demo" if self.world is not None else "session",
                    params=self.state.params(),
                ),
            )
            self.state.sinks.append(self._record_sink)
        if self.options.igtl.port is not None:
            from app.runtime.igtl import IgtlStreamer

            self.igtl = IgtlStreamer(self.options.igtl.port, host=self.options.igtl.host)
        if self.link is not None:
            self.link.start()
        if not self.options.headless:
            self._start_viewers()
        self._spawn(self._tracking_loop, "tracking")
        self._promote_realtime()
        if self.operator is not None:
            # Headless, nobody can open a page: "page" means at once (an explicit "button" still waits for
            # start_operator() or a "start" request, for scripted tests).
            if self.options.operator_start == "now" or (
                self.options.headless and self.options.operator_start == "page"
            ):
                self._run = "running"
            self._spawn_operator()
        return self

    def _promote_realtime(self) -> None:
        """The tracking thread, the device link's reader and heartbeat and a live camera's capture thread in the
        real-time class (`ServerConfig.realtime_priority`); one warning if the OS refuses (why, how to grant)."""
        from app.runtime import realtime

        threads = [t for t in self._threads if t.name == "breastnav-tracking"]
        if self.link is not None:
            threads += list(getattr(self.link, "threads", ()))
        threads += list(getattr(self.source, "threads", ()))
        priority = self.options.server.realtime_priority
        self.scheduling = realtime.promote(threads, priority)
        if priority > DISPLAY_PRIORITY and all(p.policy == "SCHED_FIFO" for p in self.scheduling):
            # The display threads share Python's GIL with the tracking thread. At an ordinary priority, one that
            # holds it is preempted by any other program (a browser drawing in software) and the tracking thread
            # waits, off the CPU, until the OS runs it again (before a dropped frame: 35-49 ms). In the real-time
            # class below tracking they are never preempted by ordinary programs, and never run before tracking.
            self.scheduling += realtime.promote(self._display_threads, DISPLAY_PRIORITY)
        realtime.log_refusals([*self.scheduling, *self.world_scheduling])
        log.info(
            "scheduling: %s",
            ", ".join(
                f"{p.thread} {p.policy} {p.priority}" for p in [*self.scheduling, *self.world_scheduling]
            ),
        )

    def _spawn_operator(self) -> None:
        if not self._operator_thread_started:
            self._operator_thread_started = True
            self._spawn(self._operator_loop, "operator")

    def start_operator(self, operator: Any = None) -> None:
        """Start the scripted operator now (e.g. once a browser is watching); demo sessions only."""
        if self.world is None or self.device_sim is None:
            raise ValueError("start_operator: the scripted operator needs the simulated room (build_demo)")
        if self._run in ("running", "paused", "withdrawing"):
            raise ValueError("start_operator: the operator is already running")
        from app.sim.operator import ScriptedOperator

        if operator is not None or self.operator is None:
            self.operator = operator or ScriptedOperator()
        self._run = "running"
        self._spawn_operator()

    @property
    def run_state(self) -> str:
        """Who runs the case now (app.ui.workflow.RunState)."""
        return self._run

    def _spawn(self, fn, name: str) -> None:
        def guarded() -> None:
            if name != "tracking":
                # a thread inherits its creator's class: work the real-time tracking loop starts (an FE build,
                # a re-segmentation, Replay's withdrawal) runs at ordinary priority
                from app.runtime.realtime import ordinary

                ordinary(f"breastnav-{name}")
            try:
                fn()
            except Exception as exc:  # a dying worker must end the session visibly, not silently
                from app.runtime.sources import WorldProcessFailed

                if isinstance(exc, WorldProcessFailed):  # its message says why: no traceback of ours
                    log.error("%s thread stopped: %s", name, exc)
                else:
                    log.exception("%s thread failed", name)
                if self.error is None:  # the first failure is the cause; the others follow from it
                    self.error = f"{name} thread failed: {exc}"
                self.failed.set()
                self.state.stop_event.set()

        th = threading.Thread(target=guarded, name=f"breastnav-{name}", daemon=True)
        th.start()
        self._threads.append(th)

    def _start_viewers(self) -> None:
        from app.ui.security import Guard, new_token

        if self.options.server.host not in LOOPBACK_HOSTS:
            log.warning(
                "the control UI binds to %s: anyone who can reach it can steer", self.options.server.host
            )
        self.token = new_token()
        demo = self.device_sim is not None
        guard = Guard(host=self.options.server.host, token=self.token)
        guard.on_refusal = lambda r: self.state.log_event(
            "security", "refused", reason=r.reason, origin=r.origin
        )
        self._start_viewer(
            guard,
            self.options.server.host,
            self.options.server.port,
            "breastnav",
            controls=True,
            demo="operator" if self.operator is not None else ("manual" if demo else None),
            on_first_client=lambda: self.state.request("page-live", source="viewer"),
            max_fps=self.options.server.page_fps,
            software_fps=self.options.server.software_page_fps,
            software_pixel_ratio=self.options.server.software_pixel_ratio,
        )
        if self.options.server.observe_port is not None:
            oguard = Guard(host=self.options.server.observe_host, token=None)
            oguard.on_refusal = guard.on_refusal
            self._start_viewer(
                oguard,
                self.options.server.observe_host,
                self.options.server.observe_port,
                "breastnav observer",
                controls=False,
                title="breastnav (observer)",
                max_fps=self.options.server.observer_page_fps,
                software_fps=self.options.server.software_observer_page_fps,
                software_pixel_ratio=self.options.server.software_pixel_ratio,
            )

    def _start_viewer(self, guard: Any, host: str, port: int, label: str, **kwargs: Any) -> None:
        """One guarded viser server on host:port and the viewer publishing this session's state to it."""
        from app.ui.security import open_server
        from app.ui.viewer import SliceImages, Viewer

        if self._slice_images is None:  # one rendering of the MRI views for every server's viewer
            self._slice_images = SliceImages()
        before = {t.ident for t in threading.enumerate()}
        server = open_server(host=host, port=port, label=label, guard=guard)
        self.guards.append(guard)
        self.servers.append(server)
        viewer = Viewer(
            server,
            self.state,
            volume=self.volume,
            guidance=self.guidance_config,
            min_confidence=self.steering_config.min_confidence,
            slice_images=self._slice_images,
            **kwargs,
        )
        viewer.start()
        self.viewers.append(viewer)
        # The server's threads and the publisher yield the CPU to tracking (threads they start inherit it); a
        # thread of the navigation's own started meanwhile (all named "breastnav-...") keeps its priority.
        display = [
            t for t in threading.enumerate() if t.ident not in before and not t.name.startswith("breastnav-")
        ]
        lower_priority(display, self.options.server.display_nice)
        self._display_threads += display

    def check_viewers(self) -> None:
        """A viewer whose publisher died makes the session fail visibly (the UI would silently freeze)."""
        for v in self.viewers:
            if getattr(v, "failed", None) is not None and v.failed.is_set() and not self.failed.is_set():
                self.error = f"viewer failed: {getattr(v, 'error', '')}"
                self.failed.set()
                self.state.stop_event.set()

    def run_for(self, seconds: float) -> None:
        """Block for `seconds` (or until the session fails or the scripted procedure is done)."""
        end = time.monotonic() + seconds
        while not self.state.stop_event.is_set():
            left = end - time.monotonic()
            if left <= 0:
                break
            if self.done.wait(min(left, 0.1)):
                break
            self.check_viewers()

    def stop(self, timeout: float = 1.0) -> None:
        """Stop every thread: device told to hold, port closed, threads joined (within ~timeout)."""
        if self._stopped:
            return
        self._stopped = True
        self.state.stop_event.set()
        deadline = time.monotonic() + timeout
        for th in self._threads:
            th.join(max(0.05, deadline - time.monotonic()))
        if self.link is not None:
            try:
                self.link.stop(timeout=max(0.2, deadline - time.monotonic()))
            except Exception:
                log.exception("device link did not stop cleanly")
        for v in self.viewers:
            v.stop()
        for s in self.servers:
            with contextlib.redirect_stdout(sys.stderr):  # viser's "Server stopped" is not a result
                s.stop()
        if self.device_sim is not None:
            try:
                self.device_sim.stop()
            except RuntimeError as exc:  # its process has died: the session's error says so already
                log.warning("device simulator not stopped: %s", exc)
        try:
            self.source.close()
        except Exception:
            log.exception("frame source did not close cleanly")
        if self.igtl is not None:
            self.igtl.stop()
        if self.recorder is not None:
            self.recorder.close()

    # -- buttons (demo / scripted sessions) ---------------------------------------------------------------
    def press(self) -> None:
        if self.device_sim is None:
            raise ValueError("press: no simulated device in this session (the real button is on the device)")
        self.device_sim.press()

    def release(self) -> None:
        if self.device_sim is None:
            raise ValueError("release: no simulated device in this session")
        self.device_sim.release()

    # -- the tracking thread ------------------------------------------------------------------------------
    def _pipeline_config(self, params: Params) -> Any:
        return dataclasses.replace(
            self._pipeline_base,
            blobs=params.blobs,
            stereo=params.stereo,
            registration=params.registration,
            tps_smoothing=params.tps_smoothing,
        )

    def _tracking_loop(self) -> None:
        from device.steering import SteeringInput, SteeringState
        from device.steering import step as steering_step

        stop = self.state.stop_event
        sstate = SteeringState()
        gstate = GuidanceState()
        pstate = workflow.ProcedureState(run=self._run)  # type: ignore[arg-type]
        last_params: Params | None = None
        while not stop.is_set():
            if self.link is not None:
                self.link.feed()  # heartbeats go out only while this loop runs (a frozen loop holds the device)
            for action, kw in self.state.pop_requests():
                self._handle_request(action, kw)
            if self._reset_requested.is_set():  # Replay: a new case from the first step
                self._reset_requested.clear()
                sstate, gstate = SteeringState(), GuidanceState()
                pstate = workflow.ProcedureState(run=self._run)  # type: ignore[arg-type]
            frame = self.source.read(timeout=0.5)
            if frame is None:
                if getattr(self.source, "finished", False):
                    self.done.set()
                    break
                continue
            params = self.state.params()
            if params is not last_params:
                self.tracker.config = self._pipeline_config(params)
                last_params = params
                if params.registration in FE_MODES:
                    self._ensure_fem()
            context = self.tracker.context  # one model for the whole frame, even if a re-segmentation lands
            # a full-frame search due only by the schedule waits until this frame's SET is out (finish_search
            # below): new and returning markers join one frame later, off the capture -> SET path
            result = self.tracker.process_frame(frame, defer_search=True)
            lesion_name = self.state.selected_lesion()
            lesion = result.lesion(lesion_name)
            status = self.link.status() if self.link is not None else None
            # The needle pose is from the frame's capture instant: take the device angles from the same instant.
            at_capture = self.link.status_at(frame.t_capture) if self.link is not None else None
            angles = at_capture if at_capture is not None else status
            link_state = self.link.link_state if self.link is not None else "down"
            hello = self.link.hello if self.link is not None else None
            now = time.monotonic()
            surf = result.surface_camera_mm
            # Faces of the model this frame was warped with (a re-segmentation replaces the mesh).
            mesh = context.model.surface
            faces = mesh.faces if mesh is not None else None
            inp = SteeringInput(
                t_now=now,
                result_t_capture=frame.t_capture,
                T_camera_tool=result.tool.T_camera_tool if result.tool is not None else None,
                tool=self.state.tool,
                lesion_mm=lesion.estimate_mm if lesion is not None else None,
                confidence=result.confidence,
                device_az_deg=angles.az_deg if angles is not None else None,
                device_el_deg=angles.el_deg if angles is not None else None,
                button=bool(status.button) if status is not None else False,
                link_up=link_state == "up",
                enabled=params.steering_enabled,
                surface_vertices_mm=surf if (surf is not None and faces is not None) else None,
                surface_faces_or_normals=faces if surf is not None else None,
                device_fault=self.link.fault if self.link is not None else "",
                device_refusal=self.link.refusal if self.link is not None else "",
                device_cone_deg=status.cone if status is not None else None,
                device_gear=hello.gear if hello is not None else None,
                uncertain=result.uncertain_reason or ("tracking uncertain" if result.uncertain else ""),
            )
            sstate, decision = steering_step(sstate, inp, self.steering_config)
            latency_ms = None
            if self.link is not None:
                # The link forwards the decision (MOD on change and after a reconnect, DST at its rate, SET
                # through its own safety gate); the device shows "idle" while its button is released.
                held = status is not None and status.button
                forwarded = decision if held else dataclasses.replace(decision, phase="idle")
                if self.link.apply(forwarded, distance_hz=self.options.distance_rate_hz):
                    latency_ms = (time.monotonic() - frame.t_capture) * 1e3
                    self._sent_set += 1
                    self._record(
                        "/device/command",
                        time.monotonic(),
                        {"kind": "SET", "az_deg": decision.az_deg, "el_deg": decision.el_deg},
                    )
                elif not decision.send:
                    self._decisions_refused[decision.reason] = (
                        self._decisions_refused.get(decision.reason, 0) + 1
                    )
            self.tracker.finish_search()
            # Cues.
            breast_ok = (
                result.registration is not None and result.confidence >= self.steering_config.min_confidence
            )
            ginp = GuidanceInput(
                t=now,
                button=inp.button,
                phase=decision.phase,
                aligned=decision.aligned,
                distance_mm=decision.distance_mm if math.isfinite(decision.distance_mm) else None,
                tool_visible=result.tool is not None,
                breast_tracked=breast_ok,
                link_up=inp.link_up or self.link is None,
                device_ok=not inp.device_fault,
                tracking_certain=not result.uncertain or not breast_ok,  # one warning when both
            )
            gstate, cues = guidance_step(gstate, ginp, self.guidance_config)
            for cue in cues:
                self.state.add_cue(cue.kind, cue.text, cue.pitch_hz)
            truth = (frame.truth or {}).get("world")
            if truth is not None:
                self._truth = truth
            pstate = self._step_procedure(pstate, now, result, decision, inp, breast_ok, lesion, lesion_name)
            self._account(frame, result, decision, latency_ms, lesion)
            with self._mlock:
                times = list(self._frame_times)
            rate = (
                (len(times) - 1) / (times[-1] - times[0]) if len(times) > 2 and times[-1] > times[0] else 0.0
            )
            self.state.update(
                result=result,
                decision=decision,
                device=status,
                link_state=link_state,
                link_stats=self.link.stats() if self.link is not None else None,
                tracking_rate_hz=rate,
                latency_ms=latency_ms if latency_ms is not None else (now - frame.t_capture) * 1e3,
                frames=self._frames,
                dropped=int(getattr(self.source, "dropped", 0)),
                images=(frame.left, frame.right),
                extra={"lesion": lesion_name, "operator": self.operator.phase if self.operator else None},
                procedure=pstate,
            )
            self._record_frame(frame, result, decision, status)
            if self.igtl is not None:
                self.igtl.publish(result, t=frame.t_capture)

    def _account(self, frame, result, decision, latency_ms, lesion) -> None:
        with self._mlock:
            self._frames += 1
            self._frame_times.append(frame.t_capture)
            if latency_ms is not None:
                self._latencies_ms.append(latency_ms)
            if result.tool is not None:
                self._tool_seen += 1
            if not self._phases or self._phases[-1] != decision.phase:
                self._phases.append(decision.phase)
        truth = (frame.truth or {}).get("world")
        if truth is not None and self.evaluation is not None:
            self.evaluation.observe(result, truth, lesion)

    def _step_procedure(
        self, pstate, now, result, decision, inp, breast_ok, lesion, lesion_name
    ) -> workflow.ProcedureState:
        normal = along = None
        if lesion is not None and result.tool is not None:
            from app.ui.targeting import needle_miss

            along, miss = needle_miss(lesion.estimate_mm, result.tool.tip_mm, result.tool.axis)
            normal = float(np.linalg.norm(miss))
        distance = decision.distance_mm if math.isfinite(decision.distance_mm) else None
        was_done = pstate.done
        pstate = workflow.step(
            pstate,
            workflow.ProcedureInput(
                t=now,
                run=self._run,  # type: ignore[arg-type]
                has_target=bool(self.state.model.lesions),
                tool_visible=result.tool is not None,
                breast_tracked=breast_ok,
                link_up=inp.link_up or self.link is None,
                button=inp.button,
                phase=decision.phase,
                aligned=decision.aligned,
                distance_mm=distance,
                normal_mm=normal,
                along_mm=along,
                lesion=lesion_name,
                operator_done=self._operator_finished,
                reach_mm=self.guidance_config.reach_mm,
            ),
        )
        if pstate.t_start is not None and self._start_depth_mm is None and self._truth is not None:
            self._start_depth_mm = float(self._truth.depth_mm)  # where Replay brings the needle back to
        comp = pstate.completion
        if comp is not None and not was_done:
            self.state.log_event(
                "procedure",
                "complete",
                distance_mm=comp.distance_mm,
                normal_mm=comp.normal_mm,
                along_mm=comp.along_mm,
                duration_s=comp.duration_s,
            )
            if self.evaluation is not None:
                self.evaluation.mark_final()  # the next frame's ground truth is the final one (no-op if set)
            self.done.set()
        if comp is not None and comp.truth_mm is None and self.evaluation is not None:
            ev = self.evaluation.summary()
            if ev.get("final_error_at") == "operator stopped" and ev.get("final_error_mm") is not None:
                truth = {k: float(v) for k, v in ev["final_error_mm"].items()}
                pstate = dataclasses.replace(pstate, completion=dataclasses.replace(comp, truth_mm=truth))
        return pstate

    def _handle_request(self, action: str, kw: dict) -> None:
        demo = self.world is not None and self.device_sim is not None
        if action == "resegment":
            self._spawn(lambda: self._resegment(kw.get("threshold")), "resegment")
        elif action in ("start", "pause", "resume", "replay", "page-live") and self.operator is None:
            if action == "replay" and demo:
                self._begin_withdraw()
            elif action != "page-live":
                self.state.add_cue(
                    "info", "No scripted operator in this session: hold the guide's button yourself"
                )
        elif action == "start":
            proc = self.state.snapshot().procedure
            if self._operator_finished or (proc is not None and proc.done):
                self._begin_withdraw()  # Start after the end of a case: the same as Replay
            elif self._run in ("waiting", "paused"):
                self._run = "running"
        elif action == "page-live":
            if (
                self.options.operator_start == "page"
                and self._run == "waiting"
                and not self._operator_finished
            ):
                self._run = "running"
        elif action == "pause":
            if self._run == "running":
                self._run = "paused"
        elif action == "resume":
            if self._run == "paused":
                self._run = "running"
        elif action == "replay":
            if demo:
                self._begin_withdraw()
        elif action == "button":
            if not demo:
                log.warning("button request ignored: no simulated device (the real button is on the device)")
            elif self.operator is not None:
                self.state.add_cue(
                    "info", "The scripted operator holds the button in this demo (--no-operator)"
                )
            else:
                (self.device_sim.press if kw.get("held") else self.device_sim.release)()
        elif action == "reset_device":
            if self.link is None:
                self.state.add_cue("info", "No device link in this session")
            elif self.link.reset_fault():
                self.state.log_event("device", "reset requested", fault=self.link.fault)
                self.state.add_cue("info", "Device reset sent: it faults again at once if the cause remains")
            else:
                self.state.add_cue("warning", "Device reset not sent (link down or read-only device)")
        elif action == "needle_speed":
            speed = float(kw.get("mm_s", 0.0))
            if demo and self.operator is None and math.isfinite(speed):
                self.world.set_insertion_speed(speed)
        else:
            log.warning("unknown request %r ignored", action)

    def _begin_withdraw(self) -> None:
        """Replay: release the button and pull the needle back to where the case started, then start again."""
        if self.world is None or self.device_sim is None or self._run == "withdrawing":
            return
        self.device_sim.release()
        self._withdraw_deadline = time.monotonic() + 30.0
        self._run = "withdrawing"
        if self.operator is None:
            self._spawn(self._withdraw_loop, "withdraw")

    def _withdraw_step(self) -> bool:
        """One step of Replay's withdrawal (speed set on the world); True once the needle is back."""
        truth = self._truth
        back = (
            truth is None
            or self._start_depth_mm is None
            or float(truth.depth_mm) <= self._start_depth_mm + 0.5
            or time.monotonic() > self._withdraw_deadline
        )
        self.world.set_insertion_speed(0.0 if back else -20.0)
        return back

    def _restart_case(self) -> None:
        from app.sim.operator import OperatorConfig, ScriptedOperator

        if self.operator is not None:
            self.operator = ScriptedOperator(getattr(self.operator, "config", OperatorConfig()))
        if self.evaluation is not None:
            self.evaluation = type(self.evaluation)()
        self._operator_finished = False
        self.done.clear()
        self._run = "running" if self.operator is not None else "manual"
        self._reset_requested.set()
        self.state.log_event("procedure", "replay")

    def _withdraw_loop(self) -> None:
        """Replay without a scripted operator: withdraw, then a new case (the user holds the button again)."""
        stop = self.state.stop_event
        while not stop.wait(1 / 30):
            if self._withdraw_step():
                self._restart_case()
                return

    def _resegment(self, threshold: float | None) -> None:
        if self.volume is None:
            self.state.add_cue(
                "info", "Re-segmentation needs the MRI volume, which this session does not have"
            )
            return
        from mri.segment import SegmentationConfig, segment_volume

        config = SegmentationConfig() if threshold is None else SegmentationConfig(marker_threshold=threshold)
        model, report = segment_volume(self.volume, config)
        if len(model.markers_mm) != len(self.state.model.markers_mm):
            self.state.add_cue(
                "warning",
                f"Re-segmentation found {len(model.markers_mm)} markers, expected "
                f"{len(self.state.model.markers_mm)}; model kept",
            )
            return
        # Keep marker identities: number the new markers like the old ones (nearest neighbour, one to one), so
        # labels, recordings and the display stay comparable across a re-segmentation.
        old = self.state.model.markers_mm
        d = np.linalg.norm(old[:, None, :] - model.markers_mm[None, :, :], axis=2)
        order = np.argmin(d, axis=1)
        reset = False
        if len(set(order.tolist())) == len(order) and float(d[np.arange(len(order)), order].max()) < 5.0:
            radii = None if model.marker_radii_mm is None else np.asarray(model.marker_radii_mm)[order]
            model = dataclasses.replace(model, markers_mm=model.markers_mm[order], marker_radii_mm=radii)
        else:
            reset = True  # different markers: labelling starts from scratch
        self.state.replace_model(model)
        # the FE model belongs to the old mesh: TPS until the new one is built
        self.tracker.replace_context(
            dataclasses.replace(self.tracker.context, model=model, fem=None), reset=reset
        )
        self.state.log_event("session", "resegmented", markers=len(model.markers_mm), threshold=threshold)
        if self.state.params().registration in FE_MODES:
            self._ensure_fem()

    def _ensure_fem(self) -> None:
        """Build the FE registration model of the current patient model in the background (a one-off cost of
        seconds to a minute); frames use TPS, and say so, until it is in. Once per model."""
        model = self.tracker.context.model
        if self.tracker.context.fem is not None or self._fem_for is model:
            return
        self._fem_for = model
        if getattr(model, "tetmesh", None) is None:
            self.state.add_cue(
                "warning",
                "The patient model has no tetrahedral mesh: FE registration uses TPS (segment again)",
            )
            return
        self.state.add_cue(
            "info", "Building the finite-element model (about a minute); TPS until it is ready"
        )

        def build() -> None:
            from tracking.fem import fem_model_for

            t0 = time.monotonic()
            try:
                fem = fem_model_for(model)
            except (ValueError, ArithmeticError, np.linalg.LinAlgError) as exc:  # the case goes on with TPS
                log.warning("FE model not built: %s", exc)
                self.state.add_cue("warning", f"FE model could not be built ({exc}): TPS is used")
                return
            context = self.tracker.context
            if context.model is not model:  # re-segmented meanwhile: that model gets its own
                return
            self.tracker.replace_context(dataclasses.replace(context, fem=fem))
            self.state.add_cue("info", "Finite-element model ready: FE registration is live")
            self.state.log_event("session", "fem-ready", seconds=round(time.monotonic() - t0, 1))

        self._spawn(build, "fem")

    # -- the scripted operator (demo) ---------------------------------------------------------------------
    def _operator_loop(self) -> None:
        """The scripted operator on its own clock: it waits (Start / first page), pauses, and after Replay's
        withdrawal runs a new case."""
        stop = self.state.stop_event
        pressed = False
        clock = 0.0
        last = time.monotonic()
        while not stop.wait(1 / 30):
            now = time.monotonic()
            dt, last = now - last, now
            run = self._run
            if run == "withdrawing":
                if pressed:
                    self.device_sim.release()
                    pressed = False
                if self._withdraw_step():
                    clock = 0.0
                    self._restart_case()
                continue
            if run != "running" or self._operator_finished:
                if run == "paused":
                    self.world.set_insertion_speed(0.0)
                continue
            clock += dt
            action = self.operator.act(clock, self.state.snapshot(), now)
            if action.button != pressed:
                (self.device_sim.press if action.button else self.device_sim.release)()
                pressed = action.button
                self.state.log_event("operator", "button", held=pressed)
            self.world.set_insertion_speed(action.speed_mm_s)
            if not self._operator_phases or self._operator_phases[-1] != action.phase:
                self._operator_phases.append(action.phase)
                self.state.log_event("operator", "phase", phase=action.phase)
            if action.phase in ("holding", "done"):
                if self.evaluation is not None:
                    self.evaluation.mark_final()  # the next frame's ground truth gives the final error
            if action.phase == "done":
                self._operator_finished = True
                self.done.set()

    # -- recording --------------------------------------------------------------------------------------
    def _record(self, topic: str, t: float, payload: dict) -> None:
        if self.recorder is not None:
            self.recorder.write(topic, t, payload)

    def _record_sink(self, kind: str, item: Any) -> None:
        from app.recording.payloads import dataclass_payload

        self._record("/cues" if kind == "cue" else "/gui/events", item.t, dataclass_payload(item))

    def _record_frame(self, frame, result, decision, status) -> None:
        if self.recorder is None:
            return
        from app.recording.payloads import dataclass_payload, frame_result_payload

        if self.options.recording.frames:
            self.recorder.write_image("/frames/left", frame.t_capture, frame.left)
            self.recorder.write_image("/frames/right", frame.t_capture, frame.right)
        self.recorder.write("/tracking/result", frame.t_capture, frame_result_payload(result))
        self.recorder.write("/steering/decision", frame.t_capture, dataclass_payload(decision))
        if status is not None:
            self.recorder.write("/device/status", status.t_rx, dataclass_payload(status))
        truth = (frame.truth or {}).get("world")
        if truth is not None:
            self.recorder.write("/truth", frame.t_capture, truth.to_json())

    # -- summary ----------------------------------------------------------------------------------------
    def summary(self) -> dict:
        """The headless-run summary (see the README): rates, latency, labelling, device, cues, phases, errors."""
        from app.runtime.realtime import table

        with self._mlock:
            frames = self._frames
            lat = np.array(self._latencies_ms)
            phases = list(self._phases)
        elapsed = self.elapsed()
        stats = self.link.stats() if self.link is not None else None
        device = None
        if stats is not None:
            device = dataclasses.asdict(stats) if dataclasses.is_dataclass(stats) else dict(stats)
            device["link_state"] = self.link.link_state
            device["set_sent"] = self._sent_set
            device["refused"] = dict(self._decisions_refused)
        out = {
            "duration_s": elapsed,
            "frames": frames,
            "dropped_frames": int(getattr(self.source, "dropped", 0)),
            "tracking_rate_hz": frames / elapsed if elapsed > 0 else 0.0,
            "latency_ms": summary_stats(lat),
            "tool_visible_fraction": self._tool_seen / frames if frames else None,
            "device": device,
            "cues": [
                {"t": c.t - (self._t0 or 0.0), "kind": c.kind, "text": c.text} for c in self.state.all_cues()
            ],
            "events": [
                {"t": e.t - (self._t0 or 0.0), "source": e.source, "kind": e.kind, "detail": e.detail}
                for e in self.state.events_since(0)
            ],
            "phases": phases,
            "operator_phases": list(self._operator_phases),
            "error": self.error,
            # where the simulated room ran: its own child process (`build_demo(world_process=True)`) or this
            # one; None without a simulated room
            "world_process": None if self.world is None else getattr(self.source, "pid", None) is not None,
            # the scheduling class each latency-critical thread got (`ServerConfig.realtime_priority`), and the
            # simulated room's threads (demo only: they stand in for the camera's and the guide's own clocks)
            "scheduling": table(self.scheduling),
            "world_scheduling": table(self.world_scheduling) if self.world is not None else None,
        }
        # Only a simulated room has ground truth (the paper's EM sensors): these stay None elsewhere.
        out.update(
            self.evaluation.summary()
            if self.evaluation is not None
            else {
                "labelling_correct_fraction": None,
                "lesion_estimate_error_mm": None,
                "final_error_mm": None,
            }
        )
        return out


def lower_priority(threads: list[threading.Thread], niceness: int) -> int:
    """Lower the CPU priority of `threads` (of this process) by the nice increment `niceness`; returns how many
    were changed. Linux only (elsewhere a thread has no priority of its own: 0). A process may lower its own
    threads' priority without privilege; raising it back needs privilege, so this is one-way.

    Why: the pages' feeders (publishers, viser's event loop) share the CPU with the tracking thread; when the
    cores are busy (a browser drawing WebGL in software, other programs), every millisecond the scheduler gives
    them is one the tracking thread waits in the run queue. At a lower priority they run in its idle time.
    """
    if niceness <= 0 or not sys.platform.startswith("linux"):
        return 0
    changed = 0
    for t in threads:
        tid = t.native_id
        if tid is None or not t.is_alive():
            continue
        try:
            os.setpriority(os.PRIO_PROCESS, tid, min(19, os.getpriority(os.PRIO_PROCESS, tid) + niceness))
            changed += 1
        except OSError as exc:  # a thread that just ended; or a sandbox that forbids it: priority stays
            log.debug("could not lower the priority of thread %s: %s", t.name, exc)
    return changed


def _display_host(host: str) -> str:
    return "127.0.0.1" if host in ("0.0.0.0", "") else ("[::1]" if host == "::" else host)
