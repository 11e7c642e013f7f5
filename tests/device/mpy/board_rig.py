# ruff: noqa: UP031
"""The board rig: the reference board's HAL (device/firmware/boards/pico_w.py) and its main loop on the fake
`machine` (fake_machine.py), behind the same interface as firmware_checks.RecordingRig, so the protocol
conformance suite runs unchanged on it. Also the board-only checks (PIO encoder counts, display frames, the
watchdog, every exit path of main() turning the motors off) and the loop-rate / heap measurement.

MicroPython-compatible. `use()` installs the fakes and makes firmware_checks.RIG this rig.
"""

import sys

import fake_machine

_REAL_TIME = None
_pico = None


def _load(replace_time):
    """Import the board HAL against the fakes (once)."""
    global _pico, _REAL_TIME
    if _pico is None:
        if replace_time:  # MicroPython: the HAL's `import time` must find the fake clock
            _REAL_TIME = sys.modules.get("time")
            if _REAL_TIME is None:
                import time as _t

                _REAL_TIME = _t
        fake_machine.install(replace_time)
        from device.firmware.boards import pico_w

        if not replace_time:  # CPython: keep the interpreter's own time module, point the HAL at the fake
            pico_w.time = fake_machine.time_module
        _pico = pico_w
    return _pico


class BoardRig:
    """firmware_checks' rig interface on the Pico W HAL + fake machine (host bytes go through the fake UART)."""

    name = "pico-w"
    replace_time = True

    def __init__(self, config, wrap=False, start=None):
        from device.firmware.controller import Firmware
        from device.firmware.kinematics import angles_from_motors, motors_from_angles

        pico = _load(self.replace_time)
        self.config = config
        m0 = (0.0, 0.0) if start is None else motors_from_angles(start[0], start[1], config.ratio_el,
                                                                  config.ratio_az, config.gear)  # fmt: skip
        self.world = fake_machine.new_world(pico.PINS, config.counts_per_deg, start_motor_deg=m0)
        self._angles_from_motors = angles_from_motors
        if start is not None:
            w = self.world
            w.home_flags = (
                lambda: 1 if self.true_angles()[0] > config.home_az_deg else 0,
                lambda: 1 if self.true_angles()[1] > config.home_el_deg else 0,
            )
            w.step(0.0)
        self.pico = pico
        # without `start` the checks expect the power-up position to be zero (RecordingRig's meaning): a board
        # built without home flags; with it, the reference build's flags and homing
        self.hal = pico.PicoWHAL(home_sensors=start is not None)
        self.fw = Firmware(self.hal, config)

    def write(self, data):
        self.world.host_write(data)
        while self.pico.read_input(self.hal, self.fw):  # the main loop's input stage, until the UART is empty
            pass

    def tick(self, t_ms):
        self.world.ticks = t_ms
        self.pico.loop_once(self.hal, self.fw)
        self.world.step(0.001)

    def take_output(self):
        return self.world.host_read()

    def set_button(self, pressed):
        self.world.button = bool(pressed)
        self.world.levels[self.pico.PINS["button"]] = 1 if pressed else 0

    def set_volts(self, volts):
        self.world.vbat = volts

    def set_bt(self, connected):
        self.world.bt = bool(connected)
        self.world.levels[self.pico.PINS["bt_state"]] = 1 if connected else 0

    def display(self):
        return self.hal.lines

    def duties(self):
        return (self.world.duty(0), self.world.duty(1))

    def true_angles(self):
        c = self.config
        w = self.world
        m = [w.motors[i].angle + w.start_motor_deg[i] for i in range(2)]
        return self._angles_from_motors(m[0], m[1], c.ratio_el, c.ratio_az, c.gear)

    def current_sensing(self, on):
        return True  # the reference board always measures motor current (DRV8833 sense resistors)

    def inject(self, kind, motor=0):
        w = self.world
        if kind == "encoder-stuck":
            w.enc_stuck[motor] = True
        elif kind == "encoder-reversed":
            w.enc_reversed[motor] = True
            w.enc_count[motor] = -w.enc_count[
                motor
            ]  # the wires swapped: the decoder now counts the other way
        elif kind == "stall":
            w.motors[motor].stalled = True
        elif kind == "weak":
            w.motors[motor].weak = 0.1
        elif kind == "slip":
            w.enc_offset[motor] += int(300 * self.config.counts_per_deg)
        else:
            raise ValueError("inject: unknown fault %r" % (kind,))


def use(checks_module):
    """Run `checks_module`'s checks on the board rig."""
    checks_module.RIG = BoardRig


# ------------------------------------------------------------------------------------------- board-only checks
def _rig(**config):
    from device.firmware.controller import Config

    return BoardRig(Config(**config))


