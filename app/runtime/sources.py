"""Stereo frame sources: one interface over the simulated IR camera, image-pair folders and live devices.

Every source delivers `StereoFrame`s (grayscale uint8 left/right images, capture time in `time.monotonic()`
seconds, a frame index) through `read(timeout)` and is released with `close()`. `read` returns None at the end of
the stream or when no frame arrives within `timeout`.

- `SimulatedSource`: renders a scene function's spheres through a `StereoCalibration` (tracking.sim.camera).
  Frame k is rendered from `scene_fn(k / fps, k)` with a generator seeded by (seed, k), so a frame's content
  depends only on the seed and its index. In real time it paces itself to `fps` (30, 60 and 90 Hz are the rates of
  common IR stereo cameras; any rate works) with the camera's exposure-to-delivery time `readout_s`, and, like a
  camera whose consumer is slow, skips the frames it is late for (counted in `dropped`); `frame_drop_probability`
  simulates frames the camera itself loses.
- `FolderSource`: `left*`/`right*` image pairs matched by suffix, in name order (or a left/right video pair).
- `VideoCaptureSource`: `cv2.VideoCapture` (a device index or a video file): one side-by-side stream (the
  StereoPi layout, left half = left camera) or two streams.
- `ProcessSource`: a realtime source (the simulated camera and the world it films) run in a child process, its
  frames delivered through a shared-memory ring: the camera stands outside the navigation process, as a real
  one does, instead of competing with the tracking loop for the interpreter.
"""

from __future__ import annotations

import contextlib
import math
import multiprocessing.connection
import os
import pickle
import signal
import socket
import subprocess
import sys
import threading
import time
import traceback
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Literal, Protocol, runtime_checkable

import cv2
import numpy as np

from tracking.calibration import StereoCalibration, find_image_pairs
from tracking.sim.camera import RenderConfig, SimScene, render_stereo

_DEFAULT_RENDER = RenderConfig()

__all__ = [
    "FolderSource",
    "FrameSource",
    "ProcessSource",
    "SimScene",
    "SimulatedSource",
    "StereoFrame",
    "VideoCaptureSource",
]


@dataclass(frozen=True)
class StereoFrame:
    """One stereo pair.

    Attributes:
        left, right: (H, W) uint8 grayscale images.
        t_capture: capture time, `time.monotonic()` seconds.
        index: frame number in the source's stream (gaps where frames were dropped).
        truth: simulator ground truth (the scene's `truth` dict plus "centres_mm", "radii_mm", "visible", "t_s"),
            None for real cameras.
    """

    left: np.ndarray
    right: np.ndarray
    t_capture: float
    index: int
    truth: dict | None = None


@runtime_checkable
class FrameSource(Protocol):
    def read(self, timeout: float = 1.0) -> StereoFrame | None: ...

    def close(self) -> None: ...


def _gray(image: np.ndarray) -> np.ndarray:
    if image.ndim == 2:
        return image if image.dtype == np.uint8 else cv2.convertScaleAbs(image)
    if image.ndim == 3 and image.shape[2] == 1:
        return image[:, :, 0]
    if image.ndim == 3 and image.shape[2] == 4:
        return cv2.cvtColor(image, cv2.COLOR_BGRA2GRAY)
    return cv2.cvtColor(image, cv2.COLOR_BGR2GRAY)


