"""app/runtime/sources.py: folder pairs on written images, simulated camera determinism / pacing / drops, and
cv2.VideoCapture on real video files (side-by-side and two streams) written with cv2.VideoWriter."""

from __future__ import annotations

import os
import time

import cv2
import numpy as np
import pytest

from app.runtime.sources import (
    FolderSource,
    FrameSource,
    LatestFrameSource,
    SimulatedSource,
    StereoFrame,
    VideoCaptureSource,
)
from tracking.blobs import detect_blobs
from tracking.calibration import simulated_calibration
from tracking.sim.camera import RenderConfig, SimScene, marker_scene

CALIB = simulated_calibration(width=640, height=360)
CENTRES, RADII = marker_scene(6, rng=np.random.default_rng(0))


def scene_fn(t: float, index: int) -> SimScene:
    moved = CENTRES + np.array([10.0 * t, 0.0, 0.0])
    return SimScene(centres_mm=moved, radii_mm=RADII, truth={"t": t, "index": index})


# ------------------------------------------------------------------------------------------------ folder


def test_folder_source_reads_pairs_in_suffix_order(tmp_path):
    for k in (2, 0, 1):
        left = np.full((40, 60), 10 * k, np.uint8)
        right = np.full((40, 60, 3), 10 * k + 5, np.uint8)  # colour on disk: delivered as grayscale
        cv2.imwrite(str(tmp_path / f"left_{k:03d}.png"), left)
        cv2.imwrite(str(tmp_path / f"right_{k:03d}.png"), right)
    cv2.imwrite(str(tmp_path / "left_999.png"), np.zeros((40, 60), np.uint8))  # no partner: ignored
    src = FolderSource(tmp_path)
    assert isinstance(src, FrameSource) and len(src) == 3
    frames = [src.read() for _ in range(3)]
    assert src.read() is None
    assert [f.index for f in frames] == [0, 1, 2]
    assert [int(f.left[0, 0]) for f in frames] == [0, 10, 20]
    assert [int(f.right[0, 0]) for f in frames] == [5, 15, 25]
    assert all(f.left.ndim == 2 and f.right.dtype == np.uint8 for f in frames)
    assert frames[0].t_capture <= frames[1].t_capture <= time.monotonic()
    assert frames[1].truth["suffix"] == "_001"


def test_folder_source_loops_and_closes(tmp_path):
    for k in range(2):
        cv2.imwrite(str(tmp_path / f"left{k}.png"), np.full((8, 8), k, np.uint8))
        cv2.imwrite(str(tmp_path / f"right{k}.png"), np.full((8, 8), k, np.uint8))
    src = FolderSource(tmp_path, loop=True)
    frames = [src.read() for _ in range(5)]
    assert [int(f.left[0, 0]) for f in frames] == [0, 1, 0, 1, 0]
    assert [f.index for f in frames] == [0, 1, 2, 3, 4]  # the stream index keeps counting
    src.close()
    assert src.read() is None


def test_folder_source_size_mismatch_named(tmp_path):
    cv2.imwrite(str(tmp_path / "left1.png"), np.zeros((8, 8), np.uint8))
    cv2.imwrite(str(tmp_path / "right1.png"), np.zeros((9, 8), np.uint8))
    with pytest.raises(ValueError, match=r"right1.png: expected the size of left1.png"):
        FolderSource(tmp_path).read()


def test_folder_source_paces_to_fps(tmp_path):
    for k in range(3):
        cv2.imwrite(str(tmp_path / f"left{k}.png"), np.zeros((8, 8), np.uint8))
        cv2.imwrite(str(tmp_path / f"right{k}.png"), np.zeros((8, 8), np.uint8))
    src = FolderSource(tmp_path, fps=5.0)
    a = src.read()
    assert src.read(timeout=0.01) is None  # the next frame is 0.2 s away
    b = src.read(timeout=1.0)
    assert b.index == 1 and b.t_capture - a.t_capture >= 0.19


# ------------------------------------------------------------------------------------------------ simulated


