"""device/protocol.py + device/link.py: host framing and decoding, and HostLink over real ptys.

Two peers: a tiny scripted device on os.openpty (exact bytes, full control of STA/ACK/ERR/HEL), and the real
firmware behind device/sim.py's DeviceSimulator. Waits are on queues, Events and `HostLink.wait_for` with
timeouts, never a bare sleep.
"""

from __future__ import annotations

import contextlib
import functools
import math
import os
import queue
import select
import threading
import time
from pathlib import Path

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from device import protocol
from device.firmware import nmea
from device.link import HostLink, LinkEvent
from device.sim import DeviceSimulator

WAIT = 5.0  # generous: the machine is shared


def _xor(body: bytes) -> int:
    return functools.reduce(lambda a, b: a ^ b, body, 0)


def _sentence(body: str) -> bytes:
    return b"$" + body.encode() + b"*" + f"{_xor(body.encode()):02X}".encode() + b"\r\n"


# ------------------------------------------------------------------------------------------- encoding
def test_encode_exact_bytes():
    assert protocol.encode_set(7, 12.345, -3.0) == _sentence("SET,7,12.35,-3.00")
    assert protocol.encode_set(8, -0.001, 0.0) == _sentence("SET,8,0.00,0.00")  # never "-0.00"
    assert protocol.encode_distance(9, 42.26) == _sentence("DST,9,42.3")
    assert protocol.encode_distance(9, math.nan) == protocol.encode_distance(9, None) == _sentence("DST,9,-")
    assert protocol.encode_heartbeat(10) == _sentence("HBT,10")
    assert protocol.encode_mode(11, "insertion") == _sentence("MOD,11,insertion")
    assert protocol.encode_hold(12) == _sentence("HLD,12")


@pytest.mark.parametrize(
    ("call", "match"),
    [
        (lambda: protocol.encode_set(1, math.nan, 0.0), "az_deg: expected a finite number"),
        (lambda: protocol.encode_set(1, 0.0, math.inf), "el_deg: expected a finite number"),
        (lambda: protocol.encode_set(-1, 0.0, 0.0), "seq: expected a non-negative int"),
        (lambda: protocol.encode_mode(1, "fast"), "mode: expected one of"),
        (lambda: protocol.encode_distance(1, math.inf), "distance_mm: expected a finite number"),
    ],
)
def test_encode_rejects(call, match):
    with pytest.raises(ValueError, match=match):
        call()


# ------------------------------------------------------------------------------------------- parser
STA = _sentence("STA,41,1,87,12.50,-3.25,15,positioning,-,-,-")
STA_V1 = _sentence("STA,41,1,87,12.50,-3.25,15")


def fed(link: HostLink, period: float = 0.02) -> HostLink:
    """`link`, fed every `period` s by a thread standing in for the app's steering loop, until it stops."""

    def loop() -> None:
        while link.alive:
            link.feed()
            time.sleep(period)  # pacing a stand-in loop, not waiting for a result

    threading.Thread(target=loop, daemon=True).start()
    return link


@contextlib.contextmanager
def feeding(link: HostLink, period: float = 0.02):
    """A stand-in for the app's steering loop: feeds the link every `period` s (heartbeats need it)."""
    stop = threading.Event()

    def loop() -> None:
        while not stop.is_set():
            link.feed()
            stop.wait(period)

    t = threading.Thread(target=loop, daemon=True)
    t.start()
    try:
        yield
    finally:
        stop.set()
        t.join(1.0)


def test_parser_decodes_every_device_sentence():
    p = protocol.HostParser()
    data = (
        STA
        + _sentence("ACK,5")
        + _sentence("ERR,6,2,clamped to 90.00 0.00 (range)")
        + _sentence("HEL,0.2.0,2,el-carrier")
        + _sentence("STA,42,1,87,12.50,-3.25,65,insertion,stall,10.00,-2.00")
        + STA_V1
        + _sentence("HEL,0.1.0,1")
    )
    msgs = p.feed(data, t_rx=3.5)
    assert msgs == [
        protocol.DeviceStatus(t_rx=3.5, seq=41, button=True, battery_pct=87.0, az_deg=12.5, el_deg=-3.25, flags=0x15,
                     mode="positioning"),
        protocol.Ack(t_rx=3.5, seq=5),
        protocol.DeviceError(t_rx=3.5, seq=6, code="2", text="clamped to 90.00 0.00 (range)"),
        protocol.Hello(t_rx=3.5, firmware="0.2.0", protocol="2", gear="el-carrier"),
        protocol.DeviceStatus(t_rx=3.5, seq=42, button=True, battery_pct=87.0, az_deg=12.5, el_deg=-3.25, flags=0x65,
                     mode="insertion", fault="stall", cone=(10.0, -2.0)),
        protocol.DeviceStatus(t_rx=3.5, seq=41, button=True, battery_pct=87.0, az_deg=12.5, el_deg=-3.25, flags=0x15,
                     protocol=1),
        protocol.Hello(t_rx=3.5, firmware="0.1.0", protocol="1"),
    ]  # fmt: skip
    s = msgs[0]
    assert s.clamped and not s.heartbeat_hold and s.moving and not s.low_battery and not s.faulted
    assert s.homed and not s.cone_armed
    f = msgs[4]
    assert f.faulted and f.cone_armed and f.flag_names == ("clamped", "moving", "fault", "cone")
    assert p.counters().sentences == 7