class SimulatedSource:
    """Simulated IR stereo camera (see module docstring).

    The camera model (real time): frame k is exposed at t_k = t_start + k / fps (its `t_capture`) and delivered at
    t_k + readout_s, the camera's readout (default 1 ms: a global-shutter sensor on a fast interface). So that it
    can be delivered then, the source renders it shortly before: the render starts when it is expected to end at
    t_k + readout_s (a running estimate of the render time), shows the scene at world time t_k, and takes the
    device's motor angles as they are at that moment (a render time, ~1-2 ms, before t_k). A frame is never
    delivered before it is rendered: a render slower than expected delivers it late, and the delay counts in every
    latency measured from `t_capture`.

    Args:
        calib: the simulated rig.
        scene_fn: (t seconds since start, frame index) -> SimScene.
        fps: frame rate, Hz (e.g. 30, 60 or 90).
        readout_s: exposure-to-delivery time of a frame, s (real time only).
        seed: seed of the per-frame noise and nuisances.
        render: appearance and nuisances (ignored when `renderer` is given).
        renderer: (scene, rng) -> (left, right): who takes the pictures, e.g. `SimWorld.render_scene` (the
            world's appearance model and centroid jitter); default `render_stereo` with `render`.
        realtime: pace to fps and skip frames the consumer is late for; False = one frame per read, no waiting.
        frame_drop_probability: chance that the camera loses a frame (the index skips it), 0..1.
        max_frames: stop (read returns None) after this many frame indices; None = endless.
    """

    def __init__(
        self,
        calib: StereoCalibration,
        scene_fn: Callable[[float, int], SimScene],
        *,
        fps: float = 30.0,
        readout_s: float = 0.001,
        seed: int = 0,
        render: RenderConfig = _DEFAULT_RENDER,
        renderer: Callable[[SimScene, np.random.Generator], tuple[np.ndarray, np.ndarray]] | None = None,
        realtime: bool = True,
        frame_drop_probability: float = 0.0,
        max_frames: int | None = None,
    ) -> None:
        if not (isinstance(fps, (int, float)) and math.isfinite(fps) and fps > 0):
            raise ValueError(f"fps: expected a number > 0, got {fps!r}")
        period = 1.0 / fps
        if not (isinstance(readout_s, (int, float)) and math.isfinite(readout_s) and 0 <= readout_s < period):
            raise ValueError(
                f"readout_s: expected 0 <= s < one frame period ({period:g} s), got {readout_s!r}"
            )
        if not 0.0 <= frame_drop_probability < 1.0:
            raise ValueError(f"frame_drop_probability: expected 0 <= p < 1, got {frame_drop_probability!r}")
        if max_frames is not None and max_frames < 0:
            raise ValueError(f"max_frames: expected >= 0 or None, got {max_frames!r}")
        self.calib = calib
        self.scene_fn = scene_fn
        self.fps = float(fps)
        self.readout_s = float(readout_s)
        self.seed = int(seed)
        self.render = render
        self.renderer = renderer
        self.realtime = bool(realtime)
        self.frame_drop_probability = float(frame_drop_probability)
        self.max_frames = max_frames
        self.dropped = 0  # frames skipped: consumer late (realtime) + simulated camera drops
        self.late_drops = 0
        self.camera_drops = 0
        self.frames_delivered = 0
        self._next = 0
        self._t0: float | None = None
        self._render_s = 0.002  # running estimate of a render's duration (fast attack, slow decay)
        # Where the frame is handed over before it reaches its consumer (a ProcessSource's child: the shared
        # ring), the render starts this much earlier, and read returns as soon as the frame is rendered: the
        # consumer waits for t_capture + readout_s itself (`hand_over`).
        self.hand_over_s: float | None = None
        self._closed = threading.Event()

    @property
    def finished(self) -> bool:
        """True once `max_frames` frame indices have gone by (read returns None from then on)."""
        return self.max_frames is not None and self._next >= self.max_frames

    def start_at(self, t0: float) -> None:
        """Real time: frame 0 is exposed at monotonic time `t0` (default: the first `read`)."""
        self._t0 = float(t0)

    def _camera_drops_frame(self, index: int) -> bool:
        if self.frame_drop_probability <= 0:
            return False
        rng = np.random.default_rng([self.seed, index, 0xD50])
        return bool(rng.random() < self.frame_drop_probability)

    def render_frame(self, index: int, *, t_capture: float | None = None) -> StereoFrame:
        """Frame `index` of this source's stream (deterministic per seed and index, no pacing)."""
        t_s = index / self.fps
        scene = self.scene_fn(t_s, index)
        if not isinstance(scene, SimScene):
            raise ValueError(f"scene_fn: expected a SimScene, got {type(scene).__name__}")
        rng = np.random.default_rng([self.seed, index])
        if self.renderer is not None:
            left, right = self.renderer(scene, rng)
        else:
            left, right = render_stereo(
                self.calib,
                scene.centres_mm,
                scene.radii_mm,
                rng=rng,
                config=self.render,
                visible=scene.visible,
            )
        truth = {
            "t_s": t_s,
            "centres_mm": scene.centres_mm,
            "radii_mm": scene.radii_mm,
            "visible": scene.visible,
        }
        truth.update(scene.truth)
        if t_capture is None:
            t_capture = (self._t0 if self._t0 is not None else time.monotonic()) + t_s
        return StereoFrame(left=left, right=right, t_capture=float(t_capture), index=index, truth=truth)

    def read(self, timeout: float = 1.0) -> StereoFrame | None:
        """The next frame; None when closed, past max_frames, or (realtime) its time is more than timeout away."""
        if self._closed.is_set():
            return None
        now = time.monotonic()
        if self._t0 is None:
            self._t0 = now
        index = self._next
        if self.realtime:
            due = math.floor((now - self._t0) * self.fps + 1e-9)
            if due > index:
                # The consumer is late: the camera has produced (and overwritten) the frames in between.
                self.late_drops += due - index
                self.dropped += due - index
                index = due
        while self._camera_drops_frame(index):
            self.camera_drops += 1
            self.dropped += 1
            index += 1
        if self.max_frames is not None and index >= self.max_frames:
            self._next = index
            return None
        t_frame = self._t0 + index / self.fps
        if self.realtime:
            wait = t_frame - time.monotonic()
            if wait > timeout:
                self._closed.wait(max(timeout, 0.0))
                return None
            # start the render so that it ends at t_frame + readout_s
            start = t_frame + self.readout_s - self._render_s - (self.hand_over_s or 0.0) - time.monotonic()
            if start > 0 and self._closed.wait(start):
                return None
        self._next = index + 1
        self.frames_delivered += 1
        if not self.realtime:
            return self.render_frame(index, t_capture=time.monotonic())
        t_render = time.monotonic()
        frame = self.render_frame(index, t_capture=t_frame)
        took = time.monotonic() - t_render
        self._render_s = min(max(took, 0.95 * self._render_s), 0.5 / self.fps)
        if self.hand_over_s is not None:
            return frame
        rest = t_frame + self.readout_s - time.monotonic()
        if rest > 0 and self._closed.wait(rest):
            return None
        return frame

    def close(self) -> None:
        self._closed.set()


