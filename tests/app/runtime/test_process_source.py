"""app/runtime/sources.py ProcessSource: a realtime simulated camera in a child process, its frames through shared
memory. The same frames as in this process, the same timing model, the newest frame for a late reader, remote
calls, and failure that stays visible: a child that fails or dies makes read raise, never an orphan process."""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import textwrap
import time
from pathlib import Path

import numpy as np
import pytest

from app.runtime.sources import ProcessSource, SimulatedSource
from tests.support import wait_until
from tracking.calibration import simulated_calibration
from tracking.sim.camera import SimScene, marker_scene

W, H = 320, 240
FPS = 30.0


def _scene(t: float, index: int) -> SimScene:
    centres, radii = marker_scene(5, rng=np.random.default_rng(0))
    return SimScene(
        centres_mm=centres + np.array([20.0 * t, 0.0, 0.0]), radii_mm=radii, truth={"index": index}
    )


class _Thing:
    """An object the tests reach in the child."""

    answer = 42

    def add(self, a: float, b: float) -> float:
        return a + b

    def fail(self) -> None:
        raise ValueError("thing: asked to fail")

    def die(self) -> None:
        os._exit(7)  # the child crashes hard (no clean-up, no error text)

    def pid(self) -> int:
        return os.getpid()


def _source(**kw) -> SimulatedSource:
    return SimulatedSource(simulated_calibration(width=W, height=H), _scene, fps=FPS, seed=3, **kw)


def camera_factory(max_frames=None, frame_drop_probability=0.0):
    src = _source(max_frames=max_frames, frame_drop_probability=frame_drop_probability)
    return src, {"thing": _Thing()}, {"fps": src.fps, "readout_s": src.readout_s}


def broken_factory():
    raise ValueError("world: the phantom could not be built")


def _processes_named(pid: int) -> bool:
    return Path(f"/proc/{pid}").exists() and "zombie" not in _state(pid)


def _state(pid: int) -> str:
    try:
        return Path(f"/proc/{pid}/status").read_text().split("State:")[1].split("\n")[0].lower()
    except (OSError, IndexError):
        return "gone"


@pytest.fixture
def camera():
    src = ProcessSource(camera_factory, (), width=W, height=H)
    yield src
    src.close()


def test_frames_are_those_of_the_camera_in_this_process_with_their_truth_and_timing(camera):
    t_first_read = time.monotonic()
    frames = [camera.read(timeout=2.0) for _ in range(6)]
    assert all(f is not None for f in frames)
    here = _source(realtime=False)
    for f in frames:
        ref = here.render_frame(f.index)
        assert np.array_equal(f.left, ref.left) and np.array_equal(f.right, ref.right)
        assert f.truth["index"] == f.index and np.allclose(f.truth["centres_mm"], ref.truth["centres_mm"])
        assert f.left.base is None and f.right.base is None  # copies: the ring's slot is reused
    # frame k is exposed at t0 + k / fps, t0 being the first read
    t0 = frames[0].t_capture - frames[0].index / FPS
    assert abs(t0 - t_first_read) < 0.05
    for f in frames:
        assert f.t_capture == pytest.approx(t0 + f.index / FPS, abs=1e-6)
    assert [f.index for f in frames] == sorted({f.index for f in frames})
    assert camera.fps == FPS and camera.readout_s == pytest.approx(0.001)


def test_frames_are_never_delivered_before_their_readout(camera):
    for _ in range(5):
        f = camera.read(timeout=2.0)
        assert time.monotonic() >= f.t_capture + camera.readout_s


def test_a_late_reader_gets_the_newest_frame_and_the_skipped_ones_are_counted(camera):
    first = camera.read(timeout=2.0)
    time.sleep(0.35)  # ~10 frame periods
    newest = camera.read(timeout=2.0)
    assert newest.index - first.index >= 8
    assert time.monotonic() - newest.t_capture < 2.0 / FPS + 0.05  # the newest, not the next in line
    assert camera.dropped >= newest.index - first.index - 1 - camera.camera_drops
    assert camera.late_drops >= 7