def test_parser_any_split_gives_same_messages():
    data = STA + b"\r\n" + _sentence("ACK,5") + STA
    whole = protocol.HostParser().feed(data, 0.0)
    for cut in range(1, len(data)):
        p = protocol.HostParser()
        assert p.feed(data[:cut], 0.0) + p.feed(data[cut:], 0.0) == whole
    p = protocol.HostParser()
    assert [m for b in data for m in p.feed(bytes([b]), 0.0)] == whole


@pytest.mark.parametrize(
    ("data", "counter"),
    [
        (b"hello world", "garbage"),
        (STA[:-4] + b"00\r\n", "checksum_errors"),
        (b"$STA,1,1,80\r\n", "parse_errors"),  # no *HH
        (_sentence("STA,1,1,80,1.00"), "parse_errors"),  # too few fields
        (_sentence("STA,1,7,80,1.00,2.00,00"), "parse_errors"),  # button not 0/1
        (_sentence("STA,1,1,80,nan,2.00,00"), "parse_errors"),  # not finite
        (_sentence("XYZ,1"), "unknown"),
        (_sentence("SET,1,2.00,3.00"), "unknown"),  # host tags echoed back are not device sentences
        (b"$" + b"A" * 200 + b"\r\n", "overlong"),
        (STA[:20] + STA, "garbage"),  # cut off by a new '$'
    ],
)
def test_parser_counts_each_kind_of_bad_input(data, counter):
    p = protocol.HostParser()
    msgs = p.feed(data + STA, 0.0)
    assert getattr(p.counters(), counter) >= 1
    assert isinstance(msgs[-1], protocol.DeviceStatus)  # and the next good sentence still comes through


@settings(max_examples=300, deadline=None)
@given(st.binary(max_size=600))
def test_fuzz_random_bytes_never_raise(data):
    p = protocol.HostParser()
    p.feed(data, 0.0)
    assert isinstance(p.feed(STA, 1.0), list)


@settings(max_examples=150, deadline=None)
@given(st.lists(st.binary(max_size=40).filter(lambda b: b"$" not in b), min_size=1, max_size=8))
def test_fuzz_garbage_between_sentences_loses_nothing(garbage):
    p = protocol.HostParser()
    data = b"".join(g + STA for g in garbage)
    msgs = p.feed(data, 0.0)
    assert len(msgs) == len(garbage)


