"""device/sim.py over a real pseudo-terminal with pyserial, exactly as the host talks to the real device.

Two clocks: `realtime=False` simulators are stepped by the test (`advance`), so the timing rules are checked
exactly and fast; `realtime=True` ones run their own 500 Hz thread and are watched through a reader thread
and a queue with timeouts (never sleep-and-hope).
"""

from __future__ import annotations

import json
import math
import os
import queue
import signal
import subprocess
import sys
import threading
import time
from pathlib import Path

import pytest
import serial

from device.firmware import nmea
from device.firmware.controller import (
    ERR_NOT_ENABLED,
    FIRMWARE_VERSION,
    FLAG_BUTTON,
    FLAG_HEARTBEAT_HOLD,
)
from device.sim import DeviceSimulator


def _open(port: str) -> serial.Serial:
    s = serial.Serial(port, 115200, timeout=0.05, write_timeout=1.0)
    s.reset_input_buffer()
    return s


class SteppedHost:
    """Host side for a realtime=False simulator: write, advance the device, read what it answered."""

    def __init__(self, sim: DeviceSimulator) -> None:
        self.sim = sim
        self.port = serial.Serial(sim.port, 115200, timeout=0.05, write_timeout=1.0)
        self.parser = nmea.Parser(nmea.DEVICE_TAGS)
        self.seq = 0
        self.rx_bytes = (
            sim.bytes_out
        )  # pyserial's open() flushed the start-up HEL (the device is stepped: no race)
        self.got: list[tuple[str, list[str]]] = []

    def send(self, tag: str, *fields) -> int:
        self.seq += 1
        self.port.write(nmea.encode(tag, [self.seq, *fields]))
        self.port.flush()
        return self.seq

    def advance(self, seconds: float, *, hbt_every: float | None = 0.1) -> list[tuple[str, list[str]]]:
        """Advance the device `seconds`, sending a heartbeat every `hbt_every` s; returns the new sentences."""
        new = []
        step = hbt_every if hbt_every else 0.1  # read at least every 0.1 s: unread output beyond 1 kB is lost
        t = 0.0
        while t < seconds - 1e-9:
            if hbt_every:
                self.send("HBT")
            self.sim.advance(min(step, seconds - t))
            t += step
            new += self._read()
        return new

    def _read(self) -> list[tuple[str, list[str]]]:
        # Read exactly what the device has written so far (the pty hands bytes over asynchronously, so an
        # empty in_waiting does not mean "nothing more is coming").
        out = []
        deadline = time.monotonic() + 5.0
        while self.rx_bytes < self.sim.bytes_out and time.monotonic() < deadline:
            data = self.port.read(max(1, self.port.in_waiting))
            self.rx_bytes += len(data)
            out += self.parser.feed(data)
        assert self.rx_bytes == self.sim.bytes_out, (self.rx_bytes, self.sim.bytes_out)
        self.got += out
        return out

    def discard(self) -> None:
        """Read and drop everything the device has said so far."""
        self._read()
        self.got.clear()

    def close(self) -> None:
        self.port.close()


@pytest.fixture
def stepped():
    sim = DeviceSimulator(realtime=False, seed=1)
    sim.start()
    host = SteppedHost(sim)
    yield sim, host
    host.close()
    sim.stop()


def test_hello_when_host_speaks_after_silence(stepped):
    sim, host = stepped
    for _ in range(15):  # the device booted, said HEL and 1.5 s of STA that the host ignores
        sim.advance(0.1)
        host.discard()
    host.send("HBT")
    got = host.advance(0.05, hbt_every=None)
    assert ("HEL", [FIRMWARE_VERSION, nmea.PROTOCOL_VERSION, "el-carrier"]) in got


def test_status_rate_is_25_hz_of_device_time(stepped):
    sim, host = stepped
    host.advance(0.2)
    got = host.advance(2.0)
    sta = [f for tag, f in got if tag == "STA"]
    assert len(sta) == 50, len(sta)  # 25 Hz; the host needs >= 20 Hz
    seqs = [int(f[0]) for f in sta]
    assert seqs == list(range(seqs[0], seqs[0] + 50))
    assert host.parser.errors() == 0


