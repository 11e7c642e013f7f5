"""Pivot calibration: the tool-tip offset and the fixed pivot point from tracked tool poses.

While the tip rests in a divot and the tool is swung about it, every pose (R_i, p_i) = T_tracker_tool satisfies
R_i t + p_i = q, with t the tip in the tool frame and q the pivot in the tracker frame. Stacking all poses gives
the algebraic least-squares system [R_i | -I] [t; q] = -p_i (as SciKit-Surgery's `pivot_calibration`). RANSAC
(minimal samples of 3 poses, consensus by the 3-D residual |R_i t + p_i - q| below a threshold, refit on the
inliers) rejects poses where the tip slipped or the tracker glitched.

The RMS residual reported, `rms_mm`, is the RMS over poses of the 3-D residual distance; `rms_axis_mm` is the
per-coordinate RMS that SciKit-Surgery reports (rms_mm / sqrt(3) when the residual is isotropic).
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from typing import Literal

import numpy as np


@dataclass(frozen=True)
class PivotResult:
    """Result of a pivot calibration.

    Attributes:
        tip_offset_mm: (3,) tip in the tool frame.
        pivot_mm: (3,) pivot point in the tracker frame.
        rms_mm: RMS over the poses used of the 3-D residual |R_i t + p_i - pivot|.
        method: "lstsq" or "ransac".
        n_poses: poses given.
        n_inliers: poses used in the final fit (n_poses for lstsq).
        rms_axis_mm: per-coordinate RMS residual (SciKit-Surgery's `residual_error`).
    """

    tip_offset_mm: np.ndarray
    pivot_mm: np.ndarray
    rms_mm: float
    method: str
    n_poses: int
    n_inliers: int
    rms_axis_mm: float = float("nan")


def _read_matrices(path: Path) -> np.ndarray:
    try:
        values = np.loadtxt(path, dtype=np.float64, ndmin=2)
    except ValueError as exc:
        raise ValueError(f"{path}: expected rows of 4 numbers ({exc})") from None
    if values.ndim != 2 or values.shape[1] != 4 or len(values) % 4 != 0 or len(values) == 0:
        raise ValueError(
            f"{path}: expected 4x4 matrices (rows of 4 numbers, 4 rows each), got shape {values.shape}"
        )
    return values.reshape(-1, 4, 4)


def load_poses(path: str | Path) -> np.ndarray:
    """Read tracked 4x4 poses.

    Args:
        path: a folder of text files with one 4x4 matrix each (read in name order; names starting with "." and
            files named LICENSE/README* are skipped), or one text file of stacked 4x4 matrices (rows of 4).
    Returns:
        (P, 4, 4) float64 poses, mm.
    Raises:
        ValueError when a file is not 4x4 numbers, a matrix is not rigid, or nothing was found.
    """
    path = Path(path)
    if path.is_dir():
        files = sorted(
            p
            for p in path.iterdir()
            if p.is_file()
            and not p.name.startswith(".")
            and p.suffix.lower() in (".txt", ".tfm", ".mat", ".csv", "")
            and p.stem.upper() not in ("LICENSE", "README")
        )
        if not files:
            raise ValueError(f"{path}: no pose files (.txt) in the folder")
        poses = np.concatenate([_read_matrices(p) for p in files])
    elif path.is_file():
        poses = _read_matrices(path)
    else:
        raise FileNotFoundError(f"{path}: no such file or directory")
    _check_poses(poses, str(path))
    return poses


def _check_poses(poses: np.ndarray, source: str) -> None:
    if poses.ndim != 3 or poses.shape[1:] != (4, 4):
        raise ValueError(f"{source}: expected (P, 4, 4) poses, got shape {poses.shape}")
    if not np.all(np.isfinite(poses)):
        raise ValueError(f"{source}: poses contain NaN or inf")
    R = poses[:, :3, :3]
    err = np.abs(R @ np.swapaxes(R, 1, 2) - np.eye(3)).max(axis=(1, 2))
    bad = np.nonzero(err > 1e-3)[0]
    if bad.size:
        raise ValueError(
            f"{source}: pose {int(bad[0])} has a non-orthonormal rotation (error {err[bad[0]]:.2g})"
        )


def _solve(poses: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    n = len(poses)
    A = np.zeros((3 * n, 6))
    A[:, :3] = poses[:, :3, :3].reshape(3 * n, 3)
    A[:, 3:] = -np.tile(np.eye(3), (n, 1))
    b = -poses[:, :3, 3].reshape(3 * n)
    x, *_ = np.linalg.lstsq(A, b, rcond=None)
    return x[:3], x[3:]


def _residuals(poses: np.ndarray, tip: np.ndarray, pivot: np.ndarray) -> np.ndarray:
    """(P, 3) residual vectors R_i t + p_i - pivot."""
    return poses[:, :3, :3] @ tip + poses[:, :3, 3] - pivot


def pivot_calibration(
    poses: np.ndarray,
    *,
    method: Literal["lstsq", "ransac"] = "lstsq",
    threshold_mm: float = 4.0,
    iterations: int = 200,
    seed: int = 0,
    min_rotation_deg: float = 10.0,
) -> PivotResult:
    """Tip offset (tool frame) and pivot point (tracker frame) from poses swung about a fixed tip.

    Args:
        poses: (P, 4, 4) T_tracker_tool, mm, P >= 3 (RANSAC: P >= 4).
        method: "lstsq" (algebraic least squares over all poses) or "ransac".
        threshold_mm: RANSAC inlier threshold on the 3-D residual, mm.
        iterations: RANSAC minimal samples tried.
        seed: RANSAC random seed (deterministic results).
        min_rotation_deg: the poses must span at least this rotation, else the system is degenerate.
    Returns:
        PivotResult.
    Raises:
        ValueError for bad input, too few poses or poses without enough rotation.
    """
    poses = np.asarray(poses, dtype=np.float64)
    _check_poses(poses, "poses")
    n = len(poses)
    if method not in ("lstsq", "ransac"):
        raise ValueError(f"method: expected 'lstsq' or 'ransac', got {method!r}")
    if n < 3:
        raise ValueError(f"poses: expected at least 3 poses, got {n}")
    if not np.isfinite(threshold_mm) or threshold_mm <= 0:
        raise ValueError(f"threshold_mm: expected a positive number, got {threshold_mm!r}")
    if iterations < 1:
        raise ValueError(f"iterations: expected >= 1, got {iterations}")
    # Rotation spread: the largest angle between the first pose and any other (cheap, good enough).
    R = poses[:, :3, :3]
    cos = np.clip((np.einsum("ij,nij->n", R[0], R) - 1.0) / 2.0, -1.0, 1.0)
    spread = float(np.degrees(np.arccos(cos)).max())
    if spread < min_rotation_deg:
        raise ValueError(
            f"poses: rotate the tool more about the pivot: largest rotation {spread:.1f} deg, "
            f"expected >= {min_rotation_deg:g} deg"
        )
    if method == "lstsq":
        inliers = np.ones(n, dtype=bool)
        tip, pivot = _solve(poses)
    else:
        if n < 4:
            raise ValueError(f"poses: RANSAC needs at least 4 poses, got {n}")
        rng = np.random.default_rng(seed)
        best = np.zeros(n, dtype=bool)
        best_rms = np.inf
        for _ in range(iterations):
            sample = rng.choice(n, 3, replace=False)
            tip, pivot = _solve(poses[sample])
            d = np.linalg.norm(_residuals(poses, tip, pivot), axis=1)
            inl = d < threshold_mm
            rms = float(np.sqrt(np.mean(d[inl] ** 2))) if inl.any() else np.inf
            if inl.sum() > best.sum() or (inl.sum() == best.sum() and rms < best_rms):
                best, best_rms = inl, rms
        if best.sum() < 3:
            raise ValueError(
                f"threshold_mm: fewer than 3 poses within {threshold_mm:g} mm of any candidate pivot"
            )
        inliers = best
        # Refit on the consensus set, then once more on the refit's own inliers.
        for _ in range(2):
            tip, pivot = _solve(poses[inliers])
            d = np.linalg.norm(_residuals(poses, tip, pivot), axis=1)
            nxt = d < threshold_mm
            if nxt.sum() < 3 or np.array_equal(nxt, inliers):
                break
            inliers = nxt
        tip, pivot = _solve(poses[inliers])
    res = _residuals(poses[inliers], tip, pivot)
    return PivotResult(
        tip_offset_mm=tip,
        pivot_mm=pivot,
        rms_mm=float(np.sqrt(np.mean(np.sum(res**2, axis=1)))),
        method=method,
        n_poses=n,
        n_inliers=int(inliers.sum()),
        rms_axis_mm=float(np.sqrt(np.mean(res**2))),
    )
