"""Headless sessions: the whole closed loop on the phantom (real pipeline, real pty to the device firmware).

One scripted procedure is run once per module and several tests read its summary; the safety tests run
their own short sessions.
"""

from __future__ import annotations

import json
import math
import subprocess
import sys
import threading
import time
from pathlib import Path

import numpy as np
import pytest

from app.runtime.build import build_demo
from app.runtime.session import SessionOptions
from tests.support import wait_until

pytestmark = pytest.mark.slow


@pytest.fixture(scope="module")
def procedure():
    """A full scripted procedure: approach, press, align, insert, stop, release."""
    session = build_demo(seed=1, options=SessionOptions(headless=True))
    session.start()
    try:
        session.run_for(45.0)
    finally:
        t0 = time.monotonic()
        session.stop()
        stop_s = time.monotonic() - t0
    return session, session.summary(), stop_s


def test_procedure_completes_with_all_phases(procedure):
    session, s, _ = procedure
    assert s["error"] is None
    assert session.done.is_set(), s["operator_phases"]
    assert s["operator_phases"][:4] == ["approach", "aiming", "inserting", "holding"]
    assert "positioning" in s["phases"] and "insertion" in s["phases"]


def test_tracking_runs_and_labels_correctly(procedure):
    _, s, _ = procedure
    # Speed is the bench's business (`breastnav bench --only e2e`); here: the loop ran and kept labelling.
    assert s["frames"] > 100 and s["tracking_rate_hz"] > 0
    assert s["labelling_correct_fraction"] >= 0.95
    assert s["tool_visible_fraction"] >= 0.95


def test_final_targeting_error_against_ground_truth(procedure):
    _, s, _ = procedure
    fe = s["final_error_mm"]
    assert s["final_error_at"] == "operator stopped"
    assert math.isfinite(fe["norm"]) and fe["norm"] < 5.0, fe
    assert fe["normal"] <= fe["norm"] + 1e-9


def test_cues_follow_the_procedure(procedure):
    _, s, _ = procedure
    kinds = [c["kind"] for c in s["cues"]]
    assert "aligned" in kinds and "beep" in kinds and "target_reached" in kinds
    assert kinds.index("aligned") < kinds.index("beep") < kinds.index("target_reached")
    beeps = [c["t"] for c in s["cues"] if c["kind"] == "beep"]
    gaps = [b - a for a, b in zip(beeps, beeps[1:], strict=False)]
    assert gaps and gaps[-1] < gaps[0]  # beeps quicken towards the lesion


def test_commands_only_while_the_button_is_held(procedure):
    session, s, _ = procedure
    dev = s["device"]
    assert dev["set_sent"] > 20
    # Before the operator pressed the button, every decision was refused for that reason.
    assert any("button" in reason for reason in dev["refused"]), dev["refused"]
    assert dev["checksum_errors"] == 0


def test_latency_is_measured(procedure):
    _, s, _ = procedure
    lat = s["latency_ms"]
    assert lat["n"] > 20 and 0 < lat["median"] <= lat["p99"]


def test_stop_is_clean_and_quick(procedure):
    session, _, stop_s = procedure
    # Design: threads joined within 1 s; 3 s leaves room for a machine busy with other work.
    assert stop_s < 3.0, f"session.stop() took {stop_s:.2f} s (join budget 1 s, bound 3 s)"
    assert not any(th.is_alive() for th in session._threads), [
        th.name for th in session._threads if th.is_alive()
    ]


class _FreezableCamera:
    """The camera cable pulled: the wrapped source stops delivering frames while `frozen` is set."""

    def __init__(self, source) -> None:
        self.source = source
        self.frozen = threading.Event()
        self.frozen_reads = 0  # reads answered with nothing since the freeze

    def read(self, timeout: float = 1.0):
        frame = self.source.read(timeout)
        if self.frozen.is_set():
            time.sleep(min(timeout, 0.05))
            self.frozen_reads += 1
            return None
        return frame

    def close(self) -> None:
        self.source.close()