# ------------------------------------------------------------------------------------------- scripted pty peer
class ScriptedDevice:
    """A minimal device on a real pty: streams STA at `sta_hz`, ACKs every host sentence with a seq, records
    what arrives (tag, fields, raw bytes, time) on a queue. Its path is a symlink that `drop`/`restore` move."""

    def __init__(
        self, tmp: Path, *, button: bool = True, sta_hz: float = 50.0, ack: bool = True, protocol: int = 2
    ) -> None:
        self.link = tmp / "scripted-device"
        self.button = button
        self.protocol = protocol
        self.mode = "idle"
        self.fault = "-"
        self.cone = ("-", "-")
        self.extra_flags = 0
        self.sta_hz = sta_hz
        self.ack = ack
        self.streaming = threading.Event()
        self.streaming.set()
        self.received: queue.Queue[tuple[float, str, list[str], bytes]] = queue.Queue()
        self.extra: queue.Queue[bytes] = queue.Queue()  # bytes to inject into the stream
        self._stop = threading.Event()
        self._lock = threading.Lock()
        self._master: int | None = None
        self._slave: int | None = None
        self._open()
        self._thread = threading.Thread(target=self._run, daemon=True)
        self._thread.start()

    def _open(self) -> None:
        m, s = os.openpty()
        os.set_blocking(m, False)
        tmp = self.link.with_name(self.link.name + ".tmp")
        if tmp.is_symlink():
            tmp.unlink()
        os.symlink(os.ttyname(s), tmp)
        os.replace(tmp, self.link)
        with self._lock:
            self._master, self._slave = m, s

    def drop(self) -> None:
        """The port disappears: pty closed, symlink removed."""
        with self._lock:
            for fd in (self._master, self._slave):
                os.close(fd)
            self._master = self._slave = None
        self.link.unlink()

    def restore(self) -> None:
        self._open()

    def _write(self, data: bytes) -> None:
        with self._lock:
            if self._master is not None:
                try:
                    os.write(self._master, data)
                except OSError:
                    pass

    def _run(self) -> None:
        parser = nmea.Parser(tags=nmea.HOST_TAGS)
        raw = bytearray()
        k = 0
        next_sta = time.monotonic()
        while not self._stop.is_set():
            with self._lock:
                m = self._master
            if m is None:
                self._stop.wait(0.01)
                continue
            try:
                r, _, _ = select.select([m], [], [], 0.005)
                data = os.read(m, 4096) if r else b""
            except OSError:
                data = b""
            if data:
                t = time.monotonic()
                for b in data:
                    raw.append(b)
                    if b == 0x0A:
                        line, raw[:] = bytes(raw), b""
                        for tag, fields in parser.feed(line):
                            self.received.put((t, tag, fields, line))
                            if tag == "MOD" and len(fields) == 2:
                                self.mode = fields[1]
                            if self.ack and fields:
                                self._write(nmea.encode("ACK", (fields[0],)))
            while not self.extra.empty():
                self._write(self.extra.get_nowait())
            now = time.monotonic()
            if self.streaming.is_set() and now >= next_sta:
                k += 1
                flags = (0x10 if self.button else 0) | self.extra_flags
                fields = [k, 1 if self.button else 0, 80, 0.0, 0.0, f"{flags:02X}"]
                if self.protocol >= 2:
                    fields += [self.mode, self.fault, *self.cone]
                self._write(nmea.encode("STA", fields))
                next_sta = max(next_sta + 1.0 / self.sta_hz, now - 0.1)

    def next(self, tag: str | None = None, timeout: float = WAIT) -> tuple[float, str, list[str], bytes]:
        """Next received sentence (of `tag`, skipping others)."""
        deadline = time.monotonic() + timeout
        while True:
            item = self.received.get(timeout=max(0.001, deadline - time.monotonic()))
            if tag is None or item[1] == tag:
                return item

    def drain(self) -> list[tuple[float, str, list[str], bytes]]:
        out = []
        while True:
            try:
                out.append(self.received.get_nowait())
            except queue.Empty:
                return out

    def close(self) -> None:
        self._stop.set()
        self._thread.join(2.0)
        with self._lock:
            for fd in (self._master, self._slave):
                if fd is not None:
                    os.close(fd)
            self._master = self._slave = None


@pytest.fixture
def scripted(tmp_path):
    dev = ScriptedDevice(tmp_path)
    yield dev
    dev.close()


@pytest.fixture
def events():
    q: queue.Queue[LinkEvent] = queue.Queue()
    return q


def _next_event(q: queue.Queue[LinkEvent], kind: str, timeout: float = WAIT) -> LinkEvent:
    deadline = time.monotonic() + timeout
    while True:
        ev = q.get(timeout=max(0.001, deadline - time.monotonic()))
        if ev.kind == kind:
            return ev


def _up(link: HostLink) -> bool:
    return link.wait_for(lambda lk: lk.link_state == "up", WAIT)


def test_link_rejects_bad_arguments():
    with pytest.raises(ValueError, match="heartbeat_hz: expected >= 10 Hz"):
        HostLink("loop://", heartbeat_hz=8.0)
    with pytest.raises(ValueError, match="feed_timeout_s: expected a number > 0"):
        HostLink("loop://", feed_timeout_s=0.0)
    with pytest.raises(ValueError, match="accept_v1: expected 'read-only' or 'refuse'"):
        HostLink("loop://", accept_v1="maybe")
    with pytest.raises(ValueError, match="port: expected"):
        HostLink("")
    with pytest.raises(ValueError, match="up_timeout_s: expected a number > 0"):
        HostLink("loop://", up_timeout_s=0.0)


def test_exact_bytes_heartbeat_and_set(scripted, events):
    link = fed(HostLink(str(scripted.link), on_event=events.put).start())
    try:
        t, tag, fields, raw = scripted.next("HBT")
        assert raw == protocol.encode_heartbeat(int(fields[0]))
        assert _up(link)
        assert _next_event(events, "up").kind == "up"
        assert link.send_target(12.345, -3.0)
        t_written = link.stats().last_set_write_t
        _, tag, fields, raw = scripted.next("SET")
        assert (
            raw
            == protocol.encode_set(int(fields[0]), 12.345, -3.0)
            == _sentence(f"SET,{fields[0]},12.35,-3.00")
        )
        assert t_written is not None and t_written <= time.monotonic()
        assert link.send_distance(87.25) and link.send_mode("positioning") and link.hold()
        got = [scripted.next(tag) for tag in ("DST", "MOD", "HLD")]
        assert [g[3] for g in got] == [
            protocol.encode_distance(int(got[0][2][0]), 87.25),
            protocol.encode_mode(int(got[1][2][0]), "positioning"),
            protocol.encode_hold(int(got[2][2][0])),
        ]
        # one sequence counter for all host sentences: SET < DST < MOD < HLD
        seqs = [int(fields[0])] + [int(g[2][0]) for g in got]
        assert seqs == sorted(seqs) and len(set(seqs)) == 4
        # every sentence was ACKed: RTT measured
        assert link.wait_for(lambda lk: lk.stats().acks >= 4, WAIT)
        assert 0.0 < link.stats().rtt_ms < 1000.0
    finally:
        link.stop()


