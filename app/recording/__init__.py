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

from app.recording.payloads import frame_result_payload, session_metadata
from app.recording.reader import (
    RecordedMessage,
    RecordingSource,
    SessionInfo,
    iter_records,
    read_session,
    read_session_info,
    session_context,
)
from app.recording.writer import FORMAT_VERSION, METADATA_NAME, TOPICS, Recorder

__all__ = [
    "FORMAT_VERSION",
    "METADATA_NAME",
    "TOPICS",
    "RecordedMessage",
    "Recorder",
    "RecordingSource",
    "SessionInfo",
    "frame_result_payload",
    "iter_records",
    "read_session",
    "read_session_info",
    "session_context",
    "session_metadata",
]
