# ruff: noqa: UP031
"""A fake `machine`, `rp2` and `time` for the Pico W board HAL, under real MicroPython and under CPython.

`install()` puts the three modules into sys.modules (before device.firmware.boards.pico_w is imported) and
`new_world(...)` starts a fresh outside world; every fake object reads the current world at call time:

- two DC gear motors (first-order speed lag, static friction, back-EMF current), driven by the DRV8833 inputs'
  PWM duties, powered only while the enable button is held (the button switches the motor supply);
- quadrature encoders: each count step is one real edge on the A/B pins (Gray code), seen by pin interrupts
  AND by the PIO: `rp2.asm_pio` assembles the HAL's program and a small PIO interpreter runs it on every edge,
  so the jump table, the FIFO draining and the 32-bit wrap are tested, not assumed;
- the ADCs (12-bit, as on the RP2040: battery divider, DRV8833 sense resistors), home-flag pins, the HC-05's
  state pin, a UART with bounded receive buffer, an I2C SSD1306 that keeps the last frame, and a WDT that
  records a reset when it is not fed in time.

No floats in the MCU's own arithmetic are changed here (MicroPython's WebAssembly port has double floats);
tests/device/test_board.py runs the same rig under CPython with single-precision emulation.
"""

import sys

_PERIOD = 1 << 30
_HALF = _PERIOD // 2
GRAY = (0, 2, 3, 1)  # B<<1|A for count % 4 = 0, 1, 2, 3 (the order the decoder counts up)

WORLD = None


class FakeMotor:
    def __init__(self, no_load_dps, tau_s, friction_duty, stall_amps):
        self.no_load = no_load_dps
        self.tau = tau_s
        self.friction = friction_duty
        self.stall_amps = stall_amps
        self.speed = 0.0
        self.angle = 0.0  # output shaft, degrees from power-up
        self.duty = 0.0
        self.stalled = False
        self.weak = 1.0

    def step(self, dt):
        if self.stalled:
            self.speed = 0.0
            return
        d = self.duty if abs(self.duty) >= self.friction else 0.0
        target = d * self.no_load * self.weak
        k = 1.0 - 2.718281828459045 ** (-dt / self.tau)
        v0 = self.speed
        self.speed = v0 + (target - v0) * k
        self.angle += 0.5 * (v0 + self.speed) * dt

    def current(self):
        return abs(self.duty - self.speed / self.no_load) * self.stall_amps + (0.02 if self.duty else 0.0)


