# ruff: noqa: UP031  (firmware: %-formatting is the MicroPython-safe choice on small ports)
"""Board HAL of the reference build: Raspberry Pi Pico W (RP2040) + DRV8833 + two N20 gear motors with magnetic
quadrature encoders + SSD1306 OLED + HC-05 Bluetooth serial module (docs/hardware.md has the wiring and parts).

Same interface as the simulated board (device/firmware/hal.py): PWM motor drive, encoders counted by the PIO
(one state machine per motor, so no edge is lost whatever Python is doing), the enable button (it switches the
motor supply; the pin senses that supply), battery and motor-current ADCs, home flags, the HC-05's state pin,
the display, the UART, and `machine.WDT` in the main loop.

`main()` is what the board runs (device/firmware/main.py calls it): every way out of it - an exception, Ctrl-C
over USB, the end of a bounded run - passes through `finally`, which sets both duties to zero; a watchdog reset
restarts the chip with every pin an input, which the DRV8833 reads as "coast" (its inputs have pull-downs).

MicroPython-compatible: no `__future__`, no typing. On CPython this module imports only with a fake `machine`
(tests/device/mpy/fake_machine.py).
"""

import time

import machine

try:
    import rp2
except ImportError:  # a port without PIO: pin-interrupt encoders instead
    rp2 = None

from .. import wire
from ..controller import Config, Firmware
from ..hal import HAL

# GPIO numbers (docs/hardware.md, wiring table). The encoder B pin must be A + 1: the PIO reads both at once.
PINS = {
    "uart_tx": 0,  # -> HC-05 RXD
    "uart_rx": 1,  # <- HC-05 TXD
    "m1_in1": 2,  # DRV8833 AIN1
    "m1_in2": 3,  # DRV8833 AIN2
    "m2_in1": 4,  # DRV8833 BIN1
    "m2_in2": 5,  # DRV8833 BIN2
    "enc1_a": 6,
    "enc1_b": 7,
    "enc2_a": 8,
    "enc2_b": 9,
    "button": 10,  # the switched motor supply through a 100k/100k divider: high = button held
    "home_az": 11,  # slotted optical switch on the output gear's flag: high = azimuth above its home edge
    "home_el": 12,  # slotted optical switch on the carrier's flag: high = elevation above its home edge
    "bt_state": 13,  # HC-05 STATE: high while a host is connected
    "i2c_sda": 14,  # SSD1306
    "i2c_scl": 15,
    "vbat_adc": 26,  # battery through a 100k/100k divider
    "isense1_adc": 27,  # DRV8833 AISEN: 0.2 ohm sense resistor to ground
    "isense2_adc": 28,  # DRV8833 BISEN
}

PWM_HZ = 20000  # above hearing
ADC_VREF = 3.3
VBAT_DIVIDER = 2.0  # 100k / 100k
SENSE_OHM = 0.2
UART_BAUD = 115200
RX_CHUNK = 64  # bytes handled per loop iteration at most: a burst never starves the control loop
WDT_MS = 500  # the loop runs at ~1 kHz; a hang this long resets the chip (motors coast)
OLED_ADDR = 0x3C

# The reference build's mechanics (docs/hardware.md): N20 100:1 with a 7-pulse magnetic encoder = 2800 counts per
# output turn, a 1:1 spur pair onto each side gear, 20/20 bevel gears.
# The motors run at ~1000 deg/s no-load on a 1S cell; the profile asks for at most 120 deg/s at the motor
# (60 deg/s per needle axis with these 1:1 ratios).
BOARD_CONFIG = {
    "counts_per_deg": 2800.0 / 360.0,
    "ratio_el": 1.0,
    "ratio_az": 1.0,
    "max_speed_dps": 120.0,
    "max_accel_dps2": 1000.0,
    "stop_accel_dps2": 4000.0,
    "kff": 1.0 / 1000.0,
    "kaf": 0.015 / 1000.0,
}