def test_simulated_source_is_deterministic_per_seed():
    a = SimulatedSource(CALIB, scene_fn, fps=30, seed=3, realtime=False, render=RenderConfig(hot_pixels=5))
    b = SimulatedSource(CALIB, scene_fn, fps=30, seed=3, realtime=False, render=RenderConfig(hot_pixels=5))
    c = SimulatedSource(CALIB, scene_fn, fps=30, seed=4, realtime=False, render=RenderConfig(hot_pixels=5))
    fa, fb, fc = ([s.read() for _ in range(3)] for s in (a, b, c))
    for x, y, z in zip(fa, fb, fc, strict=True):
        np.testing.assert_array_equal(x.left, y.left)
        np.testing.assert_array_equal(x.right, y.right)
        assert not np.array_equal(x.left, z.left)
    assert [f.index for f in fa] == [0, 1, 2]
    # a frame is a function of (seed, index) alone, whatever was read before
    np.testing.assert_array_equal(a.render_frame(1).left, fa[1].left)


def test_simulated_frames_carry_truth_and_show_the_scene():
    src = SimulatedSource(CALIB, scene_fn, fps=10, realtime=False, max_frames=2)
    f0, f1 = src.read(), src.read()
    assert src.read() is None
    assert isinstance(f0, StereoFrame) and f0.left.shape == (360, 640)
    assert f1.truth["t"] == pytest.approx(0.1) and f1.truth["index"] == 1
    np.testing.assert_allclose(f1.truth["centres_mm"], CENTRES + [1.0, 0, 0])
    assert len(detect_blobs(f0.left)) == 6 and len(detect_blobs(f0.right)) == 6


def test_simulated_source_paces_and_times_out():
    src = SimulatedSource(CALIB, scene_fn, fps=4.0, realtime=True)
    f0 = src.read()
    assert f0.index == 0
    assert src.read(timeout=0.01) is None  # frame 1 is due 0.25 s after frame 0
    f1 = src.read(timeout=1.0)
    assert f1.index == 1
    assert f1.t_capture - f0.t_capture == pytest.approx(0.25, abs=1e-9)  # nominal exposure times
    assert time.monotonic() >= f1.t_capture
    assert src.dropped == 0
    src.close()
    assert src.read() is None


def test_simulated_frames_are_delivered_a_readout_after_their_exposure():
    """The camera model: frame k is exposed at t_0 + k / fps (its t_capture) and never delivered before
    t_capture + readout_s (nor before it is rendered)."""
    src = SimulatedSource(CALIB, scene_fn, fps=20.0, readout_s=0.004, realtime=True)
    frames = []
    for _ in range(6):
        f = src.read(timeout=1.0)
        frames.append((f, time.monotonic()))
    t0 = frames[0][0].t_capture
    for f, delivered in frames:
        assert f.t_capture == pytest.approx(t0 + f.index / 20.0, abs=1e-9)
        assert delivered >= f.t_capture + 0.004
    src.close()
    with pytest.raises(ValueError, match="readout_s: expected 0 <= s < one frame period"):
        SimulatedSource(CALIB, scene_fn, fps=100.0, readout_s=0.02)


def test_simulated_source_drops_frames_when_the_consumer_is_late():
    src = SimulatedSource(CALIB, scene_fn, fps=100.0, realtime=True)
    f0 = src.read()
    time.sleep(0.2)  # ~20 frame periods late
    f1 = src.read()
    assert f1.index >= 15
    assert src.dropped == src.late_drops == f1.index - f0.index - 1
    assert f1.t_capture == pytest.approx(f0.t_capture + f1.index / 100.0, abs=1e-9)


def test_simulated_camera_drops_are_deterministic_and_counted():
    def run(seed):
        src = SimulatedSource(CALIB, scene_fn, fps=30, seed=seed, realtime=False, frame_drop_probability=0.4)
        idx = [src.read().index for _ in range(30)]
        return idx, src

    idx, src = run(1)
    assert idx == run(1)[0] and idx != run(2)[0]
    gaps = int(np.sum(np.diff([-1] + idx) - 1))
    assert gaps == src.camera_drops == src.dropped > 0
    assert idx == sorted(set(idx))


