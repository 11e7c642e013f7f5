# ruff: noqa: UP031  (firmware: %-formatting is the MicroPython-safe choice on small ports)
"""The needle-guide firmware: protocol handling, motor position control, button, battery, display, safety.

Main loop on the board (see docs/protocol.md):

    fw = Firmware(hal, Config())
    while True:
        data = uart.read()
        if data:
            fw.feed(data)
        fw.tick(hal.ticks_ms())

Safety rules enforced here, whatever the host sends:
- the motors move only while the (debounced) button is held AND a host sentence arrived in the last
  `heartbeat_timeout_ms` (500 ms); otherwise the device holds its position and, when the link timed out,
  sets STA flag 2. After any hold the old target is dropped: motion resumes only on a new SET.
- SET angles outside az [-90, 90], el [-40, 45] degrees (or outside the insertion cone in insertion mode) are
  clamped, flagged (STA flag 1) and reported with ERR code 2; never executed as sent.

MicroPython-compatible: no `__future__`, no dataclasses, no typing, `%` formatting.
"""

from . import nmea
from .kinematics import angles_from_motors, motors_from_angles

FIRMWARE_VERSION = "0.1.0"

# STA flag bits
FLAG_CLAMPED = 1
FLAG_HEARTBEAT_HOLD = 2
FLAG_MOVING = 4
FLAG_LOW_BATTERY = 8
FLAG_BUTTON = 16

# ERR codes
ERR_FIELDS = 1  # wrong number of fields or a field that is not a finite number
ERR_CLAMPED = 2  # SET out of range (or outside the insertion cone): clamped, executed clamped
ERR_NOT_ENABLED = 3  # SET while the button is released or the link was down: acknowledged, not executed
ERR_MODE = 4  # MOD with an unknown mode name
ERR_FRAMING = 5  # a dropped sentence (bad checksum, malformed, overlong, unknown tag, partial); seq = 0

MODES = ("idle", "positioning", "insertion")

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


class Config:
    """Firmware parameters (all keyword arguments; unknown names raise ValueError).

    Units: degrees, milliseconds, degrees/s at the motor shafts, volts.
    """

    _DEFAULTS = (
        ("ratio_el", 2.0),  # motor deg per deg elevation
        ("ratio_az", 3.0),  # motor deg per deg azimuth
        ("counts_per_deg", 10.0),  # encoder counts per motor degree (3600 counts/rev)
        ("max_speed_dps", 360.0),  # motor speed limit of the trapezoidal profile
        ("max_accel_dps2", 3000.0),  # motor acceleration limit
        ("stop_accel_dps2", 12000.0),  # deceleration of a safety stop (hold): short, but no jerk
        ("kp", 0.05),  # duty per motor degree of following error
        ("kff", 1.0 / 600.0),  # duty per motor deg/s of profile speed (1 / no-load speed)
        ("moving_tolerance_deg", 1.0),  # motor deg: following error above this counts as moving
        ("az_min", -90.0),
        ("az_max", 90.0),
        ("el_min", -40.0),
        ("el_max", 45.0),
        ("insertion_cone_deg", 5.0),  # +- per axis around the angles at the start of insertion
        ("heartbeat_timeout_ms", 500),
        ("hello_silence_ms", 1000),
        ("status_period_ms", 40),  # STA at 25 Hz
        ("debounce_ms", 30),
        ("battery_period_ms", 100),
        ("battery_filter", 0.2),  # EMA weight of a new voltage sample
        ("low_battery_pct", 15.0),
        ("display_period_ms", 200),
        ("error_report_period_ms", 200),  # at most one framing ERR per period
    )

    def __init__(self, **kwargs) -> None:
        for name, value in self._DEFAULTS:
            setattr(self, name, value)
        names = [n for n, _ in self._DEFAULTS]
        for name in kwargs:
            if name not in names:
                raise ValueError("Config: unknown parameter %r" % (name,))
            setattr(self, name, kwargs[name])
        for name in ("ratio_el", "ratio_az"):
            if getattr(self, name) == 0:
                raise ValueError("Config.%s: expected a non-zero gear ratio, got 0" % name)
        for name in (
            "counts_per_deg",
            "max_speed_dps",
            "max_accel_dps2",
            "status_period_ms",
            "heartbeat_timeout_ms",
        ):
            if not getattr(self, name) > 0:
                raise ValueError("Config.%s: expected > 0, got %r" % (name, getattr(self, name)))
        if not (self.az_min < self.az_max and self.el_min < self.el_max):
            raise ValueError("Config: expected az_min < az_max and el_min < el_max")