def test_stale_tracking_never_moves_the_motors():
    """Freeze the camera while the button is held: no SET goes out and the needle stays where it is."""
    session = build_demo(seed=2, options=SessionOptions(headless=True), operator=False)
    session.source = camera = _FreezableCamera(session.source)
    session.start()
    try:
        session.run_for(2.0)
        session.press()
        deadline = time.monotonic() + 60.0  # a busy machine may take a while to lock on and steer
        while session._sent_set == 0 and time.monotonic() < deadline and session.error is None:
            session.run_for(0.2)
        assert session._sent_set > 0, f"steering never went live (error: {session.error})"
        camera.frozen.set()
        # A frame already in the pipeline may still steer (it is fresh); wait until the loop has asked the
        # frozen camera twice, i.e. every frame captured before the freeze is done, and the motors settled.
        reads = camera.frozen_reads
        deadline = time.monotonic() + 30.0
        while camera.frozen_reads < reads + 2 and time.monotonic() < deadline:
            time.sleep(0.05)
        assert camera.frozen_reads >= reads + 2, "the tracking loop stopped reading the camera"
        time.sleep(0.3)
        angles = session.device_sim.true_angles()
        sent = session._sent_set
        time.sleep(1.0)
        assert session._sent_set == sent, f"{session._sent_set - sent} SET(s) sent with the camera frozen"
        after = session.device_sim.true_angles()
        assert abs(after[0] - angles[0]) < 0.5 and abs(after[1] - angles[1]) < 0.5, (angles, after)
    finally:
        session.stop()


def test_headless_demo_cli_writes_the_summary(tmp_path: Path):
    out = tmp_path / "summary.json"
    proc = subprocess.run(
        [
            sys.executable,
            "-m",
            "app",
            "demo",
            "--headless",
            "--duration",
            "6",
            "--summary",
            str(out),
            "--seed",
            "3",
        ],
        capture_output=True,
        text=True,
        timeout=120,
    )
    assert proc.returncode == 0, proc.stderr
    s = json.loads(out.read_text())
    for key in (
        "frames",
        "tracking_rate_hz",
        "latency_ms",
        "labelling_correct_fraction",
        "device",
        "cues",
        "phases",
        "final_error_mm",
    ):
        assert key in s
    assert s["frames"] > 0  # the loop ran; its rate is the bench's business (`breastnav bench --only e2e`)
    # the default (build.WORLD_PROCESS): the simulated room in this process
    assert s["world_process"] is False


def test_sigterm_shuts_down_cleanly_and_promptly(tmp_path: Path):
    out = tmp_path / "summary.json"
    proc = subprocess.Popen(
        [sys.executable, "-m", "app", "-v", "demo", "--headless", "--duration", "120", "--summary", str(out)],
        stderr=subprocess.PIPE,
        text=True,
    )
    running = threading.Event()
    lines: list[str] = []

    def watch():
        for line in proc.stderr:
            lines.append(line)
            # -v logs the operator's phases: aiming means the loop has been tracking for a while (a fixed sleep
            # was too short on a busy machine: SIGTERM landed during segmentation, before the handler)
            if "phase" in line and "aiming" in line:
                running.set()

    threading.Thread(target=watch, daemon=True).start()
    try:
        assert running.wait(180), "no 'phase aiming' within 180 s:\n" + "".join(lines[-20:])
        t0 = time.monotonic()
        proc.terminate()
        proc.wait(timeout=30)
        elapsed = time.monotonic() - t0
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait()
    assert proc.returncode == 0, "".join(lines[-20:])
    # Design: threads joined within 1 s; the bound adds interpreter exit and room for a busy machine.
    assert elapsed < 5.0, f"SIGTERM to exit took {elapsed:.2f} s (bound 5 s)"
    assert json.loads(out.read_text())["frames"] > 0


