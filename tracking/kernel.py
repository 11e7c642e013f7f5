"""The bordered kernel system that TPS, the elastic body spline and the FE registration all solve, with the
leave-one-marker-out residuals and the kriging variance that give each of them an expected model error.

A kernel registration of 3-D displacements d (n markers, stacked as 3n values, marker-major) is
    [[K + lam I, P], [P^T, 0]] [alpha; beta] = [d; 0],
K (3n, 3n) the kernel between the markers, P (3n, p) the polynomial part (affine for TPS/EBS, linearised rigid
for FE). The estimate at x is k_x alpha + p_x beta with k_x (3, 3n), p_x (3, p).

Read as a Gaussian process with covariance s^2 K (universal kriging), the same matrices give
- the leave-one-out residual of marker i (Dubrule 1983): e_i = B_ii^-1 alpha_i, B = top-left block of the
  inverse, with covariance s^2 B_ii^-1;
- the amplitude s^2 = mean_i(e_i^T B_ii e_i) / 3 (how much the markers disagree with the model);
- the prediction variance at x: s^2 trace(k_xx - [k_x p_x] M^-1 [k_x p_x]^T).
So the model's own error at the lesion is estimated from how well the model predicts each marker from the others.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np


@dataclass(frozen=True)
class KernelSolution:
    """minv: (3n + p, 3n + p) inverse of the bordered matrix; alpha: (3n,) kernel weights; beta: (p,)."""

    minv: np.ndarray
    alpha: np.ndarray
    beta: np.ndarray

    @property
    def n(self) -> int:
        return len(self.alpha) // 3

    def weights(self, kx: np.ndarray, px: np.ndarray) -> np.ndarray:
        """(3K, 3n) linear weights of the estimate at K points on the data d: estimate = W @ d."""
        m = len(self.alpha)
        return np.hstack([kx, px]) @ self.minv[:, :m]

    def loo_residuals(self) -> np.ndarray:
        """(n, 3) leave-one-marker-out prediction residuals: data minus the prediction from the others."""
        n = self.n
        out = np.empty((n, 3))
        for i in range(n):
            s = slice(3 * i, 3 * i + 3)
            out[i] = np.linalg.solve(self.minv[s, s], self.alpha[s])
        return out

    def amplitude(self) -> float:
        """ML estimate of the process variance s^2 from the leave-one-out residuals (mm^2 per kernel unit)."""
        n = self.n
        total = 0.0
        for i in range(n):
            s = slice(3 * i, 3 * i + 3)
            e = np.linalg.solve(self.minv[s, s], self.alpha[s])
            total += float(e @ self.minv[s, s] @ e)
        return total / (3 * n)

    def variance(self, kx: np.ndarray, px: np.ndarray, kxx: np.ndarray) -> float:
        """trace of the (unit-amplitude) prediction covariance at one point; kx (3, 3n), px (3, p), kxx (3, 3)."""
        v = np.hstack([kx, px])
        return float(max(np.trace(kxx - v @ self.minv @ v.T), 0.0))


def solve_kernel(K: np.ndarray, P: np.ndarray, d: np.ndarray, *, smoothing: float = 0.0) -> KernelSolution:  # noqa: N803
    """Solve the bordered system for displacements d (3n,) (or (n, 3)).

    Raises:
        ValueError if the system is singular (e.g. markers on a plane with an affine part).
    """
    m = K.shape[0]
    p = P.shape[1]
    M = np.zeros((m + p, m + p))
    # a jitter far below any smoothing keeps a nearly rank-deficient kernel (a low-rank FE prior) solvable
    M[:m, :m] = K + (smoothing + 1e-10 * float(np.max(np.abs(K)))) * np.eye(m)
    M[:m, m:] = P
    M[m:, :m] = P.T
    try:
        minv = np.linalg.inv(M)
    except np.linalg.LinAlgError:
        raise ValueError("kernel system is singular (degenerate marker layout)") from None
    if not np.all(np.isfinite(minv)) or np.max(np.abs(M @ minv - np.eye(m + p))) > 1e-4:
        raise ValueError("kernel system is singular (degenerate marker layout)")
    rhs = np.asarray(d, dtype=np.float64).reshape(-1)
    sol = minv[:, :m] @ rhs
    return KernelSolution(minv=minv, alpha=sol[:m], beta=sol[m:])


def affine_basis(points: np.ndarray) -> np.ndarray:
    """(3K, 12) the affine part [1, x, y, z] (x) I3 for displacements of K points, marker-major."""
    p = np.asarray(points, dtype=np.float64).reshape(-1, 3)
    scalar = np.hstack([np.ones((len(p), 1)), p])
    return np.kron(scalar, np.eye(3))


def rigid_basis(points: np.ndarray, centre: np.ndarray) -> np.ndarray:
    """(3K, 6) linearised rigid motions about `centre`: translations x, y, z then rotations omega_k x (p - c)."""
    r = np.asarray(points, dtype=np.float64).reshape(-1, 3) - np.asarray(centre, dtype=np.float64)
    out = np.zeros((len(r), 3, 6))
    out[:, :, :3] = np.eye(3)
    for k in range(3):
        out[:, :, 3 + k] = np.cross(np.eye(3)[k], r)
    return out.reshape(-1, 6)
