"""Session recording: one MCAP file per session, JSON-schema channels plus compressed image channels.

Why MCAP: it is the open, documented log container that Foxglove Studio and the ROS tool chain read, with a
maintained Python writer (`mcap`). See `docs/recording.md` for the topics and their payloads.

Append safety: the file is written *unchunked* (every message is its own record, straight after the
previous one) and the OS buffer is flushed at least every `flush_interval_s` (0.25 s by default) by a small
flusher thread, so a crash (even SIGKILL) loses at most the last flush interval. A file that was not closed
has no summary/footer; `read_session` reads it sequentially and stops cleanly at the truncated record. The
mcap library's own readers need the footer (seeking) or raise at the truncation (non-seeking), so use
`read_session` / `iter_records` for crashed sessions.

Times: every `write(topic, t, payload)` takes `t` on the `time.monotonic()` clock (the capture time for
frames and results, the event time otherwise). MCAP wants nanoseconds since an epoch; the recorder keeps
a (wall-clock, monotonic) anchor taken when it starts and converts `t -> anchor_wall + (t - anchor_mono)`.
`publish_time` is the converted `t`; `log_time` is the converted time the message reached the recorder
(spec: "time at which the message was recorded"). The anchor is stored in the file's `breastnav` metadata
record, so `read_session` gives back `t` on the recording process's monotonic clock.
"""

from __future__ import annotations

import base64
import dataclasses
import json
import math
import queue
import threading
import time
from collections.abc import Iterator
from pathlib import Path
from typing import IO, Any

import cv2
import numpy as np
from mcap.records import Channel, Footer, Message, Metadata, Schema
from mcap.stream_reader import StreamReader
from mcap.well_known import MessageEncoding, SchemaEncoding
from mcap.writer import CompressionType, Writer

FORMAT_VERSION = 1
"""Bumped when the topic payloads change incompatibly; stored in the metadata record."""

METADATA_NAME = "breastnav"

