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
"""

from __future__ import annotations

import math
import threading
import time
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
        self._closed = threading.Event()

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
            start = t_frame + self.readout_s - self._render_s - time.monotonic()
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
