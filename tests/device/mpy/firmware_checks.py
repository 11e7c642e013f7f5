# ruff: noqa: UP031
"""Firmware behaviour checks that run under CPython (via tests/device/test_firmware.py) AND under real
MicroPython (via tests/device/mpy/run_firmware_tests.mjs, the WebAssembly port).

Plain functions named check_*, plain `assert`s, no pytest, no `__future__`, no f-strings with format specs:
this file is executed by MicroPython as is. Time is fake (integer ms, one tick per ms), so every timing rule
is checked exactly.
"""

from device.firmware import nmea
from device.firmware.controller import (
    ERR_CLAMPED,
    ERR_FIELDS,
    ERR_FRAMING,
    ERR_MODE,
    ERR_NOT_ENABLED,
    FIRMWARE_VERSION,
    FLAG_BUTTON,
    FLAG_CLAMPED,
    FLAG_HEARTBEAT_HOLD,
    FLAG_LOW_BATTERY,
    FLAG_MOVING,
    Config,
    Firmware,
    battery_percent,
)
from device.firmware.hal import RecordingHAL
from device.firmware.kinematics import angles_from_motors, motors_from_angles

_TICKS_PERIOD = 1 << 30  # MicroPython's time.ticks_ms wraps here
_TICKS_HALF = _TICKS_PERIOD // 2


class WrappingHAL(RecordingHAL):
    """RecordingHAL whose clock arithmetic wraps like MicroPython's ticks_ms/ticks_diff/ticks_add."""

    def ticks_diff(self, a, b):
        return ((a - b + _TICKS_HALF) % _TICKS_PERIOD) - _TICKS_HALF

    def ticks_add(self, a, delta):
        return (a + delta) % _TICKS_PERIOD


class Bench:
    """Firmware + RecordingHAL on a fake millisecond clock; collects what the device sends.

    `ticks_offset` starts the HAL clock there (with wrapping MicroPython tick arithmetic when given)."""

    def __init__(self, button=False, ticks_offset=None, **config):
        cpd = config.get("counts_per_deg", 10.0)
        self.hal = (
            RecordingHAL(counts_per_deg=cpd) if ticks_offset is None else WrappingHAL(counts_per_deg=cpd)
        )
        self.offset = ticks_offset or 0
        self.fw = Firmware(self.hal, Config(**config))
        self.parser = nmea.Parser(nmea.DEVICE_TAGS)
        self.t = 0
        self.out = []  # (t_ms, tag, fields)
        self.hal.button_raw = button
        self.seq = 0
        self.last_host = None

    def send(self, tag, *fields):
        self.seq += 1
        self.fw.feed(nmea.encode(tag, [self.seq] + list(fields)))
        self.last_host = self.t
        self._collect()
        return self.seq

    def send_raw(self, data):
        self.fw.feed(data)
        self._collect()

    def _collect(self):
        for tag, fields in self.parser.feed(self.hal.take_output()):
            self.out.append((self.t, tag, fields))

    def run(self, ms, hbt_every=None):
        """Run `ms` ticks of 1 ms; with `hbt_every`, the host sends HBT every that many ms."""
        for _ in range(ms):
            if hbt_every and (self.last_host is None or self.t - self.last_host >= hbt_every):
                self.send("HBT")
            self.fw.tick((self.t + self.offset) % _TICKS_PERIOD)
            self.hal.step(0.001)
            self._collect()
            self.t += 1

    def run_until(self, predicate, limit_ms, hbt_every=None):
        for _ in range(limit_ms):
            if predicate():
                return True
            self.run(1, hbt_every)
        return predicate()

    def tagged(self, tag, since=0):
        return [(t, f) for (t, g, f) in self.out if g == tag and t >= since]

    def errors(self, seq=None):
        return [(int(f[1]), f[2]) for (_, f) in self.tagged("ERR") if seq is None or int(f[0]) == seq]

    def acks(self):
        return [int(f[0]) for (_, f) in self.tagged("ACK")]

    def last_sta(self):
        sta = self.tagged("STA")
        return sta[-1][1] if sta else None

    def flags(self):
        return int(self.last_sta()[5], 16)

    def angles(self):
        return self.fw.measured_angles()


def _close(a, b, tol):
    return abs(a - b) <= tol


def check_hello_at_startup():
    b = Bench()
    b.run(1)
    assert b.out[0][1] == "HEL", b.out[:2]
    assert b.out[0][2] == [FIRMWARE_VERSION, nmea.PROTOCOL_VERSION]


