# ruff: noqa: UP031  (firmware: %-formatting is the MicroPython-safe choice on small ports)
"""The needle-guide firmware: protocol handling, motor position control, homing, faults, button, battery, display.

Main loop on the board (device/firmware/boards/pico_w.py runs it; see docs/protocol.md):

    fw = Firmware(hal, Config())
    while True:
        data = uart.read(64)          # bounded: a burst of input never starves the control loop
        if data:
            fw.feed(data)
        fw.tick(hal.ticks_ms())

Safety rules enforced here, whatever the host sends (docs/protocol.md, "Safety rules"):
- the motors move only while the (debounced) button is held AND a host sentence arrived in the last
  `heartbeat_timeout_ms` (500 ms); after `pause_ms` (150 ms) of host silence the motion already pauses. After
  any hold the old target is dropped: motion resumes only on a new SET.
- SET angles outside the range (or, while the insertion cone is armed, outside the cone) are clamped, flagged
  and reported; the cone is centred on the MEASURED angles when insertion starts and is released only by CEN,
  sent outside insertion mode. While it is armed the needle moves at `insertion_speed_dps` at most.
- a fault (encoder stuck or reversed, stall, following error, implausible angle, battery below cut-off, homing
  failure) turns the motors off until RST.

MicroPython-compatible: no `__future__`, no dataclasses, no typing, `%` formatting. Protocol constants live in
wire.py; every name used here comes from there.
"""

from . import nmea, wire
from .kinematics import angles_from_motors, motors_from_angles
from .wire import (
    ERR_CLAMPED,
    ERR_FAULT,
    ERR_FIELDS,
    ERR_FRAMING,
    ERR_MODE,
    ERR_NOT_ENABLED,
    ERR_SEQ,
    FAULT_BATTERY,
    FAULT_ENCODER_REVERSED,
    FAULT_ENCODER_STUCK,
    FAULT_FOLLOWING,
    FAULT_HOMING,
    FAULT_RANGE,
    FAULT_STALL,
    FLAG_BUTTON,
    FLAG_CLAMPED,
    FLAG_CONE,
    FLAG_FAULT,
    FLAG_HEARTBEAT_HOLD,
    FLAG_LOW_BATTERY,
    FLAG_MOVING,
    FLAG_NOT_HOMED,
    MODES,
    NONE_FIELD,
    PROTOCOL_VERSION,
    SEQ_MAX_DIGITS,
    SEQ_MODULO,
)

FIRMWARE_VERSION = "0.2.0"

_ENCODER_FAULTS = (FAULT_ENCODER_STUCK, FAULT_ENCODER_REVERSED, FAULT_RANGE, FAULT_FOLLOWING, FAULT_STALL)

# 1S LiPo open-circuit voltage -> state of charge (%), piecewise linear
_LIPO_CURVE = (
    (3.30, 0.0),
    (3.50, 5.0),
    (3.60, 10.0),
    (3.70, 25.0),
    (3.80, 45.0),
    (3.90, 62.0),
    (4.00, 77.0),
    (4.10, 90.0),
    (4.20, 100.0),
)


def battery_percent(volts) -> float:
    """State of charge (0..100 %) of a 1S LiPo from its voltage (piecewise-linear discharge curve)."""
    if volts <= _LIPO_CURVE[0][0]:
        return 0.0
    for i in range(1, len(_LIPO_CURVE)):
        v1, p1 = _LIPO_CURVE[i]
        if volts <= v1:
            v0, p0 = _LIPO_CURVE[i - 1]
            return p0 + (p1 - p0) * (volts - v0) / (v1 - v0)
    return 100.0


def _clamp(value, lo, hi):
    if value < lo:
        return lo
    if value > hi:
        return hi
    return value


def _round2(value) -> float:
    """`value` rounded as it goes over the wire (2 decimals), so host and device hold the same number."""
    return float(nmea.format_float(value))