def test_heartbeat_sequence_and_rate(scripted):
    link = fed(HostLink(str(scripted.link), heartbeat_hz=20.0).start())
    try:
        beats = [scripted.next("HBT") for _ in range(12)]
    finally:
        link.stop()
    seqs = [int(b[2][0]) for b in beats]
    assert all(b > a for a, b in zip(seqs, seqs[1:], strict=False))
    assert link.stats().heartbeats >= 12
    # the rate itself is reported by the bench (no timing assertions here); it is at least positive
    assert beats[-1][0] > beats[0][0]


def test_gate_no_set_while_button_released(tmp_path):
    dev = ScriptedDevice(tmp_path, button=False)
    link = fed(HostLink(str(dev.link)).start())
    try:
        assert _up(link)
        assert link.wait_for(lambda lk: lk.status() is not None and not lk.status().button, WAIT)
        assert link.send_target(10.0, 5.0) is False
        dev.button = True
        assert link.wait_for(lambda lk: lk.status().button, WAIT)
        assert link.send_target(11.0, 5.0) is True
        _, _, fields, _ = dev.next("SET")
        assert fields[1:] == ["11.00", "5.00"]  # the refused SET never reached the port
        assert link.stats().refused == 1
    finally:
        link.stop()
        dev.close()


def test_gate_no_set_when_status_stale(scripted):
    link = fed(HostLink(str(scripted.link)).start())
    try:
        assert _up(link)
        scripted.streaming.clear()  # device goes quiet (but the port stays)
        assert link.wait_for(lambda lk: time.monotonic() - lk.status().t_rx > 0.2, WAIT)
        assert link.send_target(10.0, 5.0) is False
        assert all(item[1] != "SET" for item in scripted.drain())
        assert link.wait_for(lambda lk: lk.link_state == "down", WAIT)
        scripted.streaming.set()
        assert _up(link)
        assert link.send_target(10.0, 5.0) is True
    finally:
        link.stop()


def test_set_rejects_non_finite(scripted):
    link = HostLink(str(scripted.link)).start()
    try:
        with pytest.raises(ValueError, match="az_deg: expected a finite angle"):
            link.send_target(math.nan, 0.0)
    finally:
        link.stop()


def test_events_down_and_up_again(scripted, events):
    link = fed(HostLink(str(scripted.link), on_event=events.put).start())
    try:
        _next_event(events, "up")
        scripted.streaming.clear()
        down = _next_event(events, "down")
        assert "lost" in down.message
        scripted.streaming.set()
        _next_event(events, "up")
    finally:
        link.stop()


def test_err_and_hel_reach_snapshots_and_events(scripted, events):
    link = fed(HostLink(str(scripted.link), on_event=events.put).start())
    try:
        assert _up(link)
        scripted.extra.put(
            _sentence("HEL,9.9.9,2,el-carrier") + _sentence("ERR,3,2,clamped to 90.00 0.00 (range)")
        )
        hello = _next_event(events, "hello")
        assert "9.9.9" in hello.message and "mismatch" not in hello.message and "el-carrier" in hello.message
        err = _next_event(events, "device-error")
        assert err.code == "2" and "clamped" in err.message
        assert not link.read_only
        scripted.extra.put(_sentence("HEL,9.9.9,1"))
        assert "mismatch" in _next_event(events, "hello").message
        assert link.wait_for(lambda lk: lk.hello is not None, WAIT)
        assert link.hello.firmware == "9.9.9"
        assert link.last_device_error.seq == 3
        assert link.stats().device_errors == 1
    finally:
        link.stop()


def test_garbage_on_the_line_is_counted_and_survived(scripted):
    link = fed(HostLink(str(scripted.link)).start())
    try:
        assert _up(link)
        bad = b"\x00\xff noise " + STA[:-4] + b"00\r\n" + b"$" + b"B" * 150 + b"\r\n" + _sentence("ZZZ,1")
        scripted.extra.put(bad)
        assert link.wait_for(lambda lk: lk.stats().overlong >= 1 and lk.stats().unknown >= 1, WAIT)
        s = link.stats()
        assert s.garbage >= 8 and s.checksum_errors >= 1
        n = s.received
        assert link.wait_for(lambda lk: lk.stats().received > n + 3, WAIT)
        assert link.link_state == "up"
    finally:
        link.stop()