VIDEO_SUFFIXES = (".avi", ".mp4", ".mkv", ".mov", ".m4v", ".webm")


class FolderSource:
    """Image pairs `left<S>.*` / `right<S>.*` of a folder, in suffix order, as grayscale frames; or, in a
    folder without image pairs, the video pair `left.<ext>` / `right.<ext>` (e.g. left.avi, right.avi).

    Args:
        folder: the folder.
        fps: pace reads to this rate (Hz); None = as fast as read.
        loop: start again after the last pair (image pairs only).
    Raises:
        ValueError: neither image pairs nor a video pair in the folder.
    """

    def __init__(self, folder: str | Path, *, fps: float | None = None, loop: bool = False) -> None:
        if fps is not None and not (math.isfinite(fps) and fps > 0):
            raise ValueError(f"fps: expected a number > 0 or None, got {fps!r}")
        self.folder = Path(folder)
        self._video: VideoCaptureSource | None = None
        try:
            self.pairs = find_image_pairs(self.folder)
        except ValueError:
            videos = self._video_pair(self.folder)
            if videos is None:
                raise
            self.pairs = []
            self._video = VideoCaptureSource(str(videos[0]), layout="two", device_right=str(videos[1]))
        self.fps = fps
        self.loop = loop
        self._i = 0
        self._n = 0
        self._t_last: float | None = None
        self._closed = threading.Event()

    @staticmethod
    def _video_pair(folder: Path) -> tuple[Path, Path] | None:
        if not folder.is_dir():
            return None
        for ext in VIDEO_SUFFIXES:
            left, right = folder / f"left{ext}", folder / f"right{ext}"
            if left.is_file() and right.is_file():
                return left, right
        return None

    def __len__(self) -> int:
        return len(self.pairs)

    def _pace(self, timeout: float) -> bool:
        if self.fps is not None and self._t_last is not None:
            wait = self._t_last + 1.0 / self.fps - time.monotonic()
            if wait > timeout:
                # not due within `timeout`: wait it out (a caller polling read() in a loop, possibly in the
                # real-time class, must block, not spin)
                self._closed.wait(max(timeout, 0.0))
                return False
            if wait > 0 and self._closed.wait(wait):
                return False
        return True

    def read(self, timeout: float = 1.0) -> StereoFrame | None:
        if self._closed.is_set():
            return None
        if self._video is not None:
            if not self._pace(timeout):
                return None
            frame = self._video.read(timeout)
            if frame is not None:
                self._t_last = frame.t_capture
            return frame
        if self._i >= len(self.pairs):
            if not self.loop:
                return None
            self._i = 0
        if not self._pace(timeout):
            return None
        suffix, lp, rp = self.pairs[self._i]
        t = time.monotonic()
        left = cv2.imread(str(lp), cv2.IMREAD_GRAYSCALE)
        right = cv2.imread(str(rp), cv2.IMREAD_GRAYSCALE)
        if left is None or right is None:
            raise ValueError(f"{lp if left is None else rp}: expected a readable image")
        if left.shape != right.shape:
            raise ValueError(
                f"{rp}: expected the size of {lp.name} {left.shape[::-1]}, got {right.shape[::-1]}"
            )
        index = self._n
        self._i += 1
        self._n += 1
        self._t_last = t
        return StereoFrame(
            left=left, right=right, t_capture=t, index=index, truth={"suffix": suffix, "left": str(lp)}
        )

    @property
    def finished(self) -> bool:
        """True once every pair has been read (never with loop=True)."""
        if self._video is not None:
            return bool(getattr(self._video, "finished", False))
        return not self.loop and self._i >= len(self.pairs)

    def close(self) -> None:
        self._closed.set()
        if self._video is not None:
            self._video.close()