def test_remote_objects_read_call_and_raise(camera):
    thing = camera.remote("thing")
    assert thing.answer == 42
    assert thing.add(2, 3) == 5
    assert thing.pid() == camera.pid != os.getpid()
    with pytest.raises(ValueError, match="asked to fail"):
        thing.fail()


def test_the_end_of_the_stream_is_the_end():
    src = ProcessSource(camera_factory, (4,), width=W, height=H)
    try:
        got = []
        while (f := src.read(timeout=2.0)) is not None:
            got.append(f.index)
        assert got and got[-1] <= 3 and src.finished
    finally:
        src.close()


def test_a_world_that_cannot_be_built_fails_with_its_reason():
    with pytest.raises(RuntimeError, match="the phantom could not be built"):
        ProcessSource(broken_factory, (), width=W, height=H)


def test_a_child_that_dies_makes_read_fail_with_its_exit_code_and_leaves_no_process(camera):
    camera.read(timeout=2.0)
    pid = camera.pid
    with pytest.raises(RuntimeError, match="simulated world's process failed"):
        camera.remote("thing").die()
    with pytest.raises(RuntimeError, match="exit code 7"):
        for _ in range(100):
            camera.read(timeout=0.1)
    camera.close()
    assert not _processes_named(pid)


def test_close_stops_the_child_and_frees_the_shared_memory():
    src = ProcessSource(camera_factory, (), width=W, height=H)
    src.read(timeout=2.0)
    pid, name = src.pid, src._shm.name
    assert Path(f"/dev/shm/{name}").exists()
    t0 = time.monotonic()
    src.close()
    src.close()  # idempotent
    assert time.monotonic() - t0 < 3.0
    assert not _processes_named(pid)
    assert not Path(f"/dev/shm/{name}").exists()
    assert src.read() is None


def test_ctrl_c_is_the_parents_to_handle(camera):
    camera.read(timeout=2.0)
    os.kill(camera.pid, signal.SIGINT)  # what the terminal sends the whole process group
    time.sleep(0.3)
    assert camera.read(timeout=2.0) is not None  # the child goes on until the parent stops it


def test_the_child_never_outlives_its_parent(tmp_path):
    """The parent killed outright (no close, no atexit): the child sees its socket close and ends."""
    script = textwrap.dedent(
        """
        import os, sys
        from app.runtime.sources import ProcessSource
        from tests.app.runtime.test_process_source import camera_factory, W, H
        src = ProcessSource(camera_factory, (), width=W, height=H)
        src.read(timeout=2.0)
        print(src.pid, flush=True)
        os.kill(os.getpid(), 9)
        """
    )
    root = Path(__file__).resolve().parents[3]
    out = subprocess.run(
        [sys.executable, "-c", script], cwd=root, capture_output=True, text=True, timeout=120
    )
    pid = int(out.stdout.split()[0])
    wait_until(lambda: not _processes_named(pid), 10.0, f"child {pid} to end with its parent")


# ------------------------------------------------------------------------------------------------ the demo


@pytest.mark.slow
@pytest.mark.parametrize("world_process", [True, False])
def test_the_demo_tracks_the_world_with_its_truth_run_either_way(world_process):
    from app.runtime.build import build_demo
    from app.runtime.session import SessionOptions
    from app.runtime.sources import RemoteObject
    from app.sim.truth import WorldTruth

    session = build_demo(
        seed=2, options=SessionOptions(headless=True), operator=False, world_process=world_process
    )
    assert isinstance(session.world, RemoteObject) == world_process
    assert isinstance(session.source, ProcessSource) == world_process
    session.start()
    try:
        session.run_for(4.0)
        session.world.set_insertion_speed(0.0)  # the operator's hand, reached wherever the world runs
        angles = session.device_sim.true_angles()
        assert len(angles) == 2 and all(np.isfinite(angles))
    finally:
        session.stop()
    s = session.summary()
    assert s["error"] is None and s["frames"] > 20
    assert isinstance(session._truth, WorldTruth)  # the ground truth came with the frames
    assert s["labelling_correct_fraction"] is not None and s["labelling_correct_fraction"] > 0.9


