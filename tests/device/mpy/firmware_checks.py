# ruff: noqa: UP031
"""The protocol conformance suite: firmware behaviour checks that run under CPython (tests/device/test_firmware.py)
AND under real MicroPython (tests/device/mpy/run_firmware_tests.mjs, the WebAssembly port), on two rigs:

- `RecordingRig`: the firmware on device/firmware/hal.py's RecordingHAL (ideal motors), fed directly;
- the board rig (tests/device/mpy/board_rig.py): the reference board's HAL (device/firmware/boards/pico_w.py)
  and its main loop on a fake `machine` module with simulated DC motors, quadrature encoders, button and ADC;
  host bytes go through the fake UART.

The checks are the same for both (`RIG` picks the rig). Plain functions named check_*, plain `assert`s, no
pytest, no `__future__`, no f-strings with format specs: this file is executed by MicroPython as is. Time is
fake (integer ms, one tick per ms), so every timing rule is checked exactly.
"""

from device.firmware import nmea, wire
from device.firmware.controller import FIRMWARE_VERSION, Config, Firmware, battery_percent
from device.firmware.hal import RecordingHAL
from device.firmware.kinematics import angles_from_motors, motors_from_angles

_TICKS_PERIOD = 1 << 30  # MicroPython's time.ticks_ms wraps here
_TICKS_HALF = _TICKS_PERIOD // 2


def wrap_diff(a, b):
    return ((a - b + _TICKS_HALF) % _TICKS_PERIOD) - _TICKS_HALF


def wrap_add(a, delta):
    return (a + delta) % _TICKS_PERIOD


class RigHAL(RecordingHAL):
    """RecordingHAL with what the checks inject: faults, home flags, the Bluetooth state pin, wrapping ticks.

    Positions are motor degrees from power-up (the encoders read zero there); `start` is where the mechanism
    really was at power-up (needle angles), which only the home flags can tell.
    """

    def __init__(self, config, wrap=False, start=None):
        RecordingHAL.__init__(self, counts_per_deg=config.counts_per_deg)
        self.config = config
        self.wrap = wrap
        self.start = start
        self.stuck = [None, None]  # frozen encoder count
        self.reversed = [False, False]
        self.stalled = [False, False]
        self.weak = [1.0, 1.0]  # fraction of the normal speed (a failing motor / blocked gear)
        self.jump = [0, 0]  # encoder counts added (a slipping encoder)
        self.current_sensing = False
        self.bt = None

    def ticks_diff(self, a, b):
        return wrap_diff(a, b) if self.wrap else a - b

    def ticks_add(self, a, delta):
        return wrap_add(a, delta) if self.wrap else a + delta

    def encoder(self, index):
        if self.stuck[index] is not None:
            return self.stuck[index]
        count = int(self.position_deg[index] * self.counts_per_deg) + self.jump[index]
        return -count if self.reversed[index] else count

    def step(self, dt_s):
        for i in range(2):
            if not self.stalled[i]:
                self.position_deg[i] += self.duty[i] * self.max_speed_dps * self.weak[i] * dt_s

    def motor_current(self, index):
        if not self.current_sensing:
            return None
        d = abs(self.duty[index])
        return d * (1.2 if self.stalled[index] else 0.1)

    def true_angles(self):
        c = self.config
        m = [self.position_deg[0], self.position_deg[1]]
        if self.start is not None:
            m0 = motors_from_angles(self.start[0], self.start[1], c.ratio_el, c.ratio_az, c.gear)
            m = [m[0] + m0[0], m[1] + m0[1]]
        return angles_from_motors(m[0], m[1], c.ratio_el, c.ratio_az, c.gear)

    def home_sensors(self):
        if self.start is None:
            return None
        az, el = self.true_angles()
        return (az > self.config.home_az_deg, el > self.config.home_el_deg)

    def link_connected(self):
        return self.bt


class RecordingRig:
    """The firmware on RigHAL, fed directly (no UART). See the module docstring."""

    name = "recording"

    def __init__(self, config, wrap=False, start=None):
        self.hal = RigHAL(config, wrap, start)
        self.fw = Firmware(self.hal, config)

    def write(self, data):
        self.fw.feed(data)

    def tick(self, t_ms):
        self.fw.tick(t_ms)
        self.hal.step(0.001)

    def take_output(self):
        return self.hal.take_output()

    def set_button(self, pressed):
        self.hal.button_raw = pressed

    def set_volts(self, volts):
        self.hal.volts = volts

    def set_bt(self, connected):
        self.hal.bt = connected

    def display(self):
        return self.hal.lines

    def duties(self):
        return tuple(self.hal.duty)

    def true_angles(self):
        return self.hal.true_angles()

    def current_sensing(self, on):
        self.hal.current_sensing = on
        return True

    def inject(self, kind, motor=0):
        h = self.hal
        if kind == "encoder-stuck":
            h.stuck[motor] = h.encoder(motor)
        elif kind == "encoder-reversed":
            h.reversed[motor] = True
        elif kind == "stall":
            h.stalled[motor] = True
        elif kind == "weak":
            h.weak[motor] = 0.1
        elif kind == "slip":
            h.jump[motor] += int(300 * h.counts_per_deg)
        else:
            raise ValueError("inject: unknown fault %r" % (kind,))