class Config:
    """Firmware parameters (all keyword arguments; unknown names raise ValueError).

    Units: degrees, milliseconds, degrees/s (at the motor shafts unless the name says needle), volts.
    """

    _DEFAULTS = (
        ("gear", wire.GEAR_EL_CARRIER),  # which needle angle the differential's carrier turns (kinematics.py)
        ("ratio_el", 2.0),  # motor deg per deg elevation
        ("ratio_az", 3.0),  # motor deg per deg azimuth
        ("counts_per_deg", 10.0),  # encoder counts per motor degree (3600 counts/rev)
        ("max_speed_dps", 360.0),  # motor speed limit of the trapezoidal profile
        ("max_accel_dps2", 3000.0),  # motor acceleration limit
        ("stop_accel_dps2", 12000.0),  # deceleration of a safety stop (hold): short, but no jerk
        ("kp", 0.08),  # duty per motor degree of following error
        ("kd", 0.003),  # duty per motor deg/s of speed error (damping: no overshoot past the target)
        ("kff", 1.0 / 600.0),  # duty per motor deg/s of profile speed (1 / no-load speed)
        (
            "kaf",
            0.03 / 600.0,
        ),  # duty per motor deg/s^2 of profile acceleration (~ time constant / no-load speed)
        ("guard_deg", 1.0),  # a target this close to a range limit is approached slowly ...
        ("guard_speed_dps", 3.0),  # ... at this needle speed, so no motor's lag carries the needle past it
        ("ki", 0.5),  # duty per motor degree-second of error (friction and load: no steady-state error)
        ("ki_limit", 0.15),  # largest duty the integral term may add
        ("ki_deadband_deg", 0.2),  # motor degrees of error the integral term leaves alone
        ("speed_filter_ms", 4.0),  # time constant of the measured-speed filter
        ("moving_tolerance_deg", 1.0),  # motor deg: following error above this counts as moving
        ("az_min", -90.0),
        ("az_max", 90.0),
        ("el_min", -40.0),
        ("el_max", 45.0),
        ("insertion_cone_deg", 5.0),  # +- per axis around the measured angles at the start of insertion
        ("insertion_speed_dps", 5.0),  # needle deg/s per axis while the cone is armed (needle in tissue)
        ("insertion_accel_dps2", 50.0),  # needle deg/s^2 per axis while the cone is armed
        ("heartbeat_timeout_ms", 500),
        ("pause_ms", 150),  # host silence after which motion pauses (resumes when the host speaks again)
        ("hello_silence_ms", 1000),
        ("status_period_ms", 40),  # STA at 25 Hz
        ("debounce_ms", 30),
        ("battery_period_ms", 100),
        ("battery_filter", 0.2),  # EMA weight of a new voltage sample
        ("low_battery_pct", 15.0),
        ("battery_cutoff_v", 3.3),  # below this (filtered, for battery_cutoff_ms): fault, SETs refused
        ("battery_cutoff_ms", 500),
        ("display_period_ms", 200),
        ("error_report_period_ms", 200),  # at most one framing ERR per period
        ("fault_duty", 0.3),  # |duty| at or above this counts as driving the motor
        ("stuck_ms", 60),  # driven this long with less than stuck_deg of motion: stall or stuck encoder
        ("stuck_deg", 0.5),  # motor degrees
        ("reversed_dps", 30.0),  # moving at least this fast against the drive ...
        ("reversed_samples", 4),  # ... without slowing down, in this many 10 ms samples: encoder reversed
        ("following_limit_deg", 20.0),  # motor degrees of following error ...
        ("following_ms", 200),  # ... held this long: following-error fault
        ("range_margin_deg", 5.0),  # a measured angle this far outside the range is implausible: fault
        ("stall_current_a", 0.4),  # with current sensing: a non-moving driven motor drawing this much stalls
        ("home_az_deg", 0.0),  # azimuth at the az home flag's edge
        ("home_el_deg", 0.0),  # elevation at the el home flag's edge
        ("homing_speed_dps", 10.0),  # needle deg/s while homing
        ("homing_span_deg", 200.0),  # no edge within this travel: homing fault
    )

    def __init__(self, **kwargs) -> None:
        for name, value in self._DEFAULTS:
            setattr(self, name, value)
        names = [n for n, _ in self._DEFAULTS]
        for name in kwargs:
            if name not in names:
                raise ValueError("Config: unknown parameter %r" % (name,))
            setattr(self, name, kwargs[name])
        if self.gear not in wire.GEARS:
            raise ValueError("Config.gear: expected one of %s, got %r" % (", ".join(wire.GEARS), self.gear))
        for name in ("ratio_el", "ratio_az"):
            if getattr(self, name) == 0:
                raise ValueError("Config.%s: expected a non-zero gear ratio, got 0" % name)
        for name in (
            "counts_per_deg",
            "max_speed_dps",
            "max_accel_dps2",
            "status_period_ms",
            "heartbeat_timeout_ms",
            "pause_ms",
            "insertion_speed_dps",
            "insertion_accel_dps2",
            "homing_speed_dps",
        ):
            if not getattr(self, name) > 0:
                raise ValueError("Config.%s: expected > 0, got %r" % (name, getattr(self, name)))
        if not self.pause_ms <= self.heartbeat_timeout_ms:
            raise ValueError("Config: expected pause_ms <= heartbeat_timeout_ms")
        if not (self.az_min < self.az_max and self.el_min < self.el_max):
            raise ValueError("Config: expected az_min < az_max and el_min < el_max")


