"""tracking/registration.py: Kabsch, TPS (against scipy), fallbacks, expected lesion error."""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from scipy.interpolate import RBFInterpolator
from scipy.spatial.transform import Rotation

from tracking.geometry import apply_transform
from tracking.registration import (
    expected_lesion_error,
    fit_breast,
    fit_rigid,
    rigid_tre_rms,
    tps_weights,
)

seeds = st.integers(min_value=0, max_value=2**31 - 1)


def _markers(rng: np.random.Generator, n: int = 9) -> np.ndarray:
    """Markers on a dome (breast-like), MRI mm."""
    theta = rng.uniform(0, 2 * np.pi, n)
    phi = rng.uniform(0.2, 1.2, n)
    r = 60.0
    return np.c_[r * np.sin(phi) * np.cos(theta), r * np.cos(phi), r * np.sin(phi) * np.sin(theta)]


def _pose(rng: np.random.Generator) -> np.ndarray:
    T = np.eye(4)
    T[:3, :3] = Rotation.random(random_state=rng.integers(1 << 31)).as_matrix()
    T[:3, 3] = rng.uniform(-300, 300, 3)
    return T


@settings(max_examples=40, deadline=None)
@given(seeds)
def test_fit_rigid_recovers_a_known_pose_and_reports_its_residuals(seed):
    """The geometry's Kabsch is tested in test_geometry; here what fit_rigid adds: FRE and per-point residuals."""
    rng = np.random.default_rng(seed)
    moving = rng.uniform(-50, 50, (6, 3))
    T = _pose(rng)
    assert np.allclose(fit_rigid(apply_transform(T, moving), moving).T_fixed_moving, T, atol=1e-8)
    fixed = apply_transform(T, moving) + rng.normal(0.0, 0.2, moving.shape)
    fit = fit_rigid(fixed, moving)
    residuals = np.linalg.norm(fixed - apply_transform(fit.T_fixed_moving, moving), axis=1)
    assert np.allclose(fit.residuals_mm, residuals, atol=1e-9)
    assert fit.fre_mm == pytest.approx(np.sqrt(np.mean(residuals**2)), abs=1e-9)
    assert np.allclose(fit.T_fixed_moving[:3, :3], T[:3, :3], atol=0.05)


@settings(max_examples=40, deadline=None)
@given(seeds, st.sampled_from([0.0, 0.5, 5.0]))
def test_tps_reproduces_affine_maps_exactly(seed, smoothing):
    rng = np.random.default_rng(seed)
    src = _markers(rng)
    A = np.eye(3) + rng.uniform(-0.3, 0.3, (3, 3))
    t = rng.uniform(-100, 100, 3)
    reg = fit_breast(src, src @ A.T + t, smoothing=smoothing)
    assert reg.mode == "tps"
    q = rng.uniform(-80, 80, (50, 3))
    assert np.allclose(reg.apply(q), q @ A.T + t, atol=1e-6)


def test_reflection_guard():
    # a non-planar point set and its mirror image: the unconstrained SVD solution is a reflection (det -1);
    # Kabsch with the guard must return a proper rotation instead (with a large residual).
    moving = np.array([[0, 0, 0], [10, 0, 0], [0, 20, 0], [0, 0, 30.0]])
    fixed = moving * [-1, 1, 1]
    a, b = moving - moving.mean(0), fixed - fixed.mean(0)
    u, _, vt = np.linalg.svd(a.T @ b)
    assert np.linalg.det(vt.T @ u.T) < 0  # the unguarded answer would be a reflection
    fit = fit_rigid(fixed, moving)
    assert np.linalg.det(fit.T_fixed_moving[:3, :3]) == pytest.approx(1.0)
    assert fit.fre_mm > 1.0


