# ruff: noqa: UP031  (firmware: %-formatting is the MicroPython-safe choice on small ports)
"""Differential bevel-gear kinematics: needle azimuth/elevation <-> the two motors' angles, and the 3-D rotation
the gear really produces.

Two motors drive the two side gears of a differential; the side gears share one axis. Turning both the same
way turns the carrier (which holds the output gear) about that shared axis; turning them opposite ways spins
the output gear about its own axis, which the carrier carries. The needle is fixed to the output gear, square to
the output gear's axis. With motor angles m1, m2 (degrees at the motor shafts' encoders) and `carrier` / `output`
the needle angles the carrier and the output gear produce:

    m1 = ratio_carrier * carrier + ratio_output * output
    m2 = ratio_carrier * carrier - ratio_output * output

Rotation order. The carrier is the parent joint (it turns about a fixed axis of the base), the output gear the
child (its axis turns with the carrier), so the needle frame maps into the base frame as
R = R_carrier(carrier angle) @ R_output(output angle). In the reference build (`gear = "el-carrier"`) the side
gears' axis is the base x axis: the carrier sets the elevation and the output gear the azimuth, so

    R(az, el) = Rx(el) @ Ry(az),   R @ z = (sin az, -sin el cos az, cos el cos az).

A build with the side gears' axis vertical (`gear = "az-carrier"`) has the carrier set the azimuth:
R = Ry(az) @ Rx(el), direction (cos el sin az, -sin el, cos el cos az) - a pan-tilt head. The two differ by 3 deg
at (30, 20) and 45 deg at (90, 45), so the host must use the device's own layout (it is in HEL).

`ratio_el` = motor degrees per degree of elevation (gearbox x carrier reduction), `ratio_az` = motor degrees per
degree of azimuth; negative ratios flip a direction (a motor mounted mirror-wise). MicroPython-compatible: no
numpy, no `__future__`.
"""

import math

from .wire import GEAR_EL_CARRIER, GEARS


def _check_gear(gear) -> None:
    if gear not in GEARS:
        raise ValueError("gear: expected one of %s, got %r" % (", ".join(GEARS), gear))


def _check_ratio(name, value) -> None:
    if not isinstance(value, (int, float)) or value != value or value == 0 or abs(value) > 1e6:
        raise ValueError("%s: expected a finite non-zero gear ratio, got %r" % (name, value))


def motors_from_angles(az, el, ratio_el=2.0, ratio_az=3.0, gear=GEAR_EL_CARRIER) -> tuple:
    """Motor angles for a needle direction.

    Args:
        az: azimuth, degrees.
        el: elevation, degrees.
        ratio_el: motor degrees per degree of elevation (non-zero).
        ratio_az: motor degrees per degree of azimuth (non-zero).
        gear: "el-carrier" (the carrier sets elevation: equal motor rotation = elevation) or "az-carrier".
    Returns:
        (m1, m2) motor angles, degrees.
    Raises:
        ValueError: a ratio is zero or not finite, or an unknown gear.
    """
    _check_ratio("ratio_el", ratio_el)
    _check_ratio("ratio_az", ratio_az)
    if gear == GEAR_EL_CARRIER:
        return (ratio_el * el + ratio_az * az, ratio_el * el - ratio_az * az)
    _check_gear(gear)
    return (ratio_az * az + ratio_el * el, ratio_az * az - ratio_el * el)


def angles_from_motors(m1, m2, ratio_el=2.0, ratio_az=3.0, gear=GEAR_EL_CARRIER) -> tuple:
    """Needle direction from motor angles (the inverse of `motors_from_angles`).

    Args:
        m1: motor 1 angle, degrees.
        m2: motor 2 angle, degrees.
        ratio_el: motor degrees per degree of elevation (non-zero).
        ratio_az: motor degrees per degree of azimuth (non-zero).
        gear: "el-carrier" or "az-carrier" (see `motors_from_angles`).
    Returns:
        (az, el) degrees.
    Raises:
        ValueError: a ratio is zero or not finite, or an unknown gear.
    """
    _check_ratio("ratio_el", ratio_el)
    _check_ratio("ratio_az", ratio_az)
    if gear == GEAR_EL_CARRIER:
        return ((m1 - m2) / (2.0 * ratio_az), (m1 + m2) / (2.0 * ratio_el))
    _check_gear(gear)
    return ((m1 + m2) / (2.0 * ratio_az), (m1 - m2) / (2.0 * ratio_el))


