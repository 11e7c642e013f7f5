"""Which reconstructed 3-D point is which breast (model) marker: `label_markers`.

The tool's markers are found first by `tracking.toolfind.find_tool` (re-exported here) and excluded by the
caller (`exclude`). Three methods label the N model markers among the remaining points, all on pairwise
distances (rotation- and translation-free):

- ``"production"`` (this module): frame-to-frame tracking. Stage 1: the markers seen in the previous frame are
  predicted (last position, optional constant velocity) and assigned by gated assignment
  (`scipy.optimize.linear_sum_assignment`, a "missing" dummy column per marker at the gate cost); the assigned
  set is checked against the *previous frame's* distances (strain tolerance, so slow deformation is absorbed)
  and against the rigid motion of the others. Stage 2: missing markers are carried along with that rigid motion
  and re-found in a tight gate (growing while unseen); markers never measured are predicted by an affine fit of
  the model. (Re-)found markers are on probation for a while: a stand-in (flicker, static reflection) that
  vanishes or drifts from where it was found is undone. Start-up, loss of track or too few markers trigger
  re-acquisition from scratch: an interpretation tree (maximum consistent set) against the *model* distance
  matrix under a strain tolerance (absolute + relative: the breast deforms by ~10 mm), with bitset forward
  checking and branch-and-bound, a proper rigid fit that rejects mirror-image interpretations and an affine
  leave-one-out check. After re-acquisition the reference distances are the measured (deformed) configuration
  and follow it frame by frame. Tolerances widen with the point noise, estimated on line from the rigid-fit
  residuals.
- ``"paper-distance"`` and ``"paper-permutation"``: the paper's two methods, in `tracking.labelling_baselines`.

Units mm throughout. Pure: no I/O, no threads.
"""

from __future__ import annotations

import functools
import math
from dataclasses import dataclass, field, replace
from typing import Literal

import numpy as np
from scipy.optimize import linear_sum_assignment

from tracking.geometry import kabsch, pairwise_distances
from tracking.labelling_baselines import paper_distance, paper_permutation, resolve_by_previous
from tracking.toolfind import ToolMatch, check_points, find_tool, rigid_rms

__all__ = [
    "METHODS",
    "LabelConfig",
    "LabelResult",
    "LabelState",
    "Method",
    "ToolMatch",
    "find_tool",
    "label_markers",
]

Method = Literal["production", "paper-distance", "paper-permutation"]
METHODS: tuple[str, ...] = ("production", "paper-distance", "paper-permutation")
_BIG = 1e9


# ------------------------------------------------------------------------------------------------ helpers


def _affine_predict(src: np.ndarray, dst: np.ndarray, query: np.ndarray) -> np.ndarray:
    """Map query (Q, 3) by the least-squares affine src -> dst (>= 5 points), else by the rigid fit."""
    if len(src) >= 5:
        a = np.hstack([src, np.ones((len(src), 1))])
        coef, *_ = np.linalg.lstsq(a, dst, rcond=None)
        # a badly conditioned affine (near-coplanar markers) extrapolates wildly: check its fit first
        if np.linalg.cond(a) < 1e4:
            return np.hstack([query, np.ones((len(query), 1))]) @ coef
    r, t, _ = kabsch(dst, src)
    return query @ r.T + t


def _affine_loo_residuals(src: np.ndarray, dst: np.ndarray) -> np.ndarray:
    """(n,) leave-one-out residual norms (mm) of the least-squares affine map src -> dst (n >= 5), from the hat
    matrix (e_i / (1 - h_ii)); inf where a point is needed to determine the map (h_ii ~ 1)."""
    a = np.hstack([src, np.ones((len(src), 1))])
    h = a @ np.linalg.pinv(a)
    e = np.linalg.norm(dst - h @ dst, axis=1)
    lev = 1.0 - np.diag(h)
    return np.where(lev > 1e-6, e / np.maximum(lev, 1e-6), np.inf)


# ------------------------------------------------------------------------------------------------ config


