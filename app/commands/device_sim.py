"""`breastnav device-sim`: the needle-guide firmware on a simulated device behind a pseudo-terminal.

Prints one JSON line on stdout as soon as the port is open, e.g.
`{"port": "/tmp/breastnav-device", "pty": "/dev/pts/3", "button": "held", "firmware": "0.2.0", "protocol": "2",
"fault": null}`,
then runs until Ctrl-C / SIGTERM (exit 0) or `--duration` seconds. Connect with pyserial, `HostLink(port)`,
or a serial monitor (`picocom -b 115200 PORT`) and type sentences by hand (see docs/protocol.md).
"""

from __future__ import annotations

import argparse
import json
import signal
import sys
import threading
import time

from app.commands._args import info, non_negative_float, positive_float


def add_arguments(parser: argparse.ArgumentParser) -> None:
    from device.sim import FAULTS, MOTOR_MODELS

    arg = parser.add_argument
    arg(
        "--link",
        metavar="PATH",
        default=None,
        help="make PATH a stable symlink to the pty (re-pointed after simulated Bluetooth drops); "
        "default: no symlink, print the /dev/pts path",
    )
    arg(
        "--button",
        choices=("held", "released"),
        default="released",
        help="state of the simulated steering-enable button (motors move only while held)",
    )
    arg("--seed", type=int, default=0, help="seed for button bounce and battery noise")
    arg(
        "--duration",
        type=non_negative_float,
        default=0.0,
        help="stop after this many seconds (0 = run until Ctrl-C / SIGTERM)",
    )
    arg("--tick-hz", type=positive_float, default=500.0, help="firmware control-loop rate, Hz")
    arg(
        "--battery-volts",
        type=positive_float,
        default=4.12,
        help="initial battery voltage of the simulated 1S LiPo, volts (3.3 V = empty and the firmware's "
        "cut-off, 4.2 V = full)",
    )
    arg(
        "--fault",
        choices=FAULTS,
        default=None,
        help="break motor 1: its encoder stops counting, counts backwards, or its shaft is blocked "
        "(the firmware must turn the motors off and report ERR code 6)",
    )
    arg(
        "--fault-after",
        type=non_negative_float,
        default=0.0,
        metavar="S",
        help="inject --fault after this many seconds of simulated time (default 0: from the start)",
    )
    arg(
        "--motor",
        choices=tuple(MOTOR_MODELS),
        default="n20",
        help="simulated gear-motor model (speed, inertia, friction)",
    )


def run(args: argparse.Namespace) -> int:
    from device.firmware import nmea
    from device.firmware.controller import FIRMWARE_VERSION
    from device.sim import DeviceSimulator

    stop = threading.Event()
    sim = DeviceSimulator(
        link_path=args.link,
        button=args.button,
        seed=args.seed,
        tick_hz=args.tick_hz,
        battery_volts=args.battery_volts,
        fault=args.fault,
        fault_after_s=args.fault_after,
        motor=args.motor,
    )
    previous = signal.signal(signal.SIGTERM, lambda signum, frame: stop.set())
    try:
        port = sim.start()
        line = {
            "port": port,
            "pty": sim.pty_path,
            "button": args.button,
            "firmware": FIRMWARE_VERSION,
            "protocol": nmea.PROTOCOL_VERSION,
            "fault": args.fault,
        }
        sys.stdout.write(json.dumps(line) + "\n")
        sys.stdout.flush()
        info(f"device simulator on {port} (button {args.button}); Ctrl-C to stop")
        deadline = time.monotonic() + args.duration if args.duration else None
        while not stop.wait(0.2):
            if sim.failed is not None:
                info(f"device simulator failed: {sim.failed!r}")
                return 1
            if deadline is not None and time.monotonic() >= deadline:
                break
    except KeyboardInterrupt:
        pass
    finally:
        sim.stop()
        signal.signal(signal.SIGTERM, previous)
    fw = sim.firmware
    info(
        f"device simulator stopped: received {sum(fw.received.values())} sentences, "
        f"sent {sum(fw.sent.values())}, dropped {fw.parser.errors()} malformed, faults {fw.faults}"
        + (f" (last: {fw.fault})" if fw.fault else "")
    )
    return 0