RIG = RecordingRig  # the board test replaces this with its rig


class Bench:
    """Firmware on a rig with a fake millisecond clock; collects what the device sends.

    `ticks_offset` starts the clock there (with wrapping MicroPython tick arithmetic when given); `start`
    = (az, el) where the mechanism really is at power-up, and gives the rig home flags."""

    def __init__(self, button=False, ticks_offset=None, start=None, **config):
        self.rig = RIG(Config(**config), ticks_offset is not None, start)
        self.fw = self.rig.fw
        self.offset = ticks_offset or 0
        self.parser = nmea.Parser(wire.DEVICE_TAGS)
        self.t = 0
        self.out = []  # (t_ms, tag, fields)
        self.rig.set_button(button)
        self.seq = 0
        self.last_host = None

    def send(self, tag, *fields):
        self.seq += 1
        self.rig.write(nmea.encode(tag, [self.seq] + list(fields)))
        self.last_host = self.t
        self._collect()
        return self.seq

    def send_raw(self, data):
        self.rig.write(data)
        self._collect()

    def _collect(self):
        for tag, fields in self.parser.feed(self.rig.take_output()):
            self.out.append((self.t, tag, fields))

    def run(self, ms, hbt_every=None):
        """Run `ms` ticks of 1 ms; with `hbt_every`, the host sends HBT every that many ms."""
        for _ in range(ms):
            if hbt_every and (self.last_host is None or self.t - self.last_host >= hbt_every):
                self.send("HBT")
            self.rig.tick((self.t + self.offset) % _TICKS_PERIOD)
            self._collect()
            self.t += 1

    def run_until(self, predicate, limit_ms, hbt_every=None):
        for _ in range(limit_ms):
            if predicate():
                return True
            self.run(1, hbt_every)
        return predicate()

    def press(self):
        self.rig.set_button(True)

    def release(self):
        self.rig.set_button(False)

    def tagged(self, tag, since=0):
        return [(t, f) for (t, g, f) in self.out if g == tag and t >= since]

    def errors(self, seq=None, since=0):
        return [(int(f[1]), f[2]) for (_, f) in self.tagged("ERR", since) if seq is None or int(f[0]) == seq]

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


def _settled(b):
    return not b.fw.moving()


def _settle(b, limit_ms=4000):
    """Run until the moving flag would clear (1 motor degree), then 300 ms more for the last fraction."""
    ok = b.run_until(lambda: _settled(b), limit_ms, hbt_every=50)
    b.run(300, hbt_every=50)
    return ok


def _linked_bench(ms, hbt_every):
    """A bench with the steering button held after `ms` ms of host heartbeats every `hbt_every` ms (link up)."""
    b = Bench(button=True)
    b.run(ms, hbt_every=hbt_every)
    return b


def check_hello_at_startup():
    b = Bench()
    b.run(1)
    assert b.out[0][1] == "HEL", b.out[:2]
    assert b.out[0][2] == [FIRMWARE_VERSION, wire.PROTOCOL_VERSION, wire.GEAR_EL_CARRIER]


def check_status_rate_25hz_and_fields():
    b = Bench()
    b.run(2000)
    sta = b.tagged("STA")
    assert len(sta) == 50, len(sta)
    for i in range(1, len(sta)):
        assert sta[i][0] - sta[i - 1][0] == 40
    f = sta[-1][1]
    assert len(f) == len(wire.STA_FIELDS)
    assert int(f[0]) == 50  # STA's own sequence number counts up
    assert f[1] == "0" and f[3] == "0.00" and f[4] == "0.00"
    assert 0 <= int(f[2]) <= 100
    assert f[6] == "idle" and f[7] == wire.NONE_FIELD  # mode, no fault
    assert f[8] == wire.NONE_FIELD and f[9] == wire.NONE_FIELD  # no cone


def check_debounce_ignores_chatter_and_short_glitches():
    b = Bench(debounce_ms=30)
    b.run(100)
    # 10 ms of chatter, then held: counts as pressed exactly 30 ms after the last edge
    for k in range(10):
        b.rig.set_button(k % 2 == 0)
        b.run(1)
    b.press()
    last_edge = b.t
    b.run(1)
    assert b.run_until(lambda: b.fw.button_state, 100)
    assert (b.t - 1) - last_edge == 30, b.t - last_edge  # b.t is one past the last tick
    # a 20 ms release glitch is ignored
    b.release()
    b.run(20)
    b.press()
    b.run(100)
    assert b.fw.button_state
    # a real release is seen
    b.release()
    b.run(31)
    assert not b.fw.button_state


def check_button_mirrored_in_status():
    b = Bench(button=True)
    b.run(200)
    f = b.last_sta()
    assert f[1] == "1"
    assert int(f[5], 16) & wire.FLAG_BUTTON


def check_set_ignored_without_button():
    b = Bench(button=False)
    b.run(100, hbt_every=100)
    seq = b.send("SET", 20.0, 10.0)
    b.run(500, hbt_every=100)
    assert seq in b.acks()
    assert (wire.ERR_NOT_ENABLED, "button released") in b.errors(seq)
    az, el = b.angles()
    assert az == 0.0 and el == 0.0