@pytest.mark.parametrize(
    ("fixed", "moving", "pattern"),
    [
        (np.zeros((4, 2)), np.zeros((4, 2)), r"fixed: expected shape \(N, 3\), got \(4, 2\)"),
        (np.zeros((2, 3)), np.zeros((2, 3)), r"fixed: expected at least 3 points, got 2"),
        (np.zeros((4, 3)), np.zeros((5, 3)), r"same shape, got \(4, 3\) and \(5, 3\)"),
        (np.full((4, 3), np.nan), np.zeros((4, 3)), r"fixed: contains NaN or inf"),
        (np.zeros((4, 3)), np.c_[np.arange(4.0), np.zeros(4), np.zeros(4)], r"moving: points are collinear"),
    ],
)
def test_fit_rigid_validation(fixed, moving, pattern):
    with pytest.raises(ValueError, match=pattern):
        fit_rigid(fixed, moving)


@pytest.mark.parametrize("smoothing", [0.0, 3.0])
def test_tps_matches_scipy_rbfinterpolator(smoothing):
    rng = np.random.default_rng(1)
    src = _markers(rng, 10)
    dst = apply_transform(_pose(rng), src) + rng.normal(0, 3, src.shape)
    reg = fit_breast(src, dst, smoothing=smoothing)
    q = rng.uniform(-80, 80, (2000, 3))
    ref = RBFInterpolator(src, dst, kernel="linear", degree=1, smoothing=smoothing)(q)
    assert np.allclose(reg.apply(q), ref, atol=1e-8)
    if smoothing == 0:
        assert np.allclose(reg.apply(src), dst, atol=1e-8) and reg.fre_mm < 1e-8
    else:
        assert reg.fre_mm > 0.01
    assert reg.rigid_fre_mm > 1.0


def test_missing_markers_are_ignored():
    rng = np.random.default_rng(2)
    src = _markers(rng, 9)
    dst = apply_transform(_pose(rng), src) + rng.normal(0, 2, src.shape)
    holes = dst.copy()
    holes[[1, 4]] = np.nan
    reg = fit_breast(src, holes)
    ref = fit_breast(np.delete(src, [1, 4], 0), np.delete(dst, [1, 4], 0))
    q = rng.uniform(-50, 50, (20, 3))
    assert reg.n_markers == 7 and not reg.used[1] and not reg.used[4]
    assert np.allclose(reg.apply(q), ref.apply(q))


def test_fewer_than_5_markers_falls_back_to_rigid_with_a_message():
    rng = np.random.default_rng(3)
    src = _markers(rng, 6)
    T = _pose(rng)
    dst = apply_transform(T, src)
    dst[[0, 2]] = np.nan
    reg = fit_breast(src, dst, mode="tps")
    assert reg.mode == "rigid" and reg.fell_back
    assert "TPS needs >= 5 markers, 4 found" in reg.message
    assert np.allclose(reg.apply(src), apply_transform(T, src), atol=1e-8)
    asked = fit_breast(src, dst, mode="rigid")
    assert asked.mode == "rigid" and not asked.fell_back and asked.message == ""


def test_coplanar_markers_fall_back():
    src = np.c_[np.random.default_rng(4).uniform(-50, 50, (6, 2)), np.zeros(6)]
    reg = fit_breast(src, src + 10.0)
    assert reg.mode == "rigid" and reg.fell_back and "coplanar" in reg.message


def test_fit_breast_validation():
    src = _markers(np.random.default_rng(5), 6)
    with pytest.raises(ValueError, match=r"markers_camera: expected shape \(6, 3\) like model_markers_mri"):
        fit_breast(src, src[:5])
    dst = src.copy()
    dst[:4] = np.nan
    with pytest.raises(ValueError, match="need at least 3 markers found, got 2"):
        fit_breast(src, dst)
    with pytest.raises(
        ValueError,
        match=r"mode: expected one of \('tps', 'rigid', 'ebs', 'fem', 'hybrid', 'select'\), got 'affine'",
    ):
        fit_breast(src, src, mode="affine")
    with pytest.raises(ValueError, match="smoothing: expected a number >= 0, got -1"):
        fit_breast(src, src, smoothing=-1)


def test_apply_single_point_and_shape_check():
    src = _markers(np.random.default_rng(6), 7)
    reg = fit_breast(src, src + 1.0)
    assert reg.apply(np.zeros(3)).shape == (3,)
    with pytest.raises(ValueError, match=r"points_mri: expected shape \(K, 3\) or \(3,\), got \(4, 2\)"):
        reg.apply(np.zeros((4, 2)))


