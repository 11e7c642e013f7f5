"""Reading recordings (also crashed, footer-less ones), the context a replay needs, and a FrameSource over
the recorded stereo pairs."""

from __future__ import annotations

import base64
import dataclasses
import json
import logging
import math
import time
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import cv2
import numpy as np
from mcap.records import Channel, Footer, Message, Metadata, Schema
from mcap.stream_reader import StreamReader

from app.recording.writer import IMAGE_SCHEMA_NAME, METADATA_NAME

log = logging.getLogger(__name__)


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
    from mri.model import load_model, model_from_dict
    from tracking.calibration import calibration_from_json, load_calibration
    from tracking.tool import DEFAULT_TOOL_PATH, load_tool, tool_from_dict

    def part(name: str, path: Any, load: Any, from_doc: Any, flag: str) -> Any:
        if path is not None:
            return load(path)
        if isinstance(metadata.get(name), dict):
            return from_doc(metadata[name], source=f"{source}: {name}")
        if name == "tool":
            return load_tool(DEFAULT_TOOL_PATH)
        raise ValueError(f"{source}: the recording has no {name} in its metadata; pass {flag}")

    calib = part("calibration", calib_path, load_calibration, calibration_from_json, "--calib CALIB.json")
    model = part("model", model_path, load_model, model_from_dict, "--model MODEL.json")
    tool = part("tool", tool_path, load_tool, tool_from_dict, "--tool TOOL.json")
    return calib, model, tool


class RecordingSource:
    """A FrameSource (app.runtime.sources protocol) over a recording's `/frames/left` + `/frames/right` pairs.

    Pairs are matched by capture time (in any file order) and delivered in the order their pair completes; a
    `/truth` message with the same time is attached as `frame.truth["world"]` (an `app.sim.truth.WorldTruth`),
    the recorded time as `frame.truth["recorded_t"]`. Recordings of format 1 (before the one truth type) have
    their `/truth` ignored, with a warning.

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
        from app.sim.truth import WorldTruth

        info = read_session_info(self.path)
        fmt = int(info.metadata.get("format_version", 1))
        truths: dict[float, Any] = {}
        if fmt >= 2:
            for m in iter_records(self.path, topics={"/truth"}):
                truths[round(m.t, 6)] = WorldTruth.from_json(m.payload, source=f"{self.path}: /truth")
        elif info.message_counts.get("/truth"):
            log.warning(
                "%s: format %d recording: its /truth stream is not read (format 2 is)", self.path, fmt
            )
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
        """The next recorded pair as an app.runtime.sources.StereoFrame, None at the end."""
        from app.runtime.sources import StereoFrame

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
            extra["world"] = truth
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
