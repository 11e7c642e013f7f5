"""Measure issue 13's items 1-9 against the firmware simulator, speaking only the wire protocol.

Not a test (no assertions): prints one JSON object with the numbers the closing note reports. It uses only what
both protocol versions share (SET/MOD/HBT/HLD by bytes, STA fields 0-5, the simulator's true angles), so the
same script measures the code before and after the fixes:

    .venv/bin/python tests/device/measure_issue13.py            # this tree
    PYTHONPATH=/path/to/old/tree .venv/bin/python tests/device/measure_issue13.py

Faults are injected by replacing the simulated encoder / motor (the simulator's own `--fault` is newer).
"""

from __future__ import annotations

import json
import os
import sys
import threading
import time

if os.environ.get("PYTHONPATH"):  # measure the tree named there, not this one
    sys.path.insert(0, os.environ["PYTHONPATH"].split(os.pathsep)[0])

import serial  # noqa: E402

from device.firmware import nmea  # noqa: E402
from device.sim import DeviceSimulator  # noqa: E402


class Host:
    """Stepped host on a realtime=False simulator: write, advance, read (exact device time)."""

    def __init__(self, **sim_kw) -> None:
        self.sim = DeviceSimulator(realtime=False, seed=1, **sim_kw)
        self.sim.start()
        self.port = serial.Serial(self.sim.port, 115200, timeout=0.05)
        self.rx = self.sim.bytes_out
        self.parser = nmea.Parser(nmea.DEVICE_TAGS)
        self.seq = 0
        self.got: list[tuple[float, str, list[str]]] = []

    def send(self, tag: str, *fields) -> None:
        self.seq += 1
        self.raw(nmea.encode(tag, [self.seq, *fields]))

    def raw(self, data: bytes) -> None:
        self.port.write(data)
        self.port.flush()

    def advance(self, seconds: float, hbt_every: float | None = 0.1, step: float = 0.01) -> None:
        t = 0.0
        last_hbt = -1e9
        while t < seconds - 1e-9:
            if hbt_every and t - last_hbt >= hbt_every - 1e-9:
                self.send("HBT")
                last_hbt = t
            self.sim.advance(step)
            t += step
            self._read()

    def _read(self) -> None:
        deadline = time.monotonic() + 5.0
        while self.rx < self.sim.bytes_out and time.monotonic() < deadline:
            data = self.port.read(max(1, self.port.in_waiting))
            self.rx += len(data)
            for tag, fields in self.parser.feed(data):
                self.got.append((self.sim.now_s(), tag, fields))

    def sta(self, since: float = 0.0):
        return [(t, f) for t, g, f in self.got if g == "STA" and t >= since]

    def errs(self, since: float = 0.0):
        return [f for t, g, f in self.got if g == "ERR" and t >= since]

    def close(self) -> None:
        self.port.close()
        self.sim.stop()


def item1() -> dict:
    h = Host(button="held")
    h.advance(0.2)
    h.send("SET", 60.0, 0.0)
    h.advance(0.25)
    az_at_mod = h.sim.true_angles()[0]
    h.send("MOD", "insertion")
    h.send("SET", 0.0, 0.0)
    h.advance(2.0)
    az_end = h.sim.true_angles()[0]
    h.close()
    return {"az_at_insertion_deg": round(az_at_mod, 2), "az_end_deg": round(az_end, 2),
            "moved_in_insertion_deg": round(abs(az_end - az_at_mod), 2)}  # fmt: skip


def item2() -> dict:
    h = Host(button="held")
    h.advance(0.2)
    h.send("MOD", "insertion")
    h.advance(0.1)
    entry = h.sim.true_angles()[0]
    for _ in range(6):
        h.send("SET", 90.0, 0.0)
        h.advance(0.5)
        h.send("MOD", "idle")
        h.advance(0.1)
        h.send("MOD", "insertion")
        h.advance(0.1)
    h.send("SET", 90.0, 0.0)
    h.advance(1.0)
    end = h.sim.true_angles()[0]
    h.close()
    return {"cycles": 6, "off_entry_direction_deg": round(abs(end - entry), 2)}