def check_set_moves_with_button_and_link():
    b = _linked_bench(100, hbt_every=100)
    seq = b.send("SET", 20.0, -10.0)
    assert _settle(b)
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
    b = _linked_bench(50, hbt_every=100)
    b.send("SET", 60.0, 0.0)
    b.run(100, hbt_every=100)
    assert b.flags() & wire.FLAG_MOVING
    b.run_until(lambda: not b.fw.moving(), 3000, hbt_every=100)
    b.run(100, hbt_every=100)
    assert not b.flags() & wire.FLAG_MOVING


def check_release_mid_move_holds_and_does_not_resume():
    b = _linked_bench(50, hbt_every=100)
    b.send("SET", 80.0, 30.0)
    b.run(150, hbt_every=100)
    az_mid, _ = b.angles()
    assert 1.0 < az_mid < 79.0, az_mid
    b.release()
    b.run(31 + 100, hbt_every=100)  # debounce, then settle
    az_held, el_held = b.angles()
    b.run(500, hbt_every=100)
    assert _close(b.angles()[0], az_held, 0.05) and _close(b.angles()[1], el_held, 0.05)
    assert az_held < 79.0
    # pressing again does not resume the old target by itself
    b.press()
    b.run(500, hbt_every=100)
    assert _close(b.angles()[0], az_held, 0.05)
    b.send("SET", 80.0, 30.0)
    assert b.run_until(lambda: _close(b.angles()[0], 80.0, 0.1), 3000, hbt_every=100)


def check_heartbeat_timeout_holds_at_500ms():
    b = _linked_bench(50, hbt_every=100)
    b.send("SET", 80.0, 40.0)
    b.run(100)  # the host goes silent right after the SET
    last = b.last_host
    b.run(500 - (b.t - last))  # now exactly 500 ms (minus the tick) of silence: still alive
    assert b.fw.link_alive() and not b.fw.heartbeat_hold
    assert b.run_until(lambda: b.fw.heartbeat_hold, 5)
    hold_latency = b.t - last
    assert 500 < hold_latency <= 502, hold_latency
    az_stop = b.angles()[0]
    assert b.run_until(lambda: b.flags() & wire.FLAG_HEARTBEAT_HOLD, 45)  # reported in the next STA
    b.run(500)  # the safety stop brakes at stop_accel_dps2, the position loop settles
    az_held, el_held = b.angles()
    assert abs(az_held - az_stop) < 2.0 and az_held < 79.0, (az_stop, az_held)  # stopped mid-move
    b.run(300)
    assert _close(b.angles()[0], az_held, 0.05) and _close(b.angles()[1], el_held, 0.05)
    # host comes back: flag clears, still no motion until a new SET
    b.run(1, hbt_every=100)
    b.run(100, hbt_every=100)
    assert not b.flags() & wire.FLAG_HEARTBEAT_HOLD
    assert _close(b.angles()[0], az_held, 0.1)
    return hold_latency


def check_out_of_range_set_clamped_and_flagged():
    b = _linked_bench(50, hbt_every=100)
    seq = b.send("SET", 120.0, -60.0)
    errs = b.errors(seq)
    assert len(errs) == 1 and errs[0][0] == wire.ERR_CLAMPED, errs
    assert "90.00" in errs[0][1] and "-40.00" in errs[0][1]
    assert seq in b.acks()
    assert b.run_until(lambda: not b.fw.moving(), 3000, hbt_every=100)
    az, el = b.angles()
    assert _close(az, 90.0, 0.1) and _close(el, -40.0, 0.1), (az, el)
    assert b.fw.config.az_min <= az <= b.fw.config.az_max + 0.1
    b.run(50, hbt_every=100)
    assert b.flags() & wire.FLAG_CLAMPED
    seq = b.send("SET", 10.0, 45.0)  # in range (el at its limit): flag clears
    assert b.errors(seq) == []
    b.run(50, hbt_every=100)
    assert not b.flags() & wire.FLAG_CLAMPED


def check_insertion_cone():
    b = _linked_bench(50, hbt_every=100)
    b.send("SET", 10.0, 5.0)
    _settle(b)
    b.send("MOD", "insertion")
    seq = b.send("SET", 30.0, 5.0)
    errs = b.errors(seq)
    assert errs and errs[0][0] == wire.ERR_CLAMPED and "cone" in errs[0][1], errs
    _settle(b)
    assert _close(b.fw.cone[0], 10.0, 0.1), b.fw.cone
    assert _close(b.angles()[0], b.fw.cone[0] + 5.0, 0.1), b.angles()
    # positioning alone does not release the cone: only CEN does
    b.send("MOD", "positioning")
    seq = b.send("SET", 30.0, 5.0)
    assert b.errors(seq) and b.errors(seq)[0][0] == wire.ERR_CLAMPED
    b.send("CEN")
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
    b = _linked_bench(50, hbt_every=100)
    b.send_raw(nmea.encode("SET", [7, "abc", 1]))
    assert b.errors(7) and b.errors(7)[0][0] == wire.ERR_FIELDS
    b.send_raw(nmea.encode("SET", [8, 1.0]))
    assert b.errors(8)[0][0] == wire.ERR_FIELDS
    b.send_raw(nmea.encode("SET", [9, "nan", 1.0]))
    assert b.errors(9)[0][0] == wire.ERR_FIELDS
    b.send_raw(nmea.encode("MOD", [10, "turbo"]))
    assert b.errors(10)[0][0] == wire.ERR_MODE
    b.send_raw(nmea.encode("HBT", ["x"]))
    assert b.errors(0)[-1][0] == wire.ERR_FIELDS
    assert 7 not in b.acks() and 10 not in b.acks()
    b.run(100, hbt_every=100)
    assert b.angles() == (0.0, 0.0)


