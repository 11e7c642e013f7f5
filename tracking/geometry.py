"""Rigid geometry shared by every layer: Kabsch, 4x4 transforms, unit vectors, tilts.

The one home of these: `tracking.registration.fit_rigid` (validated, for callers' data), the labeller's and the
tool finder's inner loops, the viewer and the simulated world all call `kabsch` here.

Transforms are 4x4 and named `T_target_source` (maps points from `source` into `target`). Units mm, degrees.
Pure: functions on numpy arrays, no state.
"""

from __future__ import annotations

import math
from collections.abc import Callable

import numpy as np
from scipy.linalg.lapack import dgesdd as _dgesdd
from scipy.linalg.lapack import dsyevd as _dsyevd


def unit(v: np.ndarray) -> np.ndarray:
    """`v` scaled to length 1.

    Raises:
        ValueError if `v` has zero or non-finite length.
    """
    a = np.asarray(v, dtype=np.float64)
    n = float(np.linalg.norm(a))
    if n == 0 or not math.isfinite(n):
        raise ValueError(f"expected a non-zero finite vector, got {a.tolist()}")
    return a / n


def homogeneous(R: np.ndarray | None = None, t: np.ndarray | None = None) -> np.ndarray:  # noqa: N803
    """(4, 4) transform from a rotation (3, 3) and a translation (3,) (identity where omitted)."""
    T = np.eye(4)
    if R is not None:
        T[:3, :3] = R
    if t is not None:
        T[:3, 3] = np.asarray(t, dtype=np.float64).reshape(3)
    return T


def apply_transform(T: np.ndarray, points: np.ndarray) -> np.ndarray:  # noqa: N803
    """Points (K, 3) or one point (3,) mapped by a 4x4 transform (same shape back)."""
    p = np.asarray(points, dtype=np.float64)
    return p @ T[:3, :3].T + T[:3, 3]


def invert_transform(T: np.ndarray) -> np.ndarray:  # noqa: N803
    """Inverse of a rigid 4x4 transform (R^T, -R^T t)."""
    T = np.asarray(T, dtype=np.float64)
    out = np.eye(4)
    out[:3, :3] = T[:3, :3].T
    out[:3, 3] = -T[:3, :3].T @ T[:3, 3]
    return out


def svd3(h: np.ndarray, *, compute_uv: bool = True) -> tuple[np.ndarray, np.ndarray, np.ndarray] | np.ndarray:
    """`np.linalg.svd(h, compute_uv=...)` of one small float64 matrix, through LAPACK's dgesdd directly (the routine
    numpy calls, without numpy's per-call overhead: a third of the time for 3x3; the same floats where numpy and scipy
    link the same LAPACK build, to rounding otherwise); numpy's own call for other dtypes and when dgesdd does not
    converge (so its error is numpy's)."""
    if h.dtype == np.float64 and h.ndim == 2:
        u, s, vt, info = _dgesdd(h, compute_uv=int(compute_uv))
        if info == 0:
            return (u, s, vt) if compute_uv else s
    return np.linalg.svd(h, compute_uv=compute_uv)


def eigvalsh(a: np.ndarray) -> np.ndarray:
    """`np.linalg.eigvalsh(a)` of one small symmetric float64 matrix (its lower triangle), through LAPACK's dsyevd
    directly (the routine numpy calls: less than half the time for 6x6; the same floats where numpy and scipy link the
    same LAPACK build, to rounding otherwise); numpy's own call otherwise."""
    if a.dtype == np.float64 and a.ndim == 2:
        w, _, info = _dsyevd(a, compute_v=0, lower=1)
        if info == 0:
            return w
    return np.linalg.eigvalsh(a)


_FLIP_LAST = np.array([1.0, 1.0, -1.0])  # kabsch's reflection guard: the last right singular vector negated


def _det3(r: np.ndarray) -> float:
    """Determinant of a 3x3 matrix in plain floats (cofactors along the first row): kabsch takes only the sign of
    an orthogonal matrix's (+-1 to rounding, so the sign is the same as np.linalg.det's), at a fifth of its cost."""
    (a, b, c), (d, e, f), (g, h, i) = r.tolist()
    return a * (e * i - f * h) - b * (d * i - f * g) + c * (d * h - e * g)