def test_set_moves_simulated_motors_only_while_pressed(stepped):
    sim, host = stepped
    host.advance(0.2)
    seq = host.send("SET", 30.0, 15.0)
    got = host.advance(1.0)
    assert ("ERR", [str(seq), str(ERR_NOT_ENABLED), "button released"]) in got
    assert sim.true_angles() == (0.0, 0.0)

    sim.press()
    got = host.advance(0.1)
    assert int([f for tag, f in got if tag == "STA"][-1][5], 16) & FLAG_BUTTON
    seq = host.send("SET", 30.0, 15.0)
    got = host.advance(1.5)
    assert ("ACK", [str(seq)]) in got
    az, el = sim.true_angles()
    assert az == pytest.approx(30.0, abs=0.2) and el == pytest.approx(15.0, abs=0.2)
    sta = [f for tag, f in got if tag == "STA"][-1]
    assert float(sta[3]) == pytest.approx(30.0, abs=0.2) and float(sta[4]) == pytest.approx(15.0, abs=0.2)

    # release mid-move: the mechanism stops where it is
    host.send("SET", -60.0, -30.0)
    host.advance(0.15)
    sim.release()
    host.advance(0.3)
    az_held, el_held = sim.true_angles()
    assert -59.0 < az_held < 29.0
    host.advance(1.0)
    az, el = sim.true_angles()
    assert az == pytest.approx(az_held, abs=0.1) and el == pytest.approx(el_held, abs=0.1)


def test_heartbeat_loss_holds_within_500_ms_of_device_time(stepped):
    sim, host = stepped
    sim.press()
    host.advance(0.2)
    host.send("SET", 80.0, 40.0)
    host.advance(0.1)
    az_moving = sim.true_angles()[0]
    host.send("HBT")  # the last heartbeat
    got = host.advance(0.1, hbt_every=None)  # silent for 100 ms: still moving
    assert sim.true_angles()[0] > az_moving + 2.0
    got += host.advance(0.39, hbt_every=None)  # 490 ms: paused since 150 ms, no hold flag yet
    assert not any(int(f[5], 16) & FLAG_HEARTBEAT_HOLD for tag, f in got if tag == "STA")
    assert sim.firmware.paused and sim.true_angles()[0] < az_moving + 12.0
    got = host.advance(0.06, hbt_every=None)  # 550 ms: held and reported
    assert any(int(f[5], 16) & FLAG_HEARTBEAT_HOLD for tag, f in got if tag == "STA")
    host.advance(0.2, hbt_every=None)  # the safety stop brakes and settles
    az_held = sim.true_angles()[0]
    assert az_held < 79.0
    host.advance(1.0, hbt_every=None)
    assert sim.true_angles()[0] == pytest.approx(az_held, abs=0.2)


def test_out_of_range_set_is_clamped_over_the_wire(stepped):
    sim, host = stepped
    sim.press()
    host.advance(0.2)
    seq = host.send("SET", -150.0, 80.0)
    got = host.advance(2.5)
    errs = [f for tag, f in got if tag == "ERR" and f[0] == str(seq)]
    assert errs and errs[0][1] == "2" and errs[0][2].startswith("clamped to -90.00 45.00")
    az, el = sim.true_angles()
    assert az == pytest.approx(-90.0, abs=0.2) and el == pytest.approx(45.0, abs=0.2)
    assert int([f for tag, f in got if tag == "STA"][-1][5], 16) & 1


def test_garbage_from_host_is_survived_and_reported(stepped):
    sim, host = stepped
    host.port.write(os.urandom(2000) + b"$SET,1,2*00\r\n" + b"$" + b"9" * 300 + b"\r\n")
    got = host.advance(0.3)
    assert any(tag == "ERR" and f[1] == "5" for tag, f in got)
    assert any(tag == "STA" for tag, f in got)
    assert sim.firmware.parser.errors() > 0
    assert sim.failed is None