@dataclass(frozen=True)
class LabelConfig:
    """Tuning of breast-marker labelling. Distances mm; per-frame quantities per call of `label_markers`.

    gate_mm: tracking gate around a marker seen in the previous frame.
    gate_max_mm: largest re-find gate (the re-find gate grows while a marker is unseen).
    strain_abs_mm, strain_rel: frame-to-frame distance check, |d - d_prev| <= abs + rel * d_prev.
    drift_mm_per_frame: growth per unseen frame of a missing marker's re-find gate (deformation meanwhile), and
        per frame of the probation tolerance.
    predicted_tol_mm: initial gate growth of markers predicted from the model at re-acquisition.
    gate_model_mm: gate around a missing marker's prediction from the model (affine fit to the markers seen).
    gate_reappear_mm: gate around a missing marker's last position carried along with the others' motion.
    noise_mm: initial point-noise estimate (per axis); tracking re-estimates it from the rigid-fit residuals
        and widens strain_abs_mm (to 8 sigma) and gate_reappear_mm (to 7 sigma) when it is larger.
    model_abs_mm, model_rel: re-acquisition against the model distance matrix, |d - d_model| <= abs + rel * d_model
        (covers the breast's deformation since the MRI).
    max_rigid_rms_mm: a re-acquired set whose proper rigid fit to the model is worse than this is rejected
        (mirror images, wrong interpretations).
    max_affine_loo_mm: re-acquisition drops a marker farther than this from its prediction by an affine fit of
        the model to the other markers (leave-one-out).
    outlier_factor, outlier_floor_mm: re-acquisition also drops a marker whose rms distance residual against
        the model exceeds outlier_factor x the median of the others' and outlier_floor_mm (0 = off): with
        little deformation present, a stand-in for a hidden marker fits visibly worse than the real ones.
    min_markers: fewest markers that make a labelling (>= 3).
    min_confidence: below it the track is declared lost and the next frame re-acquires.
    max_model_violation: fraction of the found markers' pairs allowed outside the model tolerance before the
        track is declared wrong and re-acquired.
    constant_velocity: predict with the last frame-to-frame velocity.
    missing_penalty_mm: paper-permutation: a pair involving a missing marker costs this, squared.
    distance_accept_mm: paper-distance: a marker whose best mean row residual exceeds this is missing.
    max_search_nodes: cap on search-tree nodes per frame (re-acquisition, permutation search).
    confirm_frames: frames a (re-)found marker stays on probation (must keep its place relative to the others).
    extend_every: every this many frames, markers never measured since re-acquisition are also searched by
        their model distances to the markers found (0 = never).
    """

    gate_mm: float = 6.0
    gate_max_mm: float = 8.0
    strain_abs_mm: float = 2.0
    strain_rel: float = 0.02
    drift_mm_per_frame: float = 0.03
    predicted_tol_mm: float = 0.0
    gate_model_mm: float = 8.0
    gate_reappear_mm: float = 3.0
    noise_mm: float = 0.3
    model_abs_mm: float = 4.0
    model_rel: float = 0.12
    max_rigid_rms_mm: float = 8.0
    max_affine_loo_mm: float = 16.0
    outlier_factor: float = 3.0
    outlier_floor_mm: float = 1.5
    min_markers: int = 4
    min_confidence: float = 0.3
    max_model_violation: float = 0.5
    constant_velocity: bool = False
    missing_penalty_mm: float = 10.0
    distance_accept_mm: float = 6.0
    max_search_nodes: int = 200_000
    confirm_frames: int = 60
    extend_every: int = 10

    def __post_init__(self) -> None:
        positive = (
            "gate_mm",
            "gate_max_mm",
            "strain_abs_mm",
            "gate_model_mm",
            "gate_reappear_mm",
            "noise_mm",
            "model_abs_mm",
            "max_rigid_rms_mm",
            "max_affine_loo_mm",
            "outlier_floor_mm",
            "missing_penalty_mm",
            "distance_accept_mm",
        )
        for name in positive:
            v = getattr(self, name)
            if not (isinstance(v, int | float) and math.isfinite(v) and v > 0):
                raise ValueError(f"LabelConfig.{name}: expected a finite number > 0, got {v!r}")
        for name in ("strain_rel", "drift_mm_per_frame", "model_rel", "predicted_tol_mm", "outlier_factor"):
            v = getattr(self, name)
            if not (isinstance(v, int | float) and math.isfinite(v) and v >= 0):
                raise ValueError(f"LabelConfig.{name}: expected a finite number >= 0, got {v!r}")
        if self.gate_max_mm < self.gate_reappear_mm:
            raise ValueError(
                f"LabelConfig.gate_max_mm: expected >= gate_reappear_mm ({self.gate_reappear_mm}), got {self.gate_max_mm!r}"
            )
        for name in ("min_confidence", "max_model_violation"):
            v = getattr(self, name)
            if not (isinstance(v, int | float) and 0 <= v <= 1):
                raise ValueError(f"LabelConfig.{name}: expected a number in [0, 1], got {v!r}")
        if (
            not isinstance(self.min_markers, int)
            or isinstance(self.min_markers, bool)
            or self.min_markers < 3
        ):
            raise ValueError(f"LabelConfig.min_markers: expected an int >= 3, got {self.min_markers!r}")
        if not isinstance(self.confirm_frames, int) or self.confirm_frames < 0:
            raise ValueError(f"LabelConfig.confirm_frames: expected an int >= 0, got {self.confirm_frames!r}")
        if not isinstance(self.extend_every, int) or self.extend_every < 0:
            raise ValueError(f"LabelConfig.extend_every: expected an int >= 0, got {self.extend_every!r}")
        if not isinstance(self.max_search_nodes, int) or self.max_search_nodes < 1:
            raise ValueError(
                f"LabelConfig.max_search_nodes: expected an int >= 1, got {self.max_search_nodes!r}"
            )
        if not isinstance(self.constant_velocity, bool):
            raise ValueError(
                f"LabelConfig.constant_velocity: expected a bool, got {self.constant_velocity!r}"
            )


# ------------------------------------------------------------------------------------------------ results


