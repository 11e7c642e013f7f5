"""The paper's two breast-marker labelling methods, kept as baselines for the production labeller
(`tracking.labelling.label_markers(..., method="paper-distance" | "paper-permutation")` calls these).

* `paper_distance` (method 1): per model marker, the reconstructed point whose distances to the other points best
  match that marker's row of the model distance matrix (row matching); points claimed by several markers
  (discordant results) go to the claimant closest to it in the previous frame.
* `paper_permutation` (method 2): the labelling minimising the mean squared distance-matrix error, with "missing"
  labels at a penalty, found by exact branch-and-bound (not enumeration).
* `resolve_by_previous`: markers where the two disagree are resolved by the previous frame's closest point.

Units mm throughout. Pure: no I/O, no threads.
"""

from __future__ import annotations

import numpy as np
from scipy.spatial.distance import cdist

from tracking.geometry import pairwise_distances


def _row_match_cost(dp: np.ndarray, dm: np.ndarray, cap: float) -> np.ndarray:
    """(N, K) mean over the other model markers of the best-matching distance from point j (row matching)."""
    n = len(dm)
    k = len(dp)
    dpo = dp.copy()
    np.fill_diagonal(dpo, np.inf)
    # for each point j, its distances to the other points sorted: a nearest-value lookup per model distance
    srt = np.sort(dpo, axis=1)[:, : max(k - 1, 0)]  # (K, K-1)
    if k < 2:
        return np.full((n, k), cap)
    cost = np.empty((n, k))
    for j in range(k):
        row = srt[j]
        pos = np.searchsorted(row, dm)  # (N, N)
        lo = np.clip(pos - 1, 0, k - 2)
        hi = np.clip(pos, 0, k - 2)
        e = np.minimum(np.abs(row[lo] - dm), np.abs(row[hi] - dm))
        e = np.minimum(e, cap)
        np.fill_diagonal(e, 0.0)
        cost[:, j] = e.sum(axis=1) / max(n - 1, 1)
    return cost


def resolve_by_previous(
    candidates: dict[int, list[int]], p: np.ndarray, prev: np.ndarray | None, gate: float
) -> dict[int, int]:
    """For discordant markers (several candidate points), the candidate nearest the marker's previous position."""
    out: dict[int, int] = {}
    for a, cands in candidates.items():
        cands = [c for c in cands if c >= 0]
        if prev is None or not np.all(np.isfinite(prev[a])) or not cands:
            continue
        d = np.linalg.norm(p[cands] - prev[a], axis=1)
        i = int(np.argmin(d))
        if d[i] <= gate:
            out[a] = cands[i]
    return out


def paper_distance(
    p: np.ndarray, dm: np.ndarray, prev: np.ndarray | None, *, accept_mm: float, gate_mm: float
) -> tuple[np.ndarray, np.ndarray]:
    """Method (1): per model marker the best row-matching point (mean residual <= distance_accept_mm, else
    missing). Discordant results, a point claimed by several markers, go to the claimant whose previous-frame
    position is closest to it (lowest cost without a previous frame); the others take their next best point.

    Args:
        p: (K, 3) candidate points, mm. dm: (N, N) model distance matrix, mm.
        prev: (N, 3) the markers' previous positions (NaN unknown) or None.
        accept_mm: a marker whose best mean row residual exceeds this is missing.
        gate_mm: a previous position farther than this from a contested point does not resolve the clash.
    Returns (labels into p or -1, per-marker cost mm)."""
    n = len(dm)
    lab = -np.ones(n, dtype=np.int64)
    if len(p) == 0:
        return lab, np.full(n, np.inf)
    cost = _row_match_cost(pairwise_distances(p), dm, cap=2.0 * accept_mm)
    cost[cost > accept_mm] = np.inf
    prev_d = None
    if prev is not None:
        prev_d = cdist(np.where(np.isfinite(prev), prev, 1e9), p)  # (N, K); unknown previous = far away
    for _ in range(n):
        best = np.argmin(cost, axis=1)
        bcost = cost[np.arange(n), best]
        lab = np.where(np.isfinite(bcost), best, -1)
        clash = False
        for j in np.unique(lab[lab >= 0]):
            claim = np.flatnonzero(lab == j)
            if len(claim) < 2:
                continue
            clash = True
            if prev_d is not None and np.min(prev_d[claim, j]) <= gate_mm:
                winner = claim[np.argmin(prev_d[claim, j])]
            else:
                winner = claim[np.argmin(bcost[claim])]
            cost[claim[claim != winner], j] = np.inf
        if not clash:
            break
    out_cost = np.where(lab >= 0, cost[np.arange(n), np.maximum(lab, 0)], np.inf)
    return lab, out_cost