def test_reconnect_after_port_vanishes(scripted, events):
    link = fed(HostLink(str(scripted.link), on_event=events.put).start())
    try:
        _next_event(events, "up")
        scripted.drop()
        _next_event(events, "down")
        assert link.link_state == "down"
        assert link.send_target(1.0, 1.0) is False
        scripted.restore()
        _next_event(events, "up")
        assert link.stats().reconnects == 1
        assert link.send_target(1.0, 1.0) is True
        _, _, fields, _ = scripted.next("SET")
        assert fields[1:] == ["1.00", "1.00"]
    finally:
        link.stop()


def test_a_timed_out_write_alone_keeps_the_port_a_lasting_stall_reopens_it(scripted, events):
    """The link's writes time out (a stalled Bluetooth link, or this process descheduled on a busy computer):
    a short run of timeouts drops those sentences but keeps the port; writes that keep timing out for
    write_stall_reopen_s reopen it."""
    import serial

    link = fed(HostLink(str(scripted.link), on_event=events.put, write_stall_reopen_s=1.0).start())
    try:
        _next_event(events, "up")
        port = link._serial
        real, stalled = port.write, threading.Event()

        def write(data):
            if stalled.is_set():
                raise serial.SerialTimeoutException("Write timeout")
            return real(data)

        port.write = write
        stalled.set()
        time.sleep(0.4)  # heartbeats keep trying: each times out
        stalled.clear()
        assert link.wait_for(lambda lk: lk.send_target(1.0, 1.0), WAIT)
        st = link.stats()
        assert st.write_errors > 0 and st.reconnects == 0, st
        _, _, fields, _ = scripted.next("SET")
        assert fields[1:] == ["1.00", "1.00"]
        stalled.set()  # now for good (on this port object: a reopened port writes again)
        assert link.wait_for(lambda lk: lk.stats().reconnects == 1, WAIT + 2.0), link.stats()
        assert link.wait_for(lambda lk: lk.send_target(2.0, 2.0), WAIT)
    finally:
        link.stop()


def test_port_absent_at_start_then_appears(tmp_path):
    path = tmp_path / "late-device"
    link = HostLink(str(path)).start()
    try:
        assert link.link_state == "connecting"
        assert link.send_target(0.0, 0.0) is False
        dev = ScriptedDevice(tmp_path)
        os.replace(dev.link, path)
        try:
            assert _up(link)
        finally:
            dev.link = path
            dev.close()
    finally:
        link.stop()


def test_stop_sends_hold_then_idle_and_joins(scripted):
    link = fed(HostLink(str(scripted.link)).start())
    assert _up(link)
    scripted.drain()
    threads = list(link._threads)
    link.stop(timeout=1.0)
    assert not any(t.is_alive() for t in threads)
    tags = []
    while True:
        try:
            tags.append(scripted.next(timeout=0.5)[1])
        except queue.Empty:
            break
    assert tags[-2:] == ["HLD", "MOD"]
    assert link.link_state != "up"


def test_loop_url_is_a_port_but_never_a_device():
    link = fed(HostLink("loop://").start())
    try:
        # our own heartbeats come back: framed fine, but host tags are not device sentences
        assert link.wait_for(lambda lk: lk.stats().unknown >= 3, WAIT)
        assert link.link_state == "connecting"
        assert link.send_target(0.0, 0.0) is False
    finally:
        link.stop()


def test_broken_event_callback_does_not_stop_the_link(scripted):
    def boom(event):
        raise RuntimeError("callback broke")

    link = fed(HostLink(str(scripted.link), on_event=boom).start())
    try:
        assert _up(link)
        assert link.wait_for(lambda lk: "callback broke" in lk.stats().last_error, WAIT)
        n = link.stats().heartbeats
        assert link.wait_for(lambda lk: lk.stats().heartbeats > n + 2, WAIT)
    finally:
        link.stop()


# ------------------------------------------------------------------------------------------- DeviceSimulator
@pytest.fixture
def sim(tmp_path):
    s = DeviceSimulator(link_path=tmp_path / "breastnav-device", button="released", seed=1)
    s.start()
    yield s
    s.stop()


def _near(status: protocol.DeviceStatus | None, az: float, el: float, tol: float = 0.3) -> bool:
    return status is not None and abs(status.az_deg - az) < tol and abs(status.el_deg - el) < tol


