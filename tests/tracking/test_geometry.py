"""tracking/geometry.py: Kabsch (proper and mirrored), 4x4 transforms, unit vectors, tilts."""

from __future__ import annotations

import math

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from scipy.spatial.transform import Rotation

from tracking.geometry import (
    apply_transform,
    homogeneous,
    invert_transform,
    kabsch,
    pairwise_distances,
    perpendicular_basis,
    tilt,
    unit,
)

seeds = st.integers(min_value=0, max_value=2**31 - 1)


def _pose(rng: np.random.Generator) -> np.ndarray:
    return homogeneous(Rotation.random(random_state=rng).as_matrix(), rng.uniform(-300, 300, 3))


@settings(max_examples=40, deadline=None)
@given(seeds)
def test_transform_times_inverse_is_identity(seed):
    T = _pose(np.random.default_rng(seed))
    assert np.allclose(T @ invert_transform(T), np.eye(4), atol=1e-10)
    assert np.allclose(invert_transform(T) @ T, np.eye(4), atol=1e-10)


@settings(max_examples=40, deadline=None)
@given(seeds)
def test_kabsch_recovers_a_known_pose_without_reflection(seed):
    rng = np.random.default_rng(seed)
    moving = rng.uniform(-50, 50, (5, 3))
    T = _pose(rng)
    r, t, rms = kabsch(apply_transform(T, moving), moving)
    assert np.allclose(homogeneous(r, t), T, atol=1e-8)
    assert np.linalg.det(r) == pytest.approx(1.0)
    assert rms < 1e-8


def test_kabsch_never_returns_a_reflection_but_mirrored_fits_one():
    rng = np.random.default_rng(3)
    moving = rng.uniform(-50, 50, (6, 3))
    mirror = moving * np.array([1.0, 1.0, -1.0])
    r, _, rms = kabsch(mirror, moving)
    assert np.linalg.det(r) == pytest.approx(1.0)
    assert rms > 1.0  # a rotation cannot fit a mirror image of a non-planar set
    r_m, _, rms_m = kabsch(mirror, moving, mirrored=True)
    assert np.linalg.det(r_m) == pytest.approx(-1.0)
    assert rms_m < 1e-8


def test_apply_transform_keeps_the_shape_of_one_point():
    T = homogeneous(np.eye(3), [1.0, 2.0, 3.0])
    assert apply_transform(T, np.zeros(3)).shape == (3,)
    assert np.allclose(apply_transform(T, np.zeros((2, 3))), [[1, 2, 3], [1, 2, 3]])


def test_unit_rejects_zero_length():
    with pytest.raises(ValueError, match="non-zero finite vector"):
        unit(np.zeros(3))


@settings(max_examples=30, deadline=None)
@given(seeds, st.floats(0.0, 90.0), st.floats(0.0, 2 * math.pi))
def test_tilt_turns_by_the_asked_angle(seed, angle, azimuth):
    d = unit(np.random.default_rng(seed).normal(size=3))
    out = tilt(d, angle, azimuth)
    assert np.linalg.norm(out) == pytest.approx(1.0)
    assert math.degrees(math.acos(np.clip(out @ d, -1, 1))) == pytest.approx(angle, abs=1e-6)
    u, v = perpendicular_basis(d)
    assert np.allclose(np.cross(u, v), d, atol=1e-12)


def test_pairwise_distances_are_symmetric_with_zero_diagonal():
    p = np.array([[0.0, 0, 0], [3, 4, 0], [0, 0, 12]])
    d = pairwise_distances(p)
    assert np.allclose(d, d.T)
    assert np.allclose(np.diag(d), 0)
    assert d[0, 1] == pytest.approx(5.0)


@pytest.mark.parametrize("mirrored", [False, True])
def test_kabsch_of_stacked_sets_equals_one_fit_per_set(mirrored):
    rng = np.random.default_rng(5)
    moving = rng.uniform(-40, 40, (6, 4, 3))
    fixed = np.stack([apply_transform(_pose(rng), m) for m in moving]) + rng.normal(0, 0.3, (6, 4, 3))
    fixed[2, :, 0] *= -1.0  # one set is best fitted by a reflection
    r, t, rms = kabsch(fixed, moving, mirrored=mirrored)
    assert r.shape == (6, 3, 3) and t.shape == (6, 3) and rms.shape == (6,)
    for b in range(6):
        rb, tb, eb = kabsch(fixed[b], moving[b], mirrored=mirrored)
        np.testing.assert_allclose(r[b], rb, atol=1e-12)
        np.testing.assert_allclose(t[b], tb, atol=1e-9)
        assert rms[b] == pytest.approx(eb, abs=1e-9)
        assert np.linalg.det(r[b]) == pytest.approx(-1.0 if mirrored else 1.0)


def test_spaced_points_keeps_the_gap_and_says_when_it_cannot():
    from tracking.geometry import pairwise_distances, spaced_points

    rng = np.random.default_rng(3)
    pts = spaced_points(lambda: rng.uniform(-50, 50, 3), 12, 15.0, tries=10_000)
    d = pairwise_distances(pts)
    assert pts.shape == (12, 3) and d[np.triu_indices(12, 1)].min() >= 15.0
    rejected = iter(
        [None, np.zeros(3), np.zeros(3), np.ones(3) * 20]
    )  # None and a too-close point are skipped
    assert np.array_equal(
        spaced_points(lambda: next(rejected), 2, 5.0, tries=4), [np.zeros(3), np.ones(3) * 20]
    )
    assert spaced_points(lambda: rng.uniform(-1, 1, 3), 5, 10.0, tries=200) is None  # a 2 mm cube holds one