def rotation(az, el, gear=GEAR_EL_CARRIER) -> tuple:
    """The needle frame in the device base frame: 3x3 rotation as a tuple of three row tuples.

    "el-carrier": Rx(el) @ Ry(az); "az-carrier": Ry(az) @ Rx(el) (see the module docstring). Rx(e) turns +z
    towards -y for e > 0 (the needle lifts), Ry(a) turns +z towards +x.
    """
    a = math.radians(az)
    e = math.radians(el)
    ca, sa, ce, se = math.cos(a), math.sin(a), math.cos(e), math.sin(e)
    if gear == GEAR_EL_CARRIER:
        # [[1,0,0],[0,ce,-se],[0,se,ce]] @ [[ca,0,sa],[0,1,0],[-sa,0,ca]]
        return ((ca, 0.0, sa), (se * sa, ce, -se * ca), (-ce * sa, se, ce * ca))
    _check_gear(gear)
    # [[ca,0,sa],[0,1,0],[-sa,0,ca]] @ [[1,0,0],[0,ce,-se],[0,se,ce]]
    return ((ca, sa * se, sa * ce), (0.0, ce, -se), (-sa, ca * se, ca * ce))


def direction(az, el, gear=GEAR_EL_CARRIER) -> tuple:
    """Unit needle direction (x, y, z) in the device base frame: the third column of `rotation`."""
    a = math.radians(az)
    e = math.radians(el)
    if gear == GEAR_EL_CARRIER:
        return (math.sin(a), -math.sin(e) * math.cos(a), math.cos(e) * math.cos(a))
    _check_gear(gear)
    return (math.cos(e) * math.sin(a), -math.sin(e), math.cos(e) * math.cos(a))


def angles_of(x, y, z, gear=GEAR_EL_CARRIER) -> tuple:
    """(az, el) degrees of a direction (any length > 0); the inverse of `direction` for |az|, |el| <= 90."""
    if gear == GEAR_EL_CARRIER:
        return (math.degrees(math.atan2(x, math.sqrt(y * y + z * z))), math.degrees(math.atan2(-y, z)))
    _check_gear(gear)
    return (math.degrees(math.atan2(x, z)), math.degrees(math.atan2(-y, math.sqrt(x * x + z * z))))


def ratios_from_teeth(gearbox, side_teeth, spider_teeth, carrier_ratio=1.0) -> tuple:
    """Gear ratios (ratio_el, ratio_az) from a motor gearbox and the bevel gears' tooth counts.

    Elevation: the carrier turns at the mean of the side gears, times `carrier_ratio` (output reduction).
    Azimuth: the spider turns at (s1 - s2) / 2 * side_teeth / spider_teeth.

    Args:
        gearbox: motor-to-side-gear reduction (> 0), e.g. 1.0 when the encoders sit on the side gears.
        side_teeth: side-gear tooth count (> 0).
        spider_teeth: spider (needle) gear tooth count (> 0).
        carrier_ratio: carrier-to-needle-tilt reduction (> 0).
    Returns:
        (ratio_el, ratio_az) motor degrees per needle degree.
    """
    for name, value in (
        ("gearbox", gearbox),
        ("side_teeth", side_teeth),
        ("spider_teeth", spider_teeth),
        ("carrier_ratio", carrier_ratio),
    ):
        if not isinstance(value, (int, float)) or not value > 0:
            raise ValueError("%s: expected a positive number, got %r" % (name, value))
    return (gearbox * carrier_ratio, gearbox * spider_teeth / side_teeth)