class VideoCaptureSource:
    """Frames from `cv2.VideoCapture`: a camera index or a video file.

    Args:
        device: camera index or video path/URL.
        layout: "side-by-side" (one stream, left half = left camera; StereoPi) or "two" (device + device_right).
        device_right: the right camera's device (layout "two").
        width, height: requested capture size of one stream, px (None = the device's default).
    Raises:
        ValueError: the device cannot be opened, or layout/device_right are inconsistent.
    """

    def __init__(
        self,
        device: int | str,
        *,
        layout: Literal["side-by-side", "two"] = "side-by-side",
        device_right: int | str | None = None,
        width: int | None = None,
        height: int | None = None,
    ) -> None:
        if layout not in ("side-by-side", "two"):
            raise ValueError(f"layout: expected 'side-by-side' or 'two', got {layout!r}")
        if layout == "two" and device_right is None:
            raise ValueError("device_right: expected the right camera's device for layout 'two', got None")
        if layout == "side-by-side" and device_right is not None:
            raise ValueError(f"device_right: only used with layout 'two', got {device_right!r}")
        self.layout = layout
        self._caps = [self._open(device, width, height)]
        if layout == "two":
            self._caps.append(self._open(device_right, width, height))
        self._index = 0
        self.finished = False
        self._lock = threading.Lock()

    @staticmethod
    def _open(device: Any, width: int | None, height: int | None) -> cv2.VideoCapture:
        src = device
        if isinstance(device, str) and device.isdigit():
            src = int(device)
        cap = cv2.VideoCapture(src if isinstance(src, int) else str(src))
        if not cap.isOpened():
            raise ValueError(f"camera device: cannot open {device!r} with cv2.VideoCapture")
        if width is not None:
            cap.set(cv2.CAP_PROP_FRAME_WIDTH, int(width))
        if height is not None:
            cap.set(cv2.CAP_PROP_FRAME_HEIGHT, int(height))
        return cap

    def read(self, timeout: float = 1.0) -> StereoFrame | None:
        """Next pair (None at the end of a file or on a failed grab). Blocks in the driver; `timeout` is not
        enforced by OpenCV's capture API."""
        with self._lock:
            if not self._caps:
                return None
            # Grab every stream first (as close together as possible), then decode.
            t = time.monotonic()
            if not all(cap.grab() for cap in self._caps):
                self.finished = True  # end of a video file, or the camera went away
                return None
            frames = []
            for cap in self._caps:
                ok, img = cap.retrieve()
                if not ok or img is None:
                    self.finished = True
                    return None
                frames.append(_gray(img))
            if self.layout == "side-by-side":
                full = frames[0]
                half = full.shape[1] // 2
                left, right = full[:, :half].copy(), full[:, half : 2 * half].copy()
            else:
                left, right = frames
            index = self._index
            self._index += 1
        return StereoFrame(left=left, right=right, t_capture=t, index=index)

    def close(self) -> None:
        with self._lock:
            for cap in self._caps:
                cap.release()
            self._caps = []


class LatestFrameSource:
    """Wraps a live source: a capture thread reads it continuously and keeps only the newest frame.

    A camera driver queues frames while the consumer is busy; reading them in order would make tracking lag
    further and further behind. Here the consumer always gets the newest frame and the older ones are dropped
    (counted in `dropped`), so tracking stays as fresh as the processing time allows. For recorded folders, where
    every frame matters, use the source directly.

    Args:
        source: any FrameSource (e.g. VideoCaptureSource).
    """

    def __init__(self, source: FrameSource) -> None:
        self.source = source
        self.dropped = 0
        self.finished = False
        self._cond = threading.Condition()
        self._latest: StereoFrame | None = None
        self._alive = True
        self._thread = threading.Thread(target=self._capture, name="breastnav-capture", daemon=True)
        self._thread.start()

    def _capture(self) -> None:
        while self._alive:
            try:
                frame = self.source.read(timeout=0.5)
            except Exception:  # a camera that fails ends the stream visibly (read returns None, finished)
                frame = None
                self._alive = False
            if frame is None:
                if getattr(self.source, "finished", True) or not self._alive:
                    with self._cond:
                        self.finished = True
                        self._cond.notify_all()
                    return
                continue
            with self._cond:
                if self._latest is not None:
                    self.dropped += 1  # never consumed: a newer frame replaces it
                self._latest = frame
                self._cond.notify_all()

    @property
    def threads(self) -> tuple[threading.Thread, ...]:
        """The capture thread (it blocks in the driver), e.g. for real-time priority (`app.runtime.realtime`)."""
        return (self._thread,)

    def read(self, timeout: float = 1.0) -> StereoFrame | None:
        """The newest frame not yet returned (waits up to `timeout` s for one); None at the end or on timeout."""
        with self._cond:
            if self._latest is None and not self.finished:
                self._cond.wait(timeout)
            frame, self._latest = self._latest, None
            return frame

    def close(self) -> None:
        self._alive = False
        self._thread.join(1.0)
        self.source.close()


# -- a camera in a child process ---------------------------------------------------------------------------------
# Shared memory: a control block, then `slots` frame slots. Control (float64): latest published sequence number,
# the child's drop counters, its state, the length of its error text (the text follows). A slot: a header
# (float64: sequence at the start of the write, sequence at its end, frame index, t_capture, truth length), both
# images, the frame's truth (pickled). The child writes a slot's start mark, the data, then its end mark; a reader
# that finds both marks equal to the sequence it wanted after copying has an untorn frame (a seqlock).
_CONTROL = 16
_ERROR_BYTES = 4096
_HEADER = 8
_TRUTH_BYTES = 1 << 16
_LATEST, _DROPPED, _CAMERA_DROPS, _LATE_DROPS, _DELIVERED, _STATE, _ERROR_LEN = range(7)
_BUILDING, _READY, _RUNNING, _FINISHED, _FAILED = range(5)
_HAND_OVER_S = 0.0007  # the child's publishing (two images into the ring) and the reader's wake-up, copy