def check_framing_errors_reported_rate_limited():
    b = Bench()
    b.run(300)
    for _ in range(50):
        b.send_raw(b"$HBT,1*00\r\n")  # bad checksum
    framing = [e for e in b.errors(0) if e[0] == wire.ERR_FRAMING]
    assert len(framing) == 1 and framing[0][1] == "bad checksum", framing
    b.run(300)
    b.send_raw(b"$ZZZ,1*" + ("%02X" % nmea.checksum("ZZZ,1")).encode() + b"\r\n")
    framing = [e for e in b.errors(0) if e[0] == wire.ERR_FRAMING]
    assert len(framing) == 2 and framing[1][1] == "unknown tag ZZZ", framing
    assert b.fw.parser.bad_checksum == 50 and b.fw.parser.unknown == 1


def check_hold_command_stops_motion():
    b = _linked_bench(50, hbt_every=100)
    b.send("SET", 80.0, 0.0)
    b.run(100, hbt_every=100)
    b.send("HLD")
    b.run(100, hbt_every=100)
    _settle(b)
    az = b.angles()[0]
    b.run(500, hbt_every=100)
    assert _close(b.angles()[0], az, 0.05) and az < 70.0
    b.send("SET", 80.0, 0.0)  # a new SET moves again
    assert b.run_until(lambda: _close(b.angles()[0], 80.0, 0.1), 3000, hbt_every=100)


def check_mode_idle_holds():
    b = _linked_bench(50, hbt_every=100)
    b.send("SET", -80.0, 0.0)
    b.run(100, hbt_every=100)
    b.send("MOD", "idle")
    b.run(100, hbt_every=100)
    _settle(b)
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
    # with 32-bit floats (RP2040, ESP32) the profile's square root and the arrival step round: one tick may ask
    # ~2 % more than the limit (0.04 deg/s of speed); with doubles it is exact
    one = b.fw.config.max_accel_dps2 / b.fw.config.max_accel_dps2
    single = (one + 2.0**-30) == one
    tol_a = 1.03 if single else 1.0001
    tol_v = 1.001 if single else 1.0001
    b.run(50, hbt_every=100)
    b.send("SET", 60.0, 20.0)
    m = _motor_series(b, 2500)
    for pos in m:
        v, a = _max_speed_accel(pos)
        assert v <= vmax * tol_v and a <= amax * tol_a, (v, a)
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
        assert v <= vmax * tol_v and a <= amax * tol_a, (v, a)
    assert b.fw.reference_angles() == (-20.0, 40.0)


def check_reference_never_leaves_the_range_even_when_retargeted():
    b = _linked_bench(50, hbt_every=100)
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
    b.rig.set_volts(3.56)
    b.run(3000)
    f = b.last_sta()
    assert int(f[2]) == 8, f  # 3.56 V -> 8 %
    assert int(f[5], 16) & wire.FLAG_LOW_BATTERY
    assert b.fw.display_text()[0] == "BAT   8% LOW"


def check_display_text():
    b = Bench(button=True)
    b.run(300)
    assert b.rig.display()[1] == "PC --"
    b.send("MOD", "positioning")
    b.send("DST", 37.25)
    b.run(300, hbt_every=100)
    lines = b.rig.display()
    assert lines[1] == "PC OK POS", lines
    assert lines[2] == "DST  37.2 mm" or lines[2] == "DST  37.3 mm", lines
    b.run(800)
    assert b.rig.display()[1] == "PC LOST HOLD", b.rig.display()
    for line in b.rig.display():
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
    for gear in wire.GEARS:
        for az in (-90.0, -12.5, 0.0, 33.3, 90.0):
            for el in (-40.0, -1.0, 0.0, 20.25, 45.0):
                m1, m2 = motors_from_angles(az, el, 2.0, 3.0, gear)
                az2, el2 = angles_from_motors(m1, m2, 2.0, 3.0, gear)
                assert _close(az2, az, 1e-9) and _close(el2, el, 1e-9)
    assert motors_from_angles(10.0, 0.0, 2.0, 3.0, wire.GEAR_AZ_CARRIER) == (30.0, 30.0)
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