TOPICS: dict[str, str] = {
    "/frames/left": "left camera image (foxglove.CompressedImage, PNG or JPEG), optional",
    "/frames/right": "right camera image (foxglove.CompressedImage, PNG or JPEG), optional",
    "/tracking/result": "per-frame FrameResult: blobs, 3-D points, labels, tool pose, lesion estimates, registration",
    "/steering/decision": "SteeringDecision of device.steering.step",
    "/device/status": "DeviceStatus parsed from the device's STA sentence",
    "/device/command": "command sent to the device (SET/DST/MOD/HLD)",
    "/cues": "audio/visual cue (app.state.Cue)",
    "/gui/events": "control change or link event (app.state.Event)",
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
            "markers_camera_mm": {**_POINTS, "description": "(N,3) labelled markers, null = missing"},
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


def jsonable(obj: Any) -> Any:
    """numpy arrays/scalars, dataclasses, tuples, Paths, NaN -> plain JSON values (NaN/inf -> null).

    Full float precision (the recording is the raw record; rounding belongs to reports).
    """
    if dataclasses.is_dataclass(obj) and not isinstance(obj, type):
        return {f.name: jsonable(getattr(obj, f.name)) for f in dataclasses.fields(obj)}
    if isinstance(obj, np.ndarray):
        return jsonable(obj.tolist())
    if isinstance(obj, (bool, np.bool_)):
        return bool(obj)
    if isinstance(obj, (np.integer, int)):
        return int(obj)
    if isinstance(obj, (np.floating, float)):
        value = float(obj)
        return value if math.isfinite(value) else None
    if isinstance(obj, dict):
        return {str(k): jsonable(v) for k, v in obj.items()}
    if isinstance(obj, (list, tuple)):
        return [jsonable(v) for v in obj]
    if isinstance(obj, Path):
        return str(obj)
    if obj is None or isinstance(obj, str):
        return obj
    return str(obj)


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


# -- reading ------------------------------------------------------------------------------------------------
@dataclasses.dataclass(frozen=True)
class SessionInfo:
    """What `read_session_info` finds in a recording."""

    path: Path
    metadata: dict[str, Any]  # the Recorder's metadata, JSON-decoded
    anchor_wall_ns: int
    anchor_monotonic_s: float
    complete: bool  # True when the file ends with a footer (closed cleanly)
    truncated: str | None  # why reading stopped early (a crashed file's partial last record), else None
    message_counts: dict[str, int]
    t_first: float | None  # monotonic s (publish time) of the first/last message
    t_last: float | None


@dataclasses.dataclass(frozen=True)
class RecordedMessage:
    """One recorded message: topic, `t` (monotonic s, the recorder's clock), `payload` (dict).

    Image payloads carry the decoded image under "image" ((H, W) or (H, W, 3) uint8) when decoded, else the
    compressed bytes under "data_bytes", plus "format" and "frame_id".
    """

    topic: str
    t: float
    payload: dict[str, Any]
    log_t: float  # when it reached the recorder, monotonic s
    sequence: int


_MAGIC = bytes((137, 77, 67, 65, 80, 48, 13, 10))


def _records(path: Path, state: dict[str, Any]) -> Iterator[Any]:
    """Records in file order, stopping quietly at a truncated tail (a crashed session)."""
    with open(path, "rb") as fh:
        if fh.read(len(_MAGIC)) != _MAGIC:
            raise ValueError(f"{path}: not an MCAP file (bad magic)")
        fh.seek(0)
        reader = StreamReader(fh, skip_magic=False)
        it = iter(reader.records)
        while True:
            try:
                record = next(it)
            except StopIteration:
                return
            except Exception as exc:  # EndOfFile, struct.error, length-limit... from the partial last record
                state["truncated"] = f"{type(exc).__name__}: {exc}"
                return
            if isinstance(record, Footer):
                state["complete"] = True
            yield record


def _decode_metadata(record: Metadata) -> tuple[dict[str, Any], int, float]:
    raw = dict(record.metadata)
    wall = int(raw.pop("anchor_wall_ns"))
    mono = float(raw.pop("anchor_monotonic_s"))
    out: dict[str, Any] = {}
    for key, value in raw.items():
        try:
            out[key] = json.loads(value)
        except json.JSONDecodeError:
            out[key] = value
    return out, wall, mono


def iter_records(
    path: str | Path, *, topics: set[str] | None = None, decode_images: bool = True
) -> Iterator[RecordedMessage]:
    """Every message of a recording in file (= recording) order; works on crashed, unfinished files.

    Args:
        path: a `.mcap` written by `Recorder`.
        topics: only these topics (None = all).
        decode_images: decode image payloads to arrays (`payload["image"]`); else keep the bytes.

    Raises:
        FileNotFoundError: no such file.
        ValueError: not an MCAP file, or not written by breastnav's Recorder (no anchor metadata).
    """
    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"{path}: no such recording")
    state: dict[str, Any] = {}
    channels: dict[int, Channel] = {}
    schemas: dict[int, Schema] = {}
    anchor: tuple[int, float] | None = None
    for record in _records(path, state):
        if isinstance(record, Metadata) and record.name == METADATA_NAME and anchor is None:
            _, wall, mono = _decode_metadata(record)
            anchor = (wall, mono)
        elif isinstance(record, Schema):
            schemas[record.id] = record
        elif isinstance(record, Channel):
            channels[record.id] = record
        elif isinstance(record, Message):
            if anchor is None:
                raise ValueError(f"{path}: no '{METADATA_NAME}' metadata before the first message")
            channel = channels.get(record.channel_id)
            if channel is None:
                raise ValueError(f"{path}: message on unknown channel {record.channel_id}")
            if topics is not None and channel.topic not in topics:
                continue
            payload = json.loads(record.data)
            schema = schemas.get(channel.schema_id)
            if schema is not None and schema.name == IMAGE_SCHEMA_NAME:
                data = base64.b64decode(payload.pop("data"))
                if decode_images:
                    image = cv2.imdecode(np.frombuffer(data, np.uint8), cv2.IMREAD_UNCHANGED)
                    if image is None:
                        raise ValueError(
                            f"{path}: {channel.topic}: undecodable {payload.get('format')} image"
                        )
                    payload["image"] = image
                else:
                    payload["data_bytes"] = data
            wall, mono = anchor
            yield RecordedMessage(
                topic=channel.topic,
                t=mono + (record.publish_time - wall) / 1e9,
                payload=payload,
                log_t=mono + (record.log_time - wall) / 1e9,
                sequence=record.sequence,
            )


def read_session(
    path: str | Path, *, topics: set[str] | None = None, decode_images: bool = True
) -> Iterator[tuple[str, float, dict[str, Any]]]:
    """(topic, t monotonic s, payload) for every message, in recording order (images: payload["image"])."""
    for msg in iter_records(path, topics=topics, decode_images=decode_images):
        yield msg.topic, msg.t, msg.payload