def test_unread_output_is_not_replayed_seconds_later(stepped):
    """Like a Bluetooth link nobody listens to: a host that reads late gets recent status, not a stale backlog."""
    sim, host = stepped
    sim.advance(3.0)  # 75 STA, ~2.6 kB, nobody reading
    data = b""
    while True:
        chunk = host.port.read(4096)  # 50 ms timeout: stop when the pty is drained
        if not chunk:
            break
        data += chunk
    assert 0 < len(data) < 1500 and sim.bytes_discarded > 1000
    sta = [f for tag, f in nmea.Parser(nmea.DEVICE_TAGS).feed(data) if tag == "STA"]
    assert int(sta[-1][0]) == sim.firmware.status_seq  # the newest status is there


class ThreadedHost:
    """Host side for a realtime simulator: a reader thread queues (t_rx, tag, fields); heartbeats optional."""

    def __init__(self, port: str) -> None:
        self.path = port
        self.port = _open(port)
        self.parser = nmea.Parser(nmea.DEVICE_TAGS)
        self.q: queue.Queue = queue.Queue()
        self.alive = True
        self.heartbeat = threading.Event()
        self.last_hbt_t = 0.0
        self.seq = 0
        self.errors: queue.Queue = queue.Queue()
        self._lock = threading.Lock()
        self._reader = threading.Thread(target=self._read_loop, daemon=True)
        self._beater = threading.Thread(target=self._beat_loop, daemon=True)
        self._reader.start()
        self._beater.start()

    def send(self, tag: str, *fields) -> None:
        with self._lock:
            self.seq += 1
            self.port.write(nmea.encode(tag, [self.seq, *fields]))
            if tag == "HBT":
                self.last_hbt_t = time.monotonic()

    def _beat_loop(self) -> None:
        while self.alive:
            if self.heartbeat.is_set():
                try:
                    self.send("HBT")
                except (serial.SerialException, OSError):
                    pass
            time.sleep(0.1)

    def _read_loop(self) -> None:
        while self.alive:
            try:
                data = self.port.read(256)
            except (serial.SerialException, OSError, TypeError) as exc:
                self.errors.put(exc)
                self.alive = False
                return
            t = time.monotonic()
            for tag, fields in self.parser.feed(data):
                self.q.put((t, tag, fields))

    def expect(self, predicate, timeout: float):
        deadline = time.monotonic() + timeout
        while True:
            left = deadline - time.monotonic()
            if left <= 0:
                raise AssertionError(f"expected sentence did not arrive within {timeout:.1f} s")
            try:
                item = self.q.get(timeout=left)
            except queue.Empty:
                continue
            if predicate(item[1], item[2]):
                return item

    def close(self) -> None:
        self.alive = False
        self._reader.join(1.0)
        self._beater.join(1.0)
        self.port.close()


def test_realtime_status_stream_and_heartbeat_hold(tmp_path, capsys):
    link = tmp_path / "guide"
    with DeviceSimulator(link_path=link, button="held", seed=2) as sim:
        assert os.path.islink(link) and os.readlink(link) == sim.pty_path
        host = ThreadedHost(str(link))
        try:
            host.heartbeat.set()
            first = host.expect(lambda tag, f: tag == "STA", 2.0)
            n = 0
            while True:
                t, tag, f = host.expect(lambda tag, f: tag == "STA", 2.0)
                n += 1
                if n == 50:
                    break
            rate = n / (t - first[0])
            host.send("SET", 80.0, 40.0)
            host.expect(lambda tag, f: tag == "ACK", 2.0)
            host.expect(lambda tag, f: tag == "STA" and int(f[5], 16) & 4, 2.0)  # moving
            host.heartbeat.clear()
            t_hold, _, f = host.expect(
                lambda tag, f: tag == "STA" and int(f[5], 16) & FLAG_HEARTBEAT_HOLD, 3.0
            )
            latency = t_hold - host.last_hbt_t
            assert (
                latency >= 0.5
            )  # the device cannot hold before 500 ms of silence (its clock is the wall clock)
            for _ in range(5):  # the safety stop brakes and settles
                host.expect(lambda tag, f: tag == "STA", 2.0)
            az_held = sim.true_angles()[0]
            assert az_held < 79.0
            for _ in range(5):
                host.expect(lambda tag, f: tag == "STA", 2.0)
            assert sim.true_angles()[0] == pytest.approx(az_held, abs=0.2)
            print(
                f"\nrealtime STA rate {rate:.1f} Hz; hold seen by host {latency * 1000:.0f} ms after last HBT"
            )
        finally:
            host.close()
        assert sim.failed is None