# ----------------------------------------------------------------------------- issue 13: the insertion cone
def check_cone_centred_on_measured_angles_not_the_target():
    """Item 1: SET 60 0, insertion starts mid-move at ~10 deg, then SET 0 0: the needle stays within the cone
    around where it WAS when insertion started (it moved 43 deg before the fix)."""
    b = _linked_bench(100, hbt_every=50)
    b.send("SET", 60.0, 0.0)
    b.run(250, hbt_every=50)
    az_start, el_start = b.angles()
    assert 3.0 < az_start < 40.0, az_start  # mid-move
    b.send("MOD", "insertion")
    seq = b.send("SET", 0.0, 0.0)
    b.run(2500, hbt_every=50)
    k = b.fw.config.insertion_cone_deg
    az, _ = b.angles()
    assert abs(az - az_start) <= k + 0.2, (az, az_start)
    cone = b.fw.cone
    assert _close(cone[0], az_start, 0.011) and _close(cone[1], el_start, 0.011), (cone, az_start)
    assert _close(az, cone[0] - k, 0.2), (az, cone)  # went to the cone's edge, not to 0
    errs = b.errors(seq)
    assert errs and errs[0][0] == wire.ERR_CLAMPED and "(cone)" in errs[0][1], errs
    f = b.last_sta()
    assert int(f[5], 16) & wire.FLAG_CONE and f[6] == "insertion"
    assert float(f[8]) == cone[0] and float(f[9]) == cone[1]


def check_cone_cannot_be_walked_by_mode_cycles():
    """Item 2: six (SET 90, MOD idle, MOD insertion) cycles stay within the cone of the first insertion (they
    walked 35 deg before the fix)."""
    b = _linked_bench(100, hbt_every=50)
    b.send("MOD", "insertion")
    b.run(50, hbt_every=50)
    entry = b.angles()[0]
    worst = 0.0
    for _ in range(6):
        b.send("SET", 90.0, 0.0)
        for _ in range(500):
            b.run(1, hbt_every=50)
            worst = max(worst, abs(b.angles()[0] - entry))
        b.send("MOD", "idle")
        b.run(100, hbt_every=50)
        b.send("MOD", "insertion")
        b.run(100, hbt_every=50)
    assert worst <= b.fw.config.insertion_cone_deg + 0.2, worst


def check_cen_releases_the_cone_only_outside_insertion():
    b = _linked_bench(100, hbt_every=50)
    b.send("MOD", "insertion")
    seq = b.send("CEN")
    assert b.errors(seq) and b.errors(seq)[0][0] == wire.ERR_MODE, b.errors(seq)
    assert b.fw.cone == (0.0, 0.0)
    b.send("MOD", "positioning")
    seq = b.send("CEN")
    assert seq in b.acks() and b.fw.cone is None
    seq = b.send("SET", 20.0, 0.0)
    assert b.errors(seq) == []
    assert b.run_until(lambda: _close(b.angles()[0], 20.0, 0.15), 3000, hbt_every=50)
    b.run(200, hbt_every=50)
    assert not b.flags() & wire.FLAG_CONE
    # the next insertion centres a new cone where the needle now is
    b.send("MOD", "insertion")
    assert _close(b.fw.cone[0], b.angles()[0], 0.011)


def check_insertion_speed_limit():
    """While the cone is armed the needle moves at insertion_speed_dps at most (60 deg/s otherwise)."""
    b = _linked_bench(100, hbt_every=50)
    b.send("MOD", "insertion")
    b.send("SET", 5.0, -5.0)
    prev = b.fw.reference_angles()
    fastest = 0.0
    for _ in range(1500):
        b.run(1, hbt_every=50)
        ref = b.fw.reference_angles()
        fastest = max(fastest, abs(ref[0] - prev[0]) * 1000.0, abs(ref[1] - prev[1]) * 1000.0)
        prev = ref
    limit = b.fw.config.insertion_speed_dps
    assert fastest <= limit * 1.0001, fastest
    assert fastest > 0.9 * limit, fastest  # it does move
    assert b.run_until(lambda: _close(b.angles()[0], 5.0, 0.15), 2000, hbt_every=50), b.angles()


# ----------------------------------------------------------------------------- issue 13: host silence
def _silence_after_full_speed(b, insertion):
    b.run(100, hbt_every=50)
    if insertion:
        b.send("MOD", "insertion")
        b.send("SET", 5.0, 0.0)
        b.run(100, hbt_every=50)  # under way
    else:
        b.send("SET", -85.0, 0.0)
        b.run_until(lambda: _close(b.angles()[0], -85.0, 0.2), 4000, hbt_every=50)
        b.send("SET", 85.0, 0.0)
        b.run(1000, hbt_every=50)  # at full speed
    b.send("HBT")
    t_last = b.t
    az0 = b.angles()[0]
    b.run(1500)
    travel = abs(b.angles()[0] - az0)
    clear = None
    for t, f in b.tagged("STA", t_last):
        if clear is None and not int(f[5], 16) & wire.FLAG_MOVING:
            clear = t - t_last
    return travel, clear