@dataclass(frozen=True)
class LabelResult:
    """Labels of the N model markers for one frame.

    labels: (N,) int, per MODEL marker: index into the points passed in, or -1 = missing.
    confidence: 0..1 (fraction of markers found x consistency of their distances).
    reacquired: labelling started from scratch this frame (production: re-acquisition ran; the paper methods
        label every frame from scratch and report True when no previous frame resolved discordant results).
    method: the method used.
    missing: model-marker indices labelled -1.
    search_nodes: nodes visited by a tree search this frame (0 when none ran).
    """

    labels: np.ndarray
    confidence: float
    reacquired: bool
    method: str
    missing: tuple[int, ...] = ()
    search_nodes: int = 0


@dataclass(frozen=True)
class LabelState:
    """Carried from frame to frame (treat as opaque). Arrays are per model marker.

    positions_mm: (N, 3) last measured positions, or for missing markers their last position carried along
        with the rigid motion of the markers seen (camera frame); velocity_mm: (N, 3) per frame;
    uncertainty_mm: (N,) gate growth since last measured; ref_distances_mm: (N, N) reference distances (the
        last measured configuration: they follow the deformation); labels: (N,) last labels (into that frame's
        points); seen: (N,) measured last frame; measured: (N,) measured since the last re-acquisition;
    anchor_mm: (N, 3) for markers (re-)found within the last `confirm_frames` frames, where they were found,
        carried along with the others (NaN otherwise); backup_mm, backup_unc_mm: the position (and gate
        growth) they had before, restored if the found point does not persist or drifts from its anchor;
    anchor_frames: (N,) frames since (re-)found; noise_mm: running estimate of the point noise per axis;
    model_mm: (N, 3) the model markers the state belongs to (another model restarts the labelling);
    lost: the next frame must re-acquire; method: the method that made the state; frames: frames processed.
    """

    positions_mm: np.ndarray
    velocity_mm: np.ndarray
    uncertainty_mm: np.ndarray
    ref_distances_mm: np.ndarray
    labels: np.ndarray
    seen: np.ndarray
    lost: bool
    method: str
    frames: int = 0
    model_distances_mm: np.ndarray = field(default_factory=lambda: np.zeros((0, 0)))
    measured: np.ndarray = field(default_factory=lambda: np.zeros(0, dtype=bool))
    anchor_mm: np.ndarray = field(default_factory=lambda: np.zeros((0, 3)))
    backup_mm: np.ndarray = field(default_factory=lambda: np.zeros((0, 3)))
    backup_unc_mm: np.ndarray = field(default_factory=lambda: np.zeros(0))
    anchor_frames: np.ndarray = field(default_factory=lambda: np.zeros(0, dtype=np.int64))
    noise_mm: float = 0.3
    model_mm: np.ndarray = field(default_factory=lambda: np.zeros((0, 3)))


# ------------------------------------------------------------------------------------------------ re-acquisition


def _bits_of(mask: int):
    while mask:
        low = mask & -mask
        yield low.bit_length() - 1
        mask ^= low