def check_board_pio_counts_every_edge_both_ways():
    rig = _rig()
    w = rig.world
    hal = rig.hal
    for target_deg, cpd in ((3.0, rig.config.counts_per_deg), (-7.5, rig.config.counts_per_deg)):
        w.motors[0].angle = target_deg
        w.step(0.0)
        assert hal.encoder(0) == int((target_deg * cpd) // 1), (hal.encoder(0), target_deg * cpd)
    # the SM program sits at offset 0 (it jumps to absolute addresses): padded to 32 instructions
    sm = w.machines[0]
    assert sm.offset == 0 and len(sm.prog.code) == 32
    # reading drains the FIFO and returns the newest count
    w.motors[1].angle = 1.0
    w.step(0.0)
    assert sm is not w.machines[1] and hal.encoder(1) == int(1.0 * rig.config.counts_per_deg)
    assert hal.encoder(1) == hal.encoder(1)


def check_board_pio_count_is_signed_32_bit():
    rig = _rig()
    sm = rig.world.machines[0]
    sm.y = 0xFFFFFFFF  # -1 in the SM's 32-bit register
    sm.fifo = []
    sm.run(12)
    assert rig.hal.encoder(0) == -1, rig.hal.encoder(0)


def check_board_irq_encoder_matches_the_pio_table():
    pico = _load(BoardRig.replace_time)
    rig = _rig()
    enc = pico.IrqQuadrature(pico.PINS["enc1_a"], pico.PINS["enc1_b"])
    w = rig.world
    w.motors[0].angle = 5.0
    w.step(0.0)
    w.motors[0].angle = 2.0
    w.step(0.0)
    assert enc.count() == rig.hal.encoder(0) == int(2.0 * rig.config.counts_per_deg), (enc.count(),)


def check_board_display_frame_shows_the_lines():
    rig = _rig()  # first: on CPython it installs the stand-in framebuf
    import framebuf

    for t in range(300):
        rig.tick(t)
    lines = rig.hal.lines
    assert lines and lines[1] == "PC --", lines
    expected = bytearray(1024)
    fb = framebuf.FrameBuffer(expected, 128, 64, framebuf.MONO_VLSB)
    for k, text in enumerate(lines):
        fb.text(text, 0, 24 * k, 1)
    assert rig.world.frame == bytes(expected)
    assert 0xAF in rig.world.oled_commands  # display on


def check_board_runs_without_a_display():
    from device.firmware.controller import Config

    pico = _load(BoardRig.replace_time)
    w = fake_machine.new_world(pico.PINS, 10.0)
    w.display_present = False
    hal = pico.PicoWHAL()
    assert not hal.display_ok
    hal.display(("a", "b", "c"))  # no exception
    pico.main(max_loops=50, hal=hal, config={"counts_per_deg": 10.0}, watchdog=False)
    assert Config().counts_per_deg == 10.0


def check_board_units_of_the_adcs():
    rig = _rig()
    rig.world.vbat = 3.9
    assert abs(rig.hal.battery_volts() - 3.9) < 0.005, rig.hal.battery_volts()
    rig.world.button = True
    rig.world.motors[0].stalled = True
    rig.world.pwm[rig.pico.PINS["m1_in1"]] = 32768
    rig.world.step(0.001)
    amps = rig.hal.motor_current(0)
    assert abs(amps - 0.52) < 0.02, amps  # half duty, shaft held: half the stall current + 20 mA


def check_board_motor_pins_follow_the_duty_sign():
    rig = _rig()
    p = rig.pico.PINS
    rig.hal.motor(0, 0.5)
    assert rig.world.pwm[p["m1_in1"]] == 32768 and rig.world.pwm[p["m1_in2"]] == 0
    rig.hal.motor(0, -1.0)
    assert rig.world.pwm[p["m1_in1"]] == 0 and rig.world.pwm[p["m1_in2"]] == 65535
    rig.hal.motor(1, 0.0)
    assert rig.world.pwm[p["m2_in1"]] == 0 and rig.world.pwm[p["m2_in2"]] == 0


def _main_until_exception(exc, at_loop=300):
    """Run main() with the button held and a SET under way, make the HAL raise `exc` mid-move; duties after."""
    from device.firmware import nmea

    pico = _load(BoardRig.replace_time)
    w = fake_machine.new_world(pico.PINS, 10.0)
    w.button = True
    hal = pico.PicoWHAL()
    real_encoder = hal.encoder
    n = [0]

    def encoder(i):
        n[0] += 1
        w.ticks += 1 if i == 1 else 0
        if n[0] % 20 == 0:
            w.step(0.001)
            w.host_write(nmea.encode("HBT", [n[0] // 2]))
        if n[0] == 2 * 60:
            w.host_write(nmea.encode("SET", [n[0], 40.0, 0.0]))
        if n[0] >= 2 * at_loop:
            raise exc
        return real_encoder(i)

    hal.encoder = encoder
    w.levels[pico.PINS["button"]] = 1
    try:
        pico.main(hal=hal, config={"counts_per_deg": 10.0, "ratio_el": 2.0, "ratio_az": 3.0})
    except BaseException as e:  # noqa: BLE001 - checking that every kind of exit stops the motors
        caught = e
    else:
        caught = None
    return w, caught


def check_board_every_exit_of_main_turns_the_motors_off():
    for exc in (RuntimeError("HAL failure"), KeyboardInterrupt(), OSError(5)):
        w, caught = _main_until_exception(exc)
        assert caught is exc, (caught, exc)
        assert all(v == 0 for v in w.pwm.values()), w.pwm
    # a bounded run returns through the same `finally`
    pico = _load(BoardRig.replace_time)
    w = fake_machine.new_world(pico.PINS, 10.0)
    hal = pico.PicoWHAL()
    hal.motor(0, 0.7)
    pico.main(max_loops=10, hal=hal, watchdog=False)
    assert all(v == 0 for v in w.pwm.values()), w.pwm


def check_board_moving_before_the_exit():
    w, _ = _main_until_exception(RuntimeError("late"), at_loop=900)
    assert w.motors[0].angle != 0.0 or w.motors[1].angle != 0.0  # it was really driving when it failed


def check_board_watchdog_is_fed_by_the_loop():
    pico = _load(BoardRig.replace_time)
    w = fake_machine.new_world(pico.PINS, 10.0)
    hal = pico.PicoWHAL()
    real_tick = hal.ticks_ms

    def ticks_ms():
        w.ticks += 1
        w.step(0.001)
        return real_tick()

    hal.ticks_ms = ticks_ms
    pico.main(max_loops=2000, hal=hal)
    assert w.wdt_timeout == pico.WDT_MS and w.wdt_resets == 0
    # a loop that stops feeding it: the chip resets
    for _ in range(pico.WDT_MS + 5):
        w.ticks += 1
        w.step(0.001)
    assert w.wdt_resets == 1


def check_board_uart_input_is_bounded_per_loop():
    from device.firmware import nmea

    rig = _rig()
    rig.world.host_write(b"\x00" * 900 + nmea.encode("HBT", [1]))
    n = rig.pico.read_input(rig.hal, rig.fw)
    assert n == rig.pico.RX_CHUNK and len(rig.world.uart_rx) == 900 + 11 - rig.pico.RX_CHUNK


def board_checks():
    names = sorted(n for n in globals() if n.startswith("check_board_"))
    return [(n, globals()[n]) for n in names]


class Meter:
    """Loop rate (iterations/s of pico_w.loop_once alone, the fake physics excluded) and the live heap on the board
    rig: button held, the host sends HBT every 50 ms and a SET at 200 ms. `run(n)` may be called in chunks (the
    WebAssembly port frees garbage only between its runPython calls)."""

    def __init__(self, real_time=None):
        from device.firmware.controller import Config

        self.clock = real_time if real_time is not None else _REAL_TIME
        self.rig = BoardRig(Config())
        self.rig.set_button(True)
        self.t = 0
        self.seq = 0
        self.spent_us = 0

    def run(self, n):
        from device.firmware import nmea

        rig, clock = self.rig, self.clock
        for _ in range(n):
            t = self.t
            if t % 50 == 0:
                self.seq += 1
                rig.world.host_write(nmea.encode("HBT", [self.seq]))
            if t == 200:
                self.seq += 1
                rig.world.host_write(nmea.encode("SET", [self.seq, 30.0, 10.0]))
            rig.world.ticks = t
            t0 = clock.ticks_us()
            rig.pico.loop_once(rig.hal, rig.fw)
            self.spent_us += clock.ticks_diff(clock.ticks_us(), t0)
            rig.world.step(0.001)
            rig.world.uart_tx = bytearray()
            self.t += 1

    def result(self):
        az, el = self.rig.fw.measured_angles()
        return {
            "loops": self.t,
            "loop_us_mean": self.spent_us / self.t if self.t else None,
            "loop_hz": 1e6 * self.t / self.spent_us if self.spent_us else None,
            "az": az,
            "el": el,
        }


def measure(ms=3000, real_time=None):
    """`Meter` in one go (CPython)."""
    m = Meter(real_time)
    m.run(ms)
    return m.result()