def test_drop_and_reconnect_through_the_symlink(tmp_path):
    link = tmp_path / "guide"
    with DeviceSimulator(link_path=link, button="held", seed=3) as sim:
        host = ThreadedHost(str(link))
        host.heartbeat.set()
        host.expect(lambda tag, f: tag == "STA", 2.0)
        sim.drop(1.2)
        err = host.errors.get(timeout=2.0)  # the host's port fails, as when Bluetooth drops
        assert isinstance(err, (serial.SerialException, OSError, TypeError))
        host.close()
        assert not os.path.exists(link)
        assert sim.wait_up(5.0)
        assert (
            os.path.islink(link) and os.readlink(link) == sim.pty_path
        )  # (the kernel may reuse old_pty's number)
        host = ThreadedHost(str(link))  # reconnect through the same path
        try:
            host.send("HBT")  # > 1 s of silence: the device greets again
            host.expect(lambda tag, f: tag == "HEL" and f[0] == FIRMWARE_VERSION, 2.0)
            t, tag, f = host.expect(lambda tag, f: tag == "STA", 2.0)
            host.heartbeat.set()
            host.send("SET", 10.0, 5.0)
            host.expect(lambda tag, f: tag == "ACK", 2.0)
            host.expect(
                lambda tag, f: (
                    tag == "STA" and abs(float(f[3]) - 10.0) < 0.2 and abs(float(f[4]) - 5.0) < 0.2
                ),
                5.0,
            )
        finally:
            host.close()
        assert sim.drops == 1 and sim.failed is None


def test_bad_arguments_rejected(tmp_path):
    with pytest.raises(ValueError, match="button: expected 'held' or 'released', got 'down'"):
        DeviceSimulator(button="down")
    with pytest.raises(ValueError, match="tick_hz: expected > 0"):
        DeviceSimulator(tick_hz=0)
    (tmp_path / "file").write_text("precious")
    with pytest.raises(ValueError, match="link_path: expected a free path or an old symlink"):
        DeviceSimulator(link_path=tmp_path / "file")
    assert (tmp_path / "file").read_text() == "precious"
    sim = DeviceSimulator()
    with pytest.raises(ValueError, match="seconds: expected >= 0"):
        sim.drop(-1.0)
    with pytest.raises(RuntimeError, match="advance"):
        sim.advance(1.0)


@pytest.mark.parametrize("sig", [signal.SIGTERM, signal.SIGINT])
def test_device_sim_command_prints_port_and_exits_cleanly(tmp_path, sig):
    link = tmp_path / "guide"
    proc = subprocess.Popen(
        [sys.executable, "-m", "app", "device-sim", "--link", str(link), "--button", "held", "--seed", "4"],
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
        cwd=Path(__file__).resolve().parents[2],
        # A suite started in the background (`make test &`, CI) inherits SIGINT ignored, as a shell's background
        # job does; the child must start as from a terminal, where Ctrl-C interrupts.
        preexec_fn=lambda: signal.signal(signal.SIGINT, signal.SIG_DFL),
    )
    try:
        line = json.loads(proc.stdout.readline())
        assert line["port"] == str(link) and line["button"] == "held" and line["firmware"] == FIRMWARE_VERSION
        assert os.readlink(link) == line["pty"]
        host = ThreadedHost(line["port"])
        try:
            host.heartbeat.set()
            host.expect(lambda tag, f: tag == "STA" and f[1] == "1", 5.0)  # the button is held
        finally:
            host.close()
        proc.send_signal(sig)
        out, err = proc.communicate(timeout=10)
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait()
    assert proc.returncode == 0, err
    assert out == ""  # the JSON line was the only stdout
    assert "device simulator stopped" in err
    assert not os.path.lexists(link)