def read_session_info(path: str | Path) -> SessionInfo:
    """Metadata, completeness and per-topic counts of a recording (one sequential pass, images not decoded)."""
    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"{path}: no such recording")
    state: dict[str, Any] = {}
    metadata: dict[str, Any] | None = None
    wall, mono = 0, 0.0
    channels: dict[int, str] = {}
    counts: dict[str, int] = {}
    t_first = t_last = None
    for record in _records(path, state):
        if isinstance(record, Metadata) and record.name == METADATA_NAME and metadata is None:
            metadata, wall, mono = _decode_metadata(record)
        elif isinstance(record, Channel):
            channels[record.id] = record.topic
        elif isinstance(record, Message):
            topic = channels.get(record.channel_id, "?")
            counts[topic] = counts.get(topic, 0) + 1
            t = mono + (record.publish_time - wall) / 1e9
            t_first = t if t_first is None else min(t_first, t)
            t_last = t if t_last is None else max(t_last, t)
    if metadata is None:
        raise ValueError(f"{path}: not a breastnav recording (no '{METADATA_NAME}' metadata)")
    return SessionInfo(
        path=path,
        metadata=metadata,
        anchor_wall_ns=wall,
        anchor_monotonic_s=mono,
        complete=bool(state.get("complete")),
        truncated=state.get("truncated"),
        message_counts=counts,
        t_first=t_first,
        t_last=t_last,
    )


# -- payload converters ---------------------------------------------------------------------------------------
def _blobs_payload(blobs: Any) -> dict[str, Any]:
    return {
        "centroids_px": jsonable(np.asarray(blobs.centroids_px)),
        "area_px": jsonable(np.asarray(blobs.area_px)),
        "circularity": jsonable(np.asarray(blobs.circularity)),
        "fill": jsonable(np.asarray(blobs.fill)),
    }


def frame_result_payload(result: Any, *, include_surface: bool = False) -> dict[str, Any]:
    """`/tracking/result` payload of a `tracking.pipeline.FrameResult`.

    Starts from `tracking.pipeline.result_to_json` (the `locate` JSON) when available and adds what replay
    and analysis need: both images' blobs, stereo point details, labels, per-stage timings. The warped surface
    (V x 3) is left out unless `include_surface` (it is large and recomputable from the markers).
    """
    base: dict[str, Any] = {}
    try:
        from tracking.pipeline import result_to_json
    except ImportError:  # pipeline not built: the contract's fields below are the record
        result_to_json = None
    if result_to_json is not None:
        base = jsonable(result_to_json(result))
        if not include_surface:
            for key in ("surface_camera_mm", "surface_mm", "surface"):
                base.pop(key, None)
    points = result.points
    tool = result.tool
    reg = result.registration
    base.update(
        index=int(result.index),
        t_capture=float(result.t_capture),
        blobs_left=_blobs_payload(result.blobs_left),
        blobs_right=_blobs_payload(result.blobs_right),
        points_mm=jsonable(np.asarray(points.points_mm)),
        reprojection_px=jsonable(np.asarray(points.reprojection_px)),
        left_index=jsonable(np.asarray(points.left_index)),
        right_index=jsonable(np.asarray(points.right_index)),
        labels=jsonable(np.asarray(result.labels)),
        markers_camera_mm=jsonable(np.asarray(result.markers_camera_mm)),
        missing=jsonable(result.missing),
        spurious=jsonable(result.spurious),
        confidence=float(result.confidence),
        reacquired=bool(result.reacquired),
        tool=None
        if tool is None
        else {
            **(base.get("tool") or {}),
            "T_camera_tool": jsonable(np.asarray(tool.T_camera_tool)),
            "tip_mm": jsonable(np.asarray(tool.tip_mm)),
            "axis": jsonable(np.asarray(tool.axis)),
            "fre_mm": float(tool.fre_mm),
            "point_indices": jsonable(np.asarray(tool.point_indices)),
        },
        registration=None
        if reg is None
        else {
            **(base.get("registration") or {}),
            "mode": reg.mode,
            "fell_back": bool(reg.fell_back),
            "message": reg.message,
            "fre_mm": float(reg.fre_mm),
            "n_markers": int(reg.n_markers),
        },
        lesions=[
            {
                "name": les.name,
                "estimate_mm": jsonable(np.asarray(les.estimate_mm)),
                "expected_error_mm": float(les.expected_error_mm),
            }
            for les in result.lesions
        ],
        stage_ms=jsonable(dict(result.stage_ms)),
    )
    if include_surface and result.surface_camera_mm is not None:
        base["surface_camera_mm"] = jsonable(np.asarray(result.surface_camera_mm))
    return base


