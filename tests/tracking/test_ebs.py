"""tracking/ebs.py and the "ebs" registration mode: the elastic body spline (Davis et al. 1997)."""

from __future__ import annotations

import numpy as np
import pytest
from scipy.spatial.distance import cdist
from scipy.spatial.transform import Rotation

from tracking.ebs import ebs_alpha, ebs_displacement, ebs_kernel
from tracking.geometry import apply_transform, homogeneous
from tracking.registration import fit_breast


def _markers(rng: np.random.Generator, n: int = 10) -> np.ndarray:
    d = rng.normal(size=(n, 3))
    d /= np.linalg.norm(d, axis=1, keepdims=True)
    d[:, 1] = np.abs(d[:, 1]) + 0.2
    return d * [70.0, 60.0, 60.0]


def test_kernel_is_davis_form_and_symmetric():
    x = np.array([[3.0, -4.0, 12.0]])
    g = ebs_kernel(x, np.zeros((1, 3)), poisson_ratio=0.25)
    r = 13.0
    alpha = 12 * (1 - 0.25) - 1
    assert np.allclose(g, r * (alpha * r * r * np.eye(3) - 3.0 * np.outer(x[0], x[0])))
    c = _markers(np.random.default_rng(0), 6)
    K = ebs_kernel(c, c)  # noqa: N806
    assert np.allclose(K, K.T)
    assert ebs_alpha(0.49) == pytest.approx(12 * 0.51 - 1)
    with pytest.raises(ValueError, match=r"poisson_ratio: expected 0 <= nu < 0.5, got 0.5"):
        ebs_alpha(0.5)


def test_fast_evaluation_matches_the_kernel_matrix():
    rng = np.random.default_rng(1)
    c = _markers(rng, 7)
    w = rng.normal(size=(7, 3))
    aff = rng.normal(size=(4, 3)) * 0.01
    p = rng.uniform(-50, 50, (40, 3))
    direct = (ebs_kernel(p, c) @ w.reshape(-1)).reshape(-1, 3) + aff[0] + p @ aff[1:]
    assert np.allclose(ebs_displacement(p, c, w, aff), direct)
    assert np.allclose(ebs_displacement(p, c, w, aff, distances_mm=cdist(p, c)), direct)


def test_ebs_interpolates_and_reproduces_affine_maps_exactly():
    rng = np.random.default_rng(2)
    src = _markers(rng)
    A = np.eye(3) + 0.05 * rng.normal(size=(3, 3))  # noqa: N806
    T = homogeneous(Rotation.from_rotvec([0.2, -0.3, 0.1]).as_matrix(), np.array([5.0, -3.0, 400.0]))  # noqa: N806
    dst = apply_transform(T, src @ A.T + [1.0, 2.0, 3.0])
    reg = fit_breast(src, dst, mode="ebs")
    assert reg.mode == "ebs" and not reg.fell_back
    assert np.allclose(reg.apply(src), dst, atol=1e-6)
    p = rng.uniform(-40, 40, (20, 3))
    assert np.allclose(reg.apply(p), apply_transform(T, p @ A.T + [1.0, 2.0, 3.0]), atol=1e-6)


def test_ebs_falls_back_to_rigid_with_few_markers():
    rng = np.random.default_rng(3)
    src = _markers(rng, 4)
    reg = fit_breast(src, src + 1.0, mode="ebs")
    assert reg.mode == "rigid" and reg.fell_back and "EBS needs >= 5 markers, 4 found" in reg.message


def test_ebs_expected_error_from_noise_matches_monte_carlo():
    rng = np.random.default_rng(4)
    src = _markers(rng)
    dst = src + rng.normal(0, 2.0, src.shape)
    lesion = np.array([5.0, 20.0, -3.0])
    reg = fit_breast(src, dst, mode="ebs")
    analytic = reg.lesion_error(src, lesion, fle_mm=0.5)
    sigma = 0.5 / np.sqrt(3)
    base = reg.apply(lesion)
    sq = [
        np.sum((fit_breast(src, dst + rng.normal(0, sigma, dst.shape), mode="ebs").apply(lesion) - base) ** 2)
        for _ in range(300)
    ]
    assert analytic == pytest.approx(np.sqrt(np.mean(sq)), rel=0.15)