def test_sim_gating_button_then_motion(sim):
    link = fed(HostLink(sim.port).start())
    try:
        assert _up(link)
        assert link.send_target(20.0, 10.0) is False  # released
        assert sim.firmware.received.get("SET", 0) == 0
        sim.press()
        assert link.wait_for(lambda lk: lk.status().button, WAIT)
        assert link.send_mode("positioning") and link.send_target(20.0, 10.0)
        assert link.wait_for(lambda lk: _near(lk.status(), 20.0, 10.0), WAIT)
        az, el = sim.true_angles()
        assert az == pytest.approx(20.0, abs=0.3) and el == pytest.approx(10.0, abs=0.3)
        assert link.wait_for(lambda lk: lk.stats().acks >= 2, WAIT)
        assert link.stats().rtt_ms > 0
    finally:
        link.stop()


def test_sim_heartbeat_keeps_device_alive_and_stop_holds(sim):
    sim.press()
    link = fed(HostLink(sim.port, heartbeat_hz=10.0).start())
    try:
        assert link.wait_for(lambda lk: lk.status() is not None and lk.status().button, WAIT)
        # 1 s with heartbeats only: never a heartbeat-timeout hold
        deadline = time.monotonic() + 1.0
        while time.monotonic() < deadline:
            link.wait_for(lambda lk: False, 0.05)
            assert not link.status().heartbeat_hold
        assert sim.firmware.received.get("HBT", 0) >= 3
    finally:
        link.stop()
    assert link.wait_for(lambda lk: sim.firmware.received.get("HLD", 0) == 1, WAIT)
    assert link.wait_for(lambda lk: sim.firmware.mode == "idle", WAIT)
    # host silent -> the device holds by itself after 500 ms
    assert link.wait_for(lambda lk: sim.firmware.heartbeat_hold, WAIT)


def test_sim_reconnect_after_drop(sim):
    got: queue.Queue[LinkEvent] = queue.Queue()
    link = fed(HostLink(sim.port, on_event=got.put).start())
    try:
        _next_event(got, "up")
        t0 = time.monotonic()
        sim.drop(0.3)
        _next_event(got, "down")
        up = _next_event(got, "up")
        assert up.t > t0
        assert link.stats().reconnects == 1
        sim.press()
        assert link.wait_for(lambda lk: lk.status().button, WAIT)
        assert link.send_target(-15.0, 5.0)
        assert link.wait_for(lambda lk: _near(lk.status(), -15.0, 5.0), WAIT)
    finally:
        link.stop()


def test_sim_closed_loop_steering_aligns_needle(sim):
    """steering.step + HostLink.apply against the firmware: the simulated needle ends up pointing at the lesion."""
    from device.steering import SteeringConfig, SteeringInput, SteeringState, direction, rotation, step
    from tracking.tool import T_tool_needle0, load_tool

    tool = load_tool()
    T_camera_device = np.eye(4)
    T_camera_device[:3, 3] = (10.0, -5.0, 300.0)  # the hand holds the device still
    lesion = (T_camera_device @ np.append(direction(25.0, -12.0) * 120.0, 1.0))[:3]
    cfg = SteeringConfig(rate_limit_deg_s=120.0)
    sim.press()
    link = HostLink(sim.port).start()
    state = SteeringState()
    try:
        assert link.wait_for(lambda lk: lk.status() is not None and lk.status().button, WAIT)
        deadline = time.monotonic() + 8.0
        decision = None
        while time.monotonic() < deadline:
            az, el = sim.true_angles()  # the camera sees the real needle
            R4 = np.eye(4)
            R4[:3, :3] = rotation(az, el)
            T_camera_tool = T_camera_device @ R4 @ np.linalg.inv(T_tool_needle0(tool))
            st_ = link.status()
            now = time.monotonic()
            inp = SteeringInput(
                t_now=now, result_t_capture=now, T_camera_tool=T_camera_tool, tool=tool, lesion_mm=lesion,
                confidence=1.0, device_az_deg=st_.az_deg, device_el_deg=st_.el_deg, button=st_.button,
                link_up=link.link_state == "up",
            )  # fmt: skip
            state, decision = step(state, inp, cfg)
            link.apply(decision)
            if decision.aligned and decision.error_deg < 0.5:
                break
            link.wait_for(lambda lk, t=st_.t_rx: lk.status().t_rx > t, 1.0)
        assert decision is not None and decision.aligned, decision
        assert sim.firmware.mode == "positioning"
        # DST goes out at <= 5 Hz: the display shows a distance from the last 200 ms (it shrinks as the needle turns)
        assert sim.firmware.distance_mm is not None
        assert (
            decision.distance_mm - 0.1
            <= sim.firmware.distance_mm
            <= np.linalg.norm(lesion - [10, -5, 400]) + 0.1
        )
    finally:
        link.stop()