def check_status_rate_25hz_and_fields():
    b = Bench()
    b.run(2000)
    sta = b.tagged("STA")
    assert len(sta) == 50, len(sta)
    for i in range(1, len(sta)):
        assert sta[i][0] - sta[i - 1][0] == 40
    f = sta[-1][1]
    assert len(f) == 6
    assert int(f[0]) == 50  # STA's own sequence number counts up
    assert f[1] == "0" and f[3] == "0.00" and f[4] == "0.00"
    assert 0 <= int(f[2]) <= 100


def check_debounce_ignores_chatter_and_short_glitches():
    b = Bench(debounce_ms=30)
    b.run(100)
    # 10 ms of chatter, then held: counts as pressed exactly 30 ms after the last edge
    for k in range(10):
        b.hal.button_raw = k % 2 == 0
        b.run(1)
    b.hal.button_raw = True
    last_edge = b.t
    b.run(1)
    assert b.run_until(lambda: b.fw.button_state, 100)
    assert (b.t - 1) - last_edge == 30, b.t - last_edge  # b.t is one past the last tick
    # a 20 ms release glitch is ignored
    b.hal.button_raw = False
    b.run(20)
    b.hal.button_raw = True
    b.run(100)
    assert b.fw.button_state
    # a real release is seen
    b.hal.button_raw = False
    b.run(31)
    assert not b.fw.button_state


def check_button_mirrored_in_status():
    b = Bench(button=True)
    b.run(200)
    f = b.last_sta()
    assert f[1] == "1"
    assert int(f[5], 16) & FLAG_BUTTON


def check_set_ignored_without_button():
    b = Bench(button=False)
    b.run(100, hbt_every=100)
    seq = b.send("SET", 20.0, 10.0)
    b.run(500, hbt_every=100)
    assert seq in b.acks()
    assert (ERR_NOT_ENABLED, "button released") in b.errors(seq)
    az, el = b.angles()
    assert az == 0.0 and el == 0.0


def check_set_moves_with_button_and_link():
    b = Bench(button=True)
    b.run(100, hbt_every=100)
    seq = b.send("SET", 20.0, -10.0)
    assert b.run_until(lambda: not b.fw.moving(), 2000, hbt_every=100)
    az, el = b.angles()
    assert _close(az, 20.0, 0.1) and _close(el, -10.0, 0.1), (az, el)
    assert seq in b.acks()
    assert b.errors(seq) == []
    b.run(100, hbt_every=100)  # the next STA reports the end position
    f = b.last_sta()
    assert _close(float(f[3]), 20.0, 0.1) and _close(float(f[4]), -10.0, 0.1)


def check_no_motion_without_link():
    b = Bench(button=True)
    b.run(100)  # no host at all: the button alone is not enough
    b.fw.axes[0].target = 100.0  # even a target poked in from inside does not move it
    b.run(300)
    assert b.angles() == (0.0, 0.0)


def check_moving_flag_during_move():
    b = Bench(button=True)
    b.run(50, hbt_every=100)
    b.send("SET", 60.0, 0.0)
    b.run(100, hbt_every=100)
    assert b.flags() & FLAG_MOVING
    b.run_until(lambda: not b.fw.moving(), 3000, hbt_every=100)
    b.run(100, hbt_every=100)
    assert not b.flags() & FLAG_MOVING


def check_release_mid_move_holds_and_does_not_resume():
    b = Bench(button=True)
    b.run(50, hbt_every=100)
    b.send("SET", 80.0, 30.0)
    b.run(150, hbt_every=100)
    az_mid, _ = b.angles()
    assert 1.0 < az_mid < 79.0, az_mid
    b.hal.button_raw = False
    b.run(31 + 100, hbt_every=100)  # debounce, then settle
    az_held, el_held = b.angles()
    b.run(500, hbt_every=100)
    assert _close(b.angles()[0], az_held, 0.05) and _close(b.angles()[1], el_held, 0.05)
    assert az_held < 79.0
    # pressing again does not resume the old target by itself
    b.hal.button_raw = True
    b.run(500, hbt_every=100)
    assert _close(b.angles()[0], az_held, 0.05)
    b.send("SET", 80.0, 30.0)
    assert b.run_until(lambda: _close(b.angles()[0], 80.0, 0.1), 3000, hbt_every=100)


