"""Needle-guide microcontroller firmware: protocol framing, gear kinematics, controller, HAL.

Written to run unchanged under MicroPython (copy this folder to the board as package `firmware`) and
under CPython (the simulator in device/sim.py runs the very same code). No numpy, dataclasses, typing or
`__future__` imports here. The firmware version is controller.FIRMWARE_VERSION.
"""