@pytest.mark.slow
def test_the_session_fails_visibly_when_the_worlds_process_dies():
    from app.runtime.build import build_demo
    from app.runtime.session import SessionOptions

    session = build_demo(seed=1, options=SessionOptions(headless=True), operator=False, world_process=True)
    session.start()
    try:
        wait_until(lambda: session._frames > 5, 30.0, "frames from the world's process")
        pid = session.source.pid
        os.kill(pid, signal.SIGKILL)
        wait_until(session.failed.is_set, 10.0, "the session to fail")
        assert "simulated world's process failed" in session.error and "exit code -9" in session.error
    finally:
        session.stop()
    assert not _processes_named(pid)
    assert not any(th.is_alive() for th in session._threads)


def _children(pid: int) -> list[int]:
    """Live processes whose parent is `pid`."""
    out = []
    for stat in Path("/proc").glob("[0-9]*/stat"):
        try:
            fields = stat.read_text().rsplit(")", 1)[1].split()
        except OSError:
            continue
        if int(fields[1]) == pid and fields[0] != "Z":
            out.append(int(stat.parent.name))
    return out


def test_the_demo_command_leaves_where_the_world_runs_to_build_demo_unless_told():
    import argparse

    from app.commands import demo
    from app.runtime import build

    parser = argparse.ArgumentParser()
    demo.add_arguments(parser)
    assert parser.parse_args([]).world_process is None  # build_demo decides: WORLD_PROCESS
    assert parser.parse_args(["--world-process"]).world_process is True
    assert parser.parse_args(["--no-world-process"]).world_process is False
    assert build.world_in_child(None) is build.WORLD_PROCESS is False
    assert build.world_in_child(True) is True and build.world_in_child(False) is False


@pytest.mark.slow
def test_the_demo_command_fails_in_one_line_when_the_worlds_process_dies(tmp_path):
    """`breastnav demo --headless --world-process`: kill the world's child mid-run; the command exits 1 with
    one line naming the cause (no traceback) and leaves no process behind."""
    proc = subprocess.Popen(
        [sys.executable, "-m", "app", "-v", "demo", "--headless", "--world-process", "--duration", "120"],
        stdout=subprocess.DEVNULL,
        stderr=subprocess.PIPE,
        text=True,
    )
    lines: list[str] = []
    try:
        child = None
        deadline = time.monotonic() + 180
        while proc.poll() is None and time.monotonic() < deadline:
            line = proc.stderr.readline()
            lines.append(line)
            if "phase" in line and "aiming" in line:  # tracking for a while: the world is up
                (child,) = [p for p in _children(proc.pid) if "app.runtime.sources" in _cmdline(p)]
                break
        assert child is not None, "no 'phase aiming' within 180 s:\n" + "".join(lines[-20:])
        os.kill(child, signal.SIGKILL)
        _, rest = proc.communicate(timeout=60)
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait()
    errors = [ln for ln in rest.splitlines() if ln.startswith("breastnav: error:")]
    assert proc.returncode == 1, rest[-2000:]
    assert len(errors) == 1 and "simulated world's process failed" in errors[0], rest[-2000:]
    assert "exit code -9" in errors[0]
    assert "Traceback" not in rest
    assert not _processes_named(child) and not _children(proc.pid)


def _cmdline(pid: int) -> str:
    try:
        return Path(f"/proc/{pid}/cmdline").read_bytes().replace(b"\0", b" ").decode()
    except OSError:
        return ""