def check_heartbeat_timeout_holds_at_500ms():
    b = Bench(button=True)
    b.run(50, hbt_every=100)
    b.send("SET", 80.0, 40.0)
    b.run(100)  # the host goes silent right after the SET
    last = b.last_host
    b.run(500 - (b.t - last))  # now exactly 500 ms (minus the tick) of silence: still alive
    assert b.fw.link_alive() and not b.fw.heartbeat_hold
    assert b.run_until(lambda: b.fw.heartbeat_hold, 5)
    hold_latency = b.t - last
    assert 500 < hold_latency <= 502, hold_latency
    az_stop = b.angles()[0]
    assert b.run_until(lambda: b.flags() & FLAG_HEARTBEAT_HOLD, 45)  # reported in the next STA
    b.run(100)  # the safety stop brakes at stop_accel_dps2 (< 2 degrees of azimuth from full speed)
    az_held, el_held = b.angles()
    assert az_stop <= az_held < az_stop + 2.0 and az_held < 79.0, (az_stop, az_held)  # stopped mid-move
    b.run(300)
    assert _close(b.angles()[0], az_held, 0.05) and _close(b.angles()[1], el_held, 0.05)
    # host comes back: flag clears, still no motion until a new SET
    b.run(1, hbt_every=100)
    b.run(100, hbt_every=100)
    assert not b.flags() & FLAG_HEARTBEAT_HOLD
    assert _close(b.angles()[0], az_held, 0.1)
    return hold_latency


def check_out_of_range_set_clamped_and_flagged():
    b = Bench(button=True)
    b.run(50, hbt_every=100)
    seq = b.send("SET", 120.0, -60.0)
    errs = b.errors(seq)
    assert len(errs) == 1 and errs[0][0] == ERR_CLAMPED, errs
    assert "90.00" in errs[0][1] and "-40.00" in errs[0][1]
    assert seq in b.acks()
    assert b.run_until(lambda: not b.fw.moving(), 3000, hbt_every=100)
    az, el = b.angles()
    assert _close(az, 90.0, 0.1) and _close(el, -40.0, 0.1), (az, el)
    assert b.fw.config.az_min <= az <= b.fw.config.az_max + 0.1
    b.run(50, hbt_every=100)
    assert b.flags() & FLAG_CLAMPED
    seq = b.send("SET", 10.0, 45.0)  # in range (el at its limit): flag clears
    assert b.errors(seq) == []
    b.run(50, hbt_every=100)
    assert not b.flags() & FLAG_CLAMPED


def check_insertion_cone():
    b = Bench(button=True)
    b.run(50, hbt_every=100)
    b.send("SET", 10.0, 5.0)
    b.run_until(lambda: not b.fw.moving(), 2000, hbt_every=100)
    b.send("MOD", "insertion")
    seq = b.send("SET", 30.0, 5.0)
    errs = b.errors(seq)
    assert errs and errs[0][0] == ERR_CLAMPED and "cone" in errs[0][1], errs
    b.run_until(lambda: not b.fw.moving(), 2000, hbt_every=100)
    assert _close(b.angles()[0], 15.0, 0.1), b.angles()
    b.send("MOD", "positioning")
    seq = b.send("SET", 30.0, 5.0)
    assert b.errors(seq) == []


def check_hello_after_silence():
    b = Bench()
    b.run(2000)
    assert len(b.tagged("HEL")) == 1
    b.send("HBT")  # first host sentence 2 s after boot: the host opened the port late
    assert len(b.tagged("HEL")) == 2
    b.run(900)
    b.send("HBT")  # 0.9 s of silence: no HEL
    assert len(b.tagged("HEL")) == 2
    b.run(1001)
    b.send("HBT")  # > 1 s: HEL again
    assert len(b.tagged("HEL")) == 3


def check_ack_for_every_command():
    b = Bench(button=True)
    b.run(10)
    seqs = [b.send("SET", 1.0, 1.0), b.send("MOD", "positioning"), b.send("HLD"), b.send("DST", 42.5)]
    assert b.acks() == seqs, (b.acks(), seqs)
    b.send("HBT")
    assert len(b.acks()) == 4  # heartbeats are not acknowledged: STA is their answer


def check_bad_fields_and_modes_reported():
    b = Bench(button=True)
    b.run(50, hbt_every=100)
    b.send_raw(nmea.encode("SET", [7, "abc", 1]))
    assert b.errors(7) and b.errors(7)[0][0] == ERR_FIELDS
    b.send_raw(nmea.encode("SET", [8, 1.0]))
    assert b.errors(8)[0][0] == ERR_FIELDS
    b.send_raw(nmea.encode("SET", [9, "nan", 1.0]))
    assert b.errors(9)[0][0] == ERR_FIELDS
    b.send_raw(nmea.encode("MOD", [10, "turbo"]))
    assert b.errors(10)[0][0] == ERR_MODE
    b.send_raw(nmea.encode("HBT", ["x"]))
    assert b.errors(0)[-1][0] == ERR_FIELDS
    assert 7 not in b.acks() and 10 not in b.acks()
    b.run(100, hbt_every=100)
    assert b.angles() == (0.0, 0.0)


