"""Which 4 of the reconstructed 3-D points are the tool's markers: `find_tool`, by the tool's table of 6 segment
lengths (rotation- and translation-free), verified by a proper (reflection-free) rigid fit.

Also home of two small helpers the breast-marker labeller shares: `check_points` (input validation) and
`rigid_rms` (the RMS residual of a proper rigid fit without building the rotation).

Units mm throughout. Pure: no I/O, no threads.
"""

from __future__ import annotations

import functools
import math
from dataclasses import dataclass

import numpy as np

from tracking.geometry import pairwise_distances, svd3


def check_points(name: str, value: np.ndarray, *, min_rows: int = 0) -> np.ndarray:
    """`value` as an (N, 3) float64 array with N >= min_rows, else ValueError naming `name` and the shape."""
    arr = np.asarray(value, dtype=np.float64)
    if arr.ndim != 2 or arr.shape[1] != 3 or arr.shape[0] < min_rows:
        raise ValueError(f"{name}: expected an (N, 3) array with N >= {min_rows}, got shape {arr.shape}")
    return arr


@dataclass(frozen=True)
class ToolMatch:
    """The tool's markers among the reconstructed points.

    indices: (4,) int into the points passed to `find_tool`, in tool-marker order.
    rms_mm: RMS residual of the proper rigid fit tool -> points (mm).
    distance_rms_mm: RMS of the 6 segment-length residuals (mm).
    """

    indices: np.ndarray
    rms_mm: float
    distance_rms_mm: float = 0.0


_IU4 = np.triu_indices(4, 1)


_SEG = np.zeros((4, 4), dtype=np.int64)
_SEG[_IU4] = np.arange(6)
_SEG[(_IU4[1], _IU4[0])] = np.arange(6)


@functools.lru_cache(maxsize=16)
def _tool_table(tool_bytes: bytes) -> tuple[np.ndarray, tuple[int, int, int, int], float, np.ndarray, float]:
    """Per tool geometry: the 6 segment lengths (in _IU4 order), marker order (root pair = the longest
    segment), handedness (sign of the signed volume of markers 1-3 about marker 0), centred markers and their
    sum of squares."""
    tool = np.frombuffer(tool_bytes, dtype=np.float64).reshape(4, 3)
    if not np.all(np.isfinite(tool)):  # raised on every call with such a tool (lru_cache keeps no exceptions)
        raise ValueError(f"tool_markers_mm: expected 4 finite rows (4, 3), got {tool.tolist()}")
    lengths = pairwise_distances(tool)[_IU4]
    k = int(np.argmax(lengths))
    a, b = int(_IU4[0][k]), int(_IU4[1][k])
    c, d = (m for m in range(4) if m not in (a, b))
    tc = tool - tool.mean(axis=0)
    return lengths, (a, b, c, d), float(np.sign(np.linalg.det(tool[1:] - tool[0]))), tc, float((tc**2).sum())


def find_tool(points_mm: np.ndarray, tool_markers_mm: np.ndarray, *, tolerance_mm: float) -> ToolMatch | None:
    """Find the 4 tool markers among M points by the tool's table of 6 segment lengths.

    Candidate point pairs for the longest segment come from the points' distance matrix; each candidate is
    extended to the other two markers through the four remaining segment lengths (vectorised masks), every
    complete hypothesis is verified on all 6 lengths and by a proper rigid fit (a mirror image is rejected), and
    the one with the smallest RMS wins.

    Args:
        points_mm: (M, 3) reconstructed points, mm; NaN rows are ignored.
        tool_markers_mm: (4, 3) tool markers in the tool frame, mm.
        tolerance_mm: > 0, maximum |measured - nominal| segment length and maximum rigid-fit RMS, mm.
    Returns:
        ToolMatch, or None when no 4 points match (e.g. a tool marker is occluded).
    """
    pts = check_points("points_mm", points_mm)
    tool = np.asarray(tool_markers_mm, dtype=np.float64)
    if tool.shape != (4, 3):
        raise ValueError(f"tool_markers_mm: expected 4 finite rows (4, 3), got shape {tool.shape}")
    lengths, (a, b, c, d), sign_tool, tool_c, tool_ss = _tool_table(tool.tobytes())  # and checks it is finite
    if not (isinstance(tolerance_mm, int | float) and math.isfinite(tolerance_mm) and tolerance_mm > 0):
        raise ValueError(f"tolerance_mm: expected a finite number > 0, got {tolerance_mm!r}")
    ok = np.isfinite(pts).all(axis=1)
    if ok.all():
        idx = None
        p = pts
    else:
        idx = np.flatnonzero(ok)
        p = pts[idx]
    if len(p) < 4:
        return None
    dp = pairwise_distances(p)
    dp.flat[:: len(p) + 1] = -1e6  # the diagonal (np.fill_diagonal's own assignment, without its checks)
    tol = float(tolerance_mm)
    # near[s] = points pairs whose distance matches segment s (pairs in _IU4 order), all six at once
    near = np.abs(dp[None] - lengths[:, None, None]) <= tol  # (6, M, M)
    s = _SEG
    ja, jb = np.nonzero(near[s[a, b]])  # root = the longest segment, the rarest among scene distances
    if ja.size == 0:
        return None
    # extend every root to markers c and d through the other segment lengths, all hypotheses at once
    mc = near[s[a, c]][ja] & near[s[b, c]][jb]  # (P, M)
    md = near[s[a, d]][ja] & near[s[b, d]][jb]
    hyp = mc[:, :, None] & md[:, None, :] & near[s[c, d]][None]
    hp, jc, jd = np.nonzero(hyp)
    if hp.size == 0:
        return None
    order = np.empty((hp.size, 4), dtype=np.int64)
    order[:, a], order[:, b], order[:, c], order[:, d] = ja[hp], jb[hp], jc, jd
    # the four indices are distinct: every pair matched a segment length, never the (masked) diagonal
    res = dp[order[:, _IU4[0]], order[:, _IU4[1]]] - lengths
    drms = np.sqrt(np.einsum("ij,ij->i", res, res) / 6.0)
    # a mirror image has the same lengths: require the tool's handedness (sign of the tetrahedron volume)
    q = p[order]
    vol = np.linalg.det(q[:, 1:] - q[:, :1])
    for h in np.argsort(drms).tolist() if len(order) > 1 else [0]:
        if np.sign(vol[h]) != sign_tool:
            continue
        rms = rigid_rms(q[h], tool_c, tool_ss)
        if rms <= tol:
            found = order[h] if idx is None else idx[order[h]]
            return ToolMatch(indices=found, rms_mm=rms, distance_rms_mm=float(drms[h]))
    return None


def rigid_rms(x: np.ndarray, y_centred: np.ndarray, y_ss: float) -> float:
    """RMS residual of the best proper rigid fit of y onto x (Kabsch via singular values, no rotation built)."""
    n = len(x)
    xc = x - x.sum(axis=0) / n
    h = y_centred.T @ xc
    sv = svd3(h, compute_uv=False)
    if np.linalg.det(h) < 0:  # the best proper rotation gives up the smallest singular value
        sv[2] = -sv[2]
    ss = float(np.einsum("ij,ij->", xc, xc)) + y_ss - 2.0 * float(sv.sum())
    return math.sqrt(max(ss, 0.0) / n)