class Axis:
    """Trapezoidal motion profile for one needle axis: reference position/speed chasing a target.

    Speeds and accelerations are limited per call (`vmax`, `amax`); the reference decelerates so that it stops
    on the target (v = sqrt(2 a d) near the end). `halt` brakes at `stop_accel` and drops the target.
    """

    def __init__(self, vmax, amax, stop_accel=None) -> None:
        self.vmax = vmax
        self.amax = amax
        self.stop_accel = stop_accel if stop_accel else 4.0 * amax
        self.pos = 0.0
        self.vel = 0.0
        self.acc = 0.0  # acceleration of the last step (feed-forward)
        self.target = 0.0
        self.stopping = False

    def halt(self) -> None:
        """Safety stop: brake at `stop_accel` to the nearest point the reference can stop at, then hold."""
        v = self.vel
        if v == 0.0:
            self.target = self.pos
            self.stopping = False
            return
        self.target = self.pos + v * abs(v) / (2.0 * self.stop_accel)
        self.stopping = True

    def freeze(self, pos) -> None:
        """Stand still at `pos` now (faults: the motors are off, the reference follows the needle)."""
        self.pos = pos
        self.target = pos
        self.vel = 0.0
        self.acc = 0.0
        self.stopping = False

    def step(self, dt, vmax=None, amax=None) -> None:
        """Advance the reference by `dt` seconds at speed <= vmax and acceleration <= amax (defaults: own)."""
        v0 = self.vel
        self._step(dt, self.vmax if vmax is None else vmax, self.amax if amax is None else amax)
        self.acc = (self.vel - v0) / dt if dt > 0 else 0.0

    def _step(self, dt, vmax, amax) -> None:
        d = self.target - self.pos
        if d == 0.0 and self.vel == 0.0:
            return
        a = self.stop_accel if self.stopping else amax
        dist = abs(d)
        # fastest speed v such that after this step (d - v dt left) braking by a*dt per step still stops
        # on the target: v^2 + 3 a dt v - 2 a d = 0 (the discrete-time form of sqrt(2 a d)); with it the
        # profile never needs more than `a`, even on short triangular moves
        adt = a * dt
        v_stop = 0.5 * ((9.0 * adt * adt + 8.0 * a * dist) ** 0.5 - 3.0 * adt)
        v_des = v_stop if v_stop < vmax else vmax
        if d < 0:
            v_des = -v_des
        # slowing down to a lower limit (a pause, the insertion speed) may use the stop deceleration
        dv = (self.stop_accel if abs(v_des) < abs(self.vel) and abs(self.vel) > vmax else a) * dt
        if self.vel < v_des - dv:
            self.vel += dv
        elif self.vel > v_des + dv:
            self.vel -= dv
        else:
            self.vel = v_des
        step = self.vel * dt
        if (d > 0 and step >= d) or (d < 0 and step <= d) or (dist <= adt * dt and vmax > 0):
            self.pos = self.target  # arrives within this step
            self.vel = 0.0
            self.stopping = False
            return
        self.pos += step

    def active(self) -> bool:
        return self.vel != 0.0 or self.pos != self.target


