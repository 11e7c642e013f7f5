"""A simulated needle guide: the real firmware on simulated hardware, behind a real pseudo-terminal.

`DeviceSimulator` runs device/firmware/controller.py's `Firmware` (the same code the microcontroller runs) on
`SimHAL`: two DC gear motors with inertia (first-order speed lag) and quantised encoders, a button that a test
or the demo can press (with contact bounce), a battery that drains, a display. The serial side is a real pty
(os.openpty, raw mode): the host opens the slave path with pyserial exactly as it opens the Bluetooth SPP port.

    sim = DeviceSimulator(link_path="/tmp/breastnav-device", button="held")
    port = sim.start()              # open this with serial.Serial(port) / HostLink(port)
    sim.drop(2.0)                   # Bluetooth drop: the port disappears, a new pty appears after 2 s
    sim.stop()

Clock: `realtime=True` (default) runs a thread that ticks the firmware at `tick_hz` paced to the monotonic
clock. `realtime=False` starts no thread: the caller advances simulated time with `advance(seconds)`, which
reads what the host wrote, ticks and writes replies — deterministic and as fast as the CPU allows.
"""

from __future__ import annotations

import errno
import fcntl
import logging
import os
import random
import termios
import threading
import time
import tty
from pathlib import Path

from device.firmware import wire
from device.firmware.controller import Config, Firmware
from device.firmware.hal import HAL
from device.firmware.kinematics import angles_from_motors, motors_from_angles

log = logging.getLogger(__name__)

# Bytes the host may leave unread before the simulator discards them: a real SPP link with nobody listening
# loses the device's output, it does not replay seconds of stale status when the host connects.
_MAX_BACKLOG = 1024
# The firmware's UART receive buffer: at most this many bytes wait in it; the rest stays with the sender (SPP
# has flow control: a host that writes faster than the UART carries them simply blocks).
_RX_BUFFER = 256


# Motor models (THE RULE: one of several). The firmware's defaults must hold on each of them; the tests run the
# motion checks on more than one. name -> (no-load speed deg/s at the output shaft, time constant s,
# static-friction duty, stall current A at full duty)
MOTOR_MODELS: dict[str, tuple[float, float, float, float]] = {
    "n20": (600.0, 0.02, 0.01, 1.0),  # small metal gear motor, light load (the default)
    "n20-loaded": (450.0, 0.05, 0.05, 1.2),  # slower, more inertia and friction (a stiff gear train)
    "fast": (900.0, 0.01, 0.0, 0.8),  # a quick motor with little inertia
}
FAULTS = (wire.FAULT_ENCODER_STUCK, wire.FAULT_ENCODER_REVERSED, wire.FAULT_STALL)  # the ones it can inject


