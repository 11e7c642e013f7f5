"""The elastic body spline (Davis, Khotanzad, Flamig and Harms, IEEE TMI 16(3), 1997): a point-based spline
derived from the Navier equation of a homogeneous isotropic elastic body.

Kernel (3 x 3): G(x) = r (alpha r^2 I - 3 x x^T), r = |x|, alpha = 12 (1 - nu) - 1 (nu the Poisson ratio; soft
tissue is nearly incompressible, nu ~ 0.45-0.49). Unlike the TPS's scalar kernel it couples the displacement
components the way an elastic body does. It is not rotation-equivariant (G depends on directions in the MRI
frame), so it is fitted to the markers' residual displacements after a rigid pre-alignment (Kabsch), with an
affine part: u(x) = sum_j G(x - c_j) w_j + A [1, x].

With the marker distances precomputed (the TPS's `distances_mm`), evaluating u at V points is a few (V, n)
array operations: sum_j r_j (alpha r_j^2 w_j - 3 (x - c_j)((x - c_j) . w_j)).
"""

from __future__ import annotations

import numpy as np
from scipy.spatial.distance import cdist

from tracking.kernel import affine_basis

DEFAULT_POISSON = 0.45


def ebs_alpha(poisson_ratio: float) -> float:
    if not 0.0 <= poisson_ratio < 0.5:
        raise ValueError(f"poisson_ratio: expected 0 <= nu < 0.5, got {poisson_ratio!r}")
    return 12.0 * (1.0 - poisson_ratio) - 1.0


def ebs_kernel(
    points: np.ndarray, centres: np.ndarray, *, poisson_ratio: float = DEFAULT_POISSON
) -> np.ndarray:
    """(3K, 3n) kernel matrix: block (i, j) = G(points_i - centres_j)."""
    a = ebs_alpha(poisson_ratio)
    p = np.asarray(points, dtype=np.float64).reshape(-1, 3)
    c = np.asarray(centres, dtype=np.float64).reshape(-1, 3)
    x = p[:, None, :] - c[None, :, :]  # (K, n, 3)
    r = np.linalg.norm(x, axis=2)
    g = (a * r**3)[:, :, None, None] * np.eye(3) - 3.0 * r[:, :, None, None] * x[:, :, :, None] * x[
        :, :, None, :
    ]
    return np.transpose(g, (0, 2, 1, 3)).reshape(3 * len(p), 3 * len(c))


def ebs_displacement(
    points: np.ndarray,
    centres: np.ndarray,
    weights: np.ndarray,
    affine: np.ndarray,
    *,
    poisson_ratio: float = DEFAULT_POISSON,
    distances_mm: np.ndarray | None = None,
) -> np.ndarray:
    """u at points (K, 3): kernel weights (n, 3), affine (4, 3) on [1, x, y, z]; distances_mm (K, n) optional."""
    a = ebs_alpha(poisson_ratio)
    p = np.asarray(points, dtype=np.float64).reshape(-1, 3)
    r = cdist(p, centres) if distances_mm is None else distances_mm
    s = p @ weights.T - np.sum(centres * weights, axis=1)[None, :]  # (x - c_j) . w_j, (K, n)
    rs = r * s
    u = a * (r**3) @ weights - 3.0 * (p * rs.sum(axis=1, keepdims=True) - rs @ centres)
    return u + affine[0] + p @ affine[1:]


def ebs_polynomial(points: np.ndarray) -> np.ndarray:
    return affine_basis(points)