def _fault(kind: str) -> dict:
    h = Host(button="held")
    hal = h.sim.hal
    m0 = hal.motors[0]
    if kind == "encoder-stuck":
        frozen = m0.encoder()
        m0.encoder = lambda: frozen  # type: ignore[method-assign]
    elif kind == "encoder-reversed":
        real = m0.encoder
        m0.encoder = lambda: -real()  # type: ignore[method-assign]
    elif kind == "stall":
        m0.step = lambda dt: setattr(m0, "speed_dps", 0.0)  # type: ignore[method-assign]
    h.advance(0.2)
    t0 = h.sim.now_s()
    h.send("SET", 30.0, 0.0)
    full_ms = 0
    off_at = None
    for k in range(300):  # 3 s in 10 ms steps
        h.advance(0.01, hbt_every=0.1 if k % 10 == 0 else None)
        duty = abs(m0.duty)
        if duty >= 0.99:
            full_ms += 10
        if off_at is None and duty == 0.0 and abs(hal.motors[1].duty) == 0.0 and k > 2:
            off_at = h.sim.now_s() - t0
    flags = [int(f[5], 16) for _, f in h.sta(t0)]
    errs = [f for f in h.errs(t0) if f[1] == "6"]
    true_az = h.sim.true_angles()[0]
    h.close()
    return {"full_duty_ms": full_ms, "motors_off_after_s": round(off_at, 3) if off_at is not None else None,
            "fault_flag_seen": any(f & 0x20 for f in flags), "err6": errs[:1],
            "true_az_after_3s_deg": round(true_az, 1)}  # fmt: skip


def item4() -> dict:
    h = Host(button="held", battery_volts=3.2)
    h.advance(1.0)
    pct = int(h.sta()[-1][1][2])
    t0 = h.sim.now_s()
    h.send("SET", 30.0, 0.0)
    h.advance(1.5)
    az = h.sim.true_angles()[0]
    errs = [f for f in h.errs(t0) if f[0] == str(h.seq - 0) or f[1] == "6"]
    h.close()
    return {"battery_pct": pct, "moved_deg": round(abs(az), 2), "err": errs[:2]}


def item5() -> dict:
    worst = 0.0
    for start, target in (((-89.0, 0.0), (90.0, 0.0)), ((89.0, 0.0), (-90.0, 0.0)),
                          ((0.0, -39.0), (0.0, 45.0)), ((0.0, 44.0), (0.0, -40.0)),
                          ((-80.0, -35.0), (90.0, 45.0))):  # fmt: skip
        h = Host(button="held")
        h.advance(0.2)
        h.send("SET", *start)
        h.advance(3.0)
        h.send("SET", *target)
        t0 = h.sim.now_s()
        h.advance(3.0)
        for _, f in h.sta(t0):
            az, el = float(f[3]), float(f[4])
            worst = max(worst, az - 90.0, -90.0 - az, el - 45.0, -40.0 - el)
        h.close()
    return {"max_measured_beyond_range_deg": round(worst, 3)}


def item7() -> dict:
    h = Host(button="held")
    h.advance(0.2)
    out = {}
    t0 = h.sim.now_s()
    h.raw(b"$SET,1,30,10\r\n")
    h.advance(0.05)
    out["no_checksum_reply"] = [",".join(f) for f in h.errs(t0)]
    executed = {}
    for text in ("-5", "+7", " 9", "1_1", "12"):
        before = h.sim.firmware.received.get("SET", 0)
        t0 = h.sim.now_s()
        body = f"SET,{text},1.00,1.00"
        h.raw(b"$" + body.encode() + b"*" + (f"{nmea.checksum(body):02X}").encode() + b"\r\n")
        h.advance(0.05)
        acked = any(g == "ACK" and f and f[0] == text for t, g, f in h.got if t >= t0)
        executed[text] = acked or h.sim.firmware.received.get("SET", 0) > before and not h.errs(t0)
    out["seq_accepted"] = executed
    h.seq = 100  # the heartbeats go on after the hand-made seqs
    h.advance(0.2)
    # a duplicated and an older seq after seq 150
    for seq, az in ((150, 5.0), (150, 20.0), (140, -20.0)):
        body = f"SET,{seq},{az:.2f},0.00"
        h.raw(b"$" + body.encode() + b"*" + (f"{nmea.checksum(body):02X}").encode() + b"\r\n")
        h.seq = max(h.seq, seq)
        h.advance(1.0)
    out["after_dup_and_old_seq_az_deg"] = round(h.sim.true_angles()[0], 2)  # 5 if both were refused
    h.close()
    return out