def check_framing_errors_reported_rate_limited():
    b = Bench()
    b.run(300)
    for _ in range(50):
        b.send_raw(b"$HBT,1*00\r\n")  # bad checksum
    framing = [e for e in b.errors(0) if e[0] == ERR_FRAMING]
    assert len(framing) == 1 and framing[0][1] == "bad checksum", framing
    b.run(300)
    b.send_raw(b"$ZZZ,1*" + ("%02X" % nmea.checksum("ZZZ,1")).encode() + b"\r\n")
    framing = [e for e in b.errors(0) if e[0] == ERR_FRAMING]
    assert len(framing) == 2 and framing[1][1] == "unknown tag ZZZ", framing
    assert b.fw.parser.bad_checksum == 50 and b.fw.parser.unknown == 1


def check_hold_command_stops_motion():
    b = Bench(button=True)
    b.run(50, hbt_every=100)
    b.send("SET", 80.0, 0.0)
    b.run(100, hbt_every=100)
    b.send("HLD")
    b.run(100, hbt_every=100)
    az = b.angles()[0]
    b.run(500, hbt_every=100)
    assert _close(b.angles()[0], az, 0.05) and az < 70.0
    b.send("SET", 80.0, 0.0)  # a new SET moves again
    assert b.run_until(lambda: _close(b.angles()[0], 80.0, 0.1), 3000, hbt_every=100)


def check_mode_idle_holds():
    b = Bench(button=True)
    b.run(50, hbt_every=100)
    b.send("SET", -80.0, 0.0)
    b.run(100, hbt_every=100)
    b.send("MOD", "idle")
    b.run(100, hbt_every=100)
    az = b.angles()[0]
    b.run(300, hbt_every=100)
    assert _close(b.angles()[0], az, 0.05) and az > -70.0


def _motor_series(b, ms):
    """Run `ms` ticks; the two motors' reference angles after each tick."""
    series = ([], [])
    for _ in range(ms):
        b.run(1, hbt_every=100)
        refs = b.fw.motor_references()[0]
        series[0].append(refs[0])
        series[1].append(refs[1])
    return series


def _max_speed_accel(pos):
    v = [(pos[i + 1] - pos[i]) / 0.001 for i in range(len(pos) - 1)]
    a = [(v[i + 1] - v[i]) / 0.001 for i in range(len(v) - 1)]
    return max(abs(x) for x in v), max(abs(x) for x in a)


def check_profile_respects_speed_and_acceleration_limits():
    vmax, amax = 200.0, 2000.0
    b = Bench(button=True, max_speed_dps=vmax, max_accel_dps2=amax)
    b.run(50, hbt_every=100)
    b.send("SET", 60.0, 20.0)
    m = _motor_series(b, 2500)
    for pos in m:
        v, a = _max_speed_accel(pos)
        assert v <= vmax * 1.0001 and a <= amax * 1.0001, (v, a)
    assert _max_speed_accel(m[0])[0] > 0.99 * vmax  # a long move does reach the motor speed limit
    assert _close(b.fw.reference_angles()[0], 60.0, 1e-9) and _close(b.fw.reference_angles()[1], 20.0, 1e-9)
    # a short (triangular) move, then a re-target mid-move in the opposite direction
    b.send("SET", 60.5, 20.2)
    m1 = _motor_series(b, 300)
    b.send("SET", 80.0, -30.0)
    m2 = _motor_series(b, 200)
    b.send("SET", -20.0, 40.0)
    m3 = _motor_series(b, 4000)
    for k in range(2):
        v, a = _max_speed_accel(m1[k] + m2[k] + m3[k])
        assert v <= vmax * 1.0001 and a <= amax * 1.0001, (v, a)
    assert b.fw.reference_angles() == (-20.0, 40.0)


def check_reference_never_leaves_the_range_even_when_retargeted():
    b = Bench(button=True)
    b.run(50, hbt_every=100)
    c = b.fw.config
    # corner to corner with abrupt re-targets mid-move: the path in (az, el) stays inside the box
    for az, el, ms in ((85.0, -38.0, 300), (-85.0, 44.0, 200), (90.0, 45.0, 150), (-90.0, -40.0, 400)):
        b.send("SET", az, el)
        for _ in range(ms):
            b.run(1, hbt_every=100)
            raz, rel = b.fw.reference_angles()
            assert c.az_min <= raz <= c.az_max and c.el_min <= rel <= c.el_max, (raz, rel)