def kabsch(
    fixed: np.ndarray, moving: np.ndarray, *, mirrored: bool = False
) -> tuple[np.ndarray, np.ndarray, float]:
    """Least-squares R, t with fixed ~ R @ moving + t (Arun/Kabsch with the reflection guard), and the RMS
    residual. Not validated (hot loops call it); `tracking.registration.fit_rigid` is the checked entry point.

    Args:
        fixed: (N, 3) mm, N >= 3.
        moving: (N, 3) mm, same order.
        mirrored: fit the best *reflection* (det R = -1) instead of a rotation: how well a mirror image fits.
    Returns:
        (R (3, 3), t (3,), rms_mm). Stacked inputs (B, N, 3) fit B sets at once (one batched SVD):
        (R (B, 3, 3), t (B, 3), rms_mm (B,)).
    """
    if fixed.ndim == 2:
        # one set: the batched fit's operations on 2-D arrays (the same floats, without its batch overhead)
        n = fixed.shape[0]
        cf = fixed.sum(axis=0) / n
        cm = moving.sum(axis=0) / n
        u, _, vt = svd3((moving - cm).T @ (fixed - cf))
        v, ut = vt.T, u.T
        r = v @ ut
        if (_det3(r) < 0) != mirrored:
            r = (v * _FLIP_LAST) @ ut
        t = cf - np.einsum("ij,j->i", r, cm)
        res = fixed - (moving @ r.T + t)
        return r, t, math.sqrt(np.einsum("ij,ij->", res, res) / n)
    n = fixed.shape[1]
    cf = fixed.sum(axis=1) / n
    cm = moving.sum(axis=1) / n
    h = np.swapaxes(moving - cm[:, None], 1, 2) @ (fixed - cf[:, None])
    u, _, vt = np.linalg.svd(h)
    v, ut = np.swapaxes(vt, 1, 2), np.swapaxes(u, 1, 2)
    r = v @ ut
    flip = (np.linalg.det(r) < 0) != mirrored
    if flip.any():  # (v * d) @ ut with d = 1 is v @ ut to the bit: only then multiplied again
        d = np.ones((len(h), 3))
        d[flip, 2] = -1.0
        r = (v * d[:, None, :]) @ ut
    t = cf - np.einsum("bij,bj->bi", r, cm)
    res = fixed - (moving @ np.swapaxes(r, 1, 2) + t[:, None])
    return r, t, np.sqrt(np.einsum("bij,bij->b", res, res) / n)


def pairwise_distances(points: np.ndarray) -> np.ndarray:
    """(K, K) Euclidean distances between the rows of `points` (K, 3)."""
    p = np.asarray(points, dtype=np.float64)
    d = p[:, None, :] - p[None, :, :]
    return np.sqrt(np.einsum("ijk,ijk->ij", d, d))


def spaced_points(
    draw: Callable[[], np.ndarray | None], n: int, min_gap_mm: float, *, tries: int
) -> np.ndarray | None:
    """`n` points from `draw()` (None = a rejected candidate), each kept only if it is >= `min_gap_mm` from
    every point kept before; (n, 3), or None when `tries` candidates were not enough. Random sampling with
    rejection: the result depends only on the order of the draws."""
    kept: list[np.ndarray] = []
    for _ in range(tries):
        p = draw()
        if p is None:
            continue
        if all(np.linalg.norm(p - q) >= min_gap_mm for q in kept):
            kept.append(p)
            if len(kept) == n:
                return np.array(kept)
    return None


def perpendicular_basis(d: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Two unit vectors (u, v) with (u, v, d) right-handed and orthonormal, for a unit vector `d`."""
    helper = np.array([1.0, 0.0, 0.0]) if abs(d[0]) < 0.9 else np.array([0.0, 1.0, 0.0])
    u = unit(np.cross(d, helper))
    return u, np.cross(d, u)


def tilt(d: np.ndarray, angle_deg: float, azimuth_rad: float) -> np.ndarray:
    """Unit vector `d` tilted by `angle_deg` towards the direction `azimuth_rad` around it."""
    u, v = perpendicular_basis(d)
    a = math.radians(angle_deg)
    return unit(math.cos(a) * d + math.sin(a) * (math.cos(azimuth_rad) * u + math.sin(azimuth_rad) * v))