def test_resegment_from_the_ui_replaces_the_model_and_keeps_marker_numbers():
    """The GUI's Re-segment button: the session re-runs the MRI segmentation with the new threshold on its
    own thread; the new model keeps the old marker numbering, so tracking carries on."""
    session = build_demo(seed=4, options=SessionOptions(headless=True), operator=False)
    old = session.state.model.markers_mm.copy()
    session.start()
    try:
        session.run_for(1.0)
        from mri.segment import SegmentationConfig, segment_volume

        assert session.volume is not None  # the phantom MRI the demo segmented
        _, report = segment_volume(session.volume, SegmentationConfig(surface=False))
        threshold = float(report.thresholds["marker"]) + 50.0  # a user nudging the Otsu threshold up
        session.state.request("resegment", source="test", threshold=threshold)
        deadline = time.monotonic() + 30
        done = []
        while time.monotonic() < deadline and not done:
            done = [e for e in session.state.events_since(0) if e.kind == "resegmented"]
            time.sleep(0.1)
        assert done, [e.kind for e in session.state.events_since(0)]
        assert done[0].detail["threshold"] == threshold
        new = session.state.model.markers_mm
        assert new.shape == old.shape and np.linalg.norm(new - old, axis=1).max() < 0.5
        frames = session.state.snapshot().frames
        session.run_for(1.0)
        assert session.state.snapshot().frames > frames and session.error is None
    finally:
        session.stop()


def test_the_operator_waits_for_start_pauses_and_replays():
    """Start / Pause / Replay as the bedside page's buttons send them (state requests)."""
    session = build_demo(seed=1, options=SessionOptions(headless=True, operator_start="button"))
    session.start()
    state = session.state
    try:
        wait_until(
            lambda: (state.snapshot().procedure or type("P", (), {"step": ""})).step == "align", 30, "align"
        )
        session.run_for(1.0)
        assert session.run_state == "waiting" and session._operator_phases == []
        assert session._sent_set == 0  # nobody pressed the button
        assert state.snapshot().procedure.note == "Ready: press Start to begin"
        state.request("start", source="test")
        wait_until(lambda: "inserting" in session._operator_phases, 60, "the operator to insert")
        state.request("pause", source="test")
        wait_until(lambda: session.run_state == "paused", 10, "pause")
        session.run_for(0.3)
        depth = session._truth.depth_mm
        session.run_for(1.0)
        assert abs(session._truth.depth_mm - depth) < 0.5  # held where it was (tremor aside)
        assert state.snapshot().procedure.note.startswith("Paused")
        state.request("resume", source="test")
        assert session.done.wait(60), session._operator_phases
        wait_until(lambda: state.snapshot().procedure.completion is not None, 10, "the completion")
        comp = state.snapshot().procedure.completion
        assert comp.duration_s > 3.0 and state.snapshot().procedure.step == "done"
        wait_until(
            lambda: state.snapshot().procedure.completion.truth_mm is not None, 10, "the truth on the card"
        )
        first = session.summary()["final_error_mm"]
        assert state.snapshot().procedure.completion.truth_mm["norm"] == pytest.approx(first["norm"])
        start_depth = session._start_depth_mm
        state.request("replay", source="test")
        wait_until(lambda: session.run_state == "withdrawing", 10, "the withdrawal")
        wait_until(lambda: session.run_state == "running", 30, "the needle back at the start")
        assert session._truth.depth_mm < start_depth + 1.5
        wait_until(lambda: state.snapshot().procedure.completion is None, 10, "a new case")
        assert not session.done.is_set()
        assert session.done.wait(90), "the replayed case did not finish"
        wait_until(lambda: state.snapshot().procedure.completion is not None, 10, "the second completion")
        assert [e.kind for e in state.events_since(0) if e.source == "procedure"] == [
            "complete",
            "replay",
            "complete",
        ]
    finally:
        session.stop()
    assert session.error is None


def test_without_the_operator_the_gui_holds_the_button_and_pushes_the_needle():
    session = build_demo(seed=2, options=SessionOptions(headless=True), operator=False)
    session.start()
    state = session.state
    try:
        wait_until(lambda: session._truth is not None, 30, "the first frame")
        assert session.run_state == "manual"
        state.request("button", source="test", held=True)
        wait_until(
            lambda: session.link.status() is not None and session.link.status().button, 10, "the button"
        )
        depth = session._truth.depth_mm
        state.request("needle_speed", source="test", mm_s=4.0)
        wait_until(lambda: session._truth.depth_mm > depth + 2.0, 10, "the needle to advance")
        state.request("needle_speed", source="test", mm_s=0.0)
        state.request("button", source="test", held=False)
        wait_until(lambda: not session.link.status().button, 10, "the release")
        assert state.snapshot().procedure.t_start is not None  # the case started with the first press
    finally:
        session.stop()
    assert session.error is None