def test_device_sim_command_rejects_bad_button():
    out = subprocess.run(
        [sys.executable, "-m", "app", "device-sim", "--button", "down"],
        capture_output=True,
        text=True,
        timeout=60,
        cwd=Path(__file__).resolve().parents[2],
    )
    assert out.returncode == 2
    assert out.stderr.startswith("breastnav: error: device-sim: argument --button")


# ------------------------------------------------------------------------------------------- issue 13
def _sta_flags(got):
    return [int(f[5], 16) for tag, f in got if tag == "STA"]


@pytest.mark.parametrize("motor", ["n20", "n20-loaded", "fast"])
def test_measured_angles_never_overshoot_the_range_on_any_motor_model(motor):
    """Item 5: full-speed moves into the corners; before the fix the measured angles ran 0.5 deg past the range
    (undamped position loop). Three motor models: the firmware's tuning must hold on each."""
    kw = {} if motor == "n20" else {"motor": motor}  # the default model needs no new argument
    sim = DeviceSimulator(realtime=False, seed=1, button="held", **kw)
    sim.start()
    host = SteppedHost(sim)
    c = sim.config
    worst_sta = worst_true = -math.inf
    try:
        host.advance(0.2)
        for start, target in (((-85.0, 0.0), (90.0, 0.0)), ((85.0, 0.0), (-90.0, 0.0)),
                              ((0.0, -35.0), (0.0, 45.0)), ((-80.0, -35.0), (90.0, 45.0))):  # fmt: skip
            host.send("SET", *start)
            host.advance(4.0)
            host.send("SET", *target)
            for _ in range(80):  # 4 s in 50 ms steps
                for tag, f in host.advance(0.05, hbt_every=0.05):
                    if tag == "STA":
                        az, el = float(f[3]), float(f[4])
                        worst_sta = max(worst_sta, az - c.az_max, c.az_min - az, el - c.el_max, c.el_min - el)
                az, el = sim.true_angles()
                worst_true = max(worst_true, az - c.az_max, c.az_min - az, el - c.el_max, c.el_min - el)
            assert getattr(sim.firmware, "fault", "") == ""
    finally:
        host.close()
        sim.stop()
    print(f"\n{motor}: measured beyond the range by at most {worst_sta:.3f} deg, true {worst_true:.3f} deg")
    assert worst_sta <= 0.05, worst_sta  # STA has 2 decimals; the encoder resolves 0.017 deg of azimuth
    assert worst_true <= 0.1, worst_true


@pytest.mark.parametrize("fault", ["encoder-stuck", "encoder-reversed", "stall"])
def test_injected_faults_stop_the_motors_and_are_reported(fault):
    """Item 3: before the fix a stuck or reversed encoder drove a motor at full duty for 3 s."""
    sim = DeviceSimulator(realtime=False, seed=1, button="held", fault=fault, fault_after_s=0.3)
    sim.start()
    host = SteppedHost(sim)
    try:
        host.advance(0.4)
        true0 = sim.true_angles()
        host.send("SET", 30.0, 10.0)
        full_ms = 0
        got = []
        for _ in range(100):  # 1 s
            got += host.advance(0.01, hbt_every=0.01 if len(got) % 5 == 0 else None)
            if max(abs(m.duty) for m in sim.hal.motors) >= 0.99:
                full_ms += 10
        errs = [f for tag, f in got if tag == "ERR" and f[0] == "0" and f[1] == "6"]
        assert errs and errs[0][2].startswith(fault + ":"), errs  # the simulator measures motor current
        assert full_ms <= 200, full_ms
        assert all(m.duty == 0.0 for m in sim.hal.motors)
        sta = [f for tag, f in got if tag == "STA"][-1]
        assert int(sta[5], 16) & 0x20 and sta[7] == fault, sta
        moved = max(abs(a - b) for a, b in zip(sim.true_angles(), true0, strict=True))
        assert moved < 15.0, moved  # before the fix: hundreds of degrees
        seq = host.send("SET", 0.0, 0.0)
        got = host.advance(0.1)
        assert ("ERR", [str(seq), "6", f"{fault}: motors off until RST"]) in got
        seq = host.send("RST")
        got = host.advance(0.1)
        assert ("ACK", [str(seq)]) in got and sim.firmware.fault == ""
    finally:
        host.close()
        sim.stop()