def item8() -> dict:
    sim = DeviceSimulator(realtime=True, button="held", seed=1)
    port = sim.start()
    ser = serial.Serial(port, 115200, timeout=0.05, write_timeout=10.0)
    stas: list[tuple[float, int]] = []
    alive = threading.Event()
    alive.set()
    seq = [0]

    def reader() -> None:
        p = nmea.Parser(nmea.DEVICE_TAGS)
        while alive.is_set():
            try:
                data = ser.read(256)
            except (serial.SerialException, OSError, TypeError):
                return
            t = time.monotonic()
            for tag, f in p.feed(data):
                if tag == "STA":
                    stas.append((t, int(f[5], 16)))

    def writer() -> None:
        # one 1 MB write (garbage with a heartbeat every kB), as a host that dumps a buffer would do
        rnd = bytes((k * 7919 + 13) % 256 for k in range(1000)).replace(b"$", b"#")
        burst = bytearray()
        while len(burst) < 1_000_000:
            seq[0] += 1
            burst += rnd + nmea.encode("HBT", [seq[0]])
        try:
            ser.write(bytes(burst))
        except (serial.SerialException, OSError):
            return
        while alive.is_set():  # after the burst: heartbeats as usual
            seq[0] += 1
            try:
                ser.write(nmea.encode("HBT", [seq[0]]))
            except (serial.SerialException, OSError):
                return
            time.sleep(0.1)

    r = threading.Thread(target=reader, daemon=True)
    r.start()
    time.sleep(0.5)
    w = threading.Thread(target=writer, daemon=True)
    t_burst = time.monotonic()
    w.start()
    time.sleep(4.0)
    alive.clear()
    sim.stop()
    r.join(2.0)
    w.join(2.0)
    ser.close()
    during = [(t, f) for t, f in stas if t >= t_burst]
    gaps = [b[0] - a[0] for a, b in zip(during, during[1:], strict=False)]
    return {"window_s": 4.0, "max_sta_gap_ms": round(max(gaps) * 1e3, 1) if gaps else None,
            "hold_flags_seen": sum(1 for _, f in during if f & 0x02),
            "bytes_in_per_s": round(sim.bytes_in / (time.monotonic() - t_burst), 0)}  # fmt: skip


def item9(mode: str) -> dict:
    h = Host(button="held")
    h.advance(0.2)
    if mode == "insertion":
        h.send("MOD", "insertion")
        h.advance(0.1)
        h.send("SET", 5.0, 0.0)
        h.advance(0.05)
    else:
        h.send("SET", -85.0, 0.0)
        h.advance(3.0)
        h.send("SET", 85.0, 0.0)
        h.advance(0.8)  # at full speed now
    t_last = h.sim.now_s()
    h.send("HBT")
    az0 = h.sim.true_angles()[0]
    h.sim.advance(0.0)
    speed = None
    h.advance(2.0, hbt_every=None)
    az1 = h.sim.true_angles()[0]
    clear = None
    moving_seen = False
    for t, f in h.sta(t_last):
        if int(f[5], 16) & 0x04:
            moving_seen = True
        elif moving_seen and clear is None:
            clear = t - t_last
    h.close()
    return {"mode": mode, "travel_after_last_sentence_deg": round(abs(az1 - az0), 2),
            "moving_flag_clear_ms": round(clear * 1e3) if clear is not None else None, "speed": speed}  # fmt: skip


def item6() -> dict:
    from device.link import HostLink

    sim = DeviceSimulator(realtime=True, button="held", seed=1)
    port = sim.start()
    link = HostLink(port).start()
    try:
        link.wait_for(
            lambda lk: lk.link_state == "up" and lk.status() is not None and lk.status().button, 5.0
        )
        t_end = time.monotonic() + 1.0
        while time.monotonic() < t_end:  # a 30 Hz steering loop
            link.send_target(80.0, 0.0)
            time.sleep(1 / 30)
        t_freeze = time.monotonic()
        held = link.wait_for(lambda lk: sim.firmware.heartbeat_hold, 3.0)
        t_hold = time.monotonic() - t_freeze
        hb_during = sim.firmware.received.get("HBT", 0)
    finally:
        link.stop()
        sim.stop()
    return {"frozen_s": 3.0, "device_held": held, "hold_after_freeze_ms": round(t_hold * 1e3) if held else None,
            "hbt_received_total": hb_during}  # fmt: skip


def main() -> None:
    items = {
        "1": item1, "2": item2, "3_encoder_stuck": lambda: _fault("encoder-stuck"),
        "3_encoder_reversed": lambda: _fault("encoder-reversed"), "3_stall": lambda: _fault("stall"),
        "4": item4, "5": item5, "6": item6, "7": item7, "8": item8,
        "9_positioning": lambda: item9("positioning"), "9_insertion": lambda: item9("insertion"),
    }  # fmt: skip
    only = sys.argv[1:]
    out = {}
    for name, fn in items.items():
        if only and not any(name.startswith(o) for o in only):
            continue
        try:
            out[name] = fn()
        except Exception as exc:  # noqa: BLE001 - a measurement that cannot run says why
            out[name] = {"error": repr(exc)}
        print(name, json.dumps(out[name]), file=sys.stderr, flush=True)
    print(json.dumps(out))


if __name__ == "__main__":
    main()