# ----------------------------------------------------------------------------------------------- encoders
if rp2 is not None:

    @rp2.asm_pio(in_shiftdir=rp2.PIO.SHIFT_LEFT, out_shiftdir=rp2.PIO.SHIFT_RIGHT)
    def _quadrature():
        # x4 quadrature decoder (after the Raspberry Pi pico-examples' quadrature_encoder.pio). The first 16
        # instructions are a jump table indexed by (previous AB << 2 | current AB); `mov(pc, isr)` jumps into it,
        # so the program must sit at offset 0: it is padded to the full 32 instructions, which leaves no other
        # place for it. Y is the count, pushed (non-blocking) after every sample.
        jmp("update")  # 0000  # noqa: F821 - names of MicroPython's PIO assembler
        jmp("decrement")  # 0001  # noqa: F821
        jmp("increment")  # 0010  # noqa: F821
        jmp("update")  # 0011  # noqa: F821
        jmp("increment")  # 0100  # noqa: F821
        jmp("update")  # 0101  # noqa: F821
        jmp("update")  # 0110  # noqa: F821
        jmp("decrement")  # 0111  # noqa: F821
        jmp("decrement")  # 1000  # noqa: F821
        jmp("update")  # 1001  # noqa: F821
        jmp("update")  # 1010  # noqa: F821
        jmp("increment")  # 1011  # noqa: F821
        jmp("update")  # 1100  # noqa: F821
        jmp("increment")  # 1101  # noqa: F821
        label("decrement")  # 1110  # noqa: F821
        jmp(y_dec, "update")  # noqa: F821
        wrap_target()  # noqa: F821
        label("update")  # 1111  # noqa: F821
        mov(isr, y)  # noqa: F821
        push(noblock)  # noqa: F821
        out(isr, 2)  # noqa: F821 - the current AB (low bits of the last index) back into ISR
        in_(pins, 2)  # noqa: F821 - shift in the new AB: ISR = previous AB << 2 | new AB
        mov(osr, isr)  # noqa: F821
        mov(pc, isr)  # noqa: F821
        label("increment")  # noqa: F821
        mov(y, invert(y))  # noqa: F821 - PIO only decrements: y + 1 = ~(~y - 1)
        jmp(y_dec, "increment_cont")  # noqa: F821
        label("increment_cont")  # noqa: F821
        mov(y, invert(y))  # noqa: F821
        wrap()  # noqa: F821
        for _ in range(8):  # pad to 32 instructions: the only free offset is then 0
            nop()  # noqa: F821


class PioQuadrature:
    """A motor encoder counted by one PIO state machine (the count is the SM's Y register)."""

    def __init__(self, sm_id, pin_a) -> None:
        a = machine.Pin(pin_a, machine.Pin.IN, machine.Pin.PULL_UP)
        machine.Pin(pin_a + 1, machine.Pin.IN, machine.Pin.PULL_UP)
        self.sm = rp2.StateMachine(sm_id, _quadrature, freq=10_000_000, in_base=a)
        self.sm.exec("set(y, 0)")
        self.sm.active(1)

    def count(self) -> int:
        # drain the FIFO: the last value is the newest (the SM pushes without blocking and drops when full)
        n = self.sm.rx_fifo() + 1
        value = 0
        for _ in range(n):
            value = self.sm.get()
        return value - (1 << 32) if value & (1 << 31) else value


class IrqQuadrature:
    """A motor encoder counted by pin interrupts (ports without PIO; fine for slow encoders only)."""

    _STEP = (0, -1, 1, 0, 1, 0, 0, -1, -1, 0, 0, 1, 0, 1, -1, 0)  # the same table as the PIO program

    def __init__(self, pin_a, pin_b) -> None:
        self.a = machine.Pin(pin_a, machine.Pin.IN, machine.Pin.PULL_UP)
        self.b = machine.Pin(pin_b, machine.Pin.IN, machine.Pin.PULL_UP)
        self.state = self.b.value() << 1 | self.a.value()
        self.value = 0
        trigger = machine.Pin.IRQ_RISING | machine.Pin.IRQ_FALLING
        self.a.irq(self._edge, trigger)
        self.b.irq(self._edge, trigger)

    def _edge(self, _pin) -> None:
        new = self.b.value() << 1 | self.a.value()
        self.value += self._STEP[(self.state << 2) | new]
        self.state = new

    def count(self) -> int:
        return self.value


