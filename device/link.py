"""Host side of the serial link to the needle guide: owns the port, a reader thread and a heartbeat thread.

Transport apart from protocol (like ``serial.threaded.ReaderThread`` + ``Packetizer``): the port is anything
``serial.serial_for_url`` opens (a device path, the simulator's pty or its symlink, ``loop://``); the bytes go
into `device.protocol.HostParser`, which frames and decodes them and counts what it drops.

Threads:
- reader: opens the port (reconnecting with exponential back-off when it fails or disappears), reads, parses,
  keeps the latest `DeviceStatus`/`Hello` snapshots, matches ACKs to sent sequence numbers (RTT).
- heartbeat: sends ``$HBT`` at `heartbeat_hz` (the device pauses after 150 ms and holds after 500 ms of silence)
  ONLY while the caller's steering loop keeps feeding the link (`feed()`, or `apply()`/`send_target()`, within
  `feed_timeout_s`): the heartbeat proves that the loop is alive, not merely the process. It also works out the
  link state and calls `on_event` on changes (callbacks always come from one thread, never under a lock).

Writes from any thread (heartbeat, the app's steering loop, `stop`) go through one lock. The final safety gate is
in `send_target`: no SET unless the link is up, the latest STA is fresh (< 200 ms) and says the button is held,
the device speaks protocol 2 (a version-1 device is shown read-only), and it reports no fault and is homed
(`refusal` then says why, in words for the GUI and speech). The link knows nothing of tracking.
"""

from __future__ import annotations

import collections
import dataclasses
import math
import os
import queue
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass
from typing import TYPE_CHECKING, Literal

import serial

from device.firmware import wire
from device.protocol import (
    Ack,
    DeviceError,
    DeviceStatus,
    Hello,
    HostParser,
    encode_distance,
    encode_heartbeat,
    encode_hold,
    encode_mode,
    encode_release_cone,
    encode_reset,
    encode_set,
)

if TYPE_CHECKING:
    from device.steering import SteeringDecision

__all__ = ["DeviceStatus", "Hello", "DeviceError", "HostLink", "LinkEvent", "LinkStats", "LinkState"]

LinkState = Literal["connecting", "up", "down"]
_SEQ_MOD = wire.SEQ_MODULO
_PROTOCOL = int(wire.PROTOCOL_VERSION)  # the version the host speaks, as DeviceStatus.protocol holds it


@dataclass(frozen=True)
class LinkStats:
    """Counters of one HostLink since `start()` (immutable snapshot).

    Attributes:
        sent: sentences written.
        received: device sentences decoded.
        checksum_errors, parse_errors, unknown, overlong, garbage: what the parser dropped (see ParserCounters).
        reconnects: times the port was reopened after a loss.
        rtt_ms: median round-trip time sentence -> ACK over the last 200 ACKs, ms (NaN before the first ACK).
        last_set_write_t: time.monotonic() when the last SET was written to the port (None before the first).
        heartbeats: HBT sentences written.
        acks: ACKs matched to a sent sentence.
        device_errors: ERR sentences received.
        write_errors: writes that failed (the port is then reopened).
        refused: send_target calls refused by the safety gate.
        heartbeats_withheld: heartbeat slots skipped because the steering loop had not fed the link.
        last_error: text of the last port error or device ERR ("" if none).
    """

    sent: int = 0
    received: int = 0
    checksum_errors: int = 0
    parse_errors: int = 0
    unknown: int = 0
    overlong: int = 0
    garbage: int = 0
    reconnects: int = 0
    rtt_ms: float = math.nan
    last_set_write_t: float | None = None
    heartbeats: int = 0
    acks: int = 0
    device_errors: int = 0
    write_errors: int = 0
    refused: int = 0
    heartbeats_withheld: int = 0
    last_error: str = ""