def check_host_silence_pauses_motion_within_150_ms():
    """Item 9: host silent at full speed: motion pauses after pause_ms (150 ms), the moving flag clears soon
    after; before the fix the needle ran 30 deg (the whole 500 ms timeout) and the flag cleared at ~600 ms."""
    b = Bench(button=True)
    travel, clear = _silence_after_full_speed(b, insertion=False)
    assert travel < 12.0, travel
    assert clear is not None and clear <= 320, clear
    assert b.fw.heartbeat_hold


def check_host_silence_in_insertion_moves_under_a_degree():
    b = Bench(button=True)
    travel, clear = _silence_after_full_speed(b, insertion=True)
    assert travel < 1.0, travel
    assert clear is not None and clear <= 320, clear


def check_short_silence_pauses_then_resumes():
    b = _linked_bench(100, hbt_every=50)
    b.send("SET", 60.0, 0.0)
    b.run(400, hbt_every=50)
    b.run(300)  # 300 ms gap: paused, not yet held
    assert b.fw.paused and not b.fw.heartbeat_hold
    az_paused = b.angles()[0]
    assert az_paused < 55.0
    b.send("HBT")  # the host is back before the timeout: the move goes on to its target
    assert b.run_until(lambda: _close(b.angles()[0], 60.0, 0.15), 3000, hbt_every=50), b.angles()


# ----------------------------------------------------------------------------- issue 13: faults
def _fault_bench(kind, current=False, motor=0):
    b = Bench(button=True)
    has_current = b.rig.current_sensing(current)
    b.run(100, hbt_every=50)
    b.rig.inject(kind, motor)
    t0 = b.t
    b.send("SET", 30.0, 10.0)
    full_ms = 0
    for _ in range(1500):
        b.run(1, hbt_every=50)
        if abs(b.rig.duties()[motor]) >= 0.99:
            full_ms += 1
    return b, t0, full_ms, has_current


def _assert_faulted(b, t0, names, within_ms, full_ms):
    errs = [(t, f) for t, f in b.tagged("ERR", t0) if f[1] == str(wire.ERR_FAULT) and f[0] == "0"]
    assert errs, b.errors(since=t0)
    t_fault, f = errs[0]
    name = f[2].split(":")[0]
    assert name in names, (name, names, f)
    assert t_fault - t0 <= within_ms, t_fault - t0
    assert full_ms <= within_ms, full_ms  # never driven at full duty for long
    assert b.fw.fault == name
    assert b.rig.duties() == (0.0, 0.0)
    b.run(250, hbt_every=50)  # the next STA and display update
    assert b.rig.duties() == (0.0, 0.0)
    f = b.last_sta()
    assert int(f[5], 16) & wire.FLAG_FAULT and f[7] == name, f
    assert b.rig.display()[1].startswith("FAULT"), b.rig.display()
    # refuses SETs while faulted
    seq = b.send("SET", 0.0, 0.0)
    assert (wire.ERR_FAULT, name + ": motors off until RST") in b.errors(seq), b.errors(seq)
    return name


def check_fault_encoder_stuck():
    """Item 3: a stuck encoder drove a motor at full duty for 3 s before the fix."""
    b, t0, full_ms, has_current = _fault_bench("encoder-stuck", current=True)
    _assert_faulted(b, t0, ("encoder-stuck",) if has_current else ("stall",), 250, full_ms)


def check_fault_stall():
    b, t0, full_ms, has_current = _fault_bench("stall", current=True)
    _assert_faulted(b, t0, ("stall",), 250, full_ms)


def check_fault_stall_or_stuck_without_current_sensing():
    b, t0, full_ms, _ = _fault_bench("encoder-stuck", current=False, motor=1)
    _assert_faulted(b, t0, ("stall", "encoder-stuck"), 350, full_ms)


def check_fault_encoder_reversed():
    b, t0, full_ms, _ = _fault_bench("encoder-reversed")
    _assert_faulted(b, t0, ("encoder-reversed",), 200, full_ms)
    assert abs(b.rig.true_angles()[0]) < 15.0, b.rig.true_angles()  # it did not run away


def check_fault_following_error():
    b, t0, full_ms, _ = _fault_bench("weak")
    _assert_faulted(b, t0, ("following-error", "stall"), 1200, full_ms)


def check_fault_range_plausibility():
    b = _linked_bench(100, hbt_every=50)
    t0 = b.t
    b.rig.inject("slip", 0)  # the encoder jumps by 300 motor degrees: an impossible angle
    b.run(50, hbt_every=50)
    name = _assert_faulted(b, t0, ("range",), 30, 0)
    assert name == "range"


def check_fault_cleared_only_by_rst_and_retrips():
    b, t0, full_ms, _ = _fault_bench("encoder-stuck", current=True)
    name = b.fw.fault
    assert name
    b.run(2000, hbt_every=50)
    b.release()
    b.run(100, hbt_every=50)
    b.press()
    b.run(100, hbt_every=50)
    assert b.fw.fault == name  # neither time nor the button clear it
    seq = b.send("RST")
    assert seq in b.acks() and b.fw.fault == ""
    b.run(100, hbt_every=50)
    assert not b.flags() & wire.FLAG_FAULT
    t1 = b.t
    b.send("SET", -20.0, 0.0)  # the encoder is still stuck: it trips again
    b.run(500, hbt_every=50)
    assert b.fw.fault == name and b.errors(0, since=t1)