def check_battery_estimate_and_low_flag():
    assert battery_percent(4.25) == 100.0
    assert battery_percent(3.2) == 0.0
    assert _close(battery_percent(3.75), 35.0, 1e-9)
    b = Bench()
    b.hal.volts = 3.56
    b.run(3000)
    f = b.last_sta()
    assert int(f[2]) == 8, f  # 3.56 V -> 8 %
    assert int(f[5], 16) & FLAG_LOW_BATTERY
    assert b.fw.display_text()[0] == "BAT   8% LOW"


def check_display_text():
    b = Bench(button=True)
    b.run(300)
    assert b.hal.lines[1] == "PC --"
    b.send("MOD", "positioning")
    b.send("DST", 37.25)
    b.run(300, hbt_every=100)
    assert b.hal.lines[1] == "PC OK POS", b.hal.lines
    assert b.hal.lines[2] == "DST  37.2 mm" or b.hal.lines[2] == "DST  37.3 mm", b.hal.lines
    b.run(800)
    assert b.hal.lines[1] == "PC LOST HOLD", b.hal.lines
    for line in b.hal.lines:
        assert len(line) <= 16


def check_config_rejects_unknown_names():
    try:
        Config(kp_typo=1.0)
    except ValueError as exc:
        assert "unknown parameter" in str(exc)
    else:
        raise AssertionError("Config accepted an unknown name")


def check_nmea_exact_bytes():
    assert nmea.checksum("HBT,1") == 0x43
    assert nmea.encode("HBT", [1]) == b"$HBT,1*43\r\n"
    assert nmea.encode("SET", [12, 10.5, -3.0]) == b"$SET,12,10.50,-3.00*77\r\n"
    assert (
        nmea.encode("SET", [1, -0.001, 0.004])
        == b"$SET,1,0.00,0.00*" + ("%02X" % nmea.checksum("SET,1,0.00,0.00")).encode() + b"\r\n"
    )


def check_nmea_parser_survives_damage():
    good = nmea.encode("STA", [1, 1, 88, 12.5, -3.25, "14"])
    stream = (
        b"noise\x00\xff"
        + good[:10]  # partial, cut by the next '$'
        + b"$HBT,1*44\r\n"  # bad checksum
        + b"$HBT,1\r\n"  # malformed
        + b"$"
        + b"9" * 200
        + b"\r\n"  # overlong
        + nmea.encode("ZZZ", [1])  # unknown
        + good
    )
    for chunk in (1, 3, 7, 64, len(stream)):
        p = nmea.Parser(nmea.DEVICE_TAGS)
        got = []
        for i in range(0, len(stream), chunk):
            got += p.feed(stream[i : i + chunk])
        assert got == [("STA", ["1", "1", "88", "12.50", "-3.25", "14"])], got
        c = p.counters()
        assert c["garbage"] == 7 and c["partial"] == 1 and c["bad_checksum"] == 1, c
        assert c["malformed"] == 1 and c["overlong"] == 1 and c["unknown"] == 1 and c["valid"] == 1, c


def check_kinematics_round_trip():
    for az in (-90.0, -12.5, 0.0, 33.3, 90.0):
        for el in (-40.0, -1.0, 0.0, 20.25, 45.0):
            m1, m2 = motors_from_angles(az, el, 2.0, 3.0)
            az2, el2 = angles_from_motors(m1, m2, 2.0, 3.0)
            assert _close(az2, az, 1e-9) and _close(el2, el, 1e-9)
    assert motors_from_angles(0.0, 10.0, 2.0, 3.0) == (20.0, 20.0)  # equal rotation = elevation
    assert motors_from_angles(10.0, 0.0, 2.0, 3.0) == (30.0, -30.0)  # opposite rotation = azimuth


def check_clock_wrap_keeps_rates_and_timeouts():
    b = Bench(button=True, ticks_offset=_TICKS_PERIOD - 1000)  # the HAL clock wraps 1 s after boot
    b.run(2000, hbt_every=100)
    sta = b.tagged("STA")
    assert len(sta) == 50, len(sta)
    assert b.fw.link_alive() and not b.fw.heartbeat_hold
    b.send("SET", 10.0, 5.0)
    assert b.run_until(lambda: _close(b.angles()[0], 10.0, 0.1), 2000, hbt_every=100)
    b.run(600)  # silence across the clock value where a naive subtraction would break
    assert b.fw.heartbeat_hold


def all_checks():
    """(name, function) for every check_* in this module, by name."""
    names = sorted(n for n in globals() if n.startswith("check_"))
    return [(n, globals()[n]) for n in names]