class _Ring:
    """The shared-memory layout of a ProcessSource (both sides build the same views)."""

    def __init__(self, buf: memoryview, width: int, height: int, slots: int) -> None:
        self.width, self.height, self.slots = width, height, slots
        self.control = np.ndarray((_CONTROL,), np.float64, buf, 0)
        self.error = np.ndarray((_ERROR_BYTES,), np.uint8, buf, _CONTROL * 8)
        image = width * height
        self.slot_bytes = self._slot_bytes(width, height)
        base = _CONTROL * 8 + _ERROR_BYTES
        self.headers, self.left, self.right, self.truth = [], [], [], []
        for k in range(slots):
            off = base + k * self.slot_bytes
            self.headers.append(np.ndarray((_HEADER,), np.float64, buf, off))
            off += _HEADER * 8
            self.left.append(np.ndarray((height, width), np.uint8, buf, off))
            self.right.append(np.ndarray((height, width), np.uint8, buf, off + image))
            self.truth.append(np.ndarray((_TRUTH_BYTES,), np.uint8, buf, off + 2 * image))

    @staticmethod
    def _slot_bytes(width: int, height: int) -> int:
        """One slot: header, both images, truth, padded to 64 bytes."""
        slot = _HEADER * 8 + 2 * width * height + _TRUTH_BYTES
        return slot + (-slot % 64)

    @staticmethod
    def size(width: int, height: int, slots: int) -> int:
        return _CONTROL * 8 + _ERROR_BYTES + slots * _Ring._slot_bytes(width, height)

    def set_error(self, text: str) -> None:
        data = text.encode("utf-8", "replace")[:_ERROR_BYTES]
        self.error[: len(data)] = np.frombuffer(data, np.uint8)
        self.control[_ERROR_LEN] = len(data)

    def error_text(self) -> str:
        n = int(self.control[_ERROR_LEN])
        return bytes(self.error[:n]).decode("utf-8", "replace")


def _process_source_main(rpc_fd: int, wake_fd: int) -> None:
    """The child process (`python -m app.runtime.sources RPC_FD WAKE_FD`): receive the factory and the ring's
    layout, build the source, serve calls on its objects, publish its frames."""
    from multiprocessing import resource_tracker, shared_memory

    signal.signal(signal.SIGINT, signal.SIG_IGN)  # Ctrl-C is the parent's to handle: it stops this process
    rpc = multiprocessing.connection.Connection(rpc_fd)
    os.set_blocking(wake_fd, False)  # a wake-up is never worth waiting for: the reader drains them all
    factory, args, shm_name, width, height, slots = rpc.recv()
    shm = shared_memory.SharedMemory(name=shm_name)
    # The parent owns the segment; without this the tracker would also unlink it when this process ends.
    resource_tracker.unregister(shm._name, "shared_memory")  # type: ignore[attr-defined]
    ring = _Ring(shm.buf, width, height, slots)
    stop = threading.Event()
    source = None
    objects: dict[str, Any] = {}
    try:
        try:
            source, objects, info = factory(*args)
        except BaseException as exc:  # the parent shows why the world could not be built
            ring.set_error(f"{type(exc).__name__}: {exc}\n{traceback.format_exc()}")
            ring.control[_STATE] = _FAILED
            raise
        objects = {**objects, "source": source}
        ring.control[_STATE] = _READY
        rpc.send(("ready", info))
        started = threading.Event()
        server = threading.Thread(
            target=_serve_calls, args=(rpc, objects, source, started, stop), name="world-rpc", daemon=True
        )
        server.start()
        while not started.is_set():
            if stop.wait(0.05):
                return
        ring.control[_STATE] = _RUNNING
        source.hand_over_s = _HAND_OVER_S  # the reader waits for each frame's delivery time itself
        seq = int(ring.control[_LATEST])
        while not stop.is_set():
            frame = source.read(timeout=0.5)
            if frame is None:
                if stop.is_set():
                    break
                if source.finished:
                    ring.control[_STATE] = _FINISHED
                    _wake(wake_fd)
                    break
                continue
            truth = pickle.dumps(frame.truth, protocol=pickle.HIGHEST_PROTOCOL)
            if len(truth) > _TRUTH_BYTES:
                raise ValueError(
                    f"frame truth: expected at most {_TRUTH_BYTES} bytes pickled, got {len(truth)}"
                )
            if frame.left.shape != (height, width) or frame.right.shape != (height, width):
                raise ValueError(f"frame size: expected {width}x{height}, got {frame.left.shape[::-1]}")
            seq += 1
            k = seq % slots
            head = ring.headers[k]
            head[0] = seq  # writing: a reader of the old frame in this slot sees the mark change
            ring.left[k][...] = frame.left
            ring.right[k][...] = frame.right
            ring.truth[k][: len(truth)] = np.frombuffer(truth, np.uint8)
            head[2], head[3], head[4] = frame.index, frame.t_capture, len(truth)
            head[1] = seq
            c = ring.control
            c[_DROPPED], c[_CAMERA_DROPS], c[_LATE_DROPS] = (
                source.dropped,
                source.camera_drops,
                source.late_drops,
            )
            c[_DELIVERED] = source.frames_delivered
            c[_LATEST] = seq
            _wake(wake_fd)
    except BaseException as exc:
        if int(ring.control[_STATE]) != _FAILED:
            ring.set_error(f"{type(exc).__name__}: {exc}\n{traceback.format_exc()}")
            ring.control[_STATE] = _FAILED
        traceback.print_exc()
        _wake(wake_fd)
        raise SystemExit(1) from None
    finally:
        stop.set()
        if source is not None:
            with contextlib.suppress(Exception):
                source.close()
        _close_objects(objects)