def test_host_bytes_reach_the_firmware_at_line_rate():
    """Item 8: the simulator read every pending byte before a tick (a 1 MB burst stalled the status stream
    for 400 ms). Now the UART model delivers baud / 10 bytes per second: 10 ms of device time takes ~115 bytes
    plus what its 256-byte receive buffer had room for."""
    sim = DeviceSimulator(realtime=False, seed=1)
    sim.start()
    port = serial.Serial(sim.port, 115200, timeout=0.05, write_timeout=30.0)
    done = threading.Event()
    written = [0]

    def writer() -> None:
        try:
            while not done.is_set():
                written[0] += port.write(b"\x00" * 4096)
        except (serial.SerialException, OSError):
            pass

    t = threading.Thread(target=writer, daemon=True)
    try:
        t.start()
        # precondition: the pty is full (the writer blocks), as behind a host that dumped a buffer
        deadline, last = time.monotonic() + 10.0, -1
        while time.monotonic() < deadline and written[0] != last:
            last = written[0]
            done.wait(0.2)
        assert written[0] > 1000, written
        per_10ms = []
        for _ in range(20):
            n0 = sim.bytes_in
            sim.advance(0.01)
            per_10ms.append(sim.bytes_in - n0)
    finally:
        done.set()
        sim.stop()  # closes the pty: the blocked writer returns with an error
        t.join(2.0)
        port.close()
    assert max(per_10ms) <= 0.01 * 11520 + 256 + 1, per_10ms
    assert sum(per_10ms[5:]) >= 0.9 * 15 * 0.01 * 11520, per_10ms  # and the line is used at its full rate


def test_homing_over_the_wire_finds_the_true_angles():
    sim = DeviceSimulator(realtime=False, seed=1, button="held", home_sensors=True, start_angles=(17.0, -9.0))
    sim.start()
    host = SteppedHost(sim)
    try:
        got = host.advance(0.2)
        assert all(f & 0x80 for f in _sta_flags(got))  # not homed
        for _ in range(60):
            got = host.advance(0.5)
            if sim.firmware.homed:
                break
        assert sim.firmware.homed
        az, el = sim.reported_angles()
        taz, tel = sim.true_angles()
        assert az == pytest.approx(taz, abs=0.1) and el == pytest.approx(tel, abs=0.1)
        host.advance(0.2)
        host.send("SET", 0.0, 0.0)
        host.advance(3.0)
        assert sim.true_angles() == pytest.approx((0.0, 0.0), abs=0.15)
    finally:
        host.close()
        sim.stop()


def test_device_sim_command_injects_a_fault(tmp_path):
    link = tmp_path / "guide"
    proc = subprocess.Popen(
        [
            sys.executable,
            "-m",
            "app",
            "device-sim",
            "--link",
            str(link),
            "--button",
            "held",
            "--fault",
            "stall",
        ],
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
        cwd=Path(__file__).resolve().parents[2],
    )
    try:
        line = json.loads(proc.stdout.readline())
        assert line["fault"] == "stall" and line["protocol"] == "2"
        host = ThreadedHost(line["port"])
        try:
            host.heartbeat.set()
            host.expect(lambda tag, f: tag == "STA" and f[1] == "1", 5.0)
            host.send("SET", 40.0, 0.0)
            _, _, f = host.expect(lambda tag, f: tag == "ERR" and f[1] == "6", 5.0)
            assert f[2].startswith("stall:")
            host.expect(lambda tag, f: tag == "STA" and int(f[5], 16) & 0x20 and f[7] == "stall", 5.0)
        finally:
            host.close()
        proc.send_signal(signal.SIGTERM)
        _, err = proc.communicate(timeout=10)
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait()
    assert proc.returncode == 0, err
    assert "faults 1 (last: stall)" in err