def _reacquire(
    p: np.ndarray, model: np.ndarray, dm: np.ndarray, config: LabelConfig
) -> tuple[np.ndarray, float, float, int]:
    """Maximum consistent set of model markers among candidate points p (K, 3) under the model strain tolerance.

    Interpretation tree over the markers (each either a point or missing) with pairwise-constraint forward
    checking on bitsets; maximises the number of markers found, then minimises the normalised squared distance
    residual; leaves must pass a proper rigid fit (<= max_rigid_rms_mm). Returns (labels (N,) into p or -1,
    consistency 0..1, rigid rms mm, nodes).
    """
    n = len(model)
    k = len(p)
    labels = -np.ones(n, dtype=np.int64)
    if k < config.min_markers:
        return labels, 0.0, math.inf, 0
    dp = pairwise_distances(p)
    tm = config.model_abs_mm + config.model_rel * dm
    resid = dp[None, None, :, :] - dm[:, :, None, None]  # (N, N, K, K)
    comp = np.abs(resid) <= tm[:, :, None, None]
    comp[:, :, np.arange(k), np.arange(k)] = False
    nres2 = (resid / tm[:, :, None, None]) ** 2
    # unary filter: point j may be marker a only if it is compatible with some point for enough other markers
    support = comp.any(axis=3).sum(axis=1)  # (N, K): over b
    unary = support >= config.min_markers - 1
    if k <= 62:
        w = (np.int64(1) << np.arange(k, dtype=np.int64)).astype(np.int64)
        packed = (comp.astype(np.int64) * w).sum(axis=3)  # (N, N, K)
        bits = [[[int(x) for x in packed[a, b]] for b in range(n)] for a in range(n)]
        unary_bits = [int(x) for x in (unary.astype(np.int64) * w).sum(axis=1)]
    else:
        wobj = np.array([1 << i for i in range(k)], dtype=object)
        bits = [
            [[int(np.dot(comp[a, b, j].astype(object), wobj)) for j in range(k)] for b in range(n)]
            for a in range(n)
        ]
        unary_bits = [int(np.dot(unary[a].astype(object), wobj)) for a in range(n)]
    # most constrained first: markers with the fewest candidate points
    order = sorted(range(n), key=lambda a: bin(unary_bits[a]).count("1"))
    best = {"count": config.min_markers - 1, "cost": math.inf, "labels": None, "rms": math.inf}
    fallback = {"count": -1, "cost": math.inf, "labels": None, "rms": math.inf}
    nodes = 0
    nres2_l = nres2  # local alias
    assigned: list[tuple[int, int]] = []

    def leaf(count: int, cost: float) -> None:
        lab = -np.ones(n, dtype=np.int64)
        for a, j in assigned:
            lab[a] = j
        sel = lab >= 0
        ms = model[sel]
        mc = ms - ms.sum(axis=0) / len(ms)
        rms = rigid_rms(p[lab[sel]], mc, float(np.einsum("ij,ij->", mc, mc)))
        if rms <= config.max_rigid_rms_mm:
            best.update(count=count, cost=cost, labels=lab, rms=rms)
        elif count > fallback["count"] or (count == fallback["count"] and cost < fallback["cost"]):
            fallback.update(count=count, cost=cost, labels=lab, rms=rms)

    def dfs(depth: int, count: int, cost: float, doms: dict[int, int], used: int) -> None:
        nonlocal nodes
        nodes += 1
        if nodes > config.max_search_nodes:
            return
        remaining = n - depth
        if count + remaining < best["count"]:
            return
        if count + remaining == best["count"] and cost >= best["cost"]:
            return
        if depth == n:
            leaf(count, cost)
            return
        u = order[depth]
        rest = order[depth + 1 :]
        cand = doms[u] & ~used
        # try the candidates, then "missing"
        for j in _bits_of(cand):
            bu = bits[u]
            new = {v: doms[v] & bu[v][j] for v in rest}
            nonempty = sum(1 for v in rest if new[v] & ~(used | (1 << j)))
            if count + 1 + nonempty < best["count"]:
                continue
            add = 0.0
            for a, ja in assigned:
                add += nres2_l[a, u, ja, j]
            assigned.append((u, j))
            dfs(depth + 1, count + 1, cost + add, new, used | (1 << j))
            assigned.pop()
            if nodes > config.max_search_nodes:
                return
        nonempty = sum(1 for v in rest if doms[v] & ~used)
        if count + nonempty >= best["count"]:
            dfs(depth + 1, count, cost, doms, used)

    dfs(0, 0, 0.0, {a: unary_bits[a] for a in range(n)}, 0)
    chosen = best if best["labels"] is not None else fallback
    if chosen["labels"] is None:
        return labels, 0.0, math.inf, nodes
    lab = chosen["labels"].copy()
    # distances alone can accept a spurious point near a hidden marker's place; the 3-D arrangement rejects
    # the grossest: a marker far from where an affine fit of the model to the others puts it is dropped
    while (lab >= 0).sum() > max(6, config.min_markers):
        sel = np.flatnonzero(lab >= 0)
        loo = _affine_loo_residuals(model[sel], p[lab[sel]])
        w = int(np.argmax(loo))
        if loo[w] <= config.max_affine_loo_mm:
            break
        lab[sel[w]] = -1
    # a marker whose distances fit much worse than the others' (the deformation actually present) is a stand-in
    while config.outlier_factor > 0 and (lab >= 0).sum() > config.min_markers:
        sel = np.flatnonzero(lab >= 0)
        dr = pairwise_distances(p[lab[sel]]) - dm[(sel[:, None], sel[None, :])]
        per = np.sqrt((dr**2).sum(axis=1) / (len(sel) - 1))  # rms distance residual per marker, mm
        w = int(np.argmax(per))
        others = np.median(np.delete(per, w))
        if per[w] <= max(config.outlier_factor * others, config.outlier_floor_mm):
            break
        lab[sel[w]] = -1
    found = lab >= 0
    if found.sum() != chosen["count"]:
        iu = _triu(int(found.sum()))
        sel = np.flatnonzero(found)
        chosen["cost"] = float(nres2[sel[iu[0]], sel[iu[1]], lab[sel[iu[0]]], lab[sel[iu[1]]]].sum())
        chosen["count"] = int(found.sum())
    npairs = max(1, chosen["count"] * (chosen["count"] - 1) // 2)
    consistency = math.exp(-0.5 * chosen["cost"] / npairs)
    if chosen["rms"] > config.max_rigid_rms_mm:
        consistency *= (config.max_rigid_rms_mm / chosen["rms"]) ** 2
    return lab, consistency, chosen["rms"], nodes


# ------------------------------------------------------------------------------------------------ production


def _state_after_reacquire(
    p: np.ndarray, lab: np.ndarray, model: np.ndarray, dm: np.ndarray, config: LabelConfig, frames: int
) -> LabelState:
    n = len(model)
    found = lab >= 0
    pos = np.empty((n, 3))
    pos[found] = p[lab[found]]
    unc = np.zeros(n)
    if (~found).any():
        pos[~found] = _affine_predict(model[found], pos[found], model[~found])
        unc[~found] = config.predicted_tol_mm
    # every marker found is tentative: should its point not persist, it falls back to the model's prediction
    backup = np.full((n, 3), np.nan)
    backup[found] = _affine_predict(model[found], pos[found], model[found])
    return LabelState(
        positions_mm=pos,
        velocity_mm=np.zeros((n, 3)),
        uncertainty_mm=unc,
        ref_distances_mm=pairwise_distances(pos),
        labels=lab.copy(),
        seen=found.copy(),
        lost=False,
        method="production",
        frames=frames,
        model_distances_mm=dm,
        model_mm=model,
        measured=np.zeros(n, dtype=bool),  # confirmed by the next frame's tracking
        anchor_mm=np.where(found[:, None], pos, np.nan),
        backup_mm=backup,
        backup_unc_mm=np.zeros(n),
        anchor_frames=np.zeros(n, dtype=np.int64),
        noise_mm=config.noise_mm,
    )


@functools.lru_cache(maxsize=64)
def _triu(n: int) -> tuple[np.ndarray, np.ndarray]:
    return np.triu_indices(n, 1)


def _gated_assignment(cost: np.ndarray) -> np.ndarray:
    """Rows -> columns of a cost matrix in units of the gate (> 1 = outside); each row may stay unassigned
    at cost 1 (a dummy "missing" column per row). Returns (R,) column index or -1."""
    r, k = cost.shape
    full = np.full((r, k + r), _BIG)
    full[:, :k] = np.where(cost > 1.0, _BIG, cost)
    full[np.arange(r), k + np.arange(r)] = 1.0
    rows, cols = linear_sum_assignment(full)
    out = -np.ones(r, dtype=np.int64)
    ok = (cols < k) & (full[rows, cols] < _BIG)
    out[rows[ok]] = cols[ok]
    return out


def _dist(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    d = a[:, None, :] - b[None, :, :]
    return np.sqrt(np.einsum("ijk,ijk->ij", d, d))


def _extend(
    p: np.ndarray,
    lab: np.ndarray,
    markers: np.ndarray,
    model: np.ndarray,
    dm: np.ndarray,
    config: LabelConfig,
) -> dict[int, int]:
    """Free points uniquely consistent (model distance tolerance, affine leave-one-out) with the found markers,
    for the given missing markers. Returns {marker: point index}."""
    sel = np.flatnonzero(lab >= 0)
    if len(sel) < 5:
        return {}
    taken = np.zeros(len(p), dtype=bool)
    taken[lab[sel]] = True
    free = np.flatnonzero(~taken)
    if free.size == 0:
        return {}
    q = p[lab[sel]]
    d = _dist(p[free], q)  # (F, nf)
    out: dict[int, int] = {}
    used: set[int] = set()
    for a in markers.tolist():
        ref = dm[a, sel]
        ok = np.all(np.abs(d - ref) <= config.model_abs_mm + config.model_rel * ref, axis=1)
        if ok.sum() != 1:
            continue  # none, or ambiguous: wait for a later frame
        f = int(np.flatnonzero(ok)[0])
        j = int(free[f])
        r = (d[f] - ref) / (config.model_abs_mm + config.model_rel * ref)
        if j in used or float(np.sqrt(np.mean(r**2))) > 0.5:  # only well inside the tolerance on average
            continue
        src = np.vstack([model[sel], model[a]])
        dst = np.vstack([q, p[j]])
        if _affine_loo_residuals(src, dst)[-1] > config.max_affine_loo_mm:
            continue
        out[a] = j
        used.add(j)
    return out


def _track(
    p: np.ndarray, state: LabelState, model: np.ndarray, dm: np.ndarray, config: LabelConfig
) -> tuple[np.ndarray, float, LabelState] | None:
    """One tracking step on candidate points p (K, 3). None when the track is lost.

    Stage 1, the markers seen in the previous frame: gated assignment around their predicted positions, then
    (a) their distances checked against the previous frame's (strain tolerance: slow deformation passes) and
    (b) their positions checked against the rigid motion of the others this frame (a marker that jumps by more
    than `gate_reappear_mm` relative to the rest has been replaced by a nearby spurious point).
    Stage 2, the missing markers: gated around their last position carried along with that rigid motion
    (gate growing while unseen) or, for markers never measured since re-acquisition, around their prediction
    by an affine fit of the model to the stage-1 markers. Markers (re-)found are on probation for
    `confirm_frames` frames: a marker whose point vanishes the next frame or drifts from where it was found
    (relative to the others) more than the re-find gate reverts to its previous position: this undoes a
    flicker or a static reflection that stood in for a hidden marker.
    """
    n = len(state.positions_mm)
    k = len(p)
    if k == 0:
        return None
    strain_abs = max(config.strain_abs_mm, 8.0 * state.noise_mm)
    reappear = max(config.gate_reappear_mm, 7.0 * state.noise_mm)
    # attempt 1: the markers seen last frame; attempt 2 (fewer than 3 of them left, e.g. the occluded set
    # changed): every marker at its carried position, checked by the rigid motion alone
    for attempt in (1, 2):
        lab = -np.ones(n, dtype=np.int64)
        tracked = np.flatnonzero(state.seen) if attempt == 1 else np.arange(n)
        pred = state.positions_mm[tracked]
        if config.constant_velocity:
            pred = pred + state.velocity_mm[tracked]
        lab[tracked] = _gated_assignment(_dist(pred, p) / config.gate_mm)
        resid2 = None
        while attempt == 1:  # (a) distances against the previous frame
            sel = np.flatnonzero(lab >= 0)
            if len(sel) < 2:
                break
            dref = state.ref_distances_mm[(sel[:, None], sel[None, :])]
            r = np.abs(pairwise_distances(p[lab[sel]]) - dref) / (strain_abs + config.strain_rel * dref)
            nv = (r > 1.0).sum(axis=1)
            if not nv.any():
                resid2 = r[_triu(len(sel))]
                break
            # most violations, then worst residual
            worst = max(range(len(sel)), key=lambda i: (nv[i], r[i].sum()))
            lab[sel[worst]] = -1
        while True:  # (b) positions against the others' rigid motion
            sel = np.flatnonzero(lab >= 0)
            if len(sel) < 3:
                break
            q = p[lab[sel]]
            r_, t_, _ = kabsch(q, state.positions_mm[sel])
            res = np.linalg.norm(q - (state.positions_mm[sel] @ r_.T + t_), axis=1)
            w = int(np.argmax(res))
            if res[w] <= reappear or len(sel) <= 3:
                break
            lab[sel[w]] = -1
        if len(sel) >= 3:
            break
    else:
        return None
    # (c) markers (re-)found within the last confirm_frames: still where they were found, relative to the
    # others? A spurious point (e.g. a static reflection) that stood in for a hidden marker drifts away from it
    anchor = np.where(np.isfinite(state.anchor_mm), state.anchor_mm @ r_.T + t_, np.nan)
    backup = np.where(np.isfinite(state.backup_mm), state.backup_mm @ r_.T + t_, np.nan)
    age = state.anchor_frames + 1
    has_anchor = np.isfinite(anchor[:, 0])
    revert = np.zeros(n, dtype=bool)
    banned = None
    chk = sel[has_anchor[sel]]
    if chk.size:
        dev = np.linalg.norm(p[lab[chk]] - anchor[chk], axis=1)
        bad = chk[dev > reappear + config.drift_mm_per_frame * age[chk]]
        if bad.size and len(sel) - bad.size >= 3:
            banned = (bad, lab[bad].copy())
            lab[bad] = -1
            revert[bad] = True
            sel = np.flatnonzero(lab >= 0)
            q = p[lab[sel]]
            r_, t_, _ = kabsch(q, state.positions_mm[sel])
            res = np.linalg.norm(q - (state.positions_mm[sel] @ r_.T + t_), axis=1)
    # an anchored marker lost right after being (re-)found was probably a flicker: back to its old position
    revert |= has_anchor & (lab < 0) & (age <= 1)
    sel1 = sel
    q1 = q
    # point noise per axis from the residuals (median of a chi-3 norm of a two-frame difference ~ 2.18 sigma)
    noise = float(
        np.clip(
            0.9 * state.noise_mm + 0.1 * float(np.partition(res, len(res) // 2)[len(res) // 2]) / 2.18,
            0.05,
            3.0,
        )
    )
    stage1 = lab >= 0  # confirmed: tracked from the previous frame and consistent
    missing = np.flatnonzero(lab < 0)
    # last positions carried along with this frame's rigid motion; reverted markers take their backup
    carried = state.positions_mm.copy()
    unc0 = state.uncertainty_mm.copy()
    refound = np.zeros(n, dtype=bool)
    if missing.size:
        carried[missing] = state.positions_mm[missing] @ r_.T + t_
        rv = revert & np.isfinite(backup[:, 0])
        carried[rv] = backup[rv]
        unc0[rv] = state.backup_unc_mm[rv] + config.drift_mm_per_frame * age[rv]
        taken = np.zeros(k, dtype=bool)
        taken[lab[sel1]] = True
        free = np.flatnonzero(~taken)
        if free.size:
            pf = p[free]
            gate = np.minimum(reappear + unc0[missing], max(config.gate_max_mm, reappear))
            cost = _dist(carried[missing], pf) / gate[:, None]
            if banned is not None:  # a point that just failed its anchor check is not re-found as that marker
                row = np.searchsorted(missing, banned[0])
                col = np.searchsorted(free, banned[1])
                ok = (col < len(free)) & (free[np.minimum(col, len(free) - 1)] == banned[1])
                cost[row[ok], col[ok]] = _BIG
            never = ~state.measured[missing]
            if never.any() and len(sel1) >= 5:
                mp = _affine_predict(model[sel1], q1, model[missing[never]])
                cost[never] = np.minimum(cost[never], _dist(mp, pf) / config.gate_model_mm)
            got = _gated_assignment(cost)
            lab[missing[got >= 0]] = free[got[got >= 0]]
            refound[missing[got >= 0]] = True
        # markers never measured since re-acquisition whose model prediction is poor (strong deformation):
        # every extend_every frames, look for a free point that is the only one matching their model
        # distances to the markers found (the re-acquisition's criteria, with the found markers fixed)
        never = (lab < 0) & ~state.measured
        if never.any() and config.extend_every > 0 and state.frames % config.extend_every == 0:
            for a, j in _extend(p, lab, np.flatnonzero(never), model, dm, config).items():
                lab[a] = j
                refound[a] = True
    found = lab >= 0
    nf = int(found.sum())
    if nf < config.min_markers or nf < 0.5 * int(state.seen.sum()):
        return None
    sel = np.flatnonzero(found)
    q = p[lab[sel]]
    # a wrong lock drifts away from the model: check the tracked distances against it, loosely
    dobs = pairwise_distances(q)
    dmod = dm[(sel[:, None], sel[None, :])]
    iu = _triu(nf)
    mviol = np.mean(np.abs(dobs - dmod)[iu] > (config.model_abs_mm + config.model_rel * dmod)[iu])
    if mviol > config.max_model_violation:
        return None
    consistency = math.exp(-0.5 * float(np.mean(resid2**2))) if resid2 is not None and resid2.size else 1.0
    confidence = nf / n * consistency
    vel = np.zeros((n, 3))
    prev_seen = found & state.seen
    vel[prev_seen] = p[lab[prev_seen]] - state.positions_mm[prev_seen]
    # anchors: kept while found and young; new ones for re-found markers (their backup: where they had been)
    keep = has_anchor & found & ~revert & (age <= config.confirm_frames)
    new_anchor = np.full((n, 3), np.nan)
    new_backup = np.full((n, 3), np.nan)
    new_bunc = np.zeros(n)
    new_age = np.zeros(n, dtype=np.int64)
    new_anchor[keep] = anchor[keep]
    new_backup[keep] = backup[keep]
    new_bunc[keep] = state.backup_unc_mm[keep]
    new_age[keep] = age[keep]
    new_anchor[refound] = p[lab[refound]]
    new_backup[refound] = carried[refound]
    new_bunc[refound] = unc0[refound]
    pos = carried
    pos[sel] = q
    unc = unc0 + config.drift_mm_per_frame
    unc[sel] = 0.0
    ref = state.ref_distances_mm.copy()
    ref[(sel[:, None], sel[None, :])] = dobs
    new_state = LabelState(
        positions_mm=pos,
        velocity_mm=vel,
        uncertainty_mm=unc,
        ref_distances_mm=ref,
        labels=lab.copy(),
        seen=found.copy(),
        lost=confidence < config.min_confidence,
        method="production",
        frames=state.frames + 1,
        model_distances_mm=dm,
        model_mm=model,
        measured=state.measured | stage1,
        anchor_mm=new_anchor,
        backup_mm=new_backup,
        backup_unc_mm=new_bunc,
        anchor_frames=new_age,
        noise_mm=noise,
    )
    return lab, confidence, new_state


# ------------------------------------------------------------------------------------------------ entry point


def _empty_state(n: int, method: str, dm: np.ndarray, model: np.ndarray) -> LabelState:
    return LabelState(
        positions_mm=np.full((n, 3), np.nan),
        velocity_mm=np.zeros((n, 3)),
        uncertainty_mm=np.zeros(n),
        ref_distances_mm=dm.copy(),
        labels=-np.ones(n, dtype=np.int64),
        seen=np.zeros(n, dtype=bool),
        lost=True,
        method=method,
        frames=0,
        model_distances_mm=dm,
        model_mm=model,
        measured=np.zeros(n, dtype=bool),
        anchor_mm=np.full((n, 3), np.nan),
        backup_mm=np.full((n, 3), np.nan),
        backup_unc_mm=np.zeros(n),
        anchor_frames=np.zeros(n, dtype=np.int64),
    )


def label_markers(
    points_mm: np.ndarray,
    model_markers_mm: np.ndarray,
    state: LabelState | None,
    config: LabelConfig,
    *,
    method: Method = "production",
    exclude: np.ndarray | None = None,
) -> tuple[LabelResult, LabelState]:
    """Label the N model (breast) markers among M reconstructed points.

    Args:
        points_mm: (M, 3) reconstructed points, camera frame, mm; NaN rows are ignored.
        model_markers_mm: (N, 3) model markers (MRI frame, mm), N >= 3; only their distances and shape are used.
        state: the previous frame's state, or None at start-up.
        config: LabelConfig.
        method: "production" | "paper-distance" | "paper-permutation".
        exclude: (M,) bool, points already claimed (e.g. the tool's); never labelled as breast markers.
    Returns:
        (LabelResult with labels (N,) into points_mm or -1, the new LabelState).
    Raises:
        ValueError: on malformed inputs or a state from a different model.
    """
    if method not in METHODS:
        raise ValueError(f"method: expected one of {METHODS}, got {method!r}")
    if not isinstance(config, LabelConfig):
        raise ValueError(f"config: expected a LabelConfig, got {type(config).__name__}")
    pts = check_points("points_mm", points_mm)
    model = check_points("model_markers_mm", model_markers_mm, min_rows=3)
    if not np.all(np.isfinite(model)):
        raise ValueError("model_markers_mm: expected finite values, got NaN or inf")
    m, n = len(pts), len(model)
    usable = np.isfinite(pts).all(axis=1)
    if exclude is not None:
        ex = np.asarray(exclude)
        if ex.shape != (m,) or ex.dtype != bool:
            raise ValueError(f"exclude: expected a ({m},) bool array, got shape {ex.shape} dtype {ex.dtype}")
        usable &= ~ex
    if state is not None:
        if not isinstance(state, LabelState):
            raise ValueError(f"state: expected a LabelState or None, got {type(state).__name__}")
        if state.positions_mm.shape != (n, 3):
            raise ValueError(
                f"state: expected a state for {n} model markers, got one for {len(state.positions_mm)}"
            )
        if not np.array_equal(state.model_mm, model):
            state = None  # another model (e.g. reloaded): its labels mean nothing here, start again
    dm = state.model_distances_mm if state is not None else pairwise_distances(model)
    cand = np.flatnonzero(usable)
    p = pts[cand]

    if method == "production":
        reacq = state is None or state.lost or state.method != "production"
        out = None if reacq else _track(p, state, model, dm, config)
        nodes = 0
        if out is None:
            reacq = True
            lab, consistency, _, nodes = _reacquire(p, model, dm, config)
            nf = int((lab >= 0).sum())
            frames = 0 if state is None else state.frames + 1
            if nf < config.min_markers:
                lab = -np.ones(n, dtype=np.int64)
                conf = 0.0
                new_state = _empty_state(n, "production", dm, model)
            else:
                conf = nf / n * consistency
                new_state = _state_after_reacquire(p, lab, model, dm, config, frames)
                if conf < config.min_confidence:
                    new_state = _replace_lost(new_state)
        else:
            lab, conf, new_state = out
        labels = _to_point_indices(lab, cand)
        missing = tuple(int(i) for i in np.flatnonzero(labels < 0))
        return (
            LabelResult(
                labels=labels,
                confidence=float(conf),
                reacquired=reacq,
                method=method,
                missing=missing,
                search_nodes=nodes,
            ),
            new_state,
        )

    # paper baselines: previous positions (camera frame) resolve discordant results
    prev = None
    if state is not None and state.method == method and np.isfinite(state.positions_mm).any():
        prev = state.positions_mm
    lab1, cost1 = paper_distance(p, dm, prev, accept_mm=config.distance_accept_mm, gate_mm=config.gate_mm)
    nodes = 0
    if method == "paper-distance":
        lab = lab1
        found = lab >= 0
        conf = found.mean() * (
            math.exp(-0.5 * float(np.mean((cost1[found] / config.distance_accept_mm) ** 2)))
            if found.any()
            else 0.0
        )
    else:
        inits = [lab1]
        if prev is not None:  # the previous frame's markers' nearest points: a good incumbent, found fast
            ok = np.isfinite(prev[:, 0])
            guess = -np.ones(n, dtype=np.int64)
            if ok.any() and len(p):
                guess[ok] = _gated_assignment(_dist(prev[ok], p) / config.gate_mm)
            inits.append(guess)
        else:  # no previous frame: the interpretation tree's labelling (only the search's starting bound)
            inits.append(_reacquire(p, model, dm, config)[0])
        lab2, mse, nodes = paper_permutation(
            p, dm, inits, missing_penalty_mm=config.missing_penalty_mm, max_nodes=config.max_search_nodes
        )
        lab = lab2.copy()
        disc = {int(a): [int(lab1[a]), int(lab2[a])] for a in np.flatnonzero(lab1 != lab2)}
        for a, j in resolve_by_previous(disc, p, prev, config.gate_mm).items():
            if j == lab[a]:
                continue
            if j in lab:
                continue  # keep the permutation's injective labelling where resolving would duplicate
            lab[a] = j
        found = lab >= 0
        conf = float(found.mean() * math.exp(-0.5 * mse / config.missing_penalty_mm**2))
    labels = _to_point_indices(lab, cand)
    pos = np.full((n, 3), np.nan)
    pos[lab >= 0] = p[lab[lab >= 0]]
    if prev is not None:  # keep the last known position of markers not found this frame
        keep = lab < 0
        pos[keep] = prev[keep]
    new_state = LabelState(
        positions_mm=pos,
        velocity_mm=np.zeros((n, 3)),
        uncertainty_mm=np.zeros(n),
        ref_distances_mm=dm,
        labels=labels.copy(),
        seen=lab >= 0,
        lost=False,
        method=method,
        frames=0 if state is None else state.frames + 1,
        model_distances_mm=dm,
        model_mm=model,
    )
    missing = tuple(int(i) for i in np.flatnonzero(labels < 0))
    return (
        LabelResult(
            labels=labels,
            confidence=float(conf),
            reacquired=prev is None,
            method=method,
            missing=missing,
            search_nodes=nodes,
        ),
        new_state,
    )


def _to_point_indices(lab: np.ndarray, cand: np.ndarray) -> np.ndarray:
    """Labels into the candidate subset -> labels into the points passed in (-1 stays)."""
    out = -np.ones(len(lab), dtype=np.int64)
    ok = lab >= 0
    out[ok] = cand[lab[ok]]
    return out


def _replace_lost(state: LabelState) -> LabelState:
    return replace(state, lost=True)