def _close_objects(objects: dict[str, Any]) -> None:
    """Stop what the factory started (e.g. the device simulator), each once, errors ignored."""
    for name, obj in objects.items():
        if name == "source":
            continue
        stop = getattr(obj, "stop", None)
        if callable(stop):
            with contextlib.suppress(Exception):
                stop()


def _stderr_fd() -> int:
    """The file descriptor of sys.stderr (2 when it has none, e.g. replaced by a test's capture)."""
    try:
        return sys.stderr.fileno()
    except (AttributeError, OSError, ValueError):  # io.UnsupportedOperation is OSError and ValueError
        return 2


def _wake(fd: int) -> None:
    try:
        os.write(fd, b"\x01")
    except (BlockingIOError, OSError):  # full: the reader has wake-ups pending already; gone: it stops us
        pass


def _serve_calls(
    rpc, objects: dict[str, Any], source: Any, started: threading.Event, stop: threading.Event
) -> None:
    """The child's call server: ("start", t0), ("getattr", name, attr), ("call", name, method, args, kwargs),
    ("stop",). Ends (and stops the child) when the parent goes away."""
    while not stop.is_set():
        try:
            msg = rpc.recv()
        except (EOFError, OSError):  # the parent is gone: never outlive it
            stop.set()
            return
        op = msg[0]
        try:
            if op == "start":
                source.start_at(msg[1])
                started.set()
                reply: tuple = ("ok", None)
            elif op == "stop":
                stop.set()
                reply = ("ok", None)
            elif op == "getattr":
                value = getattr(objects[msg[1]], msg[2])
                reply = ("callable", None) if callable(value) else ("ok", value)
            elif op == "call":
                reply = ("ok", getattr(objects[msg[1]], msg[2])(*msg[3], **msg[4]))
            else:
                raise ValueError(f"unknown request {op!r}")
        except Exception as exc:
            reply = ("error", exc)
        try:
            rpc.send(reply)
        except (EOFError, OSError):
            stop.set()
            return
        except Exception as exc:  # an answer that cannot be pickled
            rpc.send(("error", ValueError(f"{msg[:3]!r}: the answer cannot be sent ({exc})")))


class WorldProcessFailed(RuntimeError):
    """A ProcessSource's child failed to build, raised or died; the message names why in one line."""


class RemoteObject:
    """An object living in a ProcessSource's child (the simulated world, the device simulator): attribute reads
    and method calls go to the child and back (arguments and results are pickled; exceptions are raised here)."""

    def __init__(self, owner: ProcessSource, name: str) -> None:
        self._owner, self._name = owner, name
        self._callables: set[str] = set()

    def __getattr__(self, attr: str) -> Any:
        if attr.startswith("__"):
            raise AttributeError(attr)
        if attr in self._callables:
            return self._method(attr)
        kind, value = self._owner._call(("getattr", self._name, attr))
        if kind == "callable":
            self._callables.add(attr)
            return self._method(attr)
        return value

    def _method(self, attr: str) -> Callable[..., Any]:
        def call(*args: Any, **kwargs: Any) -> Any:
            return self._owner._call(("call", self._name, attr, args, kwargs))[1]

        call.__name__ = attr
        return call

    def __repr__(self) -> str:
        return f"<RemoteObject {self._name!r} in pid {self._owner.pid}>"


