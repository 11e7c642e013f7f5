"""device/steering.py: aim geometry, skin depth, noise-following smoothing, clamp, rate limit, phases, cone, gates."""

from __future__ import annotations

import dataclasses
import math

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from device.steering import (
    REASON_TEXT,
    SteeringConfig,
    SteeringInput,
    SteeringState,
    T_camera_device,
    aim_angles,
    angle_between_deg,
    angles_of,
    direction,
    in_cone,
    position_noise_from_camera,
    project_into_cone,
    rotation,
    step,
    tip_depth_mm,
    tool_rotation_noise_rad,
)
from tracking.tool import T_tool_needle0, ToolDefinition, load_tool

TOOL = load_tool()  # pivot at the tool origin, needle along +z, tip at 100 mm
# a tool whose gear centre is off the origin and whose needle is not along a tool axis
_axis = np.array([0.2, -0.1, 1.0]) / np.linalg.norm([0.2, -0.1, 1.0])
TOOL_OFF = dataclasses.replace(
    TOOL, axis=_axis, pivot_mm=np.array([5.0, -8.0, 12.0]), tip_mm=np.array([5.0, -8.0, 12.0]) + 90 * _axis
)

# the domains of angles_of: "el-carrier" (the default) az in [-90, 90], el in (-180, 180]; "az-carrier" swapped
angles_az = st.floats(-89.0, 89.0)
angles_el = st.floats(-170.0, 170.0)
GEARS = ("el-carrier", "az-carrier")


def _T(R: np.ndarray | None = None, t=(0.0, 0.0, 0.0)) -> np.ndarray:
    T = np.eye(4)
    if R is not None:
        T[:3, :3] = R
    T[:3, 3] = t
    return T


def _random_rotation(rng: np.random.Generator) -> np.ndarray:
    q, r = np.linalg.qr(rng.normal(size=(3, 3)))
    q = q @ np.diag(np.sign(np.diag(r)))
    if np.linalg.det(q) < 0:
        q[:, 0] = -q[:, 0]
    return q


# ------------------------------------------------------------------------------------------- geometry
@given(angles_az, angles_el, st.sampled_from(GEARS))
def test_rotation_maps_z_to_direction(az, el, gear):
    np.testing.assert_allclose(rotation(az, el, gear) @ [0.0, 0.0, 1.0], direction(az, el, gear), atol=1e-12)
    assert np.linalg.det(rotation(az, el, gear)) == pytest.approx(1.0)
    np.testing.assert_allclose(rotation(az, el, gear) @ rotation(az, el, gear).T, np.eye(3), atol=1e-12)


@given(angles_az, angles_el)
def test_angles_of_inverts_direction(az, el):
    a, e = angles_of(direction(az, el) * 37.0)
    assert a == pytest.approx(az, abs=1e-9)
    assert e == pytest.approx(el, abs=1e-9)
    # the pan-tilt layout has the domains swapped
    a, e = angles_of(direction(el, az, "az-carrier") * 3.0, "az-carrier")
    assert (a, e) == pytest.approx((el, az), abs=1e-9)


def _rx(deg):
    c, s = math.cos(math.radians(deg)), math.sin(math.radians(deg))
    return np.array([[1.0, 0.0, 0.0], [0.0, c, -s], [0.0, s, c]])


def _ry(deg):
    c, s = math.cos(math.radians(deg)), math.sin(math.radians(deg))
    return np.array([[c, 0.0, s], [0.0, 1.0, 0.0], [-s, 0.0, c]])


@given(angles_az, angles_el)
def test_gear_rotation_is_the_carrier_then_the_output_gear(az, el):
    """The differential: the carrier turns about the side gears' fixed axis (base x: elevation) and carries the
    output gear, which turns about its own axis (the carrier's y: azimuth). Composing the two joints as parent
    and child gives Rx(el) @ Ry(az); the old Ry(az) @ Rx(el) is a pan-tilt head ("az-carrier")."""
    # build it joint by joint: the output gear's axis is the carrier's y axis, expressed in the base
    carrier = _rx(el)
    output_axis_in_base = carrier @ [0.0, 1.0, 0.0]
    k = output_axis_in_base
    K = np.array([[0, -k[2], k[1]], [k[2], 0, -k[0]], [-k[1], k[0], 0]])
    a = math.radians(az)
    about_output_axis = np.eye(3) + math.sin(a) * K + (1 - math.cos(a)) * K @ K  # Rodrigues, in the base
    np.testing.assert_allclose(about_output_axis @ carrier, rotation(az, el), atol=1e-12)
    np.testing.assert_allclose(rotation(az, el), _rx(el) @ _ry(az), atol=1e-12)
    np.testing.assert_allclose(rotation(az, el, "az-carrier"), _ry(az) @ _rx(el), atol=1e-12)