@pytest.mark.parametrize("mirrored", [False, True])
def test_one_kabsch_fit_gives_the_floats_of_a_batch_of_one(mirrored):
    # the one-set path is a cost shortcut of the batched fit (LAPACK through scipy, the batch through numpy): the same
    # floats to rounding, every layout (bit for bit where both link the same LAPACK build, as the pinned wheels do)
    rng = np.random.default_rng(11)
    for k in range(300):
        n = int(rng.integers(3, 40))
        moving = rng.uniform(-60, 60, (n, 3))
        if k % 5 == 0:
            moving[:, 2] = 0.0  # coplanar
        fixed = apply_transform(_pose(rng), moving) + rng.normal(0, rng.uniform(0, 3), (n, 3))
        if k % 7 == 0:
            fixed[:, 0] *= -1.0  # best fitted by a reflection
        r1, t1, e1 = kabsch(fixed, moving, mirrored=mirrored)
        rb, tb, eb = kabsch(fixed[None], moving[None], mirrored=mirrored)
        np.testing.assert_allclose(r1, rb[0], rtol=0, atol=1e-12)
        np.testing.assert_allclose(t1, tb[0], rtol=0, atol=1e-10)
        assert abs(e1 - float(eb[0])) <= 1e-10
        assert isinstance(e1, float)


def test_svd3_is_numpys_svd_and_numpys_error_on_nan():
    # the same LAPACK routine as numpy's; bit for bit only where numpy and scipy link the same LAPACK build, so the
    # test holds to rounding: the same singular values, an exact factorisation, the same singular subspaces
    from tracking.geometry import svd3

    rng = np.random.default_rng(3)
    for k in range(500):
        h = rng.normal(size=(3, 3)) * 10.0 ** rng.uniform(-4, 5)
        if k % 9 == 0:
            h[:, 2] = h[:, 0]  # rank deficient
        u, s, vt = svd3(h)
        u_np, s_np, vt_np = np.linalg.svd(h)
        scale = s_np[0]
        np.testing.assert_allclose(s, s_np, rtol=0, atol=1e-12 * scale)
        np.testing.assert_allclose(u @ np.diag(s) @ vt, h, rtol=0, atol=1e-12 * scale)
        np.testing.assert_allclose(u.T @ u, np.eye(3), atol=1e-12)
        np.testing.assert_allclose(vt @ vt.T, np.eye(3), atol=1e-12)
        for i in range(2 if k % 9 == 0 else 3):  # a distinct singular value: its vectors agree up to sign
            assert abs(abs(u[:, i] @ u_np[:, i]) - 1.0) < 1e-9 and abs(abs(vt[i] @ vt_np[i]) - 1.0) < 1e-9
        np.testing.assert_allclose(svd3(h, compute_uv=False), s_np, rtol=0, atol=1e-12 * scale)
    with pytest.raises(np.linalg.LinAlgError):
        svd3(np.full((3, 3), np.nan))
    h32 = rng.normal(size=(3, 3)).astype(np.float32)  # not float64: numpy's own call (its single precision)
    assert svd3(h32)[1].dtype == np.float32


def test_eigvalsh_is_numpys_on_views_and_nan():  # to rounding: see the svd3 test
    from tracking.geometry import eigvalsh

    rng = np.random.default_rng(4)
    for _k in range(500):
        j = rng.normal(size=(int(rng.integers(3, 30)), 6)) * 10.0 ** rng.uniform(-3, 3)
        a = j.T @ j
        tol = 1e-12 * np.abs(np.linalg.eigvalsh(a)).max()
        np.testing.assert_allclose(eigvalsh(a), np.linalg.eigvalsh(a), rtol=0, atol=tol)
        np.testing.assert_allclose(
            eigvalsh(a[:3, :3]), np.linalg.eigvalsh(a[:3, :3]), rtol=0, atol=tol
        )  # a view
    bad = np.full((3, 3), np.nan)
    try:
        want = np.linalg.eigvalsh(bad)
    except np.linalg.LinAlgError:
        with pytest.raises(np.linalg.LinAlgError):
            eigvalsh(bad)
    else:
        np.testing.assert_array_equal(eigvalsh(bad), want)


def test_kabschs_float_determinant_has_numpys_sign_on_svd_rotations():
    # kabsch's reflection guard takes the sign of det(V U^T) in plain floats: on the orthogonal products of SVD
    # factors (degenerate inputs included) it is numpy's sign, and the value is +-1 to rounding
    from tracking.geometry import _det3

    rng = np.random.default_rng(5)
    for k in range(2000):
        h = rng.normal(size=(3, 3)) * 10.0 ** rng.uniform(-6, 6)
        if k % 4 == 0:
            h[:, 2] = h[:, 0] * rng.uniform(-2, 2)  # rank deficient: an arbitrary last singular vector
        if k % 4 == 1:
            h[2] = 0.0
        u, _, vt = np.linalg.svd(h)
        r = vt.T @ u.T
        got, want = _det3(r), float(np.linalg.det(r))
        assert (got < 0) == (want < 0) and abs(abs(got) - 1.0) < 1e-12