class World:
    """The board's outside world. Pins are GPIO numbers (device/firmware/boards/pico_w.PINS)."""

    def __init__(self, pins, counts_per_deg, start_motor_deg=(0.0, 0.0), motor=(700.0, 0.015, 0.03, 1.0)):
        self.pins = pins
        self.cpd = counts_per_deg
        self.ticks = 0
        self.us = 0
        self.motors = [FakeMotor(*motor), FakeMotor(*motor)]
        self.start_motor_deg = start_motor_deg
        self.levels = {}  # gpio -> 0/1 (inputs the world drives)
        self.irqs = {}  # gpio -> handler
        self.machines = []  # fake PIO state machines
        self.pwm = {}  # gpio -> duty_u16
        self.button = False
        self.vbat = 4.1
        self.bt = True
        self.home_flags = None  # None or (az_fn, el_fn): callables of nothing returning 0/1
        self.display_present = True
        self.frame = None  # the last SSD1306 frame (1024 bytes)
        self.oled_commands = []
        self.uart_rx = bytearray()
        self.uart_tx = bytearray()
        self.rx_capacity = 1024
        self.rx_dropped = 0
        self.wdt_timeout = None
        self.wdt_fed = 0
        self.wdt_resets = 0
        # encoders: the count each pin pair currently shows, and the faults
        self.enc_count = [0, 0]
        self.enc_offset = [0, 0]
        self.enc_stuck = [False, False]
        self.enc_reversed = [False, False]
        for i in range(2):
            self._set_enc_levels(i, 0)
        self.levels[pins["button"]] = 0
        self.levels[pins["bt_state"]] = 1
        self.levels[pins["home_az"]] = 0
        self.levels[pins["home_el"]] = 0

    # -- pins
    def _enc_pins(self, i):
        a = self.pins["enc1_a"] if i == 0 else self.pins["enc2_a"]
        return a, a + 1

    def _set_enc_levels(self, i, count):
        g = GRAY[count % 4]
        if self.enc_reversed[i]:  # A and B swapped: the same motion counts the other way
            g = ((g & 1) << 1) | (g >> 1)
        a, b = self._enc_pins(i)
        changed = []
        for pin, level in ((a, g & 1), (b, g >> 1)):
            if self.levels.get(pin) != level:
                self.levels[pin] = level
                changed.append(pin)
        for pin in changed:
            handler = self.irqs.get(pin)
            if handler is not None:
                handler(pin)
        if changed:
            for sm in self.machines:
                if sm.in_base == a:  # the state machine reading these two pins
                    sm.on_edge()

    def _update_encoder(self, i):
        if self.enc_stuck[i]:
            return
        target = int((self.motors[i].angle * self.cpd) // 1) + self.enc_offset[i]
        c = self.enc_count[i]
        while c != target:  # one edge at a time, as the wires carry them
            c += 1 if target > c else -1
            self._set_enc_levels(i, c)
        self.enc_count[i] = c

    def duty(self, i):
        a, b = ("m1_in1", "m1_in2") if i == 0 else ("m2_in1", "m2_in2")
        return (self.pwm.get(self.pins[a], 0) - self.pwm.get(self.pins[b], 0)) / 65535.0

    def step(self, dt_s):
        """Advance the physics by dt_s (the clock is set by the caller)."""
        for i in range(2):
            m = self.motors[i]
            m.duty = self.duty(i) if self.button else 0.0  # the button switches the motor supply
            m.step(dt_s)
            self._update_encoder(i)
        self.levels[self.pins["button"]] = 1 if self.button else 0
        self.levels[self.pins["bt_state"]] = 1 if self.bt else 0
        if self.home_flags is not None:
            self.levels[self.pins["home_az"]] = self.home_flags[0]()
            self.levels[self.pins["home_el"]] = self.home_flags[1]()
        if self.wdt_timeout is not None and ticks_diff(self.ticks, self.wdt_fed) > self.wdt_timeout:
            self.wdt_resets += 1
            self.wdt_fed = self.ticks

    def adc(self, gpio):
        p = self.pins
        if gpio == p["vbat_adc"]:
            volts = self.vbat / 2.0
        elif gpio == p["isense1_adc"]:
            volts = self.motors[0].current() * 0.2 if self.button else 0.0
        elif gpio == p["isense2_adc"]:
            volts = self.motors[1].current() * 0.2 if self.button else 0.0
        else:
            volts = 0.0
        raw = int(volts / 3.3 * 4095 + 0.5)
        raw = 0 if raw < 0 else (4095 if raw > 4095 else raw)
        return (raw << 4) | (raw >> 8)  # the RP2040's 12-bit reading scaled to 16 bits

    # -- the host's end of the UART
    def host_write(self, data):
        for b in data:
            if len(self.uart_rx) < self.rx_capacity:
                self.uart_rx.append(b)
            else:
                self.rx_dropped += 1

    def host_read(self):
        data = bytes(self.uart_tx)
        self.uart_tx = bytearray()
        return data


def ticks_diff(a, b):
    return ((a - b + _HALF) % _PERIOD) - _HALF


# ------------------------------------------------------------------------------------------- machine
class _Pin:
    IN = 0
    OUT = 1
    PULL_UP = 1
    PULL_DOWN = 2
    IRQ_RISING = 4
    IRQ_FALLING = 8

    def __init__(self, gpio, mode=None, pull=None, value=None):
        self.id = gpio
        self.mode = mode
        if mode == _Pin.OUT and value is not None:
            WORLD.levels[gpio] = value

    def value(self, v=None):
        if v is None:
            return WORLD.levels.get(self.id, 0)
        WORLD.levels[self.id] = 1 if v else 0
        return None

    def irq(self, handler=None, trigger=None):
        WORLD.irqs[self.id] = handler


class _PWM:
    def __init__(self, pin, freq=None, duty_u16=None):
        self.pin = pin
        WORLD.pwm[pin.id] = 0

    def freq(self, f=None):
        return 20000

    def duty_u16(self, v=None):
        if v is None:
            return WORLD.pwm.get(self.pin.id, 0)
        if not 0 <= v <= 65535:
            raise ValueError("duty_u16 out of range: %r" % (v,))
        WORLD.pwm[self.pin.id] = v


class _ADC:
    def __init__(self, gpio):
        self.gpio = gpio if isinstance(gpio, int) else gpio.id

    def read_u16(self):
        return WORLD.adc(self.gpio)


class _UART:
    def __init__(self, uart_id, baudrate=9600, tx=None, rx=None, rxbuf=256, txbuf=256):
        WORLD.rx_capacity = rxbuf

    def any(self):
        return len(WORLD.uart_rx)

    def read(self, n=None):
        buf = WORLD.uart_rx
        if not buf:
            return None
        n = len(buf) if n is None else n
        data = bytes(buf[:n])
        WORLD.uart_rx = buf[n:]
        return data

    def write(self, data):
        WORLD.uart_tx.extend(data)
        return len(data)


class _I2C:
    def __init__(self, i2c_id, sda=None, scl=None, freq=400000):
        pass

    def writeto(self, addr, data):
        if not WORLD.display_present or addr != 0x3C:
            raise OSError(19)  # ENODEV: nobody acknowledges
        if data[0] == 0x40:
            WORLD.frame = bytes(data[1:])
        else:
            WORLD.oled_commands.append(data[1])
        return len(data)


class _WDT:
    def __init__(self, id=0, timeout=5000):  # noqa: A002 - MicroPython's signature
        WORLD.wdt_timeout = timeout
        WORLD.wdt_fed = WORLD.ticks

    def feed(self):
        WORLD.wdt_fed = WORLD.ticks


class _Module:
    pass


machine = _Module()
machine.Pin = _Pin
machine.PWM = _PWM
machine.ADC = _ADC
machine.UART = _UART
machine.I2C = _I2C
machine.WDT = _WDT
machine.freq = lambda *a: 125000000


# ------------------------------------------------------------------------------------------- time
def _ticks_ms():
    return WORLD.ticks


time_module = _Module()
time_module.ticks_ms = _ticks_ms
time_module.ticks_diff = ticks_diff
time_module.ticks_add = lambda a, d: (a + d) % _PERIOD
time_module.ticks_us = lambda: WORLD.us
time_module.sleep_ms = lambda ms: None


# ------------------------------------------------------------------------------------------- rp2 (PIO)
_OPS = ("jmp", "mov", "push", "out", "in_", "set", "nop")


class _Program:
    def __init__(self, kwargs):
        self.kwargs = kwargs
        self.code = []  # (op, a, b, c)
        self.labels = {}
        self.wrap_target = 0
        self.wrap = None


def asm_pio(**kwargs):
    """Assemble a MicroPython PIO program the way rp2.asm_pio does: run the function with the assembler's names."""

    def decorator(fn):
        prog = _Program(kwargs)

        def emit(op, a=None, b=None, c=None):
            prog.code.append((op, a, b, c))

        names = {
            "jmp": lambda a, b=None: emit("jmp", a if b is not None else None, b if b is not None else a),
            "mov": lambda dst, src: emit("mov", dst, src),
            "push": lambda *a: emit("push"),
            "out": lambda dst, n: emit("out", dst, n),
            "in_": lambda src, n: emit("in_", src, n),
            "set": lambda dst, v: emit("set", dst, v),
            "nop": lambda: emit("nop"),
            "label": lambda name: prog.labels.__setitem__(name, len(prog.code)),
            "wrap_target": lambda: setattr(prog, "wrap_target", len(prog.code)),
            "wrap": lambda: setattr(prog, "wrap", len(prog.code) - 1),
            "invert": lambda r: ("~", r),
            "pins": "pins", "isr": "isr", "osr": "osr", "pc": "pc", "x": "x", "y": "y", "null": "null",
            "noblock": "noblock", "y_dec": "y_dec", "x_dec": "x_dec", "pin": "pin",
        }  # fmt: skip
        g = fn.__globals__
        saved = {k: g[k] for k in names if k in g}
        missing = [k for k in names if k not in g]
        g.update(names)
        try:
            fn()
        finally:
            for k in missing:
                del g[k]
            g.update(saved)
        if len(prog.code) > 32:
            raise ValueError("PIO program too long: %d instructions" % len(prog.code))
        if prog.wrap is None:
            prog.wrap = len(prog.code) - 1
        return prog

    return decorator


class _PIO:
    SHIFT_LEFT = 0
    SHIFT_RIGHT = 1


_M32 = 0xFFFFFFFF


class _StateMachine:
    """Runs an assembled program; the instruction memory is placed as the Pico SDK places it (highest free
    offset), so a program that jumps to absolute addresses works only if it ends up at offset 0."""

    def __init__(self, sm_id, prog, freq=None, in_base=None, **kw):
        self.prog = prog
        self.offset = 32 - len(prog.code)  # pio_add_program on an empty block
        self.in_base = in_base.id
        self.left = prog.kwargs.get("in_shiftdir", 0) == _PIO.SHIFT_LEFT
        self.out_right = prog.kwargs.get("out_shiftdir", 1) == _PIO.SHIFT_RIGHT
        self.x = self.y = self.isr = self.osr = 0
        self.pc = self.offset
        self.fifo = []
        self.running = False
        WORLD.machines.append(self)

    def exec(self, text):
        if text.replace(" ", "") == "set(y,0)":
            self.y = 0
        elif text.replace(" ", "") == "set(x,0)":
            self.x = 0
        else:
            raise ValueError("fake StateMachine.exec: unsupported %r" % (text,))

    def active(self, v=None):
        if v is not None:
            self.running = bool(v)
            if self.running:
                self.run(40)

    def rx_fifo(self):
        return len(self.fifo)

    def get(self):
        if not self.fifo:
            self.run(40)  # the real SM pushes within microseconds
        if not self.fifo:
            raise RuntimeError("fake StateMachine.get: the program pushed nothing (it would block forever)")
        return self.fifo.pop(0)

    def on_edge(self):
        if self.running:
            self.run(
                16
            )  # a real SM samples every few cycles: at least one full loop (<= 13 instructions) per edge

    def _pins(self):
        lv = WORLD.levels
        return (lv.get(self.in_base, 0)) | (lv.get(self.in_base + 1, 0) << 1)

    def _src(self, src):
        inv = isinstance(src, tuple)
        name = src[1] if inv else src
        v = {"x": self.x, "y": self.y, "isr": self.isr, "osr": self.osr, "null": 0, "pins": self._pins()}[
            name
        ]
        return (~v) & _M32 if inv else v

    def run(self, n):
        code = self.prog.code
        for _ in range(n):
            addr = self.pc - self.offset
            if not 0 <= addr < len(code):
                raise RuntimeError(
                    "fake PIO: jumped to %d, outside the program (offset %d)" % (self.pc, self.offset)
                )
            op, a, b, c = code[addr]
            nxt = self.pc + 1
            if addr == self.prog.wrap:
                nxt = self.offset + self.prog.wrap_target
            if op == "jmp":
                target = self.offset + self.prog.labels[b]
                if a is None:
                    nxt = target
                elif a == "y_dec":
                    if self.y != 0:
                        nxt = target
                    self.y = (self.y - 1) & _M32
                elif a == "x_dec":
                    if self.x != 0:
                        nxt = target
                    self.x = (self.x - 1) & _M32
            elif op == "mov":
                v = self._src(b)
                if a == "pc":
                    nxt = v & 31
                else:
                    setattr(self, a, v & _M32)
            elif op == "push":
                if len(self.fifo) < 4:  # non-blocking: a full FIFO drops the new value
                    self.fifo.append(self.isr)
                self.isr = 0
            elif op == "out":  # shift right: the low bits of OSR out into the destination
                bits = self.osr & ((1 << b) - 1)
                self.osr = self.osr >> b if self.out_right else (self.osr << b) & _M32
                if a == "isr":
                    self.isr = bits
                else:
                    setattr(self, a, bits)
            elif op == "in_":
                v = self._src(a) & ((1 << b) - 1)
                self.isr = ((self.isr << b) | v) & _M32 if self.left else (self.isr >> b) | (v << (32 - b))
            elif op == "set":
                setattr(self, a, b)
            self.pc = nxt


rp2 = _Module()
rp2.asm_pio = asm_pio
rp2.PIO = _PIO
rp2.StateMachine = _StateMachine


# ------------------------------------------------------------------------------------------- framebuf (CPython)
class _FrameBuffer:
    """CPython stand-in for MicroPython's framebuf (MONO_VLSB, fill and text only). Its glyphs are not the real
    8x8 font, but deterministic, so a frame can be compared with one rendered the same way; under MicroPython
    the real framebuf is used."""

    def __init__(self, buf, width, height, fmt):
        self.buf, self.w, self.h = buf, width, height

    def fill(self, c):
        for i in range(len(self.buf)):
            self.buf[i] = 0xFF if c else 0

    def text(self, s, x, y, c=1):
        for k, ch in enumerate(s):
            for col in range(8):
                xx = x + 8 * k + col
                if 0 <= xx < self.w and 0 <= y < self.h:
                    self.buf[(y // 8) * self.w + xx] = (ord(ch) * (col + 3)) & 0xFF if c else 0


framebuf_module = _Module()
framebuf_module.FrameBuffer = _FrameBuffer
framebuf_module.MONO_VLSB = 0


def install(replace_time=True):
    """Make `import machine`, `import rp2` (and, on MicroPython, `import time`) give the fakes; call before
    importing the HAL. CPython keeps its own `time` (the caller points the HAL module at `time_module`)."""
    sys.modules["machine"] = machine
    sys.modules["rp2"] = rp2
    try:
        import framebuf  # noqa: F401 - MicroPython has the real one
    except ImportError:
        sys.modules["framebuf"] = framebuf_module
    if replace_time:
        sys.modules["time"] = time_module


def new_world(pins, counts_per_deg, **kw):
    global WORLD
    WORLD = World(pins, counts_per_deg, **kw)
    return WORLD