def test_the_two_gear_layouts_differ_as_the_issue_says():
    assert angle_between_deg(direction(30, 20), direction(30, 20, "az-carrier")) == pytest.approx(
        3.14, abs=0.01
    )
    assert angle_between_deg(direction(90, 45), direction(90, 45, "az-carrier")) == pytest.approx(45.0)


def test_direction_convention_signs():
    # az turns towards +x, el lifts towards -y (camera/OpenCV-like: y down)
    np.testing.assert_allclose(direction(0, 0), [0, 0, 1], atol=1e-15)
    np.testing.assert_allclose(direction(90, 0), [1, 0, 0], atol=1e-15)
    np.testing.assert_allclose(direction(0, 90), [0, -1, 0], atol=1e-15)


def test_aim_straight_ahead_is_the_reported_angles():
    # tracked needle points along camera z at the lesion: the aim equals where the device already is
    T = _T(t=(0.0, 0.0, 100.0))
    for az0, el0 in [(0.0, 0.0), (10.0, 5.0), (-30.0, 40.0)]:
        az, el, dist = aim_angles(T, TOOL, np.array([0.0, 0.0, 400.0]), az0, el0)
        assert (az, el) == pytest.approx((az0, el0), abs=1e-9)
        assert dist == pytest.approx(200.0)  # tip at z = 200


def test_aim_known_offset():
    # device at zero, needle frame = camera frame: aim is the lesion's direction from the gear centre
    lesion = np.array([50.0, -50.0, 200.0])
    az, el, dist = aim_angles(np.eye(4), TOOL, lesion, 0.0, 0.0)
    # el-carrier: el turns the needle about x first (atan2(-y, z)), az then tilts it out of that plane
    assert el == pytest.approx(math.degrees(math.atan2(50, 200)))
    assert az == pytest.approx(math.degrees(math.atan2(50, math.hypot(50, 200))))
    assert dist == pytest.approx(np.linalg.norm(lesion - [0, 0, 100]))


@settings(max_examples=60, deadline=None)
@given(st.integers(0, 2**31), st.floats(-60, 60), st.floats(-35, 40), st.floats(-80, 80), st.floats(-35, 40))
def test_aim_round_trip_random_pose(seed, az0, el0, az1, el1):
    """Lesion placed along direction(az1, el1) from the gear centre in the device frame -> aim is (az1, el1)."""
    rng = np.random.default_rng(seed)
    tool = TOOL_OFF if seed % 2 else TOOL
    T = _T(_random_rotation(rng), rng.uniform(-200, 200, 3))
    T_cd = T_camera_device(T, tool, az0, el0)
    lesion = (T_cd @ np.append(direction(az1, el1) * rng.uniform(50, 300), 1.0))[:3]
    az, el, dist = aim_angles(T, tool, lesion, az0, el0)
    assert az == pytest.approx(az1, abs=1e-7)
    assert el == pytest.approx(el1, abs=1e-7)
    tip = (T @ np.append(tool.tip_mm, 1.0))[:3]
    assert dist == pytest.approx(np.linalg.norm(lesion - tip))
    # the contract: T_camera_device @ R4(az0, el0) is the needle frame at the gear centre
    R4 = _T(rotation(az0, el0))
    np.testing.assert_allclose(T_cd @ R4, T @ T_tool_needle0(tool), atol=1e-9)


