"""Fixtures of the UI tests: a steering decision and a device status to put into a SharedState."""

from __future__ import annotations

import pytest


class DeviceStatus:
    """The fields of a device.link.DeviceStatus the display reads."""

    def __init__(self, button: bool, *, fault: str | None = None) -> None:
        self.button, self.battery_pct, self.az_deg, self.el_deg, self.fault = button, 90.0, 1.0, 2.0, fault


@pytest.fixture(scope="session")
def make_decision():
    """make_decision(**changes) -> a device.steering.SteeringDecision (insertion, aligned, 20 mm by default)."""
    from device.steering import SteeringDecision

    def make(**changes):
        base = dict(
            send=True,
            az_deg=1.0,
            el_deg=2.0,
            distance_mm=20.0,
            phase="insertion",
            aligned=True,
            reason="",
            clamped=False,
        )
        base.update(changes)
        return SteeringDecision(**base)

    return make


@pytest.fixture(scope="session")
def device_status():
    """device_status(button, *, fault=None) -> a device status for the snapshot."""
    return DeviceStatus
