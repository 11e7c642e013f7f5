"""The needle guide's entry point on the board: `breastnav device flash` copies this file to the board's root.

MicroPython runs /main.py after boot. pico_w.main() never returns on the board; whatever ends it (an exception,
Ctrl-C over USB) passes through its `finally`, which turns both motors off, and a hang trips the watchdog.
"""

from device.firmware.boards.pico_w import main

main()