@dataclass(frozen=True)
class LinkEvent:
    """Something the user should hear about.

    Attributes:
        kind: "up", "down", "hello", "device-error", "fault" (the device reports a fault: motors off until reset),
            "read-only" (a version-1 device: status only, no steering) or "loop-stalled" (the steering loop
            stopped feeding the link: heartbeats withheld, the device holds).
        t: time.monotonic() when it happened.
        message: one line for the GUI / speech.
        code: the device's ERR code for "device-error" (e.g. "2" clamped, "3" button released, "6" fault), the
            fault name for "fault", else "".
    """

    kind: Literal["up", "down", "hello", "device-error", "fault", "read-only", "loop-stalled"]
    t: float
    message: str
    code: str = ""


def _is_url(port: str) -> bool:
    return "://" in port


class HostLink:
    """The PC end of the needle-guide link.

    Args:
        port: serial device path, pty path or symlink, or a pyserial URL (``loop://``, ``socket://...``).
        baud: baud rate (ignored by ptys and Bluetooth SPP, kept for real UARTs).
        heartbeat_hz: heartbeat rate, >= 10 Hz (the device pauses motion after 150 ms of silence).
        feed_timeout_s: heartbeats go out only while `feed()` (or `apply`/`send_target`) was called within this
            time; a frozen steering loop thus lets the device hold.
        accept_v1: a protocol-1 device: "read-only" (status decoded and shown, nothing commanded) or "refuse"
            (its statuses are ignored: the link never comes up); either way `refusal` says so.
        on_event: called with a `LinkEvent` on link up/down, HEL and ERR (from the heartbeat thread).
        up_timeout_s: the link is "up" while an STA arrived within this time.
        status_max_age_s: send_target needs an STA younger than this.
        read_timeout_s: reader poll interval (bounds the stop and drop-detection latency).
        backoff_initial_s, backoff_max_s: reconnect back-off, doubled after each failed open.
        write_timeout_s: a write blocked this long is dropped (counted in `write_errors`; the sentence is lost,
            the device's parser skips a cut one).
        write_stall_reopen_s: writes that keep timing out for this long (a stalled Bluetooth link) count as a
            port failure: reopen. One timed-out write alone does not: on a busy computer a thread can be
            descheduled for longer than `write_timeout_s` (a browser rendering in software on 2 cores made the
            link reconnect 3-23 times a run that way).
    Raises:
        ValueError: on a bad rate or timeout.
    """

    def __init__(
        self,
        port: str,
        *,
        baud: int = 115200,
        heartbeat_hz: float = 20.0,
        feed_timeout_s: float = 0.2,
        accept_v1: Literal["read-only", "refuse"] = "read-only",
        on_event: Callable[[LinkEvent], None] | None = None,
        up_timeout_s: float = 0.3,
        status_max_age_s: float = 0.2,
        read_timeout_s: float = 0.02,
        backoff_initial_s: float = 0.05,
        backoff_max_s: float = 0.5,
        write_timeout_s: float = 0.2,
        write_stall_reopen_s: float = 2.0,
    ) -> None:
        if not isinstance(port, str) or not port:
            raise ValueError(f"port: expected a device path or pyserial URL, got {port!r}")
        if not (
            isinstance(heartbeat_hz, int | float) and math.isfinite(heartbeat_hz) and heartbeat_hz >= 10.0
        ):
            raise ValueError(
                f"heartbeat_hz: expected >= 10 Hz (the device pauses after 150 ms), got {heartbeat_hz!r}"
            )
        if accept_v1 not in ("read-only", "refuse"):
            raise ValueError(f"accept_v1: expected 'read-only' or 'refuse', got {accept_v1!r}")
        for name, value in (
            ("feed_timeout_s", feed_timeout_s),
            ("up_timeout_s", up_timeout_s),
            ("status_max_age_s", status_max_age_s),
            ("read_timeout_s", read_timeout_s),
            ("backoff_initial_s", backoff_initial_s),
            ("backoff_max_s", backoff_max_s),
            ("write_timeout_s", write_timeout_s),
            ("write_stall_reopen_s", write_stall_reopen_s),
        ):
            if not (isinstance(value, int | float) and math.isfinite(value) and value > 0):
                raise ValueError(f"{name}: expected a number > 0 s, got {value!r}")
        self.port = port
        self.baud = int(baud)
        self.heartbeat_hz = float(heartbeat_hz)
        self.feed_timeout_s = float(feed_timeout_s)
        self.accept_v1 = accept_v1
        self.on_event = on_event
        self.up_timeout_s = float(up_timeout_s)
        self.status_max_age_s = float(status_max_age_s)
        self.read_timeout_s = float(read_timeout_s)
        self.backoff_initial_s = float(backoff_initial_s)
        self.backoff_max_s = float(backoff_max_s)
        self.write_timeout_s = float(write_timeout_s)
        self.write_stall_reopen_s = float(write_stall_reopen_s)
        self._stall_since: float | None = None  # first of the current run of timed-out writes

        self._lock = threading.Lock()  # shared state below
        self._changed = threading.Condition(self._lock)  # notified on every received message / port change
        self._wlock = threading.Lock()  # port writes and the port handle itself
        self._stop = threading.Event()
        self._threads: list[threading.Thread] = []
        self._events: queue.SimpleQueue[LinkEvent] = queue.SimpleQueue()
        self._parser = HostParser()

        self._serial: serial.SerialBase | None = None
        self._opened_path: str | None = None
        self._port_failed: BaseException | None = None
        self._seq = 0
        self._pending: collections.OrderedDict[int, float] = collections.OrderedDict()
        self._rtts: collections.deque[float] = collections.deque(maxlen=200)
        self._status: DeviceStatus | None = None
        self._history: collections.deque[DeviceStatus] = collections.deque(maxlen=128)  # ~5 s at 25 Hz
        self._hello: Hello | None = None
        self._last_device_error: DeviceError | None = None
        self._ever_up = False
        self._reported_state: LinkState = "connecting"
        self._mode_sent: str | None = None
        self._last_dst_t = -math.inf
        self._n = {k: 0 for k in ("sent", "received", "reconnects", "heartbeats", "acks", "device_errors")}
        self._n.update(write_errors=0, refused=0, heartbeats_withheld=0)
        self._fed_t = -math.inf  # time.monotonic() of the last feed()
        self._stall_reported = False
        self._protocol: int | None = None  # the device's protocol version (HEL, or the shape of its STA)
        self._fault_seen = ""
        self._mode_sent_t = -math.inf
        self._cen_t = -math.inf
        self._last_error = ""
        self._drop_reason = ""
        self._last_set_write_t: float | None = None
        self._opens = 0
        self._opened_t = math.inf  # time.monotonic() when the current port was opened

    # ------------------------------------------------------------------------------------------ lifecycle
    def start(self) -> HostLink:
        """Start the reader and heartbeat threads (the port is opened by the reader). Returns self."""
        if self._threads:
            raise RuntimeError("HostLink.start: already started")
        self._stop.clear()
        self._threads = [
            threading.Thread(target=self._reader_loop, name="breastnav-link-reader", daemon=True),
            threading.Thread(target=self._heartbeat_loop, name="breastnav-link-heartbeat", daemon=True),
        ]
        for t in self._threads:
            t.start()
        return self

    @property
    def threads(self) -> tuple[threading.Thread, ...]:
        """The reader and heartbeat threads (empty before `start()` and after `stop()`), e.g. for the caller to
        give them real-time priority: both block (the port's read timeout, the heartbeat's wait)."""
        return tuple(self._threads)

    @property
    def alive(self) -> bool:
        """The threads are running (start() called, stop() not yet)."""
        return bool(self._threads) and not self._stop.is_set()

    def stop(self, timeout: float = 1.0) -> None:
        """Tell the device to hold (HLD + MOD idle), stop the threads, close the port; returns within ~timeout."""
        if self._port_open():
            self.hold()
            self.send_mode("idle")
        self._stop.set()
        deadline = time.monotonic() + timeout
        for t in self._threads:
            t.join(max(0.0, deadline - time.monotonic()))
        with self._wlock:
            self._close_locked()
        self._threads = []
        with self._changed:
            self._changed.notify_all()

    def __enter__(self) -> HostLink:
        return self.start()

    def __exit__(self, *exc: object) -> None:
        self.stop()

    # ------------------------------------------------------------------------------------------ state
    @property
    def link_state(self) -> LinkState:
        """ "up" while the port is open and an STA arrived within up_timeout_s; "connecting" before the first
        "up"; "down" after it."""
        with self._lock:
            return self._state_locked(time.monotonic())

    def _state_locked(self, now: float) -> LinkState:
        st = self._status
        if (
            self._serial is not None
            and st is not None
            and st.t_rx >= self._opened_t  # a status from before a reconnect does not count
            and now - st.t_rx <= self.up_timeout_s
        ):
            return "up"
        return "down" if self._ever_up else "connecting"

    def status(self) -> DeviceStatus | None:
        """Latest STA (immutable, with its receive time), or None before the first."""
        with self._lock:
            return self._status

    # ------------------------------------------------------------------------------------------ the loop's watchdog
    def feed(self) -> None:
        """Call once per iteration of the steering loop: heartbeats go out only while this happens (within
        `feed_timeout_s`), so the device holds when the loop freezes even though this process still runs.
        `apply()` and `send_target()` feed too."""
        with self._lock:
            self._feed_locked(time.monotonic())

    def _feed_locked(self, now: float) -> None:
        self._fed_t = now
        self._stall_reported = False

    def _fed_locked(self, now: float) -> bool:
        return now - self._fed_t <= self.feed_timeout_s

    @property
    def loop_alive(self) -> bool:
        """The steering loop fed the link within `feed_timeout_s` (heartbeats are being sent)."""
        with self._lock:
            return self._fed_locked(time.monotonic())

    # ------------------------------------------------------------------------------------------ the device's state
    @property
    def protocol(self) -> int | None:
        """The device's protocol version (from its HEL, or the shape of its STA); None before either."""
        with self._lock:
            return self._protocol

    @property
    def read_only(self) -> bool:
        """The device speaks an older protocol: its status is shown, nothing is commanded."""
        with self._lock:
            return self._read_only_locked()

    def _read_only_locked(self) -> bool:
        return self._protocol is not None and self._protocol != _PROTOCOL

    def _note_protocol_locked(self, protocol: int) -> None:
        """The device's protocol, from its HEL or the shape of its STA; a change to an old one is announced."""
        if self._protocol != protocol:
            self._protocol = protocol
            if self._read_only_locked():
                self._emit("read-only", self._refusal_locked())

    @property
    def fault(self) -> str:
        """The fault the device reports in its latest STA (wire.FAULTS), "" when none."""
        with self._lock:
            st = self._status
            return st.fault or ("fault" if st.faulted else "") if st is not None else ""

    @property
    def refusal(self) -> str:
        """Why the device itself must not be steered now, in words for the GUI and speech; "" when it may.

        Covers the device's own state only (protocol, fault, homing); the button, link and freshness gates are
        separate (see `send_target`)."""
        with self._lock:
            return self._refusal_locked()

    def _refusal_locked(self) -> str:
        if self._read_only_locked():
            verb = "read-only" if self.accept_v1 == "read-only" else "refused"
            return (
                f"device speaks protocol {self._protocol}, the host needs {wire.PROTOCOL_VERSION}: {verb}, "
                "no steering (update the firmware)"
            )
        st = self._status
        if st is not None and st.faulted:
            name = (st.fault or "unknown").replace("-", " ")
            return f"device fault: {name}; motors off until the device is reset"
        if st is not None and not st.homed:
            return "device not homed yet: hold the button until homing ends"
        return ""

    def status_at(self, t: float) -> DeviceStatus | None:
        """The device status at time `t` (monotonic s), angles interpolated between the two STA around it.

        Use it with a camera frame's capture time: the tracked needle pose and the device angles that define the
        base frame (`T_camera_device`) then belong to the same instant even while the motors move. Before the
        oldest kept STA: None; after the newest: the newest.
        """
        with self._lock:
            history = list(self._history)
        if not history or t < history[0].t_rx:
            return None
        if t >= history[-1].t_rx:
            return history[-1]
        for a, b in zip(reversed(history[:-1]), reversed(history[1:]), strict=True):
            if a.t_rx <= t:
                span = b.t_rx - a.t_rx
                w = (t - a.t_rx) / span if span > 0 else 1.0
                return dataclasses.replace(
                    a,
                    t_rx=t,
                    az_deg=a.az_deg + w * (b.az_deg - a.az_deg),
                    el_deg=a.el_deg + w * (b.el_deg - a.el_deg),
                )
        return history[0]

    @property
    def hello(self) -> Hello | None:
        """Latest HEL (firmware and protocol versions), or None."""
        with self._lock:
            return self._hello

    @property
    def last_device_error(self) -> DeviceError | None:
        with self._lock:
            return self._last_device_error

    def stats(self) -> LinkStats:
        """Counters snapshot."""
        c = self._parser.counters()
        with self._lock:
            rtt = float(sorted(self._rtts)[len(self._rtts) // 2]) if self._rtts else math.nan
            return LinkStats(
                checksum_errors=c.checksum_errors,
                parse_errors=c.parse_errors,
                unknown=c.unknown,
                overlong=c.overlong,
                garbage=c.garbage,
                rtt_ms=rtt,
                last_set_write_t=self._last_set_write_t,
                last_error=self._last_error,
                **self._n,
            )

    def rtt_samples_ms(self) -> tuple[float, ...]:
        """The last (up to 200) round-trip times sentence -> ACK, ms, oldest first."""
        with self._lock:
            return tuple(self._rtts)

    def wait_for(self, predicate: Callable[[HostLink], bool], timeout: float) -> bool:
        """Block until `predicate(self)` is true (re-checked on every received message and every 50 ms).

        Returns:
            True if it became true within `timeout` seconds.
        """
        deadline = time.monotonic() + timeout
        while True:
            if predicate(self):
                return True
            remaining = deadline - time.monotonic()
            if remaining <= 0:
                return False
            with self._changed:
                self._changed.wait(min(remaining, 0.05))

    # ------------------------------------------------------------------------------------------ sending
    def _next_seq_locked(self) -> int:
        self._seq = (self._seq + 1) % _SEQ_MOD
        return self._seq

    def _port_open(self) -> bool:
        return self._serial is not None

    def _write(
        self, make: Callable[[int], bytes], *, is_set: bool = False, is_heartbeat: bool = False
    ) -> bool:
        """Encode with the next seq and write under the write lock. False when the port is closed or fails."""
        with self._wlock:
            ser = self._serial
            if ser is None:
                return False
            seq = self._next_seq_locked()
            data = make(seq)
            try:
                ser.write(data)
            except serial.SerialTimeoutException as exc:
                now = time.monotonic()
                if self._stall_since is None:
                    self._stall_since = now
                stalled_s = now - self._stall_since
                if stalled_s >= self.write_stall_reopen_s:
                    self._port_failed = exc
                with self._lock:
                    self._n["write_errors"] += 1
                    self._last_error = f"write timed out ({stalled_s:.1f} s of timed-out writes): {exc}"
                return False
            except (serial.SerialException, OSError) as exc:
                self._port_failed = exc
                with self._lock:
                    self._n["write_errors"] += 1
                    self._last_error = f"write failed: {exc}"
                return False
            self._stall_since = None
            t = time.monotonic()
            with self._lock:
                self._n["sent"] += 1
                if is_heartbeat:
                    self._n["heartbeats"] += 1
                if is_set:
                    self._last_set_write_t = t
                self._pending[seq] = t
                while len(self._pending) > 256:
                    self._pending.popitem(last=False)
            return True

    def send_target(self, az_deg: float, el_deg: float) -> bool:
        """Send SET if the safety gate allows: link up, STA < status_max_age_s old, button held, and the device
        itself steerable (`refusal` empty: protocol 2, no fault, homed). Feeds the loop watchdog.

        Args:
            az_deg, el_deg: target angles, degrees (the device clamps them to its ranges and flags it).
        Returns:
            True if the SET was written.
        Raises:
            ValueError: non-finite angle.
        """
        for name, value in (("az_deg", az_deg), ("el_deg", el_deg)):
            if not math.isfinite(float(value)):
                raise ValueError(f"{name}: expected a finite angle in degrees, got {value!r}")
        now = time.monotonic()
        with self._lock:
            self._feed_locked(now)
            st = self._status
            ok = (
                self._state_locked(now) == "up"
                and st is not None
                and now - st.t_rx < self.status_max_age_s
                and st.button
                and not self._refusal_locked()
            )
            if not ok:
                self._n["refused"] += 1
                return False
        return self._write(lambda seq: encode_set(seq, az_deg, el_deg), is_set=True)

    def send_distance(self, distance_mm: float | None) -> bool:
        """Send DST (distance to target for the device display; None/NaN = unknown). True if written."""
        return self._write(lambda seq: encode_distance(seq, distance_mm))

    def send_mode(self, mode: str) -> bool:
        """Send MOD (idle | positioning | insertion); a read-only device only ever gets idle. True if written."""
        if mode not in wire.MODES:
            raise ValueError(f"mode: expected one of {wire.MODES}, got {mode!r}")
        if mode != "idle" and self.read_only:
            return False
        ok = self._write(lambda seq: encode_mode(seq, mode))
        if ok:
            with self._lock:
                self._mode_sent = mode
                self._mode_sent_t = time.monotonic()
        return ok

    def hold(self) -> bool:
        """Send HLD (hold position now). True if written."""
        return self._write(encode_hold)

    def release_cone(self) -> bool:
        """Send CEN: the needle is out of tissue, the device may release its insertion cone (it refuses in
        insertion mode). `apply` sends it by itself when a positioning decision meets an armed cone."""
        if self.read_only:
            return False
        ok = self._write(encode_release_cone)
        if ok:
            with self._lock:
                self._cen_t = time.monotonic()
        return ok

    def reset_fault(self) -> bool:
        """Send RST: clear the device's fault (it trips again at once if the cause is still there)."""
        if self.read_only:
            return False
        return self._write(encode_reset)

    def apply(self, decision: SteeringDecision, *, distance_hz: float = 5.0) -> bool:
        """Forward one steering decision: MOD when the phase changed (or after a reconnect), SET when
        `decision.send` (still through the safety gate), then DST at most at `distance_hz`.

        Also: re-sends MOD when the device's STA reports another mode than the one sent (a device reset), and
        sends CEN when the decision says the needle is out of tissue ("positioning") while the device still has
        its insertion cone armed. Feeds the loop watchdog.

        Returns:
            True if a SET was written.
        """
        now = time.monotonic()
        with self._lock:
            self._feed_locked(now)
            mode_sent, mode_t = self._mode_sent, self._mode_sent_t
            st = self._status
            cen_t = self._cen_t
        device_mode_differs = (
            st is not None and st.mode is not None and st.t_rx > mode_t + 0.15 and st.mode != mode_sent
        )
        if decision.phase != mode_sent or device_mode_differs:
            self.send_mode(decision.phase)
        if decision.phase == "positioning" and st is not None and st.cone_armed and now - cen_t > 0.2:
            self.release_cone()
        # SET before DST: the display's distance is not on the capture -> SET path (MOD is: the device takes a
        # SET in the mode it was last told)
        sent = self.send_target(decision.az_deg, decision.el_deg) if decision.send else False
        if now - self._last_dst_t >= 1.0 / distance_hz:  # NaN (no lesion/tool) shows as unknown
            if self.send_distance(decision.distance_mm):
                self._last_dst_t = now
        return sent

    # ------------------------------------------------------------------------------------------ threads
    def _emit(self, kind: str, message: str, code: str = "") -> None:
        self._events.put(LinkEvent(kind=kind, t=time.monotonic(), message=message, code=code))  # type: ignore[arg-type]

    def _close_locked(self) -> None:
        ser, self._serial = self._serial, None
        self._opened_path = None
        if ser is not None:
            try:
                ser.close()
            except (serial.SerialException, OSError):
                pass

    def _drop(self, why: str) -> None:
        with self._wlock:
            self._close_locked()
            self._port_failed = None
        with self._changed:
            self._last_error = self._drop_reason = why
            self._mode_sent = None
            self._changed.notify_all()

    def _open(self) -> bool:
        # open the symlink's target itself, so the path we watch is the one we opened
        path = None if _is_url(self.port) else os.path.realpath(self.port)
        try:
            ser = serial.serial_for_url(
                path or self.port,
                baudrate=self.baud,
                timeout=self.read_timeout_s,
                write_timeout=self.write_timeout_s,
            )
        except (serial.SerialException, OSError, ValueError) as exc:
            with self._lock:
                self._last_error = f"open {self.port} failed: {exc}"
            return False
        self._parser.reset()
        with self._changed:
            self._opened_t = time.monotonic()  # before the port is visible: older statuses never count
            if self._opens > 0:
                self._n["reconnects"] += 1
            self._opens += 1
            self._mode_sent = None
        with self._wlock:
            self._serial = ser
            self._opened_path = path
            self._port_failed = None
            self._stall_since = None
        with self._changed:
            self._changed.notify_all()
        return True

    def _path_gone(self) -> bool:
        """The device path vanished or now points elsewhere (the simulator's symlink to a new pty)."""
        if self._opened_path is None:
            return False
        try:
            return os.path.realpath(self.port) != self._opened_path or not os.path.exists(self._opened_path)
        except OSError:
            return True

    def _reader_loop(self) -> None:
        while not self._stop.is_set():
            try:
                self._read_until_stopped()
            except Exception as exc:  # noqa: BLE001 - a bug must not silently end the link: report, reopen
                with self._lock:
                    self._last_error = f"reader failed: {exc!r}"
                self._drop(f"reader failed: {exc!r}")
                self._stop.wait(self.backoff_max_s)

    def _read_until_stopped(self) -> None:
        backoff = self.backoff_initial_s
        next_path_check = 0.0
        last_open = -math.inf
        while not self._stop.is_set():
            ser = self._serial
            if ser is None:
                # at most one open per backoff_initial_s, even when each open succeeds and the port fails at
                # once: this thread may run in the real-time class, where a loop that never blocks starves a core
                early = last_open + self.backoff_initial_s - time.monotonic()
                if early > 0 and self._stop.wait(early):
                    break
                last_open = time.monotonic()
                if self._open():
                    backoff = self.backoff_initial_s
                else:
                    self._stop.wait(backoff)
                    backoff = min(backoff * 2.0, self.backoff_max_s)
                continue
            if self._port_failed is not None:
                self._drop(f"port failed: {self._port_failed}")
                continue
            now = time.monotonic()
            if now >= next_path_check:
                next_path_check = now + 0.1
                if self._path_gone():
                    self._drop(f"{self.port} disappeared")
                    continue
            try:
                data = ser.read(max(1, ser.in_waiting))
            except (serial.SerialException, OSError, TypeError, AttributeError) as exc:
                # TypeError/AttributeError: pyserial on a port closed under it by stop()
                if not self._stop.is_set():
                    self._drop(f"read failed: {exc}")
                continue
            if data:
                self._handle(data, time.monotonic())

    def _handle(self, data: bytes, t_rx: float) -> None:
        messages = self._parser.feed(data, t_rx)
        if not messages:
            return
        with self._changed:
            for msg in messages:
                self._n["received"] += 1
                if isinstance(msg, DeviceStatus):
                    self._note_protocol_locked(msg.protocol)
                    if msg.protocol != _PROTOCOL and self.accept_v1 == "refuse":
                        continue  # refused: its statuses never make the link "up"
                    self._status = msg
                    self._history.append(msg)
                    if msg.faulted and msg.fault != self._fault_seen:
                        self._emit("fault", self._refusal_locked(), msg.fault)
                    self._fault_seen = msg.fault if msg.faulted else ""
                elif isinstance(msg, Ack):
                    t_sent = self._pending.pop(msg.seq, None)
                    if t_sent is not None:
                        self._n["acks"] += 1
                        self._rtts.append((t_rx - t_sent) * 1e3)
                elif isinstance(msg, Hello):
                    self._hello = msg
                    self._mode_sent = None  # the device (re)started: tell it the mode again
                    text = f"device firmware {msg.firmware}, protocol {msg.protocol}"
                    if msg.gear is not None:
                        text += f", gear {msg.gear}"
                    try:
                        proto = int(msg.protocol)
                    except ValueError:
                        proto = 0
                    if msg.protocol != wire.PROTOCOL_VERSION:
                        text += f" (host speaks protocol {wire.PROTOCOL_VERSION}: mismatch, read-only)"
                    self._note_protocol_locked(proto)
                    self._emit("hello", text)
                elif isinstance(msg, DeviceError):
                    self._last_device_error = msg
                    self._n["device_errors"] += 1
                    self._last_error = f"device error {msg.code}: {msg.text}"
                    self._emit("device-error", f"device error {msg.code}: {msg.text}", msg.code)
            if self._state_locked(t_rx) == "up":
                self._ever_up = True
            self._changed.notify_all()

    def _heartbeat_loop(self) -> None:
        period = 1.0 / self.heartbeat_hz
        next_t = time.monotonic()
        while True:
            if self._serial is not None:
                with self._lock:
                    fed = self._fed_locked(time.monotonic())
                    stalled_now = not fed and not self._stall_reported and self._fed_t > -math.inf
                    if not fed:
                        self._n["heartbeats_withheld"] += 1
                        self._stall_reported = True
                if fed:
                    self._write(encode_heartbeat, is_heartbeat=True)
                elif stalled_now:
                    self._emit(
                        "loop-stalled",
                        "steering loop stalled: heartbeats withheld, the device holds",
                    )
            self._report_state()
            next_t += period
            now = time.monotonic()
            if next_t < now:  # late (machine busy): no burst of catch-up heartbeats
                next_t = now + period
            if self._stop.wait(next_t - now):
                break
        self._drain_events()

    def _report_state(self) -> None:
        with self._lock:
            state = self._state_locked(time.monotonic())
            if state == "up":
                self._ever_up = True
            previous, self._reported_state = self._reported_state, state
            why = self._drop_reason if self._serial is None else ""
        if state != previous:
            if state == "up":
                self._emit("up", f"device link up on {self.port}")
            elif previous == "up":
                self._emit(
                    "down", f"device link lost ({why or 'no status for %.0f ms' % (self.up_timeout_s * 1e3)})"
                )
        self._drain_events()

    def _drain_events(self) -> None:
        while True:
            try:
                event = self._events.get_nowait()
            except queue.Empty:
                return
            if self.on_event is not None:
                try:
                    self.on_event(event)
                except Exception as exc:  # noqa: BLE001 - a broken callback must not stop the heartbeat
                    with self._lock:
                        self._last_error = f"on_event raised {exc!r}"