def test_weights_are_a_partition_of_unity():
    src = _markers(np.random.default_rng(7), 8)
    b = tps_weights(src, np.random.default_rng(8).uniform(-40, 40, (5, 3)))
    assert np.allclose(b.sum(axis=1), 1.0)  # affine reproduction of constants


@pytest.mark.parametrize("mode", ["tps", "rigid"])
def test_expected_lesion_error_analytic_matches_monte_carlo(mode):
    rng = np.random.default_rng(9)
    src = _markers(rng, 9)
    dst = apply_transform(_pose(rng), src) + rng.normal(0, 2, src.shape)
    dst[3] = np.nan
    lesion = np.array([5.0, 25.0, -3.0])
    analytic = expected_lesion_error(src, dst, lesion, fle_mm=0.5, mode=mode)
    mc = expected_lesion_error(
        src, dst, lesion, fle_mm=0.5, mode=mode, method="montecarlo", n_samples=3000, seed=1
    )
    assert analytic == pytest.approx(mc, rel=0.08)
    assert 0.05 < analytic < 1.0
    # scales linearly with FLE
    assert expected_lesion_error(src, dst, lesion, fle_mm=1.0, mode=mode) == pytest.approx(
        2 * analytic, rel=1e-9
    )


def test_expected_error_grows_away_from_markers():
    src = _markers(np.random.default_rng(10), 8)
    near = rigid_tre_rms(src, src.mean(axis=0), fle_mm=1.0)
    far = rigid_tre_rms(src, src.mean(axis=0) + [0, 0, 300], fle_mm=1.0)
    assert near == pytest.approx(1.0 / np.sqrt(8))  # at the centroid TRE = FLE / sqrt(N)
    assert far > 3 * near
    assert expected_lesion_error(
        src, src, src.mean(axis=0) + [0, 0, 300], fle_mm=1.0
    ) > expected_lesion_error(src, src, src.mean(axis=0), fle_mm=1.0)


def test_expected_error_validation():
    src = _markers(np.random.default_rng(11), 6)
    with pytest.raises(ValueError, match="fle_mm: expected a number >= 0"):
        expected_lesion_error(src, src, np.zeros(3), fle_mm=-0.1)
    with pytest.raises(ValueError, match="lesion_mri: expected 3 finite numbers"):
        expected_lesion_error(src, src, np.zeros(2), fle_mm=0.3)


@pytest.mark.parametrize("smoothing", [0.0, 0.7])
def test_tps_model_error_equals_the_block_kernel_system(smoothing):
    # model_error's TPS shortcut (the scalar system, cached per marker set) against the 3n-block kernel system
    # that tracking.kernel solves for every elastic mode: the same number
    from tracking.registration import _tps_kernel_solution

    rng = np.random.default_rng(11)
    for _ in range(5):
        src = rng.uniform(-50, 50, (9, 3))
        dst = src @ Rotation.from_rotvec(rng.normal(0, 0.2, 3)).as_matrix().T + rng.normal(0, 1.5, (9, 3))
        dst[rng.integers(0, 9)] = np.nan
        reg = fit_breast(src, dst, mode="tps", smoothing=smoothing)
        lesion = rng.uniform(-30, 30, 3)
        sol = _tps_kernel_solution(src[reg.used], reg)
        kx = np.kron(-np.linalg.norm(src[reg.used] - lesion, axis=1)[None], np.eye(3))
        px = np.kron(np.r_[1.0, lesion][None], np.eye(3))
        block = float(np.sqrt(sol.amplitude() * sol.variance(kx, px, np.zeros((3, 3)))))
        assert block > 0
        assert reg.model_error(src, lesion) == pytest.approx(block, rel=1e-9)
        # the cached factorisation is shared, not changed, by a second fit to the same markers
        again = fit_breast(src, dst + rng.normal(0, 1.0, dst.shape), mode="tps", smoothing=smoothing)
        assert again.model_error(src, lesion) != reg.model_error(src, lesion)
        assert reg.model_error(src, lesion) == pytest.approx(block, rel=1e-9)
