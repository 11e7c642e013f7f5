"""device/firmware/kinematics.py: the differential bevel gear, both directions."""

from __future__ import annotations

import math

import pytest
from hypothesis import given
from hypothesis import strategies as st

from device.firmware.kinematics import angles_from_motors, motors_from_angles, ratios_from_teeth

angles_az = st.floats(-90, 90, allow_nan=False)
angles_el = st.floats(-40, 45, allow_nan=False)
ratios = st.one_of(st.floats(0.1, 500), st.floats(-500, -0.1))


def test_equal_rotation_is_elevation_opposite_is_azimuth():
    assert motors_from_angles(0.0, 10.0, 2.0, 3.0) == (20.0, 20.0)
    assert motors_from_angles(10.0, 0.0, 2.0, 3.0) == (30.0, -30.0)
    assert angles_from_motors(50.0, 50.0, 2.0, 3.0) == (0.0, 25.0)
    assert angles_from_motors(30.0, -30.0, 2.0, 3.0) == (10.0, 0.0)


def test_mixed_rates_do_both():
    m1, m2 = motors_from_angles(5.0, 10.0, 2.0, 3.0)
    assert (m1, m2) == (35.0, 5.0)
    assert angles_from_motors(m1, m2, 2.0, 3.0) == (5.0, 10.0)


@given(angles_az, angles_el, ratios, ratios)
def test_round_trip_angles_motors_angles(az, el, r_el, r_az):
    m1, m2 = motors_from_angles(az, el, r_el, r_az)
    az2, el2 = angles_from_motors(m1, m2, r_el, r_az)
    assert math.isclose(az2, az, abs_tol=1e-9 * max(1.0, abs(r_el), abs(r_az)))
    assert math.isclose(el2, el, abs_tol=1e-9 * max(1.0, abs(r_el), abs(r_az)))


@given(st.floats(-1e4, 1e4), st.floats(-1e4, 1e4), ratios, ratios)
def test_round_trip_motors_angles_motors(m1, m2, r_el, r_az):
    az, el = angles_from_motors(m1, m2, r_el, r_az)
    n1, n2 = motors_from_angles(az, el, r_el, r_az)
    assert math.isclose(n1, m1, abs_tol=1e-7)
    assert math.isclose(n2, m2, abs_tol=1e-7)


@given(angles_az, angles_el, angles_az, angles_el)
def test_linear_superposition(az1, el1, az2, el2):
    a = motors_from_angles(az1, el1, 2.0, 3.0)
    b = motors_from_angles(az2, el2, 2.0, 3.0)
    c = motors_from_angles(az1 + az2, el1 + el2, 2.0, 3.0)
    assert math.isclose(c[0], a[0] + b[0], abs_tol=1e-9) and math.isclose(c[1], a[1] + b[1], abs_tol=1e-9)


def test_ratios_from_teeth():
    # encoders on the side gears (gearbox 1), 30-tooth side gears, 15-tooth spider: azimuth is geared up 2x
    assert ratios_from_teeth(1.0, 30, 15) == (1.0, 0.5)
    assert ratios_from_teeth(50.0, 20, 20, carrier_ratio=2.0) == (100.0, 50.0)


@pytest.mark.parametrize("bad", [0, 0.0, float("nan"), "2"])
def test_zero_or_bad_ratio_rejected(bad):
    with pytest.raises(ValueError, match="ratio_el: expected a finite non-zero gear ratio"):
        motors_from_angles(1.0, 1.0, bad, 3.0)
    with pytest.raises(ValueError, match="ratio_az: expected a finite non-zero gear ratio"):
        angles_from_motors(1.0, 1.0, 2.0, bad)


def test_bad_teeth_rejected():
    with pytest.raises(ValueError, match="spider_teeth: expected a positive number"):
        ratios_from_teeth(1.0, 30, 0)