def dataclass_payload(obj: Any) -> dict[str, Any]:
    """Any frozen dataclass (SteeringDecision, DeviceStatus, LinkStats, Cue, Event...) -> JSON dict."""
    if not (dataclasses.is_dataclass(obj) and not isinstance(obj, type)):
        raise ValueError(f"expected a dataclass instance, got {type(obj).__name__}")
    return jsonable(obj)


decision_payload = dataclass_payload
status_payload = dataclass_payload
cue_payload = dataclass_payload
event_payload = dataclass_payload


def command_payload(kind: str, **fields: Any) -> dict[str, Any]:
    """`/device/command` payload: kind in SET/DST/MOD/HLD/HBT plus its fields (az_deg, el_deg, mm, mode...)."""
    if kind not in ("SET", "DST", "MOD", "HLD", "HBT"):
        raise ValueError(f"command kind: expected SET/DST/MOD/HLD/HBT, got {kind!r}")
    return {"kind": kind, **jsonable(fields)}


def truth_payload(truth: dict[str, Any]) -> dict[str, Any]:
    """`/truth` payload from a simulator scene's truth dict (arrays -> lists)."""
    if not isinstance(truth, dict):
        raise ValueError(f"truth: expected a dict, got {type(truth).__name__}")
    return jsonable(truth)


# -- session context (what a replay needs to rebuild the pipeline) -------------------------------------------
def model_to_json(model: Any, *, include_surface: bool = True) -> dict[str, Any]:
    """A PatientModel as one JSON object (markers, radii, lesions, provenance, surface vertices/faces)."""
    out: dict[str, Any] = {
        "markers_mm": jsonable(np.asarray(model.markers_mm)),
        "marker_radii_mm": None
        if model.marker_radii_mm is None
        else jsonable(np.asarray(model.marker_radii_mm)),
        "lesions": [
            {
                "name": les.name,
                "centroid_mm": jsonable(np.asarray(les.centroid_mm)),
                "volume_mm3": les.volume_mm3,
            }
            for les in model.lesions
        ],
        "provenance": jsonable(dict(model.provenance)),
        "surface": None,
    }
    if include_surface and model.surface is not None:
        out["surface"] = {
            "vertices_mm": np.round(np.asarray(model.surface.vertices_mm, float), 3).tolist(),
            "faces": np.asarray(model.surface.faces, int).tolist(),
        }
    return out


def model_from_json(doc: dict[str, Any]) -> Any:
    """Inverse of `model_to_json`."""
    from mri.model import Lesion, Mesh, PatientModel

    if not isinstance(doc, dict) or "markers_mm" not in doc:
        raise ValueError(f"model: expected an object with markers_mm, got {type(doc).__name__}")
    surface = None
    if doc.get("surface"):
        surface = Mesh(
            vertices_mm=np.asarray(doc["surface"]["vertices_mm"], float),
            faces=np.asarray(doc["surface"]["faces"], np.int64),
        )
    radii = doc.get("marker_radii_mm")
    return PatientModel(
        markers_mm=np.asarray(doc["markers_mm"], float),
        lesions=tuple(
            Lesion(
                name=les["name"],
                centroid_mm=np.asarray(les["centroid_mm"], float),
                volume_mm3=les["volume_mm3"],
            )
            for les in doc.get("lesions", [])
        ),
        surface=surface,
        marker_radii_mm=None if radii is None else np.asarray(radii, float),
        provenance=dict(doc.get("provenance") or {}),
    )


def session_metadata(*, calib: Any, model: Any, tool: Any, **extra: Any) -> dict[str, Any]:
    """Recorder metadata that makes a recording self-contained for `breastnav replay`.

    Keys: "calibration" (CALIB.json object), "tool" (tool-file object), "model" (`model_to_json`), plus `extra`
    (e.g. kind="session", params=..., config path). Pass it as `Recorder(path, metadata=session_metadata(...))`.
    """
    from tracking.calibration import calibration_to_json
    from tracking.tool import tool_to_dict

    return {
        "calibration": calibration_to_json(calib),
        "tool": tool_to_dict(tool),
        "model": model_to_json(model),
        **extra,
    }


