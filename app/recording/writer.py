"""The session recorder: one MCAP file, JSON-schema channels plus compressed image channels (see the package
docstring for the append-safety and time conventions)."""

from __future__ import annotations

import base64
import json
import math
import queue
import threading
import time
from pathlib import Path
from typing import IO, Any

import cv2
import numpy as np
from mcap.well_known import MessageEncoding, SchemaEncoding
from mcap.writer import CompressionType, Writer

from app.report import jsonable

FORMAT_VERSION = 2
"""Bumped when the topic payloads change incompatibly; stored in the metadata record (2: `/tracking/result`
holds `markers` rows, null when missing, instead of `markers_camera_mm`; `/truth` is `WorldTruth.to_json`)."""

METADATA_NAME = "breastnav"

TOPICS: dict[str, str] = {
    "/frames/left": "left camera image (foxglove.CompressedImage, PNG or JPEG), optional",
    "/frames/right": "right camera image (foxglove.CompressedImage, PNG or JPEG), optional",
    "/tracking/result": "per-frame FrameResult: blobs, 3-D points, labels, tool pose, lesion estimates, registration",
    "/steering/decision": "SteeringDecision of device.steering.step",
    "/device/status": "DeviceStatus parsed from the device's STA sentence",
    "/device/command": "command sent to the device (SET/DST/MOD/HLD)",
    "/cues": "audio/visual cue (app.runtime.state.Cue)",
    "/gui/events": "control change or link event (app.runtime.state.Event)",
    "/truth": "simulator ground truth (true lesion, tip): stand-in for EM sensors",
}
"""The documented topics (docs/recording.md). Other topics are allowed (e.g. for extensions)."""

IMAGE_SCHEMA_NAME = "foxglove.CompressedImage"
# Foxglove's JSON schema for CompressedImage (bytes fields are base64 strings in the JSON encoding).
IMAGE_SCHEMA: dict[str, Any] = {
    "title": IMAGE_SCHEMA_NAME,
    "description": "A compressed image",
    "type": "object",
    "properties": {
        "timestamp": {
            "type": "object",
            "title": "time",
            "properties": {
                "sec": {"type": "integer", "minimum": 0},
                "nsec": {"type": "integer", "minimum": 0},
            },
        },
        "frame_id": {"type": "string", "description": "Frame of reference for the image"},
        "data": {"type": "string", "contentEncoding": "base64", "description": "Compressed image data"},
        "format": {"type": "string", "description": "Image format: jpeg, png, webp or avif"},
    },
}

_POINTS = {"type": "array", "items": {"type": "array", "items": {"type": ["number", "null"]}}}
_TOPIC_SCHEMAS: dict[str, dict[str, Any]] = {
    "/tracking/result": {
        "type": "object",
        "properties": {
            "index": {"type": "integer"},
            "t_capture": {"type": "number", "description": "monotonic s"},
            "points_mm": {**_POINTS, "description": "(M,3) triangulated points, left camera mm"},
            "labels": {
                "type": "array",
                "items": {"type": "integer"},
                "description": "per model marker, -1 missing",
            },
            "markers": {
                "type": "array",
                "items": {"type": ["array", "null"]},
                "description": "(N,3) labelled markers, left camera mm; null = missing",
            },
            "tool": {"type": ["object", "null"]},
            "lesions": {"type": "array"},
            "registration": {"type": ["object", "null"]},
        },
    },
    "/truth": {
        "type": "object",
        "properties": {
            "lesion_camera_mm": {"type": "array", "items": {"type": "number"}},
            "tip_camera_mm": {"type": "array", "items": {"type": "number"}},
        },
    },
}


def _json_schema(topic: str) -> dict[str, Any]:
    schema = dict(_TOPIC_SCHEMAS.get(topic, {"type": "object"}))
    schema.setdefault("title", topic)
    if topic in TOPICS:
        schema.setdefault("description", TOPICS[topic])
    return schema