class Axis:
    """Trapezoidal motion profile for one motor: reference position/speed chasing a target.

    Speeds and accelerations are limited to `vmax` and `amax`; the reference decelerates so that it stops on
    the target (v = sqrt(2 a d) near the end).
    """

    def __init__(self, vmax, amax, stop_accel=None) -> None:
        self.vmax = vmax
        self.amax = amax
        self.stop_accel = stop_accel if stop_accel else 4.0 * amax
        self.pos = 0.0
        self.vel = 0.0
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

    def step(self, dt) -> None:
        """Advance the reference by `dt` seconds."""
        d = self.target - self.pos
        if d == 0.0 and self.vel == 0.0:
            return
        a = self.stop_accel if self.stopping else self.amax
        dist = abs(d)
        # fastest speed v such that after this step (d - v dt left) braking by a*dt per step still stops
        # on the target: v^2 + 3 a dt v - 2 a d = 0 (the discrete-time form of sqrt(2 a d)); with it the
        # profile never needs more than `a`, even on short triangular moves
        adt = a * dt
        v_stop = 0.5 * ((9.0 * adt * adt + 8.0 * a * dist) ** 0.5 - 3.0 * adt)
        v_des = v_stop if v_stop < self.vmax else self.vmax
        if d < 0:
            v_des = -v_des
        dv = a * dt
        if self.vel < v_des - dv:
            self.vel += dv
        elif self.vel > v_des + dv:
            self.vel -= dv
        else:
            self.vel = v_des
        step = self.vel * dt
        if (d > 0 and step >= d) or (d < 0 and step <= d) or dist <= adt * dt:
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
        self.parser = nmea.Parser(nmea.HOST_TAGS)
        # Profiles run per NEEDLE axis (az, el), not per motor: each angle then moves monotonically between
        # in-range targets (a re-targeted profile never passes its previous stopping point), so the reference
        # never leaves the range box even mid-move, which independent motor profiles cannot promise (the
        # differential mixes both motors into each angle). Each axis gets half of every motor limit, so a
        # motor (m = ratio_el * el +- ratio_az * az) never exceeds its speed or acceleration limit.
        ra = abs(c.ratio_az)
        re = abs(c.ratio_el)
        self.axes = [
            Axis(c.max_speed_dps / (2 * ra), c.max_accel_dps2 / (2 * ra), c.stop_accel_dps2 / (2 * ra)),
            Axis(c.max_speed_dps / (2 * re), c.max_accel_dps2 / (2 * re), c.stop_accel_dps2 / (2 * re)),
        ]
        self.mode = "idle"
        self.distance_mm = None
        self.cone_center = (0.0, 0.0)
        self.clamped = False
        self.heartbeat_hold = False
        self.hold_requested = False
        self.started = False
        self.now = 0
        self.boot_ms = 0
        self.last_host_ms = None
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
        self._send("ERR", [seq, code, text])

    def _motor_deg(self, index) -> float:
        return self.hal.encoder(index) / self.config.counts_per_deg

    def measured_angles(self) -> tuple:
        """(az, el) degrees from the encoders."""
        c = self.config
        return angles_from_motors(self._motor_deg(0), self._motor_deg(1), c.ratio_el, c.ratio_az)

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
            motors_from_angles(az.pos, el.pos, c.ratio_el, c.ratio_az),
            motors_from_angles(az.vel, el.vel, c.ratio_el, c.ratio_az),
        )

    def link_alive(self) -> bool:
        """A host sentence arrived within the heartbeat timeout."""
        if self.last_host_ms is None:
            return False
        return self._diff(self.now, self.last_host_ms) <= self.config.heartbeat_timeout_ms

    def flags(self) -> int:
        """STA flags bit field (see FLAG_*)."""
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
        return f

    def moving(self) -> bool:
        """The profile is active or a motor is more than moving_tolerance_deg from its reference."""
        if self.axes[0].active() or self.axes[1].active():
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
            self._send("HEL", [FIRMWARE_VERSION, nmea.PROTOCOL_VERSION])
        self.last_host_ms = now
        if self.heartbeat_hold:
            self.heartbeat_hold = False
        seq = self._seq(fields)
        if seq is None:
            self._error(0, ERR_FIELDS, "%s needs an integer seq" % tag)
            return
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

    def _seq(self, fields):
        if not fields:
            return None
        try:
            return int(fields[0])
        except ValueError:
            return None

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
        az_req, el_req = values
        c = self.config
        az = _clamp(az_req, c.az_min, c.az_max)
        el = _clamp(el_req, c.el_min, c.el_max)
        why = "range"
        if self.mode == "insertion":
            k = c.insertion_cone_deg
            az2 = _clamp(az, self.cone_center[0] - k, self.cone_center[0] + k)
            el2 = _clamp(el, self.cone_center[1] - k, self.cone_center[1] + k)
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
            self._error(seq, ERR_MODE, "mode must be idle positioning or insertion")
            return
        mode = fields[1]
        if mode == "insertion" and self.mode != "insertion":
            self.cone_center = self.target_angles()
        if mode == "idle":
            self._hold()
        self.mode = mode
        self._send("ACK", [seq])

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
            self.button_raw = bool(hal.button())
            self.button_changed_ms = now_ms
            self._send("HEL", [FIRMWARE_VERSION, nmea.PROTOCOL_VERSION])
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

        # link supervision
        alive = self.link_alive()
        if not alive and self.last_host_ms is not None and not self.heartbeat_hold:
            self.heartbeat_hold = True

        enabled = self.button_state and alive
        if self.enabled and not enabled:
            self._hold()  # drop the target: a stale SET must never resume by itself
        self.enabled = enabled
        for ax in self.axes:
            if ax.stopping or (enabled and not self.hold_requested):
                ax.step(dt)

        # position loop per motor: profile reference + speed feed-forward, saturated duty
        refs, speeds = self.motor_references()
        for i in range(2):
            err = refs[i] - self._motor_deg(i)
            duty = c.kp * err + c.kff * speeds[i]
            hal.motor(i, _clamp(duty, -1.0, 1.0))

        # battery
        if self._diff(now_ms, self.next_battery_ms) >= 0:
            self.next_battery_ms = hal.ticks_add(now_ms, c.battery_period_ms)
            v = hal.battery_volts()
            if self.volts is None:
                self.volts = v
            else:
                self.volts += c.battery_filter * (v - self.volts)
            self.battery_pct = battery_percent(self.volts)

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

    def _send_status(self) -> None:
        az, el = self.measured_angles()
        self.status_seq = (self.status_seq + 1) % 1000000
        self._send(
            "STA",
            [
                self.status_seq,
                1 if self.button_state else 0,
                "%d" % int(self.battery_pct + 0.5),
                nmea.format_float(az),
                nmea.format_float(el),
                "%02X" % self.flags(),
            ],
        )

    def display_text(self) -> tuple:
        """The three display lines: battery, PC link state, distance to target."""
        pct = int(self.battery_pct + 0.5)
        bat = "BAT %3d%%%s" % (pct, " LOW" if self.battery_pct < self.config.low_battery_pct else "")
        if self.link_alive():
            link = "PC OK %s" % self.mode[:3].upper()
        elif self.last_host_ms is None:
            link = "PC --"
        else:
            link = "PC LOST HOLD"
        if self.distance_mm is None:
            dist = "DST ---"
        else:
            dist = "DST %5.1f mm" % self.distance_mm
        return (bat[:16], link[:16], dist[:16])