def test_a_device_fault_stops_steering_is_announced_and_cleared_by_reset():
    """A blocked motor: the device faults, the host sends no SET and says why (status line and speech); after
    the repair the GUI's Reset clears the fault and steering resumes."""
    session = build_demo(seed=2, options=SessionOptions(headless=True), operator=False)
    session.device_sim.inject_fault("stall", motor=0)  # before the first move: the first SET drives into it
    session.start()
    state = session.state
    try:
        wait_until(lambda: session._truth is not None, 30, "the first frame")
        state.request("button", source="test", held=True)
        wait_until(lambda: session.link.fault != "", 60, "the device to report the fault")
        wait_until(
            lambda: (d := state.snapshot().decision) is not None and d.reason == "device-fault",
            10,
            "steering to refuse",
        )
        decision = state.snapshot().decision
        assert not decision.send and "fault" in decision.message, decision.message
        sent = session._sent_set
        time.sleep(1.0)
        assert session._sent_set == sent, "SET sent to a faulted device"
        wait_until(
            lambda: any(c.text.startswith("Device fault") for c in state.all_cues()), 10, "the spoken warning"
        )
        session.device_sim.repair(0)
        state.request("reset_device", source="test")
        wait_until(lambda: session.link.fault == "", 10, "the fault to clear")
        wait_until(lambda: session._sent_set > sent, 60, "steering to resume")
        assert any(e.kind == "reset requested" for e in state.events_since(0))
        # The frame's cues are announced after its SET is written (and after a deferred full-frame search).
        wait_until(
            lambda: any(c.text == "Device fault cleared" for c in state.all_cues()), 10, "the all-clear cue"
        )
    finally:
        session.stop()
    assert session.error is None


def test_fem_registration_is_built_in_the_background_and_goes_live():
    session = build_demo(seed=3, options=SessionOptions(headless=True), operator=False, registration="fem")
    assert session.tracker.context.fem is None
    session.start()
    try:
        wait_until(lambda: session.tracker.context.fem is not None, 240, "the FE model")
        wait_until(
            lambda: (
                (r := session.state.snapshot().result) is not None
                and r.registration is not None
                and r.registration.mode == "fem"
                and not r.registration.fell_back
            ),
            30,
            "an FE-registered frame",
        )
        texts = [c.text for c in session.state.all_cues()]
        assert any("finite-element model" in t for t in texts) and any(
            "FE model ready" in t or "Finite-element model ready" in t for t in texts
        ), texts
    finally:
        session.stop()
    assert session.error is None


@pytest.mark.skipif(not sys.platform.startswith("linux"), reason="per-thread priority is Linux's")
def test_the_threads_that_feed_the_pages_run_at_a_lower_priority_than_tracking():
    import os

    from app.runtime.config import ServerConfig

    session = build_demo(
        seed=2,
        options=SessionOptions(server=ServerConfig(port=0, observe_port=0, display_nice=7)),
        operator=False,
    )
    base = os.getpriority(os.PRIO_PROCESS, threading.get_native_id())
    session.start()
    try:
        wait_until(lambda: session.summary()["frames"] >= 3, 60.0, "tracking frames")

        def nice(t: threading.Thread) -> int:
            return os.getpriority(os.PRIO_PROCESS, t.native_id)

        by_name = {t.name: t for t in threading.enumerate()}
        publishers = [v._thread for v in session.viewers]
        assert len(publishers) == 2 and all(nice(t) == min(19, base + 7) for t in publishers)
        # the navigation's own threads keep the process's priority
        for name in ("breastnav-tracking", "breastnav-link-reader", "breastnav-link-heartbeat"):
            assert name in by_name and nice(by_name[name]) == base, name
        # the servers' own threads (viser's event loop, unnamed) were lowered too
        lowered = [t for t in threading.enumerate() if t not in publishers and nice(t) == min(19, base + 7)]
        assert lowered, [t.name for t in threading.enumerate()]
    finally:
        session.stop()