# ------------------------------------------------------------------------------------------- skin depth
def _plane(z: float = 250.0, n: int = 11, spacing: float = 10.0):
    """Skin plane at camera z, outward normal -z (towards the camera); faces wound either way."""
    xs = (np.arange(n) - n // 2) * spacing
    X, Y = np.meshgrid(xs, xs)
    v = np.column_stack([X.ravel(), Y.ravel(), np.full(X.size, z)])
    faces = []
    for i in range(n - 1):
        for j in range(n - 1):
            a, b, c, d = i * n + j, i * n + j + 1, (i + 1) * n + j, (i + 1) * n + j + 1
            faces += [(a, b, c), (b, d, c)]
    return v, np.array(faces)


def test_tip_depth_plane_signed():
    v, f = _plane(250.0)
    normals = np.tile([0.0, 0.0, -1.0], (len(v), 1))
    assert tip_depth_mm(np.array([3.0, 2.0, 253.0]), v, normals) == pytest.approx(3.0)
    assert tip_depth_mm(np.array([3.0, 2.0, 240.0]), v, normals) == pytest.approx(-10.0)
    # faces: the normal orientation is worked out, whatever the winding
    assert tip_depth_mm(np.array([3.0, 2.0, 253.0]), v, f) == pytest.approx(3.0)
    assert tip_depth_mm(np.array([3.0, 2.0, 253.0]), v, f[:, ::-1]) == pytest.approx(3.0)


# ------------------------------------------------------------------------------------------- noise model
def test_position_noise_from_camera_formula():
    s = position_noise_from_camera(focal_px=900.0, baseline_mm=65.0, depth_mm=350.0, centroid_sigma_px=0.1)
    assert s == pytest.approx(350.0**2 * math.sqrt(2) * 0.1 / (900 * 65))
    # twice the resolution (focal length in px) halves the noise
    s2 = position_noise_from_camera(focal_px=1800.0, baseline_mm=65.0, depth_mm=350.0, centroid_sigma_px=0.1)
    assert s2 == pytest.approx(s / 2)
    with pytest.raises(ValueError, match="baseline_mm: expected > 0"):
        position_noise_from_camera(focal_px=900.0, baseline_mm=0.0, depth_mm=350.0)


def test_tool_rotation_noise_scales_with_position_noise():
    r1 = tool_rotation_noise_rad(TOOL, 0.1)
    assert r1 > 0
    assert tool_rotation_noise_rad(TOOL, 0.3) == pytest.approx(3 * r1)


# ------------------------------------------------------------------------------------------- config
@pytest.mark.parametrize(
    ("kwargs", "match"),
    [
        ({"max_age_ms": 0}, r"SteeringConfig.max_age_ms: expected a finite number > 0"),
        ({"min_confidence": 1.5}, r"SteeringConfig.min_confidence: expected 0..1"),
        ({"rate_limit_deg_s": -1.0}, r"SteeringConfig.rate_limit_deg_s"),
        ({"cone_deg": math.nan}, r"SteeringConfig.cone_deg"),
        ({"smoothing": "kalman"}, r"SteeringConfig.smoothing: expected"),
        ({"noise_source": "guess"}, r"SteeringConfig.noise_source: expected"),
        ({"az_range_deg": (10.0, -10.0)}, r"SteeringConfig.az_range_deg: expected lo < hi"),
        ({"el_range_deg": (5.0, 45.0)}, r"SteeringConfig.el_range_deg: expected the range to contain 0"),
        ({"position_noise_mm": -0.1}, r"SteeringConfig.position_noise_mm: expected a finite number >= 0"),
    ],
)
def test_config_rejects(kwargs, match):
    with pytest.raises(ValueError, match=match):
        SteeringConfig(**kwargs)


# ------------------------------------------------------------------------------------------- step helpers
FAST = SteeringConfig(smoothing="off", rate_limit_deg_s=1e6)
LESION_AHEAD = np.array([0.0, 0.0, 400.0])
POSE = _T(t=(0.0, 0.0, 100.0))  # gear centre at z = 100, tip at z = 200
S0 = SteeringState(last_t=10.0)  # as after one earlier step at t = 10 s (the rate limit has a time base)


def _inp(**kw) -> SteeringInput:
    base = dict(
        t_now=10.05,
        result_t_capture=10.0,
        T_camera_tool=POSE,
        tool=TOOL,
        lesion_mm=LESION_AHEAD,
        confidence=0.9,
        device_az_deg=0.0,
        device_el_deg=0.0,
        button=True,
        link_up=True,
    )
    base.update(kw)
    return SteeringInput(**base)


def _lesion_at(az: float, el: float, dist: float = 200.0, pose=POSE, dev=(0.0, 0.0)) -> np.ndarray:
    T_cd = T_camera_device(pose, TOOL, *dev)
    return (T_cd @ np.append(direction(az, el) * dist, 1.0))[:3]


def test_all_gates_open_sends():
    _, d = step(S0, _inp(), FAST)
    assert d.send and d.reason == ""
    assert d.phase == "positioning"
    assert (d.az_deg, d.el_deg) == pytest.approx((0.0, 0.0))
    assert d.aligned and d.distance_mm == pytest.approx(200.0)


# one test per gate: exactly one input is bad, the reason names it
@pytest.mark.parametrize(
    ("kw", "reason"),
    [
        ({"enabled": False}, "disabled"),
        ({"link_up": False}, "link-down"),
        ({"device_az_deg": None, "device_el_deg": None}, "no-device-status"),
        ({"T_camera_tool": None}, "no-tool"),
        ({"tool": None}, "no-tool"),
        ({"T_camera_tool": np.full((4, 4), np.nan)}, "no-tool"),
        ({"lesion_mm": None}, "no-lesion"),
        ({"lesion_mm": np.array([np.nan, 0.0, 1.0])}, "no-lesion"),
        ({"t_now": 10.201}, "stale"),
        ({"t_now": 9.7}, "stale"),  # result from the future: clocks mixed up
        ({"confidence": 0.49}, "low-confidence"),
        ({"confidence": math.nan}, "low-confidence"),
        ({"uncertain": "marker 3 may be a stray reflection"}, "tracking-uncertain"),
        ({"button": False}, "button-released"),
    ],
)
def test_gate_refuses_with_reason(kw, reason):
    _, d = step(S0, _inp(**kw), FAST)
    assert not d.send
    assert d.reason == reason
    assert reason in REASON_TEXT


def test_stale_threshold_is_max_age():
    _, d = step(S0, _inp(t_now=10.199), FAST)
    assert d.send
    _, d = step(S0, _inp(t_now=10.301), dataclasses.replace(FAST, max_age_ms=300.0))
    assert not d.send and d.reason == "stale"


def test_gated_decision_still_shows_the_aim():
    lesion = _lesion_at(20.0, 10.0)
    _, d = step(S0, _inp(lesion_mm=lesion, button=False), FAST)
    assert not d.send
    assert (d.az_deg, d.el_deg) == pytest.approx((20.0, 10.0))


# ------------------------------------------------------------------------------------------- clamp
@pytest.mark.parametrize(
    ("aim", "expected", "az_range"),
    [
        ((80.0, 0.0), (60.0, 0.0), (-60.0, 60.0)),
        ((-75.0, 10.0), (-60.0, 10.0), (-60.0, 60.0)),
        ((0.0, -60.0), (0.0, -40.0), (-90.0, 90.0)),
        ((30.0, 70.0), (30.0, 45.0), (-90.0, 90.0)),
        ((-20.0, 120.0), (-20.0, 45.0), (-90.0, 90.0)),
    ],
)
def test_clamp_to_device_ranges_and_flag(aim, expected, az_range):
    lesion = _lesion_at(*aim)
    _, d = step(S0, _inp(lesion_mm=lesion), dataclasses.replace(FAST, az_range_deg=az_range))
    assert d.send and d.clamped
    assert (d.az_deg, d.el_deg) == pytest.approx(expected, abs=1e-9)
    assert (d.aim_az_deg, d.aim_el_deg) == pytest.approx(aim, abs=1e-9)


def test_in_range_not_flagged():
    _, d = step(S0, _inp(lesion_mm=_lesion_at(89.0, 44.0)), FAST)
    assert not d.clamped and (d.az_deg, d.el_deg) == pytest.approx((89.0, 44.0))


# ------------------------------------------------------------------------------------------- rate limit
def test_rate_limit_steps_towards_target():
    cfg = SteeringConfig(smoothing="off", rate_limit_deg_s=30.0)
    lesion = _lesion_at(40.0, 0.0)
    state = SteeringState()
    cmds = []
    for k in range(80):
        t = 10.0 + 0.05 * k
        state, d = step(state, _inp(t_now=t + 0.01, result_t_capture=t, lesion_mm=lesion), cfg)
        assert d.send
        cmds.append((d.az_deg, d.el_deg))
    steps = np.hypot(*np.diff(np.array(cmds), axis=0).T)
    assert steps.max() <= 30.0 * 0.05 + 1e-9
    assert steps[1] == pytest.approx(1.5)
    assert cmds[-1] == pytest.approx((40.0, 0.0))


@settings(max_examples=40, deadline=None)
@given(
    st.lists(
        st.tuples(st.floats(-80, 80), st.floats(-35, 40), st.floats(0.005, 0.2)), min_size=2, max_size=20
    ),
    st.floats(5.0, 200.0),
)
def test_rate_limit_property(targets, rate):
    cfg = SteeringConfig(smoothing="off", rate_limit_deg_s=rate)
    state, t, prev = SteeringState(), 10.0, None
    for az, el, dt in targets:
        t += dt
        state, d = step(state, _inp(t_now=t, result_t_capture=t, lesion_mm=_lesion_at(az, el)), cfg)
        if prev is not None:
            assert math.hypot(d.az_deg - prev[0], d.el_deg - prev[1]) <= rate * dt + 1e-6
        assert -90 <= d.az_deg <= 90 and -40 <= d.el_deg <= 45
        prev = (d.az_deg, d.el_deg)


def test_first_command_after_gate_starts_from_device_angles():
    cfg = SteeringConfig(smoothing="off", rate_limit_deg_s=20.0)
    lesion = _lesion_at(30.0, 0.0, dev=(10.0, 0.0))
    state, _ = step(
        S0, _inp(t_now=10.0, result_t_capture=10.0, lesion_mm=lesion, device_az_deg=10.0, button=False), cfg
    )
    state, d = step(state, _inp(t_now=10.1, result_t_capture=10.1, lesion_mm=lesion, device_az_deg=10.0), cfg)
    assert d.send
    assert d.az_deg == pytest.approx(12.0)  # 20 deg/s x 0.1 s from where the device is


# ------------------------------------------------------------------------------------------- smoothing
def _jitter_run(cfg: SteeringConfig, sigma_mm: float, n: int = 300, seed: int = 1):
    rng = np.random.default_rng(seed)
    state = SteeringState()
    out, raw, alphas = [], [], []
    base = _lesion_at(10.0, 5.0, dist=250.0)
    for k in range(n):
        t = 10.0 + k / 30.0
        lesion = base + rng.normal(0, sigma_mm, 3)
        state, d = step(state, _inp(t_now=t + 0.01, result_t_capture=t, lesion_mm=lesion), cfg)
        out.append((d.az_deg, d.el_deg))
        raw.append((d.aim_az_deg, d.aim_el_deg))
        alphas.append(d.alpha)
    return np.array(out[50:]), np.array(raw[50:]), np.array(alphas[1:]), state


def test_smoothing_reduces_jitter_towards_target():
    cfg = SteeringConfig(position_noise_mm=0.5, jitter_target_deg=0.05, rate_limit_deg_s=1e6)
    out, raw, _, _ = _jitter_run(cfg, sigma_mm=0.5)
    assert out.std(axis=0).max() < 0.5 * raw.std(axis=0).min()
    assert np.abs(out.mean(axis=0) - [10.0, 5.0]).max() < 0.1  # no bias


def test_smoothing_strength_follows_noise():
    alphas = []
    for noise in (0.02, 0.2, 1.0):
        cfg = SteeringConfig(position_noise_mm=noise, rate_limit_deg_s=1e6)
        _, _, a, _ = _jitter_run(cfg, sigma_mm=0.0, n=5)
        alphas.append(a[0])
    assert alphas[0] > alphas[1] > alphas[2]  # more noise -> smaller factor -> stronger smoothing
    # no noise at all: no smoothing
    _, _, a, _ = _jitter_run(SteeringConfig(position_noise_mm=0.0), sigma_mm=0.0, n=3)
    assert a[0] == pytest.approx(1.0)


def test_measured_noise_source_tracks_actual_jitter():
    cfg = SteeringConfig(noise_source="measured", position_noise_mm=0.01, rate_limit_deg_s=1e6)
    *_, state_quiet = _jitter_run(cfg, sigma_mm=0.05)
    *_, state_noisy = _jitter_run(cfg, sigma_mm=1.0)
    # lesion jitter sigma (3-D) over the ~300 mm lever arm, per angular axis
    expected_noisy = 1.0 / 300.0
    assert math.sqrt(state_noisy.jitter_var_rad2) == pytest.approx(expected_noisy, rel=0.5)
    assert state_noisy.jitter_var_rad2 > 50 * state_quiet.jitter_var_rad2


def test_repeated_result_does_not_update_filter():
    cfg = SteeringConfig(position_noise_mm=0.5)
    state, _ = step(S0, _inp(), cfg)
    state2, d = step(state, _inp(t_now=10.08, lesion_mm=_lesion_at(20.0, 0.0)), cfg)  # same capture time
    assert math.isnan(d.alpha)
    assert state2.smoothed == state.smoothed


def test_fixed_and_off_smoothing():
    _, _, a, _ = _jitter_run(SteeringConfig(smoothing="off"), sigma_mm=0.0, n=3)
    assert a[0] == 1.0
    _, _, a, _ = _jitter_run(SteeringConfig(smoothing="fixed", smoothing_tau_s=0.1), sigma_mm=0.0, n=3)
    assert a[0] == pytest.approx(1 - math.exp(-(1 / 30) / 0.1))


# ------------------------------------------------------------------------------------------- aligned / target
def test_aligned_and_target_reached():
    _, d = step(S0, _inp(lesion_mm=_lesion_at(1.5, 0.0)), FAST)
    assert d.aligned and d.error_deg == pytest.approx(1.5)
    _, d = step(S0, _inp(lesion_mm=_lesion_at(3.0, 0.0)), FAST)
    assert not d.aligned
    tip = (POSE @ np.append(TOOL.tip_mm, 1.0))[:3]
    _, d = step(S0, _inp(lesion_mm=tip + [0.0, 1.0, 1.0]), FAST)
    assert d.target_reached and d.distance_mm == pytest.approx(math.sqrt(2))
    _, d = step(S0, _inp(lesion_mm=tip + [0.0, 0.0, 5.0]), FAST)
    assert not d.target_reached


# ------------------------------------------------------------------------------------------- phases
SKIN_V, SKIN_F = _plane(250.0, n=21, spacing=10.0)  # tip starts at z = 200, 50 mm outside


def _advance(state, depth_into_skin: float, cfg=FAST, t=10.0, lesion=None, dev=(0.0, 0.0)):
    """Needle pushed along camera z so that the tip is `depth_into_skin` past the skin plane."""
    pose = _T(t=(0.0, 0.0, 100.0 + 50.0 + depth_into_skin))
    inp = _inp(
        t_now=t + 0.01,
        result_t_capture=t,
        T_camera_tool=pose,
        lesion_mm=np.array([0.0, 0.0, 400.0]) if lesion is None else lesion,
        surface_vertices_mm=SKIN_V,
        surface_faces_or_normals=SKIN_F,
        device_az_deg=dev[0],
        device_el_deg=dev[1],
    )
    return step(state, inp, cfg)


def test_phase_positioning_then_insertion_with_hysteresis():
    cfg = dataclasses.replace(FAST, insertion_travel_mm=3.0, exit_margin_mm=1.0)
    state, d = _advance(SteeringState(), -20.0, cfg)
    assert d.phase == "positioning" and d.depth_mm == pytest.approx(-20.0)
    state, d = _advance(state, 1.0, cfg, t=10.1)  # through the skin, 1 mm travelled
    assert d.phase == "positioning" and state.entry_point is not None
    state, d = _advance(state, 2.5, cfg, t=10.2)
    assert d.phase == "positioning"
    state, d = _advance(state, 4.5, cfg, t=10.3)  # 3.5 mm past the entry point
    assert d.phase == "insertion" and d.cone_center is not None
    state, d = _advance(state, -0.5, cfg, t=10.4)  # pulled back, but not past the exit margin
    assert d.phase == "insertion"
    state, d = _advance(state, -1.5, cfg, t=10.5)
    assert d.phase == "positioning" and d.cone_center is None and state.entry_point is None


def test_skin_depth_given_directly():
    state, d = step(S0, _inp(skin_depth_mm=2.0), FAST)
    assert d.depth_mm == 2.0 and d.phase == "positioning"


def test_tracking_gap_keeps_insertion():
    state, _ = _advance(SteeringState(), 1.0)
    state, d = _advance(state, 5.0, t=10.1)
    assert d.phase == "insertion"
    state, d = step(state, _inp(T_camera_tool=None), FAST)
    assert d.phase == "idle" and not d.send
    state, d = _advance(state, 5.5, t=10.3)
    assert d.phase == "insertion"


def test_insertion_limits_commands_to_cone():
    cfg = dataclasses.replace(FAST, cone_deg=5.0)
    state, _ = _advance(SteeringState(), 1.0, cfg)
    state, d = _advance(state, 5.0, cfg, t=10.1)
    assert d.phase == "insertion"
    centre = d.cone_center
    # lesion moves 20 deg off: the command stops at the cone
    lesion = _lesion_at(20.0, 0.0, pose=_T(t=(0.0, 0.0, 156.0)))
    state, d = _advance(state, 6.0, cfg, t=10.2, lesion=lesion)
    assert d.send and d.clamped
    assert angle_between_deg(direction(*centre), direction(d.az_deg, d.el_deg)) == pytest.approx(
        5.0, abs=0.02
    )
    assert in_cone(d.az_deg, d.el_deg, centre, 5.0)


@settings(max_examples=40, deadline=None)
@given(
    st.tuples(st.floats(-60, 60), st.floats(-30, 35)),
    st.lists(
        st.tuples(st.floats(-170, 170), st.floats(-85, 85), st.floats(3.5, 30.0)), min_size=1, max_size=12
    ),
    st.floats(1.0, 10.0),
    st.sampled_from(["off", "noise"]),
)
def test_cone_property_insertion_commands_always_inside(dev, lesions, cone, smoothing):
    """Whatever the lesion does during insertion, every command stays within cone_deg of the insertion direction."""
    cfg = SteeringConfig(smoothing=smoothing, cone_deg=cone, rate_limit_deg_s=500.0)
    state, _ = _advance(SteeringState(), 1.0, cfg, dev=dev)
    state, d = _advance(state, 4.0, cfg, t=10.05, dev=dev)
    assert d.phase == "insertion"
    centre = d.cone_center
    t = 10.05
    for az, el, depth in lesions:
        t += 0.04
        pose = _T(t=(0.0, 0.0, 150.0 + depth))
        lesion = _lesion_at(az, el, pose=pose, dev=dev)
        state, d = _advance(state, depth, cfg, t=t, lesion=lesion, dev=dev)
        assert d.phase == "insertion" and d.send
        assert angle_between_deg(direction(*centre), direction(d.az_deg, d.el_deg)) <= cone + 1e-9
        assert in_cone(d.az_deg, d.el_deg, centre, cone)
        assert -90 <= d.az_deg <= 90 and -40 <= d.el_deg <= 45


@given(st.floats(-80, 80), st.floats(-35, 40), st.floats(-179, 179), st.floats(-89, 89), st.floats(0.5, 10))
def test_project_into_cone_property(caz, cel, az, el, cone):
    p_az, p_el, moved = project_into_cone(az, el, (caz, cel), cone)
    assert in_cone(p_az, p_el, (caz, cel), cone + 1e-9)
    if in_cone(az, el, (caz, cel), cone - 1e-6):  # strictly inside (on the boundary, rounding decides)
        assert not moved and (p_az, p_el) == (az, el)


def test_off_pivot_tool_geometry_in_step():
    """A tool with the gear centre off its origin: step aims from the gear centre, not the tool origin."""
    tool = TOOL_OFF
    rng = np.random.default_rng(3)
    T = _T(_random_rotation(rng), (10.0, -20.0, 300.0))
    lesion = (T_camera_device(T, tool, 5.0, -5.0) @ np.append(direction(25.0, 15.0) * 150.0, 1.0))[:3]
    _, d = step(
        S0, _inp(T_camera_tool=T, tool=tool, lesion_mm=lesion, device_az_deg=5.0, device_el_deg=-5.0), FAST
    )
    assert (d.az_deg, d.el_deg) == pytest.approx((25.0, 15.0), abs=1e-7)
    assert isinstance(tool, ToolDefinition)


def test_entering_insertion_holds_on_the_cone_centre():
    """The step that enters insertion centres the cone on the angles the device reports (the firmware centres
    its own on what it measures when MOD insertion arrives, not on its motion target) and holds there."""
    cfg = dataclasses.replace(FAST, cone_deg=5.0)
    lesion = _lesion_at(3.0, 2.0, pose=_T(t=(0.0, 0.0, 151.0)))
    state, d0 = _advance(SteeringState(last_t=9.9), 1.0, cfg, lesion=lesion)
    assert d0.phase == "positioning" and d0.send
    state, d = _advance(state, 5.0, cfg, t=10.1, lesion=lesion, dev=(1.234, -0.567))
    assert d.phase == "insertion"
    assert d.cone_center == (1.23, -0.57)
    assert (d.az_deg, d.el_deg) == pytest.approx(d.cone_center)


def test_insertion_uses_the_cone_the_device_reports():
    cfg = dataclasses.replace(FAST, cone_deg=5.0)
    state, _ = _advance(SteeringState(), 1.0, cfg)
    state, d = _advance(state, 5.0, cfg, t=10.1)
    assert d.phase == "insertion"
    lesion = _lesion_at(20.0, 0.0, pose=_T(t=(0.0, 0.0, 156.0)))
    inp = _inp(t_now=10.25, result_t_capture=10.2, T_camera_tool=_T(t=(0.0, 0.0, 156.0)), lesion_mm=lesion,
               skin_depth_mm=6.0, device_cone_deg=(2.0, 1.0))  # fmt: skip
    state, d = step(state, inp, cfg)
    assert d.cone_center == (2.0, 1.0)
    assert d.send and in_cone(d.az_deg, d.el_deg, (2.0, 1.0), 5.0)


def test_a_faulted_device_is_not_steered_and_the_decision_says_why():
    text = "device fault: encoder stuck; motors off until the device is reset"
    _, d = step(S0, _inp(device_fault="encoder-stuck", device_refusal=text), FAST)
    assert not d.send and d.reason == "device-fault" and d.fault == "encoder-stuck"
    assert d.message == text
    _, d = step(S0, _inp(device_fault="stall", T_camera_tool=None), FAST)  # also without a tool in view
    assert d.reason == "device-fault" and d.message == "device fault: stall"


def test_a_read_only_device_is_not_steered():
    text = "device speaks protocol 1, the host needs 2: read-only, no steering (update the firmware)"
    _, d = step(S0, _inp(device_refusal=text), FAST)
    assert not d.send and d.reason == "device-refused" and d.message == text and d.fault == ""
    _, d = step(S0, _inp(), FAST)
    assert d.send and d.message == ""


def test_the_device_gear_layout_decides_the_aim():
    lesion = (
        T_camera_device(POSE, TOOL, 0.0, 0.0) @ np.append(direction(30.0, 20.0, "az-carrier") * 200, 1)
    )[:3]
    _, d = step(S0, _inp(lesion_mm=lesion, device_gear="az-carrier"), FAST)
    assert (d.aim_az_deg, d.aim_el_deg) == pytest.approx((30.0, 20.0))
    _, d = step(S0, _inp(lesion_mm=lesion), FAST)  # read as the reference build, the same lesion is elsewhere
    assert abs(d.aim_az_deg - 30.0) > 1.0


def test_step_indexes_the_skin_once_and_matches_the_brute_force():
    v, f = _plane(250.0, n=41, spacing=5.0)
    state = SteeringState()
    depths = []
    for k, z in enumerate((240.0, 249.0, 251.5, 254.0)):
        pose = _T(t=(0.0, 0.0, z - 100.0))
        warped = v + np.array([0.0, 0.0, 0.3 * k])  # the mesh moves, its faces stay
        inp = _inp(t_now=10.05 + k, result_t_capture=10.0 + k, T_camera_tool=pose, surface_vertices_mm=warped,
                   surface_faces_or_normals=f)  # fmt: skip
        state, d = step(state, inp, FAST)
        depths.append((d.depth_mm, tip_depth_mm(np.array([0.0, 0.0, z]), warped, f)))
        if k == 0:
            index = state.skin_index
        assert state.skin_index is index  # built once for this mesh
    assert [a for a, _ in depths] == [b for _, b in depths]


def test_uncertain_tracking_is_never_steered_on_and_the_decision_says_why():
    reason = "marker 4 has two stand-ins 2.5 mm apart"
    _, d = step(S0, _inp(uncertain=reason, confidence=0.99), FAST)
    assert not d.send and d.reason == "tracking-uncertain"
    assert d.message == f"tracking uncertain: {reason}"
    _, d = step(S0, _inp(uncertain="", confidence=0.99), FAST)
    assert d.send


def test_angle_between_is_the_vector_formula_and_robust_near_0_and_180():
    """`angle_between_deg` (on floats, for cost) against atan2(|a x b|, a . b) with numpy, incl. near-parallel
    and near-opposite pairs, lists and arrays."""
    rng = np.random.default_rng(7)
    for _ in range(300):
        a = rng.normal(size=3) * rng.uniform(0.01, 100)
        b = a * rng.choice([1.0, -1.0]) + rng.normal(size=3) * rng.choice([1e-9, 1e-4, 1.0])
        want = np.degrees(np.arctan2(np.linalg.norm(np.cross(a, b)), a @ b))
        assert angle_between_deg(a, b) == pytest.approx(want, abs=1e-9)
        assert angle_between_deg(list(a), tuple(b)) == angle_between_deg(a, b)
    assert angle_between_deg([1, 0, 0], [1, 0, 0]) == 0.0
    assert angle_between_deg([1, 0, 0], [-1, 0, 0]) == 180.0
    assert angle_between_deg([1, 0, 0], [0, 2, 0]) == 90.0