def test_status_at_interpolates_between_statuses():
    link = HostLink("loop://")  # not started: statuses fed straight into the parse path
    link._handle(_sentence("STA,1,1,80,10.00,-4.00,10"), 100.0)
    link._handle(_sentence("STA,2,1,80,20.00,-2.00,10"), 100.04)
    assert link.status_at(99.9) is None
    mid = link.status_at(100.01)
    assert (mid.az_deg, mid.el_deg) == pytest.approx((12.5, -3.5))
    assert link.status_at(100.5).seq == 2
    assert link.status_at(100.0).az_deg == pytest.approx(10.0)


def test_reader_survives_an_internal_error(scripted):
    link = fed(HostLink(str(scripted.link)).start())
    try:
        assert _up(link)
        real_feed = link._parser.feed
        calls = {"n": 0}

        def feed_once_broken(data, t_rx):
            calls["n"] += 1
            if calls["n"] == 1:
                raise RuntimeError("parser bug")
            return real_feed(data, t_rx)

        link._parser.feed = feed_once_broken
        assert link.wait_for(lambda lk: "parser bug" in lk.stats().last_error, WAIT)
        assert link.wait_for(lambda lk: lk.stats().reconnects >= 1 and lk.link_state == "up", WAIT)
    finally:
        link.stop()


def test_status_from_before_a_reconnect_does_not_count(scripted):
    # long timeouts: only the reconnect, not the clock, can make the old status invalid
    link = fed(HostLink(str(scripted.link), up_timeout_s=10.0, status_max_age_s=10.0).start())
    try:
        assert _up(link)
        scripted.streaming.clear()
        scripted.drop()
        assert link.wait_for(lambda lk: lk.link_state == "down", WAIT)
        scripted.restore()
        assert link.wait_for(lambda lk: lk.stats().reconnects == 1, WAIT)
        assert link.link_state == "down"
        assert link.send_target(1.0, 1.0) is False
        scripted.streaming.set()
        assert _up(link)
        assert link.send_target(1.0, 1.0) is True
    finally:
        link.stop()


def test_apply_sends_mode_on_change_distance_and_gated_set(scripted):
    from device.steering import SteeringDecision

    def decision(phase, send, dist=50.0):
        return SteeringDecision(
            send=send, az_deg=4.0, el_deg=-2.0, distance_mm=dist, phase=phase, aligned=False,
            reason="" if send else "button-released", clamped=False,
        )  # fmt: skip

    link = fed(HostLink(str(scripted.link)).start())
    try:
        assert _up(link)
        scripted.drain()
        assert link.apply(decision("positioning", True), distance_hz=1e-3) is True
        assert link.apply(decision("positioning", False), distance_hz=1e-3) is False
        assert link.apply(decision("insertion", True, dist=math.nan), distance_hz=1e-3) is True
        link.hold()  # marker: everything before it has been written
        got = []
        while not got or got[-1][1] != "HLD":
            item = scripted.next()
            if item[1] != "HBT":
                got.append(item)
        tags = [(g[1], g[2][1:]) for g in got]
        assert tags == [
            ("MOD", ["positioning"]),
            ("SET", ["4.00", "-2.00"]),  # the SET first: the distance display is off the capture -> SET path
            ("DST", ["50.0"]),
            ("MOD", ["insertion"]),  # no second DST: at most distance_hz
            ("SET", ["4.00", "-2.00"]),
            ("HLD", []),
        ]
    finally:
        link.stop()


@settings(max_examples=5, deadline=None)
@given(st.lists(st.binary(min_size=1, max_size=300), min_size=1, max_size=5))
def test_fuzz_random_bytes_over_the_pty(tmp_path_factory, chunks):
    dev = ScriptedDevice(tmp_path_factory.mktemp("fuzz"))
    link = fed(HostLink(str(dev.link)).start())
    try:
        assert _up(link)
        for c in chunks:
            dev.extra.put(c)
        n = link.stats().received
        assert link.wait_for(lambda lk: lk.stats().received > n + 5, WAIT)  # STAs keep coming through
        assert link.alive and link.link_state == "up"
    finally:
        link.stop()
        dev.close()


# ------------------------------------------------------------------------------------------- issue 13
def test_frozen_steering_loop_lets_the_device_hold(tmp_path):
    """Item 6: the heartbeat thread ran on its own, so a tracking loop frozen for 3 s kept the device enabled.
    Now heartbeats go out only while the loop feeds the link; frozen, the device holds."""
    sim = DeviceSimulator(link_path=tmp_path / "dev", button="held", seed=1)
    sim.start()
    events_q: queue.Queue[LinkEvent] = queue.Queue()
    link = HostLink(sim.port, on_event=events_q.put).start()
    try:
        assert link.wait_for(lambda lk: lk.status() is not None and lk.status().button, WAIT)
        deadline = time.monotonic() + 1.0
        while time.monotonic() < deadline:  # a 30 Hz steering loop (send_target feeds the link)
            link.send_target(80.0, 0.0)
            link.wait_for(lambda lk: False, 1 / 30)
            assert not sim.firmware.heartbeat_hold
        t_freeze = time.monotonic()  # the loop freezes; the process (and the link's threads) live on
        assert link.wait_for(lambda lk: sim.firmware.heartbeat_hold, 3.0), "device still enabled"
        held_after = time.monotonic() - t_freeze
        assert link.stats().heartbeats_withheld > 0 and not link.loop_alive
        assert "stalled" in _next_event(events_q, "loop-stalled").message
        link.feed()  # the loop is back: heartbeats again, the hold flag clears (motion needs a new SET)
        assert link.wait_for(lambda lk: not sim.firmware.heartbeat_hold, WAIT)
    finally:
        link.stop()
        sim.stop()
    print(f"\nfrozen loop: device hold {held_after * 1000:.0f} ms after the last feed")