def check_button_release_cuts_the_drive():
    b = _linked_bench(100, hbt_every=50)
    b.send("SET", 60.0, 20.0)
    b.run(300, hbt_every=50)
    b.release()
    b.run(40, hbt_every=50)  # debounced
    assert b.rig.duties() == (0.0, 0.0)
    az = b.angles()[0]
    b.run(500, hbt_every=50)
    assert _close(b.angles()[0], az, 3.0)
    assert b.fw.faults == 0  # an unpowered motor that does not follow is no fault


# ----------------------------------------------------------------------------- issue 13: battery
def check_battery_below_cutoff_is_a_fault_and_refuses_sets():
    """Item 4: at 0 % the needle still moved before the fix."""
    b = Bench(button=True)
    b.rig.set_volts(3.2)
    b.run(100, hbt_every=50)
    seq = b.send("SET", 30.0, 0.0)
    assert seq in b.acks()
    errs = b.errors(seq)
    assert errs and errs[0][0] == wire.ERR_FAULT and errs[0][1].startswith("battery"), errs
    b.run(1000, hbt_every=50)
    assert b.fw.fault == "battery"
    assert b.angles() == (0.0, 0.0) and b.rig.duties() == (0.0, 0.0)
    seq = b.send("SET", 30.0, 0.0)
    assert b.errors(seq)[0][0] == wire.ERR_FAULT
    b.rig.set_volts(4.0)  # charged
    b.run(1000, hbt_every=50)
    assert b.fw.fault == "battery"  # still needs RST
    b.send("RST")
    b.run(100, hbt_every=50)
    seq = b.send("SET", 30.0, 0.0)
    assert b.errors(seq) == []
    assert b.run_until(lambda: _close(b.angles()[0], 30.0, 0.15), 3000, hbt_every=50)


# ----------------------------------------------------------------------------- issue 13: range overshoot
def check_measured_angles_stay_in_range():
    """Item 5: full-speed moves into each corner of the range: the MEASURED angles stay inside it."""
    c = Bench().fw.config
    worst = 0.0
    for start, target in (((-85.0, 0.0), (90.0, 0.0)), ((85.0, 0.0), (-90.0, 0.0)), ((0.0, -35.0), (0.0, 45.0)),
                          ((0.0, 40.0), (0.0, -40.0)), ((-80.0, -35.0), (90.0, 45.0))):  # fmt: skip
        b = Bench(button=True)
        b.run(100, hbt_every=50)
        b.send("SET", start[0], start[1])
        b.run_until(lambda b=b: not b.fw.moving(), 5000, hbt_every=50)
        b.send("SET", target[0], target[1])
        for _ in range(4000):
            b.run(1, hbt_every=50)
            az, el = b.angles()
            worst = max(worst, az - c.az_max, c.az_min - az, el - c.el_max, c.el_min - el)
    assert worst <= 0.06, worst  # within the encoder's resolution


# ----------------------------------------------------------------------------- issue 13: sequence numbers
def check_missing_checksum_is_a_framing_error():
    """Item 7: `$SET,1,30,10` without *HH was answered `ERR,0,1,reply too long` (the text had a '*')."""
    b = Bench(button=True)
    b.run(300)
    b.send_raw(b"$SET,1,30,10\r\n")
    assert (wire.ERR_FRAMING, "malformed: no checksum") in b.errors(0), b.errors(0)


def check_seq_must_be_plain_digits():
    b = _linked_bench(100, hbt_every=50)
    for text in ("-5", "+7", " 9", "1_1", "", "123456", "65536", "0x10"):
        payload = "SET,%s,1.00,1.00" % text
        n = b.fw.received.get("SET", 0)
        b.send_raw(("$%s*%02X\r\n" % (payload, nmea.checksum(payload))).encode())
        assert b.fw.received.get("SET", 0) == n + 1
        assert b.fw.target_angles() == (0.0, 0.0), text
        assert b.errors(0)[-1][0] == wire.ERR_FIELDS, (text, b.errors(0))
    b2 = Bench(button=True)
    b2.run(100)
    b2.send_raw(nmea.encode("SET", ["65535", 1.0, 1.0]))  # the first sentence opens the window anywhere
    assert 65535 in b2.acks()


def check_duplicate_and_older_seq_not_executed():
    b = _linked_bench(100, hbt_every=50)
    b.send_raw(nmea.encode("SET", [50, 5.0, 0.0]))
    b.send_raw(nmea.encode("SET", [50, 20.0, 0.0]))  # duplicate
    b.send_raw(nmea.encode("SET", [40, -20.0, 0.0]))  # older
    assert b.fw.target_angles() == (5.0, 0.0)
    assert [e[0] for e in b.errors(50)] == [wire.ERR_SEQ] and [e[0] for e in b.errors(40)] == [wire.ERR_SEQ]
    assert b.acks().count(50) == 1
    # the window wraps: 65535 -> 0 -> 1 are each newer
    b2 = Bench(button=True)
    b2.run(100)
    for seq in (65534, 65535, 0, 1):
        b2.send_raw(nmea.encode("HBT", [seq]))
    assert b2.errors() == []