@pytest.mark.parametrize(
    "kwargs, match",
    [
        ({"fps": 0.0}, "fps: expected a number > 0"),
        ({"frame_drop_probability": 1.0}, "frame_drop_probability: expected 0 <= p < 1"),
        ({"max_frames": -1}, "max_frames: expected >= 0"),
    ],
)
def test_simulated_source_rules(kwargs, match):
    with pytest.raises(ValueError, match=match):
        SimulatedSource(CALIB, scene_fn, **kwargs)


def test_scene_fn_must_return_a_sim_scene():
    src = SimulatedSource(CALIB, lambda t, i: {"centres_mm": []}, realtime=False)
    with pytest.raises(ValueError, match="scene_fn: expected a SimScene, got dict"):
        src.read()


# ------------------------------------------------------------------------------------------------ video


def _write_video(path, frames_bgr, fps=30.0):
    h, w = frames_bgr[0].shape[:2]
    writer = cv2.VideoWriter(str(path), cv2.VideoWriter_fourcc(*"FFV1"), fps, (w, h), True)
    assert writer.isOpened()
    for f in frames_bgr:
        writer.write(f)
    writer.release()


def _sbs_frames(n=4):
    sim = SimulatedSource(CALIB, scene_fn, fps=30, realtime=False)
    out = []
    for _ in range(n):
        f = sim.read()
        out.append(cv2.cvtColor(np.hstack([f.left, f.right]), cv2.COLOR_GRAY2BGR))
    return out, sim


def test_video_capture_side_by_side_file(tmp_path):
    frames, sim = _sbs_frames(4)
    path = tmp_path / "stereo_sbs.avi"
    _write_video(path, frames)
    src = VideoCaptureSource(str(path), layout="side-by-side")
    got = []
    while (f := src.read()) is not None:
        got.append(f)
    src.close()
    assert [f.index for f in got] == [0, 1, 2, 3]
    for f, k in zip(got, range(4), strict=True):
        ref = sim.render_frame(k)
        assert f.left.shape == f.right.shape == (360, 640) and f.left.dtype == np.uint8
        assert np.abs(f.left.astype(int) - ref.left).max() <= 2  # lossless codec, gray<->BGR rounding only
        assert np.abs(f.right.astype(int) - ref.right).max() <= 2
    assert got[0].t_capture <= got[-1].t_capture <= time.monotonic()
    assert src.read() is None  # closed


def test_video_capture_two_streams(tmp_path):
    frames, _ = _sbs_frames(3)
    lefts = [f[:, :640].copy() for f in frames]
    rights = [f[:, 640:].copy() for f in frames]
    _write_video(tmp_path / "left.avi", lefts)
    _write_video(tmp_path / "right.avi", rights)
    src = VideoCaptureSource(
        str(tmp_path / "left.avi"), layout="two", device_right=str(tmp_path / "right.avi")
    )
    f = src.read()
    assert np.abs(f.left.astype(int) - cv2.cvtColor(lefts[0], cv2.COLOR_BGR2GRAY)).max() <= 1
    assert np.abs(f.right.astype(int) - cv2.cvtColor(rights[0], cv2.COLOR_BGR2GRAY)).max() <= 1
    assert sum(1 for _ in iter(src.read, None)) == 2
    src.close()


def test_folder_with_a_video_pair(tmp_path):
    frames, _ = _sbs_frames(3)
    _write_video(tmp_path / "left.avi", [f[:, :640].copy() for f in frames])
    _write_video(tmp_path / "right.avi", [f[:, 640:].copy() for f in frames])
    src = FolderSource(tmp_path)
    got = list(iter(src.read, None))
    assert [f.index for f in got] == [0, 1, 2] and got[0].left.shape == (360, 640)
    assert np.abs(got[2].right.astype(int) - cv2.cvtColor(frames[2][:, 640:], cv2.COLOR_BGR2GRAY)).max() <= 1
    src.close()
    (tmp_path / "right.avi").unlink()
    with pytest.raises(ValueError, match="expected image pairs named left"):
        FolderSource(tmp_path)