class ProcessSource:
    """A realtime frame source run in a child process (multiprocessing "spawn"), with its frames delivered
    through a shared-memory ring of `slots` frames.

    The child calls `factory(*args)`, which returns `(source, objects, info)`: a realtime `SimulatedSource` (its
    timing model is kept whole: frame k exposed at t_k, delivered at t_k + readout_s, later if the render is
    late, and `t_capture` = t_k), the objects the parent may reach (`remote(name)`: e.g. the world and the
    device simulator, whose threads then run in the child too) and a picklable `info` dict (`self.info`). The
    child publishes every frame as it is delivered; `read` returns the newest one not yet returned (a consumer
    that is late skips the older ones, counted in `late_drops`), copied out of shared memory, with its truth.

    Failure stays visible: a child that fails to build, raises, or dies makes `read` (and every remote call)
    raise RuntimeError naming the cause, so the session fails with that message. The child ignores Ctrl-C (the
    parent stops it), and ends when the parent goes away; `close` stops and joins it (terminate, then kill, if
    it does not stop within `stop_timeout_s`) and frees the shared memory.

    Args:
        factory: an importable function (pickled by name) run in the child.
        args: its arguments (picklable).
        width, height: the images' size, px.
        slots: frames in the ring (>= 2; 3 leaves a reader two frame periods to copy one).
        start_timeout_s: how long the child may take to import and build (a hyperelastic tissue model may be
            solved on the first run).
        stop_timeout_s: how long `close` waits for the child.
    """

    def __init__(
        self,
        factory: Callable[..., tuple[Any, dict[str, Any], dict[str, Any]]],
        args: tuple = (),
        *,
        width: int,
        height: int,
        slots: int = 3,
        start_timeout_s: float = 600.0,
        stop_timeout_s: float = 2.0,
    ) -> None:
        from multiprocessing import shared_memory

        if slots < 2:
            raise ValueError(f"slots: expected >= 2, got {slots!r}")
        self.width, self.height, self.slots = int(width), int(height), int(slots)
        self.stop_timeout_s = float(stop_timeout_s)
        self._shm = shared_memory.SharedMemory(
            create=True, size=_Ring.size(self.width, self.height, self.slots)
        )
        self._ring = _Ring(self._shm.buf, self.width, self.height, self.slots)
        self._ring.control[:] = 0.0
        self._ring.control[_LATEST] = -1
        for head in self._ring.headers:
            head[:2] = -1
        self._lock = threading.Lock()
        self._closed = False
        self._started = False
        self._last_seq = -1
        self._parent_late = 0
        self._torn = 0
        self.finished = False
        self.frames_delivered = 0
        self._final: dict[int, int] = {}
        self._process: subprocess.Popen | None = None
        self._rpc: multiprocessing.connection.Connection | None = None
        self._wake: int | None = None
        try:
            self._launch(factory, args)
            self.info: dict[str, Any] = self._await_ready(start_timeout_s)
        except BaseException:
            self.close()
            raise
        self.fps = float(self.info.get("fps", math.nan))
        self.readout_s = float(self.info.get("readout_s", math.nan))

    def _launch(self, factory: Callable[..., Any], args: tuple) -> None:
        """Start the child (a fresh interpreter running this module: nothing of the caller's `__main__` is
        imported again) with a socket for calls and a pipe for wake-ups, and send it the factory and the layout."""
        import app

        parent_rpc, child_rpc = socket.socketpair()
        wake_r, wake_w = os.pipe()
        env = dict(os.environ)
        root = str(Path(app.__file__).resolve().parents[1])  # where `app` is importable from
        env["PYTHONPATH"] = os.pathsep.join(p for p in (root, env.get("PYTHONPATH", "")) if p)
        try:
            self._process = subprocess.Popen(
                [sys.executable, "-m", "app.runtime.sources", str(child_rpc.fileno()), str(wake_w)],
                pass_fds=(child_rpc.fileno(), wake_w),
                stdin=subprocess.DEVNULL,
                stdout=_stderr_fd(),  # this process's stdout is for its results (the demo's JSON line)
                env=env,
                close_fds=True,
            )
        finally:
            child_rpc.close()
            os.close(wake_w)
        self._rpc = multiprocessing.connection.Connection(parent_rpc.detach())
        self._wake = wake_r
        os.set_blocking(wake_r, False)
        self._rpc.send((factory, args, self._shm.name, self.width, self.height, self.slots))

    @property
    def pid(self) -> int | None:
        return self._process.pid if self._process is not None else None

    def _await_ready(self, timeout: float) -> dict[str, Any]:
        if not multiprocessing.connection.wait([self._rpc], timeout):
            raise RuntimeError(f"the simulated world's process did not start within {timeout:g} s")
        try:
            kind, info = self._rpc.recv()
        except (EOFError, OSError):
            raise WorldProcessFailed(self._death("while building")) from None
        return dict(info)

    def _death(self, when: str) -> str:
        """Why the child is gone, in one line (its error text, else its exit code)."""
        err = self._ring.error_text().strip().splitlines() if self._ring is not None else []
        code = None
        if self._process is not None:
            with contextlib.suppress(subprocess.TimeoutExpired):
                code = self._process.wait(1.0)
        why = err[0] if err else f"exit code {code}"
        return f"the simulated world's process failed {when}: {why}"

    def _alive(self) -> bool:
        return self._process is not None and self._process.poll() is None

    def _call(self, msg: tuple) -> tuple[str, Any]:
        if self._closed:
            raise RuntimeError("the simulated world's process is closed")
        with self._lock:
            try:
                self._rpc.send(msg)
                while True:
                    if multiprocessing.connection.wait([self._rpc], 10.0):
                        kind, value = self._rpc.recv()
                        break
                    if not self._alive():
                        raise WorldProcessFailed(self._death("during a call"))
            except (EOFError, OSError, BrokenPipeError):
                raise WorldProcessFailed(self._death("during a call")) from None
        if kind == "error":
            raise value
        return kind, value

    def remote(self, name: str) -> RemoteObject:
        """A proxy of the child's object `name` (the factory's `objects`, or "source")."""
        return RemoteObject(self, name)

    def _counter(self, slot: int) -> int:
        return int(self._ring.control[slot]) if self._ring is not None else self._final.get(slot, 0)

    @property
    def dropped(self) -> int:
        """Frames never returned: lost by the camera, rendered too late in the child, or skipped here."""
        return self._counter(_DROPPED) + self._parent_late

    @property
    def late_drops(self) -> int:
        """Frames skipped because their consumer was late: the child's renderer, or the reader here."""
        return self._counter(_LATE_DROPS) + self._parent_late

    @property
    def render_late_drops(self) -> int:
        """Of `late_drops`, those the child skipped because its render could not keep up."""
        return self._counter(_LATE_DROPS)

    @property
    def camera_drops(self) -> int:
        return self._counter(_CAMERA_DROPS)

    def _take(self, seq: int) -> StereoFrame | None:
        """Frame `seq` copied out of its slot, or None if the child has overwritten it meanwhile."""
        k = seq % self.slots
        ring = self._ring
        head = ring.headers[k]
        if int(head[1]) != seq:
            return None
        index, t_capture, n = int(head[2]), float(head[3]), int(head[4])
        left = ring.left[k].copy()
        right = ring.right[k].copy()
        truth = bytes(ring.truth[k][:n])
        if int(head[0]) != seq or int(head[1]) != seq:
            return None
        return StereoFrame(
            left=left, right=right, t_capture=t_capture, index=index, truth=pickle.loads(truth)
        )

    def read(self, timeout: float = 1.0) -> StereoFrame | None:
        """The newest frame not yet returned (waits up to `timeout` s for one); None when closed, at the end of
        the stream or on timeout. Raises RuntimeError if the child has failed."""
        if self._closed:
            return None
        if not self._started:
            self._started = True
            self._call(("start", time.monotonic()))
        deadline = time.monotonic() + timeout
        control = self._ring.control
        while not self._closed:
            latest = int(control[_LATEST])
            if latest > self._last_seq:
                frame = self._take(latest)
                if frame is None:
                    self._torn += 1
                    continue
                self._parent_late += latest - self._last_seq - 1  # published, never returned
                self._last_seq = latest
                self.frames_delivered += 1
                # the camera's timing model: never in the consumer's hands before its readout is over
                early = frame.t_capture + self.readout_s - time.monotonic()
                if early > 0:
                    time.sleep(early)
                return frame
            state = int(control[_STATE])
            if state == _FINISHED:
                self.finished = True
                return None
            if state == _FAILED or not self._alive():
                raise WorldProcessFailed(self._death("while running"))
            left = deadline - time.monotonic()
            if left <= 0:
                return None
            # woken by each frame; by end of file when the child dies
            if multiprocessing.connection.wait([self._wake], left):
                with contextlib.suppress(BlockingIOError):
                    if not os.read(self._wake, 4096) and not self._alive():
                        raise WorldProcessFailed(self._death("while running"))
        return None

    def close(self) -> None:
        """Stop the child (it closes its source and objects), join it and free the shared memory. Idempotent."""
        if self._closed:
            return
        proc = self._process
        if proc is not None and proc.poll() is None:
            try:
                with self._lock:
                    self._rpc.send(("stop",))
            except (OSError, ValueError, AttributeError):
                pass
            for end in (
                proc.wait,
                lambda t: (proc.terminate(), proc.wait(t)),
                lambda t: (proc.kill(), proc.wait(t)),
            ):
                try:
                    end(self.stop_timeout_s)
                    break
                except subprocess.TimeoutExpired:
                    continue
        self._closed = True
        if self._ring is not None:
            self._final = {k: int(self._ring.control[k]) for k in (_DROPPED, _LATE_DROPS, _CAMERA_DROPS)}
        if self._rpc is not None:
            self._rpc.close()
        if self._wake is not None:
            os.close(self._wake)
        self._ring = None  # type: ignore[assignment]
        import gc

        gc.collect()  # the ring's views must go before the segment closes
        try:
            self._shm.close()
        except BufferError:  # a view still alive somewhere: leave the mapping, free the name
            pass
        self._shm.unlink()


if __name__ == "__main__":  # the child of a ProcessSource
    _process_source_main(int(sys.argv[1]), int(sys.argv[2]))