def check_replayed_set_after_silence_is_not_executed():
    """After > 1 s of silence any seq opens the window again (a restarted host), but never a SET: a replayed
    old motion command would pass otherwise."""
    b = Bench(button=True)
    b.run(100)
    b.send_raw(nmea.encode("HBT", [500]))
    b.run(1200)  # silence: the window will reopen
    b.send_raw(nmea.encode("SET", [400, 30.0, 0.0]))  # an old SET, replayed
    assert [e[0] for e in b.errors(400)] == [wire.ERR_SEQ] and b.fw.target_angles() == (0.0, 0.0)
    b.send_raw(nmea.encode("HBT", [1]))  # the (restarted) host's heartbeat opens it
    seq = 2
    b.send_raw(nmea.encode("SET", [seq, 30.0, 0.0]))
    assert seq in b.acks() and b.fw.target_angles() == (30.0, 0.0)


def check_older_seq_does_not_count_as_heartbeat():
    b = Bench(button=True)
    b.run(100)
    b.send_raw(nmea.encode("HBT", [100]))
    for _ in range(8):
        b.run(100)
        b.send_raw(nmea.encode("HBT", [90]))  # a replayed old sentence proves nothing
    assert b.fw.heartbeat_hold


def check_seq_window_reopens_after_host_silence():
    """A restarted host starts its seq again: after > 1 s of silence (the device says HEL) any seq is new."""
    b = Bench(button=True)
    b.run(100)
    b.send_raw(nmea.encode("HBT", [40000]))
    b.run(1100)
    n_hel = len(b.tagged("HEL"))
    b.send_raw(nmea.encode("HBT", [1]))
    assert len(b.tagged("HEL")) == n_hel + 1 and b.errors() == []
    assert b.fw.last_seq == 1


# ----------------------------------------------------------------------------- issue 13: homing, Bluetooth
def check_homing_at_power_up_finds_the_true_zero():
    """The mechanism is at (23, -12) at power-up (the encoders read 0 there): homing finds the real angles."""
    b = Bench(button=True, start=(23.0, -12.0))
    b.run(50, hbt_every=50)
    assert b.flags() & wire.FLAG_NOT_HOMED
    seq = b.send("SET", 10.0, 0.0)
    assert (wire.ERR_NOT_ENABLED, "not homed") in b.errors(seq)
    assert b.run_until(lambda: b.fw.homed, 15000, hbt_every=50), b.fw.measured_angles()
    true = b.rig.true_angles()
    az, el = b.angles()
    assert _close(az, true[0], 0.1) and _close(el, true[1], 0.1), (az, el, true)
    b.run(100, hbt_every=50)
    assert not b.flags() & wire.FLAG_NOT_HOMED
    b.send("SET", 10.0, 5.0)
    assert b.run_until(lambda: _close(b.angles()[0], 10.0, 0.15) and _close(b.angles()[1], 5.0, 0.15), 3000,
                       hbt_every=50)  # fmt: skip
    true = b.rig.true_angles()
    assert _close(true[0], 10.0, 0.2) and _close(true[1], 5.0, 0.2), true


def check_homing_needs_button_and_host():
    b = Bench(button=False, start=(5.0, 5.0))
    b.run(2000, hbt_every=50)
    assert not b.fw.homed and b.rig.true_angles() == (5.0, 5.0)
    b.press()
    b.run(2000)  # no host
    assert not b.fw.homed and _close(b.rig.true_angles()[0], 5.0, 1e-9)


def check_homing_without_an_edge_is_a_fault():
    b = Bench(button=True, start=(5.0, 5.0), homing_span_deg=3.0)
    b.run(1000, hbt_every=50)
    assert b.fw.fault == "homing", b.fw.fault
    assert b.rig.duties() == (0.0, 0.0)


def check_bluetooth_drop_holds_at_once():
    b = Bench(button=True)
    b.rig.set_bt(True)
    b.run(100, hbt_every=50)
    b.send("SET", 80.0, 0.0)
    b.run(300, hbt_every=50)
    b.rig.set_bt(False)  # the HC-05's state pin: the connection is gone
    b.run(2)
    assert b.fw.heartbeat_hold and b.fw.last_seq is None
    assert b.rig.display()[1] == "BT --"


def check_gear_layout_changes_the_motor_mixing():
    b = Bench(button=True, gear=wire.GEAR_AZ_CARRIER)
    assert b.fw.config.gear == "az-carrier"
    b.run(1)
    assert b.out[0][2][2] == "az-carrier"
    b.run(100, hbt_every=50)
    b.send("SET", 10.0, 0.0)  # azimuth is the carrier now: both motors turn the same way
    b.run_until(lambda: _settled(b), 3000, hbt_every=50)
    m1, m2 = b.fw.motor_references()[0]
    assert _close(m1, 30.0, 1e-6) and _close(m2, 30.0, 1e-6), (m1, m2)


def all_checks():
    """(name, function) for every check_* in this module, by name."""
    names = sorted(n for n in globals() if n.startswith("check_"))
    return [(n, globals()[n]) for n in names]