def test_video_capture_errors(tmp_path):
    with pytest.raises(ValueError, match="cannot open"):
        VideoCaptureSource(str(tmp_path / "missing.avi"))
    with pytest.raises(ValueError, match="device_right: expected the right camera's device"):
        VideoCaptureSource(0, layout="two")
    with pytest.raises(ValueError, match="layout: expected 'side-by-side' or 'two'"):
        VideoCaptureSource(0, layout="stacked")  # type: ignore[arg-type]


class _PacedCamera:
    """A camera delivering frames at `fps` from a video file (VideoCapture reads a file as fast as asked)."""

    def __init__(self, source, fps: float) -> None:
        self.source, self.period, self.next_t = source, 1.0 / fps, time.monotonic()

    @property
    def finished(self) -> bool:
        return self.source.finished

    def read(self, timeout: float = 1.0):
        self.next_t += self.period
        time.sleep(max(0.0, self.next_t - time.monotonic()))
        return self.source.read(timeout)

    def close(self) -> None:
        self.source.close()


def test_latest_frame_source_drops_stale_frames_for_a_slow_consumer(tmp_path):
    frames, _ = _sbs_frames(24)
    path = tmp_path / "stereo_sbs.avi"
    _write_video(path, frames)
    camera = _PacedCamera(VideoCaptureSource(str(path), layout="side-by-side"), fps=100.0)
    src = LatestFrameSource(camera)
    got = []
    while (f := src.read(timeout=2.0)) is not None:
        got.append(f.index)
        time.sleep(0.05)  # tracking takes 5 camera periods
    src.close()
    assert src.finished and camera.finished
    assert got == sorted(got) and len(set(got)) == len(got)  # in order, never twice
    assert len(got) < 24 and src.dropped == 24 - len(got)  # the stale ones were dropped, and counted
    assert max(b - a for a, b in zip(got, got[1:], strict=False)) > 1


def test_folder_source_says_when_it_is_finished(tmp_path):
    for k in range(2):
        cv2.imwrite(str(tmp_path / f"left{k}.png"), np.zeros((8, 8), np.uint8))
        cv2.imwrite(str(tmp_path / f"right{k}.png"), np.zeros((8, 8), np.uint8))
    src = FolderSource(tmp_path)
    assert not src.finished
    assert src.read() is not None and src.read() is not None
    assert src.finished and src.read() is None


@pytest.mark.skipif(not os.path.exists("/proc/thread-self/schedstat"), reason="Linux schedstat")
def test_the_observers_bench_loop_clock_puts_cpu_work_and_waits_where_they_belong():
    """`app.bench.observers.LoopClock` (the bench's view of the tracking loop): an iteration that computes for
    three frame periods is on the CPU (not off it) and drops frames; one that waits on a lock is off the CPU."""
    import threading

    from app.bench.observers import LoopClock

    clock = LoopClock(SimulatedSource(CALIB, scene_fn, fps=20.0, realtime=True))
    t0 = time.monotonic()
    assert clock.read() is not None
    end = time.monotonic() + 0.15  # three periods of work
    while time.monotonic() < end:
        sum(range(1000))
    assert clock.read() is not None
    threading.Event().wait(0.02)  # waiting, not running: the GIL or a lock in the loop's place
    assert clock.read() is not None
    report = clock.report(t0, time.monotonic())
    busy, waiting = clock.iterations
    assert busy[1] >= 145.0 and busy[4] >= 2  # wall ms, frames dropped after it
    assert busy[2] + busy[3] >= 0.9 * busy[1]  # on a CPU, or runnable and waiting for one
    assert waiting[4] == 0 and waiting[1] - waiting[2] - waiting[3] >= 15.0  # off the CPU
    assert report["iterations"] == 2 and report["before_a_drop"]["iterations"] == 1
    assert report["before_a_drop"]["mean_ms"]["wall"] == pytest.approx(busy[1])