def paper_permutation(
    p: np.ndarray,
    dm: np.ndarray,
    init: np.ndarray | list[np.ndarray],
    *,
    missing_penalty_mm: float,
    max_nodes: int,
) -> tuple[np.ndarray, float, int]:
    """Method (2): labelling (each marker a distinct point or missing) minimising the mean squared EDM error.

    Exact depth-first branch-and-bound: cost of a pair = (d_points - d_model)^2, or missing_penalty^2 when
    either marker is missing; lower bound = cost so far + per unassigned marker its cheapest option against the
    markers assigned so far. The incumbent starts from the best of `init` (labellings: method 1's, the previous
    frame's); it only speeds up the search, the optimum is the same. Returns (labels,
    mean squared error mm^2, nodes). At most `max_nodes` search nodes are visited; pairs with a
    missing marker cost `missing_penalty_mm` squared.
    """
    n = len(dm)
    k = len(p)
    lam2 = missing_penalty_mm**2
    npairs = n * (n - 1) // 2
    dp = pairwise_distances(p)
    # C[a, u, ja, j] over point indices 0..K (K = missing)
    c = np.full((n, n, k + 1, k + 1), lam2)
    c[:, :, :k, :k] = (dp[None, None] - dm[:, :, None, None]) ** 2
    c[:, :, np.arange(k), np.arange(k)] = np.inf  # one point cannot be two markers

    def total(lab: np.ndarray) -> float:
        idx = np.where(lab >= 0, lab, k)
        m = c[np.arange(n)[:, None], np.arange(n)[None, :], idx[:, None], idx[None, :]]
        return float(np.triu(m, 1).sum())

    inits = [init] if isinstance(init, np.ndarray) else list(init)
    best = {"cost": total(-np.ones(n, dtype=np.int64)), "labels": -np.ones(n, dtype=np.int64)}
    for lab0 in inits:
        lab0 = np.asarray(lab0, dtype=np.int64).copy()
        c0 = total(lab0)
        if c0 < best["cost"]:
            best = {"cost": c0, "labels": lab0}
    nodes = 0
    assign = -np.ones(n, dtype=np.int64)

    def dfs(depth: int, cost: float, acc: np.ndarray, rem: list[int], used: np.ndarray) -> None:
        # acc: (len(rem), K+1) cost of each option of each unassigned marker against the assigned ones
        nonlocal nodes
        nodes += 1
        if nodes > max_nodes:
            return
        if not rem:
            if cost < best["cost"]:
                best["cost"] = cost
                best["labels"] = assign.copy()
            return
        masked = np.where(used[None, :], np.inf, acc)
        mins = masked.min(axis=1)
        if cost + mins.sum() >= best["cost"]:
            return
        # branch on the marker with the largest minimum (most constrained), cheapest options first
        i = int(np.argmax(mins))
        u = rem[i]
        rest = rem[:i] + rem[i + 1 :]
        base = cost + mins.sum() - mins[i]
        row = masked[i]
        opts = np.argsort(row)
        acc_rest = np.delete(acc, i, axis=0)
        rest_arr = np.asarray(rest, dtype=np.int64)
        cu = ct[u]  # (K+1, N, K+1): option j of u -> cost of every option of every marker
        for j in opts.tolist():
            if base + row[j] >= best["cost"] or not np.isfinite(row[j]):
                break
            assign[u] = j if j < k else -1
            if j < k:
                used[j] = True
            dfs(depth + 1, cost + row[j], acc_rest + cu[j][rest_arr], rest, used)
            if j < k:
                used[j] = False
            assign[u] = -1
            if nodes > max_nodes:
                return

    ct = np.ascontiguousarray(c.transpose(0, 2, 1, 3))  # (N, K+1, N, K+1)
    used = np.zeros(k + 1, dtype=bool)
    dfs(0, 0.0, np.zeros((n, k + 1)), list(range(n)), used)
    return best["labels"], best["cost"] / max(npairs, 1), nodes
