"""Hardware abstraction: everything the firmware touches on the board goes through one HAL object.

The board port subclasses `HAL` with machine.PWM / machine.Pin / encoder counters / ADC / the display driver /
UART; device/sim.py subclasses it with simulated motors. MicroPython-compatible: no `__future__`, no typing.
"""


class HAL:
    """Base HAL: a do-nothing board (motors off, button released, full battery, no serial output).

    Subclasses override what their hardware has. Times are integer milliseconds from `ticks_ms` and are only
    compared through `ticks_diff`, so MicroPython's wrapping `time.ticks_ms` works unchanged.
    """

    n_motors = 2

    def ticks_ms(self) -> int:
        """Milliseconds from an arbitrary origin (may wrap; compare with `ticks_diff`)."""
        return 0

    def ticks_diff(self, a, b) -> int:
        """a - b in milliseconds (MicroPython: time.ticks_diff)."""
        return a - b

    def ticks_add(self, a, delta) -> int:
        """a + delta milliseconds (MicroPython: time.ticks_add)."""
        return a + delta

    def motor(self, index, duty) -> None:
        """Drive motor `index` (0 or 1) with `duty` in [-1, 1] (sign = direction, 0 = brake/off)."""

    def encoder(self, index) -> int:
        """Encoder count of motor `index` (signed, zero at power-up = az = el = 0)."""
        return 0

    def button(self) -> bool:
        """Raw (bouncing) state of the steering-enable button: True = pressed."""
        return False

    def battery_volts(self) -> float:
        """Battery terminal voltage, volts."""
        return 4.2

    def motor_current(self, index):
        """Current drawn by motor `index`, amperes, or None when the board cannot measure it."""
        return None

    def home_sensors(self):
        """(az_above, el_above): the home flags' levels (True = the angle is above its home edge), or None when
        the board has no home sensors (then the power-up position counts as az = el = 0)."""
        return None

    def link_connected(self):
        """The Bluetooth module's connection-state pin (True = a host is connected), or None if not wired."""
        return None

    def display(self, lines) -> None:
        """Show `lines` (tuple of str, <= 16 characters each) on the small display."""

    def write(self, data) -> None:
        """Send bytes to the host over the serial (Bluetooth SPP) link; must not block for long."""


class RecordingHAL(HAL):
    """A HAL for tests and examples: settable inputs, recorded outputs, ideal motors (position = command).

    Motors are modelled as perfect velocity sources: each `step(dt_s)` moves motor i by
    duty * max_speed_dps * dt_s degrees.
    """

    def __init__(self, counts_per_deg=4.0, max_speed_dps=600.0) -> None:
        self.now_ms = 0
        self.duty = [0.0, 0.0]
        self.position_deg = [0.0, 0.0]
        self.counts_per_deg = counts_per_deg
        self.max_speed_dps = max_speed_dps
        self.button_raw = False
        self.volts = 4.1
        self.lines = ()
        self.output = bytearray()

    def ticks_ms(self) -> int:
        return self.now_ms

    def motor(self, index, duty) -> None:
        self.duty[index] = duty

    def encoder(self, index) -> int:
        return int(self.position_deg[index] * self.counts_per_deg)

    def button(self) -> bool:
        return self.button_raw

    def battery_volts(self) -> float:
        return self.volts

    def display(self, lines) -> None:
        self.lines = tuple(lines)

    def write(self, data) -> None:
        self.output.extend(data)

    def step(self, dt_s) -> None:
        for i in range(2):
            self.position_deg[i] += self.duty[i] * self.max_speed_dps * dt_s

    def take_output(self) -> bytes:
        data = bytes(self.output)
        self.output = bytearray()
        return data