# ----------------------------------------------------------------------------------------------- display
class Ssd1306:
    """Minimal SSD1306 128x64 I2C driver on framebuf (no external library to install on the board)."""

    _INIT = (0xAE, 0x20, 0x00, 0x40, 0xA1, 0xA8, 63, 0xC8, 0xD3, 0x00, 0xDA, 0x12, 0xD5, 0x80, 0xD9, 0xF1,
             0xDB, 0x30, 0x81, 0xFF, 0xA4, 0xA6, 0x8D, 0x14, 0xAF)  # fmt: skip

    def __init__(self, i2c, addr=OLED_ADDR) -> None:
        import framebuf

        self.i2c = i2c
        self.addr = addr
        self.buffer = bytearray(128 * 64 // 8)
        self.fb = framebuf.FrameBuffer(self.buffer, 128, 64, framebuf.MONO_VLSB)
        for cmd in self._INIT:
            self._cmd(cmd)

    def _cmd(self, cmd) -> None:
        self.i2c.writeto(self.addr, bytes((0x80, cmd)))

    def show_lines(self, lines) -> None:
        """Three text lines at rows 0, 24 and 48 (8x8 font, 16 characters)."""
        self.fb.fill(0)
        for k, text in enumerate(lines):
            self.fb.text(text, 0, 24 * k, 1)
        for cmd in (0x21, 0, 127, 0x22, 0, 7):  # whole screen
            self._cmd(cmd)
        self.i2c.writeto(self.addr, b"\x40" + self.buffer)


# ----------------------------------------------------------------------------------------------- the HAL
class PicoWHAL(HAL):
    """The reference board. Build it once at start-up; `stop_motors()` is safe to call from anywhere.

    Args:
        pins: overrides of PINS (GPIO numbers by name).
        home_sensors: the build has the two home flags (the reference build does); without them the
            power-up position counts as az = el = 0 and a reset shifts the range, so only for bench setups.
    """

    def __init__(self, pins=None, home_sensors=True) -> None:
        p = dict(PINS)
        if pins:
            p.update(pins)
        self.pins = p
        Pin = machine.Pin
        # motors first, and off: nothing may twitch while the rest starts
        self._pwm = []
        for name in ("m1_in1", "m1_in2", "m2_in1", "m2_in2"):
            pwm = machine.PWM(Pin(p[name], Pin.OUT))
            pwm.freq(PWM_HZ)
            pwm.duty_u16(0)
            self._pwm.append(pwm)
        if rp2 is not None:
            self._enc = [PioQuadrature(0, p["enc1_a"]), PioQuadrature(1, p["enc2_a"])]
        else:
            self._enc = [IrqQuadrature(p["enc1_a"], p["enc1_b"]), IrqQuadrature(p["enc2_a"], p["enc2_b"])]
        self._button = Pin(p["button"], Pin.IN, Pin.PULL_DOWN)
        self._home = (Pin(p["home_az"], Pin.IN), Pin(p["home_el"], Pin.IN)) if home_sensors else None
        self._bt = Pin(p["bt_state"], Pin.IN, Pin.PULL_DOWN)
        self._vbat = machine.ADC(p["vbat_adc"])
        self._isense = (machine.ADC(p["isense1_adc"]), machine.ADC(p["isense2_adc"]))
        self.uart = machine.UART(
            0, baudrate=UART_BAUD, tx=Pin(p["uart_tx"]), rx=Pin(p["uart_rx"]), rxbuf=1024, txbuf=1024
        )
        self.display_ok = True
        self.lines = ()
        try:
            self._oled = Ssd1306(machine.I2C(1, sda=Pin(p["i2c_sda"]), scl=Pin(p["i2c_scl"]), freq=400_000))
        except OSError:  # no display answers: run without one (the PC shows everything too)
            self._oled = None
            self.display_ok = False

    # time (the wrapping MicroPython clock)
    def ticks_ms(self) -> int:
        return time.ticks_ms()

    def ticks_diff(self, a, b) -> int:
        return time.ticks_diff(a, b)

    def ticks_add(self, a, delta) -> int:
        return time.ticks_add(a, delta)

    # motors: DRV8833 fast decay, PWM on the input of the direction's side, the other low
    def motor(self, index, duty) -> None:
        a = self._pwm[2 * index]
        b = self._pwm[2 * index + 1]
        level = int(abs(duty) * 65535.0 + 0.5)
        if level > 65535:
            level = 65535
        if duty > 0:
            b.duty_u16(0)
            a.duty_u16(level)
        elif duty < 0:
            a.duty_u16(0)
            b.duty_u16(level)
        else:
            a.duty_u16(0)
            b.duty_u16(0)

    def stop_motors(self) -> None:
        for pwm in self._pwm:
            pwm.duty_u16(0)

    def encoder(self, index) -> int:
        return self._enc[index].count()

    def motor_current(self, index):
        return self._isense[index].read_u16() * ADC_VREF / 65535.0 / SENSE_OHM

    def button(self) -> bool:
        return bool(self._button.value())

    def battery_volts(self) -> float:
        return self._vbat.read_u16() * ADC_VREF / 65535.0 * VBAT_DIVIDER

    def home_sensors(self):
        if self._home is None:
            return None
        return (bool(self._home[0].value()), bool(self._home[1].value()))

    def link_connected(self):
        return bool(self._bt.value())

    def display(self, lines) -> None:
        self.lines = tuple(lines)
        if self._oled is not None:
            try:
                self._oled.show_lines(lines)
            except OSError:  # a loose display must not stop the control loop
                self.display_ok = False

    def write(self, data) -> None:
        self.uart.write(data)


def read_input(hal, fw) -> int:
    """Hand at most RX_CHUNK waiting UART bytes to the firmware; returns how many."""
    n = hal.uart.any()
    if not n:
        return 0
    data = hal.uart.read(n if n < RX_CHUNK else RX_CHUNK)
    if not data:
        return 0
    fw.feed(data)
    return len(data)


def loop_once(hal, fw) -> None:
    """One iteration of the main loop: bounded UART input, one control tick."""
    read_input(hal, fw)
    fw.tick(hal.ticks_ms())


def _all_motor_pins_low() -> None:
    for name in ("m1_in1", "m1_in2", "m2_in1", "m2_in2"):
        machine.Pin(PINS[name], machine.Pin.OUT, value=0)


def main(max_loops=None, config=None, hal=None, watchdog=True) -> None:
    """Run the firmware on this board; returns only after `max_loops` iterations (tests), otherwise never.

    Every exit path - return, exception, KeyboardInterrupt - sets both duties to zero.
    """
    try:
        if hal is None:
            hal = PicoWHAL()
        cfg = dict(BOARD_CONFIG)
        if config:
            cfg.update(config)
        fw = Firmware(hal, Config(**cfg))
        wdt = machine.WDT(timeout=WDT_MS) if watchdog else None
        n = 0
        while max_loops is None or n < max_loops:
            loop_once(hal, fw)
            if wdt is not None:
                wdt.feed()
            n += 1
    finally:
        if hal is not None:
            hal.stop_motors()
        else:
            _all_motor_pins_low()


__all__ = ["PINS", "BOARD_CONFIG", "PicoWHAL", "PioQuadrature", "IrqQuadrature", "Ssd1306", "read_input",
           "loop_once", "main", "wire"]  # fmt: skip
