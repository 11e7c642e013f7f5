# ruff: noqa: UP031  (firmware: %-formatting is the MicroPython-safe choice on small ports)
"""Differential bevel-gear kinematics: needle azimuth/elevation <-> the two motors' angles.

Two motors drive the two side gears of a differential. Turning both side gears the same way tilts the carrier
(the needle's elevation); turning them opposite ways spins the spider gear (the needle's azimuth); mixed
rates do both. With motor angles m1, m2 (degrees at the motor shafts' encoders):

    m1 = ratio_el * el + ratio_az * az
    m2 = ratio_el * el - ratio_az * az

`ratio_el` = motor degrees per degree of elevation (gearbox x side-gear reduction), `ratio_az` = motor degrees
per degree of azimuth (gearbox x side/spider teeth ratio). Negative ratios flip a direction (a motor mounted
mirror-wise). MicroPython-compatible: no numpy, no `__future__`.
"""


def _check_ratio(name, value) -> None:
    if not isinstance(value, (int, float)) or value != value or value == 0 or abs(value) > 1e6:
        raise ValueError("%s: expected a finite non-zero gear ratio, got %r" % (name, value))


def motors_from_angles(az, el, ratio_el=2.0, ratio_az=3.0) -> tuple:
    """Motor angles for a needle direction.

    Args:
        az: azimuth, degrees.
        el: elevation, degrees.
        ratio_el: motor degrees per degree of elevation (non-zero).
        ratio_az: motor degrees per degree of azimuth (non-zero).
    Returns:
        (m1, m2) motor angles, degrees.
    Raises:
        ValueError: a ratio is zero or not finite.
    """
    _check_ratio("ratio_el", ratio_el)
    _check_ratio("ratio_az", ratio_az)
    return (ratio_el * el + ratio_az * az, ratio_el * el - ratio_az * az)


def angles_from_motors(m1, m2, ratio_el=2.0, ratio_az=3.0) -> tuple:
    """Needle direction from motor angles (the inverse of `motors_from_angles`).

    Args:
        m1: motor 1 angle, degrees.
        m2: motor 2 angle, degrees.
        ratio_el: motor degrees per degree of elevation (non-zero).
        ratio_az: motor degrees per degree of azimuth (non-zero).
    Returns:
        (az, el) degrees.
    Raises:
        ValueError: a ratio is zero or not finite.
    """
    _check_ratio("ratio_el", ratio_el)
    _check_ratio("ratio_az", ratio_az)
    return ((m1 - m2) / (2.0 * ratio_az), (m1 + m2) / (2.0 * ratio_el))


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