def session_context(
    metadata: dict[str, Any],
    *,
    source: str = "recording",
    calib_path: str | Path | None = None,
    model_path: str | Path | None = None,
    tool_path: str | Path | None = None,
) -> tuple[Any, Any, Any]:
    """(StereoCalibration, PatientModel, ToolDefinition) of a recording: from the files given, else from its
    `session_metadata` (the default tool file when the recording names none).

    Raises:
        ValueError: neither a file nor the metadata provides the calibration or the model.
    """
    from mri.model import load_model
    from tracking.calibration import calibration_from_json, load_calibration
    from tracking.tool import DEFAULT_TOOL_PATH, load_tool, tool_from_dict

    if calib_path is not None:
        calib = load_calibration(calib_path)
    elif isinstance(metadata.get("calibration"), dict):
        calib = calibration_from_json(metadata["calibration"], source=f"{source}: calibration")
    else:
        raise ValueError(
            f"{source}: the recording has no calibration in its metadata; pass --calib CALIB.json"
        )
    if model_path is not None:
        model = load_model(model_path)
    elif isinstance(metadata.get("model"), dict):
        model = model_from_json(metadata["model"])
    else:
        raise ValueError(
            f"{source}: the recording has no patient model in its metadata; pass --model MODEL.json"
        )
    if tool_path is not None:
        tool = load_tool(tool_path)
    elif isinstance(metadata.get("tool"), dict):
        tool = tool_from_dict(metadata["tool"], source=f"{source}: tool")
    else:
        tool = load_tool(DEFAULT_TOOL_PATH)
    return calib, model, tool


class RecordingSource:
    """A FrameSource (app.sources protocol) over a recording's `/frames/left` + `/frames/right` pairs.

    Pairs are matched by capture time (in any file order) and delivered in the order their pair completes; a
    `/truth` message with the same time is attached as `frame.truth = {"recorded_truth": payload}`.

    Args:
        path: the `.mcap` recording (must have been recorded with frames).
        realtime: pace frames at their recorded intervals (scaled by `speed`); False = as fast as read.
        speed: playback speed factor when realtime (> 0).
        restamp: give frames the current monotonic time as `t_capture` (needed when live code checks the age
            of a result, e.g. the steering gate); the recorded time is then in `frame.truth["recorded_t"]`.
    """

    def __init__(
        self, path: str | Path, *, realtime: bool = False, speed: float = 1.0, restamp: bool = False
    ) -> None:
        if not (speed > 0 and math.isfinite(speed)):
            raise ValueError(f"speed: expected a number > 0, got {speed!r}")
        self.path = Path(path)
        self.realtime = realtime
        self.speed = float(speed)
        self.restamp = restamp
        self.frames_read = 0
        self._iter = self._pairs()
        self._t0_rec: float | None = None
        self._t0_wall = 0.0
        self._closed = False
        self.ended = False  # True once the recording has no more pairs

    def _pairs(self) -> Iterator[tuple[float, np.ndarray, np.ndarray, dict[str, Any] | None]]:
        # Pass 1 (JSON only): ground truth by capture time. Pass 2: images paired by capture time, in any order
        # (an async recorder writes images after the JSON of the same frame).
        truths = {round(m.t, 6): m.payload for m in iter_records(self.path, topics={"/truth"})}
        pending: dict[float, dict[str, np.ndarray]] = {}
        for msg in iter_records(self.path, topics={"/frames/left", "/frames/right"}):
            key = round(msg.t, 6)
            sides = pending.setdefault(key, {})
            sides["left" if msg.topic == "/frames/left" else "right"] = msg.payload["image"]
            if len(sides) == 2:
                del pending[key]
                yield msg.t, sides["left"], sides["right"], truths.get(key)
            elif len(pending) > 64:  # a camera's frames went missing: forget the oldest unpaired image
                del pending[min(pending)]

    def read(self, timeout: float = 1.0) -> Any:
        """The next recorded pair as an app.sources.StereoFrame, None at the end."""
        from app.sources import StereoFrame

        if self._closed:
            return None
        try:
            t, left, right, truth = next(self._iter)
        except StopIteration:
            self.ended = True
            return None
        now = time.monotonic()
        if self._t0_rec is None:
            self._t0_rec, self._t0_wall = t, now
        if self.realtime:
            due = self._t0_wall + (t - self._t0_rec) / self.speed
            if due > now:
                time.sleep(due - now)
        extra: dict[str, Any] = {"recorded_t": t}
        if truth is not None:
            extra["recorded_truth"] = truth
        index = self.frames_read
        self.frames_read += 1
        return StereoFrame(
            left=left,
            right=right,
            t_capture=time.monotonic() if self.restamp else t,
            index=index,
            truth=extra,
        )

    def close(self) -> None:
        self._closed = True