def test_version_1_device_is_read_only_with_a_reason(tmp_path):
    dev = ScriptedDevice(tmp_path, protocol=1)
    q: queue.Queue[LinkEvent] = queue.Queue()
    link = fed(HostLink(str(dev.link), on_event=q.put).start())
    try:
        assert _up(link)  # its status is shown ...
        assert link.status().protocol == 1 and link.status().mode is None
        assert link.read_only and link.protocol == 1
        assert "protocol 1" in link.refusal and "read-only" in link.refusal
        assert "read-only" in _next_event(q, "read-only").message
        assert link.send_target(10.0, 5.0) is False  # ... and nothing is commanded
        assert link.send_mode("positioning") is False and link.release_cone() is False
        assert all(item[1] not in ("SET", "MOD", "CEN") for item in dev.drain())
    finally:
        link.stop()
        dev.close()


def test_version_1_device_can_be_refused(tmp_path):
    dev = ScriptedDevice(tmp_path, protocol=1)
    link = fed(HostLink(str(dev.link), accept_v1="refuse").start())
    try:
        assert link.wait_for(lambda lk: lk.protocol == 1, WAIT)
        assert not link.wait_for(lambda lk: lk.link_state == "up", 0.5)
        assert link.status() is None and "refused" in link.refusal
    finally:
        link.stop()
        dev.close()


def test_faulted_device_is_not_steered_and_says_why(tmp_path):
    dev = ScriptedDevice(tmp_path)
    dev.fault, dev.extra_flags = "encoder-stuck", 0x20
    q: queue.Queue[LinkEvent] = queue.Queue()
    link = fed(HostLink(str(dev.link), on_event=q.put).start())
    try:
        assert _up(link)
        ev = _next_event(q, "fault")
        assert ev.code == "encoder-stuck" and "encoder stuck" in ev.message
        assert link.fault == "encoder-stuck"
        assert link.refusal == "device fault: encoder stuck; motors off until the device is reset"
        assert link.send_target(1.0, 1.0) is False
        assert link.reset_fault()
        assert dev.next("RST")[1] == "RST"
        dev.fault, dev.extra_flags = "-", 0
        assert link.wait_for(lambda lk: lk.refusal == "" and lk.send_target(1.0, 1.0), WAIT)
        assert dev.next("SET")[2][1:] == ["1.00", "1.00"]
    finally:
        link.stop()
        dev.close()


def test_apply_releases_the_cone_out_of_tissue_and_confirms_the_mode(scripted):
    from device.steering import SteeringDecision

    def decision(phase):
        return SteeringDecision(
            send=False, az_deg=0.0, el_deg=0.0, distance_mm=5.0, phase=phase, aligned=False, reason="stale",
            clamped=False,
        )  # fmt: skip

    scripted.cone, scripted.extra_flags = ("10.00", "0.00"), 0x40
    link = fed(HostLink(str(scripted.link)).start())
    try:
        assert _up(link)
        link.apply(decision("insertion"), distance_hz=1e-3)  # in tissue: the cone stays
        assert scripted.next("MOD")[2][1] == "insertion"
        assert link.wait_for(lambda lk: lk.status().mode == "insertion", WAIT)
        link.apply(decision("insertion"), distance_hz=1e-3)
        link.apply(decision("positioning"), distance_hz=1e-3)  # out of tissue: MOD, then CEN
        got = [scripted.next("MOD")[2][1], scripted.next("CEN")[1]]
        assert got == ["positioning", "CEN"]
        # the device restarted and reports idle: apply tells it the mode again
        scripted.mode, scripted.cone, scripted.extra_flags = "idle", ("-", "-"), 0
        assert link.wait_for(lambda lk: lk.status().mode == "idle", WAIT)
        link.wait_for(lambda lk: False, 0.2)
        link.apply(decision("positioning"), distance_hz=1e-3)
        assert scripted.next("MOD")[2][1] == "positioning"
        assert not [i for i in scripted.drain() if i[1] == "CEN"]  # no cone armed: no CEN
    finally:
        link.stop()