class Recorder:
    """Writes one session to one MCAP file; thread-safe; append-safe (see the module docstring).

    Args:
        path: output `.mcap` file (parent folders are created; an existing file is replaced).
        metadata: free-form session description (config, model/calibration paths, versions...); stored as
            the `breastnav` metadata record, values JSON-encoded.
        image_format: "jpeg" (default: ~90 KB and ~4 ms per 1280x720 IR frame at quality 90, blob centroids
            moved by < 0.02 px) or "png" (lossless, bit-exact replay, but ~460 KB and ~50 ms per frame: too slow
            for every frame of a 30 Hz session on a small machine).
        jpeg_quality: 1..100 when `image_format` is "jpeg".
        flush_interval_s: maximum time written data may sit in the process's buffer, s (> 0, <= 1).
        async_images: compress and write images on a worker thread, so `write_image` costs the caller only a
            copy (the tracking thread stays at frame rate); the images then land in the file a little after the
            JSON messages written at the same time (readers match by time, not by order).
        max_pending_images: images waiting for the worker beyond this are dropped and counted in
            `images_dropped` (a recorder must never stall the tracking loop); 60 = 1 s of stereo at 30 Hz.

    Raises:
        ValueError: bad options.
    """

    def __init__(
        self,
        path: str | Path,
        *,
        metadata: dict[str, Any],
        image_format: str = "jpeg",
        jpeg_quality: int = 90,
        flush_interval_s: float = 0.25,
        async_images: bool = True,
        max_pending_images: int = 60,
    ) -> None:
        if image_format not in ("png", "jpeg"):
            raise ValueError(f"image_format: expected 'png' or 'jpeg', got {image_format!r}")
        if not 1 <= int(jpeg_quality) <= 100:
            raise ValueError(f"jpeg_quality: expected 1..100, got {jpeg_quality!r}")
        if int(max_pending_images) < 1:
            raise ValueError(f"max_pending_images: expected >= 1, got {max_pending_images!r}")
        if not (0 < flush_interval_s <= 1.0):
            raise ValueError(f"flush_interval_s: expected 0 < s <= 1, got {flush_interval_s!r}")
        if not isinstance(metadata, dict):
            raise ValueError(f"metadata: expected a dict, got {type(metadata).__name__}")
        self.path = Path(path)
        self.path.parent.mkdir(parents=True, exist_ok=True)
        self.image_format = image_format
        self.jpeg_quality = int(jpeg_quality)
        self.flush_interval_s = float(flush_interval_s)
        self.anchor_wall_ns = time.time_ns()
        self.anchor_monotonic_s = time.monotonic()
        self._lock = threading.Lock()
        self._file: IO[bytes] = open(self.path, "wb")  # noqa: SIM115 - closed in close()
        # Unchunked: each message is written as its own record immediately (crash-safe at message
        # granularity); images are already compressed, so chunk compression would buy little.
        self._writer = Writer(
            self._file,
            use_chunking=False,
            compression=CompressionType.NONE,
        )
        self._writer.start(profile="", library="breastnav")
        self._channels: dict[str, int] = {}
        self._sequence: dict[str, int] = {}
        self._image_schema_id: int | None = None
        self._closed = False
        self._dirty = False
        self.messages_written = 0
        meta = {k: json.dumps(jsonable(v)) for k, v in metadata.items()}
        meta.update(
            format_version=str(FORMAT_VERSION),
            anchor_wall_ns=str(self.anchor_wall_ns),
            anchor_monotonic_s=repr(self.anchor_monotonic_s),
        )
        self._writer.add_metadata(METADATA_NAME, meta)
        self._file.flush()
        self._stop = threading.Event()
        self._flusher = threading.Thread(target=self._flush_loop, name="recorder-flush", daemon=True)
        self._flusher.start()
        self.images_dropped = 0
        self._images: queue.Queue[tuple[str, float, np.ndarray, str] | None] | None = None
        self._image_worker: threading.Thread | None = None
        if async_images:
            self._images = queue.Queue(maxsize=int(max_pending_images))
            self._image_worker = threading.Thread(
                target=self._image_loop, name="recorder-images", daemon=True
            )
            self._image_worker.start()

    # -- time ---------------------------------------------------------------------------------------------
    def to_ns(self, t: float) -> int:
        """Monotonic seconds -> ns since the Unix epoch via the recorder's anchor."""
        return self.anchor_wall_ns + int(round((t - self.anchor_monotonic_s) * 1e9))

    # -- writing ------------------------------------------------------------------------------------------
    def _channel(self, topic: str, *, image: bool) -> int:
        channel_id = self._channels.get(topic)
        if channel_id is not None:
            return channel_id
        if image:
            if self._image_schema_id is None:
                self._image_schema_id = self._writer.register_schema(
                    IMAGE_SCHEMA_NAME, SchemaEncoding.JSONSchema, json.dumps(IMAGE_SCHEMA).encode()
                )
            schema_id = self._image_schema_id
        else:
            schema_id = self._writer.register_schema(
                topic.strip("/").replace("/", ".") or "root",
                SchemaEncoding.JSONSchema,
                json.dumps(_json_schema(topic)).encode(),
            )
        channel_id = self._writer.register_channel(topic, MessageEncoding.JSON, schema_id)
        self._channels[topic] = channel_id
        self._sequence[topic] = 0
        return channel_id

    def _add(self, topic: str, t: float, data: bytes, *, image: bool) -> None:
        if not isinstance(topic, str) or not topic.startswith("/"):
            raise ValueError(f"topic: expected a string starting with '/', got {topic!r}")
        t = float(t)
        if not math.isfinite(t):
            raise ValueError(f"{topic}: t must be a finite monotonic time in s, got {t!r}")
        with self._lock:
            if self._closed:
                raise ValueError(f"{self.path}: recorder is closed")
            channel_id = self._channel(topic, image=image)
            self._sequence[topic] += 1
            self._writer.add_message(
                channel_id,
                log_time=self.to_ns(time.monotonic()),
                data=data,
                publish_time=self.to_ns(t),
                sequence=self._sequence[topic],
            )
            self.messages_written += 1
            self._dirty = True

    def write(self, topic: str, t: float, payload: dict[str, Any]) -> None:
        """Record one JSON message.

        Args:
            topic: e.g. "/tracking/result" (see TOPICS); a channel + JSON schema is registered on first use.
            t: capture/event time, `time.monotonic()` s.
            payload: JSON-able dict (numpy arrays, dataclasses, NaN -> null are converted).

        Raises:
            ValueError: bad topic/time, payload not a dict, or the recorder is closed.
        """
        if not isinstance(payload, dict):
            raise ValueError(f"{topic}: payload must be a dict, got {type(payload).__name__}")
        data = json.dumps(jsonable(payload), separators=(",", ":"), allow_nan=False).encode()
        self._add(topic, t, data, image=False)

    def write_image(self, topic: str, t: float, image: np.ndarray, *, frame_id: str = "") -> None:
        """Record one camera image, compressed (foxglove.CompressedImage, PNG or JPEG).

        Args:
            topic: e.g. "/frames/left".
            t: capture time, `time.monotonic()` s.
            image: (H, W) or (H, W, 3) uint8.
            frame_id: the image's frame ("left"/"right"); defaults to the topic's last part.
        """
        image = np.asarray(image)
        if (
            image.dtype != np.uint8
            or image.ndim not in (2, 3)
            or (image.ndim == 3 and image.shape[2] not in (1, 3))
        ):
            raise ValueError(
                f"{topic}: image must be (H,W) or (H,W,3) uint8, got {image.dtype} {image.shape}"
            )
        if self._images is None:
            self._encode_and_add(topic, float(t), image, frame_id)
            return
        if self._closed:
            raise ValueError(f"{self.path}: recorder is closed")
        try:
            self._images.put_nowait((topic, float(t), image.copy(), frame_id))
        except queue.Full:
            with self._lock:
                self.images_dropped += 1

    def _encode_and_add(self, topic: str, t: float, image: np.ndarray, frame_id: str) -> None:
        if self.image_format == "png":
            ok, buf = cv2.imencode(".png", image, [cv2.IMWRITE_PNG_COMPRESSION, 1])
        else:
            ok, buf = cv2.imencode(".jpg", image, [cv2.IMWRITE_JPEG_QUALITY, self.jpeg_quality])
        if not ok:
            raise ValueError(f"{topic}: cv2.imencode failed for image {image.shape}")
        ns = self.to_ns(t)
        msg = {
            "timestamp": {"sec": ns // 1_000_000_000, "nsec": ns % 1_000_000_000},
            "frame_id": frame_id or topic.rstrip("/").rsplit("/", 1)[-1],
            "data": base64.b64encode(buf.tobytes()).decode("ascii"),
            "format": self.image_format,
        }
        self._add(topic, t, json.dumps(msg, separators=(",", ":")).encode(), image=True)

    def _image_loop(self) -> None:
        assert self._images is not None  # noqa: S101 - internal invariant, set before the thread starts
        while True:
            item = self._images.get()
            if item is None:
                return
            try:
                self._encode_and_add(*item)
            except ValueError:  # closed underneath us, or an undecodable image: count it, keep going
                with self._lock:
                    self.images_dropped += 1

    def flush(self) -> None:
        """Push everything written so far to the OS (survives a process crash, not a power cut)."""
        with self._lock:
            if not self._closed and self._dirty:
                self._file.flush()
                self._dirty = False

    def _flush_loop(self) -> None:
        while not self._stop.wait(self.flush_interval_s):
            try:
                self.flush()
            except (OSError, ValueError):  # file gone: nothing more to save
                return

    def close(self) -> None:
        """Write the pending images, then the summary (channels, statistics) and footer; idempotent."""
        if self._images is not None and self._image_worker is not None and self._image_worker.is_alive():
            self._images.put(None)  # after every queued image
            self._image_worker.join(timeout=30.0)
        self._stop.set()
        if self._flusher.is_alive() and self._flusher is not threading.current_thread():
            self._flusher.join(timeout=2.0)
        with self._lock:
            if self._closed:
                return
            self._closed = True
            try:
                self._writer.finish()
            finally:
                self._file.close()

    def __enter__(self) -> Recorder:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()