class DCMotor:
    """A DC gear motor at the encoder shaft: speed follows duty * no-load speed with a first-order lag.

    Args:
        no_load_dps: output-shaft speed at full duty, degrees/s.
        tau_s: mechanical time constant (inertia), seconds.
        counts_per_deg: encoder counts per output degree.
        friction_duty: |duty| below this does not move the motor (static friction).
        stall_amps: current at full duty with the shaft held, amperes (the current falls with speed: back-EMF).
    Faults (set the attributes): `stalled` (the shaft is blocked), `encoder_stuck` (the encoder stops counting,
    the motor still turns), `encoder_reversed` (the encoder counts the wrong way).
    """

    def __init__(
        self,
        *,
        no_load_dps: float,
        tau_s: float,
        counts_per_deg: float,
        friction_duty: float,
        stall_amps: float = 1.0,
    ) -> None:
        self.no_load_dps = no_load_dps
        self.tau_s = tau_s
        self.counts_per_deg = counts_per_deg
        self.friction_duty = friction_duty
        self.stall_amps = stall_amps
        self.duty = 0.0
        self.speed_dps = 0.0
        self.angle_deg = 0.0
        self.stalled = False
        self.encoder_stuck: int | None = None
        self.encoder_reversed = False

    def step(self, dt: float) -> None:
        """Advance by `dt` seconds (exact exponential step of the lag, stable for any dt)."""
        if self.stalled:
            self.speed_dps = 0.0
            return
        duty = self.duty
        if abs(duty) < self.friction_duty:
            duty = 0.0
        target = duty * self.no_load_dps
        k = 1.0 - pow(2.718281828459045, -dt / self.tau_s)
        # position: integrate the mean speed over the step
        v0 = self.speed_dps
        self.speed_dps = v0 + (target - v0) * k
        self.angle_deg += 0.5 * (v0 + self.speed_dps) * dt

    def current(self) -> float:
        """Armature current, amperes: (duty - speed / no-load speed) x stall current, never negative."""
        back_emf = self.speed_dps / self.no_load_dps
        return abs(self.duty - back_emf) * self.stall_amps + (0.02 if self.duty else 0.0)

    def encoder(self) -> int:
        if self.encoder_stuck is not None:
            return self.encoder_stuck
        count = int(self.angle_deg * self.counts_per_deg // 1)
        return -count if self.encoder_reversed else count


class SimHAL(HAL):
    """The simulated board. Thread-safety: only the simulator thread calls it, under the simulator's lock."""

    def __init__(
        self,
        *,
        config: Config,
        seed: int = 0,
        battery_volts: float = 4.12,
        drain_v_per_s: float = 2e-4,
        motor: str = "n20",
        home_sensors: bool = False,
        start_angles: tuple[float, float] = (0.0, 0.0),
    ):
        if motor not in MOTOR_MODELS:
            raise ValueError(f"motor: expected one of {', '.join(MOTOR_MODELS)}, got {motor!r}")
        no_load, tau, friction, stall = MOTOR_MODELS[motor]
        self.config = config
        self.rng = random.Random(seed)
        self.now_ms = 0
        self.motors = [
            DCMotor(
                no_load_dps=no_load,
                tau_s=tau,
                counts_per_deg=config.counts_per_deg,
                friction_duty=friction,
                stall_amps=stall,
            )
            for _ in range(2)
        ]
        # where the mechanism really is at power-up: the encoders read zero there
        c = config
        self.start_motor_deg = motors_from_angles(*start_angles, c.ratio_el, c.ratio_az, c.gear)
        self.has_home_sensors = home_sensors
        self.button_level = False
        self._bounce_until_ms = -1
        self.volts_open = battery_volts
        self.drain_v_per_s = drain_v_per_s
        self.internal_ohm = 0.15  # load sag: motors draw ~1 A at full duty
        self.lines: tuple[str, ...] = ()
        self.out = bytearray()

    def ticks_ms(self) -> int:
        return self.now_ms

    def motor(self, index: int, duty: float) -> None:
        self.motors[index].duty = duty

    def encoder(self, index: int) -> int:
        return self.motors[index].encoder()

    def motor_current(self, index: int) -> float:
        return self.motors[index].current()

    def true_angles(self) -> tuple[float, float]:
        """(az, el) of the mechanism itself (motor shaft angles, not encoder counts)."""
        c = self.config
        m = [self.motors[i].angle_deg + self.start_motor_deg[i] for i in range(2)]
        return angles_from_motors(m[0], m[1], c.ratio_el, c.ratio_az, c.gear)

    def home_sensors(self):
        if not self.has_home_sensors:
            return None
        az, el = self.true_angles()
        return (az > self.config.home_az_deg, el > self.config.home_el_deg)

    def set_button(self, pressed: bool) -> None:
        if pressed != self.button_level:
            self.button_level = pressed
            self._bounce_until_ms = self.now_ms + 8  # contact chatter for ~8 ms after each edge

    def button(self) -> bool:
        if self.now_ms < self._bounce_until_ms:
            return self.rng.random() < 0.5
        return self.button_level

    def battery_volts(self) -> float:
        load = sum(abs(m.duty) for m in self.motors)
        return self.volts_open - self.internal_ohm * load + self.rng.gauss(0.0, 0.003)

    def display(self, lines) -> None:
        self.lines = tuple(lines)

    def write(self, data) -> None:
        self.out.extend(data)

    def step(self, dt: float) -> None:
        """Advance the physics by `dt` seconds (the clock is advanced by the simulator)."""
        for m in self.motors:
            m.step(dt)
        self.volts_open = max(3.0, self.volts_open - self.drain_v_per_s * dt)


class DeviceSimulator:
    """The needle guide behind a real pty. See the module docstring.

    Args:
        link_path: if given, a symlink to the current pty slave, re-pointed after `drop` (open this path).
        button: initial button state, "held" or "released".
        seed: seed for button bounce and battery noise.
        realtime: True = own thread paced to the monotonic clock; False = call `advance(seconds)`.
        tick_hz: firmware tick rate, Hz.
        config: firmware Config (defaults when None).
        battery_volts: initial open-circuit battery voltage, volts.
        drain_v_per_s: battery drain, volts per second (demo-visible default ~0.7 % per minute).
        motor: motor model, a key of MOTOR_MODELS.
        home_sensors: give the mechanism home flags (the firmware then homes at power-up).
        start_angles: (az, el) where the mechanism really is at power-up (the encoders read zero there).
        fault: inject one of FAULTS into motor `fault_motor` (after `fault_after_s` of simulated time).
        baud: UART rate between the Bluetooth module and the microcontroller: host bytes reach the firmware at
            most at baud / 10 bytes per second (the rest waits in the pty, so a fast writer blocks).
    """

    def __init__(
        self,
        *,
        link_path: str | os.PathLike | None = None,
        button: str = "released",
        seed: int = 0,
        realtime: bool = True,
        tick_hz: float = 500.0,
        config: Config | None = None,
        battery_volts: float = 4.12,
        drain_v_per_s: float = 2e-4,
        motor: str = "n20",
        home_sensors: bool = False,
        start_angles: tuple[float, float] = (0.0, 0.0),
        fault: str | None = None,
        fault_motor: int = 0,
        fault_after_s: float = 0.0,
        baud: int = 115200,
    ) -> None:
        if button not in ("held", "released"):
            raise ValueError(f"button: expected 'held' or 'released', got {button!r}")
        if not tick_hz > 0:
            raise ValueError(f"tick_hz: expected > 0, got {tick_hz!r}")
        if fault is not None and fault not in FAULTS:
            raise ValueError(f"fault: expected one of {', '.join(FAULTS)}, got {fault!r}")
        if fault_motor not in (0, 1):
            raise ValueError(f"fault_motor: expected 0 or 1, got {fault_motor!r}")
        if not fault_after_s >= 0:
            raise ValueError(f"fault_after_s: expected >= 0, got {fault_after_s!r}")
        if not (isinstance(baud, int) and baud > 0):
            raise ValueError(f"baud: expected a positive integer, got {baud!r}")
        self.link_path = Path(link_path) if link_path is not None else None
        if self.link_path is not None and self.link_path.exists() and not self.link_path.is_symlink():
            # never replace a real file or folder with the pty symlink
            raise ValueError(
                f"link_path: expected a free path or an old symlink, got existing file {str(link_path)!r}"
            )
        self.realtime = realtime
        self.tick_ms = max(1, int(round(1000.0 / tick_hz)))
        self.config = config if config is not None else Config()
        self.hal = SimHAL(
            config=self.config,
            seed=seed,
            battery_volts=battery_volts,
            drain_v_per_s=drain_v_per_s,
            motor=motor,
            home_sensors=home_sensors,
            start_angles=start_angles,
        )
        self._fault = (fault, fault_motor, int(fault_after_s * 1000.0)) if fault is not None else None
        self._rx_bytes_per_ms = baud / 10.0 / 1000.0
        self._rx_budget = 0.0
        self.hal.button_level = button == "held"
        self.firmware = Firmware(self.hal, self.config)
        self._lock = threading.RLock()
        self._stop = threading.Event()
        self._up = threading.Event()
        self._thread: threading.Thread | None = None
        self._master: int | None = None
        self._slave: int | None = None
        self._pty_path: str | None = None
        self._reopen_at_ms: int | None = None
        self._started = False
        self.bytes_in = 0
        self.bytes_out = 0
        self.bytes_discarded = 0
        self.drops = 0
        self.failed: BaseException | None = None

    # ------------------------------------------------------------------ lifecycle
    def start(self) -> str:
        """Open the pty (and symlink), start the firmware; returns the path to open (link_path if set)."""
        with self._lock:
            if self._started:
                raise RuntimeError("DeviceSimulator already started")
            self._started = True
            self._open_pty()
            self.firmware.tick(self.hal.now_ms)
            self._flush_out()
        if self.realtime:
            self._thread = threading.Thread(target=self._run, name="device-sim", daemon=True)
            self._thread.start()
        return self.port

    def stop(self, timeout: float = 1.0) -> None:
        """Stop the thread, close the pty, remove the symlink. Idempotent."""
        self._stop.set()
        if self._thread is not None:
            self._thread.join(timeout)
            self._thread = None
        with self._lock:
            self._close_pty()
            if self.link_path is not None and self.link_path.is_symlink():
                try:
                    self.link_path.unlink()
                except OSError:
                    pass

    def __enter__(self) -> DeviceSimulator:
        self.start()
        return self

    def __exit__(self, *exc) -> None:
        self.stop()

    @property
    def port(self) -> str:
        """The path a host should open: link_path if set, else the current pty slave."""
        if self.link_path is not None:
            return str(self.link_path)
        return self._pty_path or ""

    @property
    def pty_path(self) -> str | None:
        """The current pty slave device path (None while dropped)."""
        return self._pty_path

    # ------------------------------------------------------------------ test/demo API
    def press(self) -> None:
        """Press the device's steering-enable button (it bounces for a few ms, then is debounced)."""
        with self._lock:
            self.hal.set_button(True)

    def release(self) -> None:
        """Release the button."""
        with self._lock:
            self.hal.set_button(False)

    def true_angles(self) -> tuple[float, float]:
        """(az, el) degrees of the simulated mechanism (exact motor angles, not the encoder counts)."""
        with self._lock:
            return self.hal.true_angles()

    def inject_fault(self, kind: str, motor: int = 0) -> None:
        """Break motor `motor` now: "encoder-stuck" (its encoder stops counting, the motor still turns),
        "encoder-reversed" (the encoder counts backwards) or "stall" (the shaft is blocked)."""
        if kind not in FAULTS:
            raise ValueError(f"fault: expected one of {', '.join(FAULTS)}, got {kind!r}")
        if motor not in (0, 1):
            raise ValueError(f"motor: expected 0 or 1, got {motor!r}")
        with self._lock:
            m = self.hal.motors[motor]
            if kind == wire.FAULT_ENCODER_STUCK:
                m.encoder_stuck = m.encoder()
            elif kind == wire.FAULT_ENCODER_REVERSED:
                m.encoder_reversed = True
            else:
                m.stalled = True

    def repair(self, motor: int = 0) -> None:
        """Fix motor `motor` (what a technician does before pressing Reset): the shaft turns freely and the
        encoder counts the right way again, from where the shaft is now."""
        if motor not in (0, 1):
            raise ValueError(f"motor: expected 0 or 1, got {motor!r}")
        with self._lock:
            m = self.hal.motors[motor]
            m.stalled, m.encoder_reversed, m.encoder_stuck = False, False, None

    def reported_angles(self) -> tuple[float, float]:
        """(az, el) degrees as the firmware measures them (encoders)."""
        with self._lock:
            return self.firmware.measured_angles()

    def display_lines(self) -> tuple[str, ...]:
        with self._lock:
            return self.hal.lines

    def now_s(self) -> float:
        """Simulated time since start, seconds."""
        return self.hal.now_ms / 1000.0

    def drop(self, seconds: float) -> None:
        """Simulate a Bluetooth drop: close the pty now (the host's port errors / vanishes); after `seconds`
        (simulated time) a new pty appears and `link_path` is re-pointed to it. Returns immediately; the
        firmware keeps running (and holds, since the host goes silent). `wait_up` waits for the return."""
        if not seconds >= 0:
            raise ValueError(f"seconds: expected >= 0, got {seconds!r}")
        with self._lock:
            self._up.clear()
            self._close_pty()
            self.drops += 1
            self._reopen_at_ms = self.hal.now_ms + int(seconds * 1000.0)

    def wait_up(self, timeout: float) -> bool:
        """Wait until the pty is open (after `start` or a `drop`); True if it is."""
        return self._up.wait(timeout)

    def advance(self, seconds: float) -> None:
        """realtime=False only: run the firmware for `seconds` of simulated time (tick by tick)."""
        if self.realtime:
            raise RuntimeError("advance() is for realtime=False simulators")
        if not self._started:
            raise RuntimeError("call start() first")
        steps = max(0, int(round(seconds * 1000.0 / self.tick_ms)))
        with self._lock:
            for _ in range(steps):
                self._step(self.tick_ms)

    # ------------------------------------------------------------------ internals
    def _open_pty(self) -> None:
        master, slave = os.openpty()
        tty.setraw(slave)  # no echo, no line editing, no CR/LF translation: bytes as on a UART
        attrs = termios.tcgetattr(slave)
        attrs[4] = attrs[5] = termios.B115200
        termios.tcsetattr(slave, termios.TCSANOW, attrs)
        os.set_blocking(master, False)
        self._master, self._slave = master, slave
        self._pty_path = os.ttyname(slave)
        if self.link_path is not None:
            tmp = self.link_path.with_name(f".{self.link_path.name}.{os.getpid()}.tmp")
            try:
                tmp.unlink()
            except FileNotFoundError:
                pass
            os.symlink(self._pty_path, tmp)
            os.replace(tmp, self.link_path)  # atomic: the path always names a pty or nothing stale
        self._up.set()
        log.info("device simulator on %s", self._pty_path)

    def _close_pty(self) -> None:
        for fd in (self._master, self._slave):
            if fd is not None:
                try:
                    os.close(fd)
                except OSError:
                    pass
        self._master = self._slave = None
        self._pty_path = None
        if self.link_path is not None and self.link_path.is_symlink():
            try:
                self.link_path.unlink()
            except OSError:
                pass

    def _read_host(self, dt_ms: int) -> None:
        # the UART delivers baud / 10 bytes per second; what it could have carried while nothing came does not
        # pile up beyond its receive buffer. So a burst from the host is read at line rate, tick by tick, and
        # never stalls the control loop (a 1 MB burst once froze the status stream for 400 ms).
        self._rx_budget = min(self._rx_budget + dt_ms * self._rx_bytes_per_ms, float(_RX_BUFFER))
        if self._master is None:
            return
        n = int(self._rx_budget)
        if n <= 0:
            return
        try:
            data = os.read(self._master, n)
        except BlockingIOError:
            return
        except OSError as exc:
            if exc.errno == errno.EIO:
                return
            raise
        if not data:
            return
        self._rx_budget -= len(data)
        self.bytes_in += len(data)
        self.firmware.feed(data)

    def _flush_out(self) -> None:
        out = self.hal.out
        if not out:
            return
        data = bytes(out)
        out.clear()
        if self._master is None:
            self.bytes_discarded += len(data)  # link down: the device's output is lost
            return
        try:
            backlog = int.from_bytes(
                fcntl.ioctl(self._slave, termios.FIONREAD, b"\0\0\0\0"), "little", signed=False
            )
        except OSError:
            backlog = 0
        if backlog > _MAX_BACKLOG:
            termios.tcflush(self._slave, termios.TCIFLUSH)
            self.bytes_discarded += backlog
        try:
            n = os.write(self._master, data)
        except BlockingIOError:
            n = 0
        except OSError as exc:
            if exc.errno != errno.EIO:
                raise
            n = 0
        self.bytes_out += n
        self.bytes_discarded += len(data) - n

    def _step(self, dt_ms: int) -> None:
        hal = self.hal
        if self._reopen_at_ms is not None and hal.now_ms >= self._reopen_at_ms:
            self._reopen_at_ms = None
            self._open_pty()
        if self._fault is not None and hal.now_ms >= self._fault[2]:
            kind, motor, _ = self._fault
            self._fault = None
            self.inject_fault(kind, motor)
        self._read_host(dt_ms)
        # physics in <= 2 ms substeps so a late thread does not destabilise the motors
        remaining = dt_ms
        while remaining > 0:
            sub = 2 if remaining > 2 else remaining
            hal.step(sub / 1000.0)
            hal.now_ms += sub
            remaining -= sub
        self.firmware.tick(hal.now_ms)
        self._flush_out()

    def _run(self) -> None:
        t0 = time.monotonic()
        base_ms = self.hal.now_ms
        period = self.tick_ms / 1000.0
        next_t = t0 + period
        try:
            while not self._stop.is_set():
                delay = next_t - time.monotonic()
                if delay > 0 and self._stop.wait(delay):
                    break
                now = time.monotonic()
                target_ms = base_ms + int((now - t0) * 1000.0)
                with self._lock:
                    dt_ms = target_ms - self.hal.now_ms
                    if dt_ms > 0:
                        # catch up in bounded steps: the firmware's dt stays realistic under CPU contention
                        while dt_ms > 0:
                            step = dt_ms if dt_ms < 20 else 20
                            self._step(step)
                            dt_ms -= step
                next_t += period
                if next_t < now - 0.1:
                    next_t = now + period
        except BaseException as exc:  # report through .failed instead of dying silently
            log.exception("device simulator thread failed")
            self.failed = exc
