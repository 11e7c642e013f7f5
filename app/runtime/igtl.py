"""OpenIGTLink streaming of tracking results, so 3D Slicer / SlicerIGT can show the needle and lesion.

Messages per published result (device names as Slicer shows them; all in the left-camera frame, mm):
- TRANSFORM "NeedleToCamera": `T_camera_tool` (tool marker frame -> camera).
- TRANSFORM "NeedleTipToCamera": identity rotation from the tool, translation = needle tip in camera mm
  (SlicerIGT's usual "tip" transform, used to drive a needle model or a distance readout).
- POINT "Lesion": lesion estimate(s), one point per lesion, named by lesion.
- POINT "Markers": the labelled breast markers that were seen this frame, named "M<index>".
Each message carries the frame's capture time (converted from the monotonic clock to Unix time, as
OpenIGTLink timestamps are wall-clock). Nothing is sent for a part that is missing (no tool -> no
transforms) and nothing is queued while no client is connected (a late client gets current data, not a
backlog).

Uses pyigtl's server with one change: pyigtl's `OpenIGTLinkServer.__init__` installs SIGINT/SIGTERM handlers
(which fails outside the main thread and takes over the app's Ctrl+C); `_QuietServer` does the same set-up
without them. pyigtl serves one client at a time (Slicer's OpenIGTLinkIF connects once).
"""

from __future__ import annotations

import socketserver
import threading
import time
from typing import Any

import numpy as np
import pyigtl
from pyigtl.comm import OpenIGTLinkBase, TCPRequestHandler


class _QuietServer(pyigtl.OpenIGTLinkServer):
    """pyigtl.OpenIGTLinkServer without the signal handlers, bound to an explicit host (port 0 = any free)."""

    def __init__(self, port: int, host: str) -> None:  # noqa: D107 - mirrors pyigtl's __init__
        OpenIGTLinkBase.__init__(self)
        self.host = host
        socketserver.TCPServer.allow_reuse_address = True
        socketserver.TCPServer.__init__(self, (host, port), TCPRequestHandler)
        self.port = self.server_address[1]
        self._previous_signal_handlers = {}

    def start(self) -> None:
        self._serve_thread = threading.Thread(target=self.serve_forever, name="igtl-server", daemon=True)
        self._serve_thread.start()

    def _close_server(self) -> None:
        self._connected = False
        self.communication_thread_stop_requested = True
        self.shutdown()
        self.server_close()


def monotonic_to_unix(t: float) -> float:
    """A `time.monotonic()` time -> Unix seconds (OpenIGTLink's timestamp clock)."""
    return time.time() - (time.monotonic() - float(t))


class IgtlStreamer:
    """OpenIGTLink server publishing tool pose, tip, lesion estimates and markers.

    Args:
        port: TCP port (18944 is OpenIGTLink's default; 0 = any free port, read `.port`).
        host: bind address; loopback by default (no network exposure unless asked).

    Raises:
        ValueError: bad port.
        OSError: the port is taken.
    """

    def __init__(self, port: int, *, host: str = "127.0.0.1") -> None:
        if not isinstance(port, int) or not 0 <= port <= 65535:
            raise ValueError(f"igtl port: expected 0-65535, got {port!r}")
        self._server = _QuietServer(port, host)
        self.host = host
        self.port: int = self._server.port
        self.sent = 0
        self._server.start()
        self._stopped = False

    @property
    def connected(self) -> bool:
        """A client is connected (pyigtl's view: set on accept, cleared on a send error)."""
        return bool(self._server.is_connected())

    def messages_for(self, result: Any, *, t: float | None = None) -> list[pyigtl.MessageBase]:
        """The OpenIGTLink messages for one `FrameResult` (see the module docstring).

        Args:
            result: a tracking.pipeline.FrameResult (reads .tool, .lesions, .markers_camera_mm, .t_capture).
            t: capture time, monotonic s (default: result.t_capture).
        """
        stamp = monotonic_to_unix(result.t_capture if t is None else t)
        out: list[pyigtl.MessageBase] = []
        tool = getattr(result, "tool", None)
        if tool is not None:
            T = np.asarray(tool.T_camera_tool, dtype=float)
            out.append(pyigtl.TransformMessage(T, timestamp=stamp, device_name="NeedleToCamera"))
            T_tip = T.copy()
            T_tip[:3, 3] = np.asarray(tool.tip_mm, dtype=float)
            out.append(pyigtl.TransformMessage(T_tip, timestamp=stamp, device_name="NeedleTipToCamera"))
        lesions = [les for les in getattr(result, "lesions", ()) if np.all(np.isfinite(les.estimate_mm))]
        if lesions:
            out.append(
                pyigtl.PointMessage(
                    positions=[[float(v) for v in les.estimate_mm] for les in lesions],
                    names=[les.name[:63] for les in lesions],
                    rgba_colors=[[255, 64, 64, 255]] * len(lesions),
                    groups="Lesion",
                    timestamp=stamp,
                    device_name="Lesion",
                )
            )
        markers = np.asarray(getattr(result, "markers_camera_mm", np.zeros((0, 3))), dtype=float).reshape(
            -1, 3
        )
        seen = np.flatnonzero(np.all(np.isfinite(markers), axis=1))
        if seen.size:
            out.append(
                pyigtl.PointMessage(
                    positions=markers[seen].tolist(),
                    names=[f"M{int(i)}" for i in seen],
                    rgba_colors=[[64, 200, 255, 255]] * int(seen.size),
                    groups="Markers",
                    timestamp=stamp,
                    device_name="Markers",
                )
            )
        return out

    def publish(self, result: Any, *, t: float | None = None) -> int:
        """Send one result's messages to the connected client (non-blocking); returns how many were queued.

        Nothing is queued while no client is connected.
        """
        if self._stopped or not self.connected:
            return 0
        n = 0
        for msg in self.messages_for(result, t=t):
            if self._server.send_message(msg, wait=False):
                n += 1
        self.sent += n
        return n

    def stop(self) -> None:
        """Close the connection and the listening socket; idempotent."""
        if self._stopped:
            return
        self._stopped = True
        self._server.stop()

    def __enter__(self) -> IgtlStreamer:
        return self

    def __exit__(self, *exc: object) -> None:
        self.stop()