class Firmware:
    """The device's control program. Pure logic: all I/O goes through `hal`.

    Args:
        hal: a HAL (device/firmware/hal.py) instance.
        config: Config (defaults when None).
    """

    def __init__(self, hal, config=None) -> None:
        self.hal = hal
        self.config = config if config is not None else Config()
        c = self.config
        self.parser = nmea.Parser(wire.HOST_TAGS)
        # Profiles run per NEEDLE axis (az, el), not per motor: each angle then moves monotonically between
        # in-range targets (a re-targeted profile never passes its previous stopping point), so the reference
        # never leaves the range box even mid-move, which independent motor profiles cannot promise (the
        # differential mixes both motors into each angle). Each axis gets half of every motor limit, so a
        # motor (m = r1 * angle1 +- r2 * angle2) never exceeds its speed or acceleration limit.
        ra = abs(c.ratio_az)
        re = abs(c.ratio_el)
        self.axes = [
            Axis(c.max_speed_dps / (2 * ra), c.max_accel_dps2 / (2 * ra), c.stop_accel_dps2 / (2 * ra)),
            Axis(c.max_speed_dps / (2 * re), c.max_accel_dps2 / (2 * re), c.stop_accel_dps2 / (2 * re)),
        ]
        self.mode = "idle"
        self.distance_mm = None
        self.cone = None  # (az, el) centre of the armed insertion cone, or None
        self.clamped = False
        self.heartbeat_hold = False
        self.hold_requested = False
        self.paused = False
        self.started = False
        self.now = 0
        self.boot_ms = 0
        self.last_host_ms = None
        self.last_seq = None  # seq of the last executed host sentence (None: any seq is accepted next)
        self.last_tick_ms = None
        self.next_status_ms = 0
        self.next_battery_ms = 0
        self.next_display_ms = 0
        self.last_error_report_ms = None
        self.reported_errors = 0
        self.status_seq = 0
        self.button_state = False
        self.button_raw = False
        self.button_changed_ms = 0
        self.enabled = False
        self.volts = None
        self.battery_pct = 100.0
        self.display_lines = ()
        self.sent = {}  # tag -> count of sentences sent
        self.received = {}  # tag -> count of valid sentences handled
        # motor state
        self.motor_offset = [0.0, 0.0]  # motor degrees subtracted from the encoder (set by homing)
        self.duty = [0.0, 0.0]
        self.speed = [0.0, 0.0]  # filtered measured motor speed, deg/s
        self.integral = [0.0, 0.0]  # duty from the integral term
        self._m_prev = [None, None]
        # faults
        self.fault = ""  # name (wire.FAULTS) or ""
        self.fault_text = ""
        self.faults = 0  # faults since start
        self._fd_next = 0
        self._fd_m = [0.0, 0.0]
        self._fd_v = [0.0, 0.0]
        self._rev_n = [0, 0]
        self._drive_sign = [0, 0]
        self._drive_since = [0, 0]
        self._drive_m0 = [0.0, 0.0]
        self._follow_since = [None, None]
        self._cutoff_since = None
        # homing: boards with home flags start unhomed; a board without (the bench, the simulator by default)
        # takes the power-up position as zero
        self.has_home_sensors = hal.home_sensors() is not None
        self.homed = not self.has_home_sensors
        self._home_axis = 1  # elevation first, then azimuth
        self._home_dir = 0
        self._home_start = 0.0
        # Bluetooth module's connection-state pin (None: the board cannot tell)
        self.bt_connected = hal.link_connected()

    # ----------------------------------------------------------------- helpers
    def _diff(self, a, b):
        return self.hal.ticks_diff(a, b)

    def _send(self, tag, fields) -> None:
        try:
            data = nmea.encode(tag, fields)
        except ValueError:
            data = nmea.encode("ERR", [0, ERR_FIELDS, "reply too long"])
            tag = "ERR"
        self.sent[tag] = self.sent.get(tag, 0) + 1
        self.hal.write(data)

    def _error(self, seq, code, text) -> None:
        self._send("ERR", [seq, code, nmea.safe_text(text)])

    def _motor_deg(self, index) -> float:
        return self.hal.encoder(index) / self.config.counts_per_deg - self.motor_offset[index]

    def measured_angles(self) -> tuple:
        """(az, el) degrees from the encoders."""
        c = self.config
        return angles_from_motors(self._motor_deg(0), self._motor_deg(1), c.ratio_el, c.ratio_az, c.gear)

    def target_angles(self) -> tuple:
        """(az, el) degrees of the current motion target."""
        return (self.axes[0].target, self.axes[1].target)

    def reference_angles(self) -> tuple:
        """(az, el) degrees of the motion profile's current reference."""
        return (self.axes[0].pos, self.axes[1].pos)

    def motor_references(self) -> tuple:
        """((m1, m2) motor reference angles in degrees, (v1, v2) motor reference speeds in deg/s)."""
        c = self.config
        az, el = self.axes[0], self.axes[1]
        return (
            motors_from_angles(az.pos, el.pos, c.ratio_el, c.ratio_az, c.gear),
            motors_from_angles(az.vel, el.vel, c.ratio_el, c.ratio_az, c.gear),
        )

    def link_alive(self) -> bool:
        """A host sentence arrived within the heartbeat timeout."""
        if self.last_host_ms is None:
            return False
        return self._diff(self.now, self.last_host_ms) <= self.config.heartbeat_timeout_ms

    def battery_cut_off(self) -> bool:
        """The (filtered) battery voltage is below the cut-off."""
        return self.volts is not None and self.volts < self.config.battery_cutoff_v

    def flags(self) -> int:
        """STA flags bit field (wire.FLAG_*)."""
        f = 0
        if self.clamped:
            f |= FLAG_CLAMPED
        if self.heartbeat_hold:
            f |= FLAG_HEARTBEAT_HOLD
        if self.moving():
            f |= FLAG_MOVING
        if self.battery_pct < self.config.low_battery_pct:
            f |= FLAG_LOW_BATTERY
        if self.button_state:
            f |= FLAG_BUTTON
        if self.fault:
            f |= FLAG_FAULT
        if self.cone is not None:
            f |= FLAG_CONE
        if not self.homed:
            f |= FLAG_NOT_HOMED
        return f

    def moving(self) -> bool:
        """The profile is active (unless paused and standing still) or a motor is more than
        moving_tolerance_deg from its reference."""
        for ax in self.axes:
            if ax.vel != 0.0 or (ax.pos != ax.target and not self.paused):
                return True
        tol = self.config.moving_tolerance_deg
        refs = self.motor_references()[0]
        for i in range(2):
            if abs(refs[i] - self._motor_deg(i)) > tol:
                return True
        return False

    def _hold(self) -> None:
        # brake the reference hard (no jerk into the hand), then the position loop keeps the needle there
        for ax in self.axes:
            ax.halt()

    def _limits(self):
        """(vmax, amax) per axis: the insertion limits while the cone is armed, homing speed while homing, and
        a slow final approach to a target at a range limit (whatever the motors' lag, the needle then stops
        inside the range: item 5 of issue 13)."""
        c = self.config
        out = []
        for k in range(2):
            ax = self.axes[k]
            if self.cone is not None:
                vmax, amax = min(ax.vmax, c.insertion_speed_dps), min(ax.amax, c.insertion_accel_dps2)
            elif not self.homed:
                vmax, amax = min(ax.vmax, c.homing_speed_dps), ax.amax
            else:
                vmax, amax = ax.vmax, ax.amax
            if self.homed:
                lo, hi = (c.az_min, c.az_max) if k == 0 else (c.el_min, c.el_max)
                d = -1.0
                if ax.target >= hi - c.guard_deg and ax.target > ax.pos:
                    d = hi - c.guard_deg - ax.pos
                elif ax.target <= lo + c.guard_deg and ax.target < ax.pos:
                    d = ax.pos - lo - c.guard_deg
                if d > -c.guard_deg:  # towards a target at a limit
                    cap = c.guard_speed_dps + (2.0 * amax * d) ** 0.5 if d > 0 else c.guard_speed_dps
                    vmax = min(vmax, cap)
            out.append((vmax, amax))
        return out

    # ----------------------------------------------------------------- faults
    def _trip(self, name, text) -> None:
        """A fault: motors off now, the reference follows the needle, report once; cleared only by RST."""
        if self.fault:
            return
        self.fault = name
        self.fault_text = text
        self.faults += 1
        for i in range(2):
            self.duty[i] = 0.0
            self.hal.motor(i, 0.0)
        self._freeze_at_measured()
        self.hold_requested = True
        self._error(0, ERR_FAULT, "%s: %s" % (name, text))

    def _freeze_at_measured(self) -> None:
        az, el = self.measured_angles()
        self.axes[0].freeze(az)
        self.axes[1].freeze(el)

    def _reset_detectors(self) -> None:
        for i in range(2):
            self._rev_n[i] = 0
            self._drive_sign[i] = 0
            self._drive_since[i] = self.now
            self._drive_m0[i] = self._motor_deg(i)
            self._fd_m[i] = self._motor_deg(i)
            self._fd_v[i] = 0.0
            self._follow_since[i] = None
        self._cutoff_since = None

    def _check_faults(self, now) -> None:
        """Encoder, stall, following-error and range checks, sampled every 10 ms."""
        c = self.config
        if self._diff(now, self._fd_next) < 0:
            return
        dt_ms = 10 + self._diff(now, self._fd_next)
        self._fd_next = self.hal.ticks_add(now, 10)
        refs = self.motor_references()[0]
        for i in range(2):
            m = self._motor_deg(i)
            d = self.duty[i]
            s = 1 if d >= c.fault_duty else (-1 if d <= -c.fault_duty else 0)
            v = (m - self._fd_m[i]) * 1000.0 / dt_ms
            # reversed: moving against the drive and not slowing down. A correct encoder shows that only while
            # something pushes harder than the motor; braking always slows down.
            if s != 0 and s * v <= -c.reversed_dps and abs(v) >= 0.9 * abs(self._fd_v[i]):
                self._rev_n[i] += 1
            else:
                self._rev_n[i] = 0
            self._fd_m[i] = m
            self._fd_v[i] = v
            if self._rev_n[i] >= c.reversed_samples:
                self._trip(
                    FAULT_ENCODER_REVERSED,
                    "motor %d moves against its drive (%d deg/s at duty %.2f)" % (i + 1, int(v), d),
                )
                return
            # stuck or stalled: driven hard, no motion
            if s == 0 or s != self._drive_sign[i]:
                self._drive_sign[i] = s
                self._drive_since[i] = now
                self._drive_m0[i] = m
            elif self._diff(now, self._drive_since[i]) >= c.stuck_ms:
                if abs(m - self._drive_m0[i]) < c.stuck_deg:
                    amps = self.hal.motor_current(i)
                    if amps is None:
                        name, how = FAULT_STALL, "stalled or encoder stuck"
                    elif amps >= c.stall_current_a:
                        name, how = FAULT_STALL, "stalled at %.2f A" % amps
                    else:
                        name, how = FAULT_ENCODER_STUCK, "turning at %.2f A" % amps
                    self._trip(name, "motor %d no motion at duty %.2f; %s" % (i + 1, d, how))
                    return
                self._drive_since[i] = now
                self._drive_m0[i] = m
            # following error
            err = refs[i] - m
            if abs(err) > c.following_limit_deg:
                if self._follow_since[i] is None:
                    self._follow_since[i] = now
                elif self._diff(now, self._follow_since[i]) >= c.following_ms:
                    self._trip(FAULT_FOLLOWING, "motor %d %.1f deg behind its reference" % (i + 1, err))
                    return
            else:
                self._follow_since[i] = None
        if self.homed:
            az, el = self.measured_angles()
            k = c.range_margin_deg
            if not (c.az_min - k <= az <= c.az_max + k and c.el_min - k <= el <= c.el_max + k):
                self._trip(FAULT_RANGE, "measured az %.1f el %.1f outside the range" % (az, el))

    def _check_battery(self, now) -> None:
        if not self.battery_cut_off():
            self._cutoff_since = None
            return
        if self._cutoff_since is None:
            self._cutoff_since = now
        elif self._diff(now, self._cutoff_since) >= self.config.battery_cutoff_ms:
            self._trip(
                FAULT_BATTERY,
                "%.2f V below the cut-off %.2f V" % (self.volts, self.config.battery_cutoff_v),
            )

    # ----------------------------------------------------------------- homing
    def _home_step(self) -> None:
        """One homing step: approach each home flag's edge from above at homing speed, latch the angle there."""
        c = self.config
        levels = self.hal.home_sensors()
        k = self._home_axis
        ax = self.axes[k]
        above = bool(levels[k])
        if self._home_dir == 0:
            self._home_dir = -1 if above else 1
            self._home_start = ax.pos
        if self._home_dir > 0 and above:
            self._home_dir = -1  # passed the edge going up: come back down onto it
        elif self._home_dir < 0 and not above:
            # the edge: this is the home angle. Shift the motor offsets (and the reference with them).
            measured = self.measured_angles()[k]
            delta = (c.home_az_deg if k == 0 else c.home_el_deg) - measured
            daz = delta if k == 0 else 0.0
            delv = delta if k == 1 else 0.0
            dm = motors_from_angles(daz, delv, c.ratio_el, c.ratio_az, c.gear)
            for i in range(2):
                self.motor_offset[i] -= dm[i]
            ax.pos += delta
            ax.target = ax.pos
            ax.halt()
            self._home_dir = 0
            if k == 1:
                self._home_axis = 0
            else:
                self._home_axis = 1
                self.homed = True
                self.hold_requested = True  # homing done: hold until a SET
                self._reset_detectors()
            return
        if abs(ax.pos - self._home_start) > c.homing_span_deg:
            self._trip(
                FAULT_HOMING, "no %s home edge within %d deg" % ("az" if k == 0 else "el", c.homing_span_deg)
            )
            return
        ax.target = ax.pos + self._home_dir * 1000.0
        ax.stopping = False

    # ----------------------------------------------------------------- input
    def feed(self, data) -> None:
        """Handle bytes received from the host (any chunking; handled at the time of the last tick)."""
        for tag, fields in self.parser.feed(data):
            self._on_host_sentence(tag, fields)
        dropped = self.parser.errors()
        if dropped != self.reported_errors:
            now = self.now
            last = self.last_error_report_ms
            if last is None or self._diff(now, last) >= self.config.error_report_period_ms:
                self._error(0, ERR_FRAMING, self.parser.last_error)
                self.reported_errors = dropped
                self.last_error_report_ms = now

    def _on_host_sentence(self, tag, fields) -> None:
        now = self.now
        self.received[tag] = self.received.get(tag, 0) + 1
        silent_since = self.last_host_ms if self.last_host_ms is not None else self.boot_ms
        if self._diff(now, silent_since) > self.config.hello_silence_ms:
            self._send("HEL", [FIRMWARE_VERSION, PROTOCOL_VERSION, self.config.gear])
            self.last_seq = None  # a new host, or the old one after a drop: its next seq opens the window
        seq = self._seq(fields)
        if seq is None:
            self._error(0, ERR_FIELDS, "%s needs a seq of digits below %d" % (tag, SEQ_MODULO))
            return
        if self.last_seq is None and tag == "SET" and self.started and self.last_host_ms is not None:
            # a motion command never opens the window: after a silence a replayed old SET would pass
            self._error(seq, ERR_SEQ, "SET cannot open the seq window: send HBT first")
            return
        if not self._seq_is_new(seq):
            self._error(seq, ERR_SEQ, "seq %d is not after %d" % (seq, self.last_seq))
            return
        self.last_seq = seq
        # only a well-formed, new sentence proves the host is there
        self.last_host_ms = now
        if self.heartbeat_hold:
            self.heartbeat_hold = False
        if tag == "HBT":
            return
        if tag == "SET":
            self._on_set(seq, fields)
        elif tag == "DST":
            self._on_dst(seq, fields)
        elif tag == "MOD":
            self._on_mod(seq, fields)
        elif tag == "HLD":
            self._hold()
            self.hold_requested = True
            self._send("ACK", [seq])
        elif tag == "CEN":
            self._on_cen(seq, fields)
        elif tag == "RST":
            self._on_rst(seq, fields)

    def _seq(self, fields):
        # decimal digits only: int() would also take "-5", "+7", " 7" and "1_0"
        if not fields:
            return None
        text = fields[0]
        if not 1 <= len(text) <= SEQ_MAX_DIGITS:
            return None
        for ch in text:
            if not "0" <= ch <= "9":
                return None
        value = int(text)
        return value if value < SEQ_MODULO else None

    def _seq_is_new(self, seq) -> bool:
        """seq comes after the last executed one (serial-number arithmetic modulo SEQ_MODULO)."""
        if self.last_seq is None:
            return True
        d = (seq - self.last_seq) % SEQ_MODULO
        return 0 < d < SEQ_MODULO // 2

    def _numbers(self, seq, fields, count):
        if len(fields) != count + 1:
            self._error(seq, ERR_FIELDS, "expected %d fields got %d" % (count + 1, len(fields)))
            return None
        values = []
        for text in fields[1:]:
            try:
                v = float(text)
            except ValueError:
                v = None
            if v is None or v != v or v in (float("inf"), float("-inf")):
                self._error(seq, ERR_FIELDS, "not a finite number: %s" % text)
                return None
            values.append(v)
        return values

    def _on_set(self, seq, fields) -> None:
        values = self._numbers(seq, fields, 2)
        if values is None:
            return
        c = self.config
        if self.fault:
            self._send("ACK", [seq])
            self._error(seq, ERR_FAULT, "%s: motors off until RST" % self.fault)
            return
        if self.battery_cut_off():
            self._send("ACK", [seq])
            self._error(seq, ERR_FAULT, "%s: %.2f V below the cut-off %.2f V" % (
                FAULT_BATTERY, self.volts, c.battery_cutoff_v))  # fmt: skip
            return
        az_req, el_req = values
        az = _clamp(az_req, c.az_min, c.az_max)
        el = _clamp(el_req, c.el_min, c.el_max)
        why = "range"
        if self.cone is not None:
            k = c.insertion_cone_deg
            az2 = _clamp(az, self.cone[0] - k, self.cone[0] + k)
            el2 = _clamp(el, self.cone[1] - k, self.cone[1] + k)
            if (az2, el2) != (az, el):
                why = "cone"
            az, el = az2, el2
        clamped = az != az_req or el != el_req
        self.clamped = clamped
        self._send("ACK", [seq])
        if clamped:
            self._error(
                seq,
                ERR_CLAMPED,
                "clamped to %s %s (%s)" % (nmea.format_float(az), nmea.format_float(el), why),
            )
        if not self.button_state:
            self._error(seq, ERR_NOT_ENABLED, "button released")
            return
        if not self.homed:
            self._error(seq, ERR_NOT_ENABLED, "not homed")
            return
        self.hold_requested = False
        for ax, value in ((self.axes[0], az), (self.axes[1], el)):
            ax.target = value
            ax.stopping = False

    def _on_dst(self, seq, fields) -> None:
        if len(fields) == 2 and fields[1] in ("", "-", "nan", "NaN"):
            self.distance_mm = None
            self._send("ACK", [seq])
            return
        values = self._numbers(seq, fields, 1)
        if values is None:
            return
        self.distance_mm = values[0]
        self._send("ACK", [seq])

    def _on_mod(self, seq, fields) -> None:
        if len(fields) != 2 or fields[1] not in MODES:
            self._error(seq, ERR_MODE, "mode must be %s" % " ".join(MODES))
            return
        mode = fields[1]
        if mode == "insertion" and self.mode != "insertion":
            # the needle may be in tissue from now on: stop where it is, and (unless a cone is still armed from
            # an earlier insertion) centre the cone on where the needle IS, not on where it was going
            self._hold()
            self.hold_requested = True
            if self.cone is None:
                az, el = self.measured_angles()
                self.cone = (_round2(az), _round2(el))
        if mode == "idle":
            self._hold()
        self.mode = mode
        self._send("ACK", [seq])

    def _on_cen(self, seq, fields) -> None:
        if len(fields) != 1:
            self._error(seq, ERR_FIELDS, "expected 1 field got %d" % len(fields))
            return
        if self.mode == "insertion":
            self._error(seq, ERR_MODE, "CEN only outside insertion mode (needle out of tissue)")
            return
        self.cone = None
        self._send("ACK", [seq])

    def _on_rst(self, seq, fields) -> None:
        if len(fields) != 1:
            self._error(seq, ERR_FIELDS, "expected 1 field got %d" % len(fields))
            return
        self._send("ACK", [seq])
        if not self.fault:
            return
        if self.fault in _ENCODER_FAULTS and self.has_home_sensors:
            self.homed = False  # the position can no longer be trusted
            self._home_axis, self._home_dir = 1, 0
        self.fault = ""
        self.fault_text = ""
        self._freeze_at_measured()
        self.hold_requested = True
        self._reset_detectors()

    # ----------------------------------------------------------------- loop
    def tick(self, now_ms) -> None:
        """Run one control cycle at time `now_ms` (HAL ticks, integer ms). Call at >= 200 Hz."""
        c = self.config
        hal = self.hal
        if not self.started:
            self.started = True
            self.boot_ms = now_ms
            self.last_tick_ms = now_ms
            self.now = now_ms
            self.next_status_ms = now_ms
            self.next_battery_ms = now_ms
            self.next_display_ms = now_ms
            self._fd_next = now_ms
            self.button_raw = bool(hal.button())
            self.button_changed_ms = now_ms
            self._reset_detectors()
            self._send("HEL", [FIRMWARE_VERSION, PROTOCOL_VERSION, c.gear])
        dt_ms = self._diff(now_ms, self.last_tick_ms)
        if dt_ms < 0:
            dt_ms = 0
        self.last_tick_ms = now_ms
        self.now = now_ms
        dt = dt_ms / 1000.0
        if dt > 0.05:
            dt = 0.05  # a stalled loop must not make the profile jump

        # button debounce: a new raw level must stay for debounce_ms before it counts
        raw = bool(hal.button())
        if raw != self.button_raw:
            self.button_raw = raw
            self.button_changed_ms = now_ms
        elif raw != self.button_state and self._diff(now_ms, self.button_changed_ms) >= c.debounce_ms:
            self.button_state = raw

        # the Bluetooth module says the connection dropped: do not wait for the heartbeat timeout
        bt = hal.link_connected()
        if bt is not None:
            if self.bt_connected and not bt and self.last_host_ms is not None:
                self.last_host_ms = hal.ticks_add(now_ms, -(c.heartbeat_timeout_ms + 1))
                self.last_seq = None
            self.bt_connected = bt

        # link supervision
        alive = self.link_alive()
        if not alive and self.last_host_ms is not None and not self.heartbeat_hold:
            self.heartbeat_hold = True
        self.paused = alive and self._diff(now_ms, self.last_host_ms) > c.pause_ms

        # the button also switches the motor supply: released = no power, whatever the duty says
        powered = self.button_state
        enabled = powered and alive and not self.fault
        if self.enabled and not enabled:
            self._hold()  # drop the target: a stale SET must never resume by itself
        self.enabled = enabled
        if enabled and not self.homed:
            self._home_step()
        limits = self._limits()
        off = self.fault or not powered
        for k in range(2):
            ax = self.axes[k]
            if off:
                continue
            if ax.stopping:
                ax.step(dt)
            elif enabled and (not self.hold_requested or not self.homed):
                vmax, amax = limits[k]
                ax.step(dt, 0.0 if self.paused else vmax, amax)
            else:
                ax.acc = 0.0

        # position loop per motor: reference + speed and acceleration feed-forward + damping, saturated duty
        refs, speeds = self.motor_references()
        accs = motors_from_angles(self.axes[0].acc, self.axes[1].acc, c.ratio_el, c.ratio_az, c.gear)
        k_speed = dt / (dt + c.speed_filter_ms / 1000.0) if dt > 0 else 0.0
        at_rest = self.axes[0].vel == 0.0 and self.axes[1].vel == 0.0
        for i in range(2):
            m = self._motor_deg(i)
            if self._m_prev[i] is not None and dt > 0:
                self.speed[i] += k_speed * ((m - self._m_prev[i]) / dt - self.speed[i])
            self._m_prev[i] = m
            if off:
                duty = 0.0
                self.integral[i] = 0.0
            else:
                err = refs[i] - m
                duty = c.kp * err + c.kd * (speeds[i] - self.speed[i]) + c.kff * speeds[i] + c.kaf * accs[i]
                # integrate only at rest (during a move the lag would wind it up), outside a small dead band, and
                # drop it once the needle is past the reference: against static friction an integral otherwise
                # builds up, breaks the motor loose and throws it past the target (stick-slip)
                if err * self.integral[i] < 0.0:
                    self.integral[i] = 0.0
                integral = _clamp(self.integral[i] + c.ki * err * dt, -c.ki_limit, c.ki_limit)
                if at_rest and abs(err) > c.ki_deadband_deg and -1.0 < duty + integral < 1.0:
                    self.integral[i] = integral
                duty = _clamp(duty + self.integral[i], -1.0, 1.0)
            self.duty[i] = duty
            hal.motor(i, duty)
        if off:
            # unpowered or faulted: the reference follows the needle, so nothing jumps when power returns
            self._freeze_at_measured()
            self._reset_detectors()
        else:
            self._check_faults(now_ms)

        # battery
        if self._diff(now_ms, self.next_battery_ms) >= 0:
            self.next_battery_ms = hal.ticks_add(now_ms, c.battery_period_ms)
            v = hal.battery_volts()
            if self.volts is None:
                self.volts = v
            else:
                self.volts += c.battery_filter * (v - self.volts)
            self.battery_pct = battery_percent(self.volts)
            self._check_battery(now_ms)

        # status at a fixed rate; after a stall skip missed slots instead of bursting
        if self._diff(now_ms, self.next_status_ms) >= 0:
            self.next_status_ms = hal.ticks_add(self.next_status_ms, c.status_period_ms)
            if self._diff(now_ms, self.next_status_ms) >= 0:
                self.next_status_ms = hal.ticks_add(now_ms, c.status_period_ms)
            self._send_status()

        if self._diff(now_ms, self.next_display_ms) >= 0:
            self.next_display_ms = hal.ticks_add(now_ms, c.display_period_ms)
            lines = self.display_text()
            if lines != self.display_lines:
                self.display_lines = lines
                hal.display(lines)

    def status_fields(self) -> list:
        """The fields of the next STA (wire.STA_FIELDS order)."""
        az, el = self.measured_angles()
        cone = self.cone
        return [
            self.status_seq,
            1 if self.button_state else 0,
            "%d" % int(self.battery_pct + 0.5),
            nmea.format_float(az),
            nmea.format_float(el),
            "%02X" % self.flags(),
            self.mode,
            self.fault or NONE_FIELD,
            nmea.format_float(cone[0]) if cone is not None else NONE_FIELD,
            nmea.format_float(cone[1]) if cone is not None else NONE_FIELD,
        ]

    def _send_status(self) -> None:
        self.status_seq = (self.status_seq + 1) % 1000000
        self._send("STA", self.status_fields())

    def display_text(self) -> tuple:
        """The three display lines: battery, link state (or the fault), distance to target."""
        pct = int(self.battery_pct + 0.5)
        bat = "BAT %3d%%%s" % (pct, " LOW" if self.battery_pct < self.config.low_battery_pct else "")
        if self.fault:
            link = "FAULT %s" % self.fault
        elif self.bt_connected is False:
            link = "BT --"
        elif self.link_alive():
            link = "PC OK %s" % self.mode[:3].upper()
            if not self.homed:
                link = "PC OK HOMING"
        elif self.last_host_ms is None:
            link = "PC --"
        else:
            link = "PC LOST HOLD"
        if self.distance_mm is None:
            dist = "DST ---"
        else:
            dist = "DST %5.1f mm" % self.distance_mm
        return (bat[:16], link[:16], dist[:16])
