"""Which reconstructed 3-D point is which breast (model) marker, and how sure that is: `label_markers`.

The tool's markers are found first by `tracking.toolfind.find_tool` (re-exported here) and excluded by the
caller (`exclude`). Three methods label the N model markers among the remaining points:

- ``"production"`` (this module): frame-to-frame tracking that is never knowingly sure of a guess.

  * Stage 1, the markers seen in the previous frame: gated assignment around their predicted positions
    (`scipy.optimize.linear_sum_assignment`, a "missing" dummy column per marker), checked against the previous
    frame's distances (strain tolerance), against the rigid motion of the others (a marker that jumps relative
    to them by more than the point noise allows was replaced by a nearby stray point) and against the marker's
    image signature (size, and whatever else the caller measures per point, relative to that marker's history).
  * Drift check: every tracked marker is compared with where the others put it, mapped from their configuration
    `drift_window` frames ago (affine or rigid fit, leave-one-out): a stand-in that stays near the marker's place
    but does not move with the breast drifts out; the deformation meanwhile is measured by the others.
  * Stage 2, the missing markers: each is predicted from the *current* positions of the others, not from its last
    position: its configuration when last measured is mapped onto the present by the markers seen both then and
    now (so deformation since is absorbed), or, for a marker not measured since start-up, the model is mapped by
    the markers found. The prediction's uncertainty is the fit's residual scale inflated by its leverage (it grows
    with the deformation since the marker was last seen), and a candidate point is scored by a heavy-tailed
    likelihood against it, against the alternatives (another point, or the marker still hidden and the point a
    stray one of density `clutter_per_mm3`) and by its image signature. A marker takes a point only when that
    posterior probability reaches `accept_probability`; otherwise its candidates are reported as ambiguous and
    the marker as missing. Markers found are predicted again from the enlarged set (a second pass), so a group
    returning together after the deformation changed is found in one frame.
  * Re-checks against the model: a young track (found less than `confirm_frames` ago) whose leave-one-out
    position under the model map of the others becomes improbable is dropped, and a free point that fits a
    marker's model prediction far better than the point holding it, for `swap_frames` frames in a row, takes
    the label (a glint adopted while the marker was hidden is revised when the marker appears). An established
    track is not sure of its marker either when a point that was not near it as its track started explains the
    marker nearly as well or better (within `rival_log_ratio`, the points a missing marker explains discounted):
    its confidence is bounded by its holder's posterior against those points until the next re-check (the
    re-checks run every `drift_every` frames and whenever a point appears that no marker takes), and the frame's
    by it. A point dropped by a check is banned for that marker for `ban_frames` frames.
  * Place probation: a tracked marker whose point is far off its recent place (the mean of its last
    `drift_block` frames, mapped rigidly by the others), or a marker taken afresh whose last frames are at hand,
    is judged over the next frames on the mean of its offsets from that frozen place. Its variance is a random
    effect: the place's own error (the block's noise, the map's error at the marker, the deformation since) is
    shared by every frame and does not average out, the frame noise does. A stand-in that took the marker's place
    as it hid stays off by its offset and is dropped in 2-3 frames, where the drift check needed 10-20. An offset
    accounted for otherwise is not a stand-in's: a flagged point's (its blob touches another, `place_flag_mm`)
    or one the others' deformation since the place matches (their rigid residuals beyond the noise).
  * Image signatures are learned from established tracks only (a young track may be a stand-in).
  * Few markers in view: an established track is held by 2-3 markers followed frame to frame (`hold_markers`;
    a start-up from scratch needs 5), so that the markers that return are found from it.
  * Start-up, loss of track or too few markers: re-acquisition from scratch by an interpretation tree (maximum
    consistent set) against the *model* distance matrix under a strain tolerance, with bitset forward checking
    and branch-and-bound, a proper rigid fit that rejects mirror-image interpretations and an affine
    leave-one-out check; then every marker found is scored by its leave-one-out model posterior against the free
    points and "missing", and kept only above `accept_probability`.

  Confidence: each labelled marker's probability that its point is that marker (the posterior above, through a
  calibration map fitted on simulated sequences so that reported values match the measured fraction of right
  labels, see `tracking.labelling_suite`), and the frame's: the probability that every label is right.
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
from scipy.special import gammaln
from scipy.stats import chi2

from tracking.geometry import eigvalsh, kabsch, pairwise_distances
from tracking.labelling_baselines import paper_distance, paper_permutation, resolve_by_previous
from tracking.labelling_calibration import calibrate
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
_LOG_CLIP = 60.0


# ------------------------------------------------------------------------------------------------ helpers


def _affine_loo_residuals(src: np.ndarray, dst: np.ndarray) -> np.ndarray:
    """(n,) leave-one-out residual norms (mm) of the least-squares affine map src -> dst (n >= 5), from the hat
    matrix (e_i / (1 - h_ii)); inf where a point is needed to determine the map (h_ii ~ 1)."""
    a = np.hstack([src, np.ones((len(src), 1))])
    h = a @ np.linalg.pinv(a)
    e = np.linalg.norm(dst - h @ dst, axis=1)
    lev = 1.0 - np.diag(h)
    return np.where(lev > 1e-6, e / np.maximum(lev, 1e-6), np.inf)


@dataclass(frozen=True)
class _Map:
    """A least-squares map src -> dst: affine (enough points, well conditioned) or proper rigid.

    coef: (4, 3), dst ~ [src - centre, 1] @ coef; s: per-axis residual scale (dof-corrected), mm; e, loo:
    (n, 3) in-sample and leave-one-out residual vectors; kind: "affine" | "rigid"; gram_inv: (4, 4) [affine] or
    (6, 6) [rigid, linearised in rotation and translation] inverse normal matrix, for a query's leverage (None:
    undetermined); centre, spread: of src."""

    coef: np.ndarray
    s: float
    e: np.ndarray
    loo: np.ndarray
    kind: str
    gram_inv: np.ndarray | None
    centre: np.ndarray
    spread: float
    n: int

    def predict(self, query: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """(Q, 3) predictions and (Q,) leverages (>= 0) of query points (Q, 3) in src's frame."""
        qc = query - self.centre
        q1 = np.hstack([qc, np.ones((len(query), 1))])
        mu = q1 @ self.coef
        if self.kind == "affine":
            h = np.einsum("ij,jk,ik->i", q1, self.gram_inv, q1)
        elif self.gram_inv is not None:  # rigid: the linearised parameter covariance at the query (lever arm)
            jq = _rigid_jacobian(qc @ self.coef[:3])
            h = np.einsum("nai,ij,naj->n", jq, self.gram_inv, jq) / 3.0
        else:
            h = np.full(len(query), np.inf)
        return mu, np.maximum(h, 0.0)

    def studentized(self) -> np.ndarray:
        """(n,) residual norms divided by sqrt(1 - leverage) (= sqrt(|e| |loo|)): noise-only values of all
        points are alike, while a leave-one-out residual overstates the lever-arm points'."""
        return np.sqrt(np.linalg.norm(self.e, axis=1) * np.linalg.norm(self.loo, axis=1))


def _fit_map(
    src: np.ndarray, dst: np.ndarray, *, min_affine: int = 7, rigid: bool = False, loo: bool = True
) -> _Map:
    """Least-squares map src (n, 3) -> dst (n, 3), n >= 3: affine with >= min_affine well-conditioned points
    (unless `rigid`), else proper rigid (Kabsch), with its residual scale and leave-one-out residuals (hat matrix
    for the affine, linearised for the rigid; loo=False leaves a rigid map's at inf, for prediction only)."""
    n = len(src)
    c = src.mean(axis=0)
    sc = src - c
    spread = float((sc**2).sum())
    if not rigid and n >= min_affine:
        a = np.hstack([sc, np.ones((n, 1))])
        gram = a.T @ a
        # well conditioned: the smallest spread of the (centred) points not tiny against the largest
        ev = eigvalsh(gram[:3, :3])
        gi = np.linalg.inv(gram) if ev[0] > 1e-6 * ev[-1] else None
        coef = gi @ (a.T @ dst) if gi is not None else None
        # an affine map that mirrors (det < 0) is no motion of a breast: a mirror-image interpretation must not
        # find its support here
        if coef is not None and np.linalg.det(coef[:3]) > 0:
            e = dst - a @ coef
            lev = np.einsum("ij,jk,ik->i", a, gi, a)
            loo = e / np.maximum(1.0 - lev, 1e-3)[:, None]
            s = math.sqrt(float(np.einsum("ij,ij->", e, e)) / max(3 * n - 12, 1))
            return _Map(coef, s, e, loo, "affine", gi, c, spread, n)
    r, t, _ = kabsch(dst, sc)
    coef = np.vstack([r.T, t])
    y = sc @ r.T
    e = dst - (y + t)
    s = math.sqrt(float(np.einsum("ij,ij->", e, e)) / max(3 * n - 6, 1))
    # leave-one-out residuals from the linearised hat matrix of the 6 rigid parameters (rotation, translation):
    # J_i = [-[y_i]x, I], H_ii = J_i (J^T J)^-1 J_i^T, loo_i = (I - H_ii)^-1 e_i
    jac = _rigid_jacobian(y)
    info = np.einsum("nki,nkj->ij", jac, jac)
    need_loo = loo
    loo = np.full_like(e, np.inf)  # a point the fit cannot do without has no leave-one-out prediction
    info_inv = None
    ev = eigvalsh(info)
    if ev[0] > 1e-12 * ev[-1]:
        info_inv = np.linalg.inv(info)
        if n >= 4 and need_loo:
            hii = np.einsum("nai,ij,nbj->nab", jac, info_inv, jac)
            m = np.eye(3) - hii
            ok = np.linalg.det(m) > 1e-6
            loo[ok] = np.linalg.solve(m[ok], e[ok][..., None])[..., 0]
    return _Map(coef, s, e, loo, "rigid", info_inv, c, spread, n)


def _rigid_jacobian(y: np.ndarray) -> np.ndarray:
    """(n, 3, 6) derivative of rotated points y (n, 3) by a small rotation and translation: [-[y]x, I]."""
    jac = np.zeros((len(y), 3, 6))
    jac[:, 0, 1], jac[:, 0, 2] = y[:, 2], -y[:, 1]
    jac[:, 1, 0], jac[:, 1, 2] = -y[:, 2], y[:, 0]
    jac[:, 2, 0], jac[:, 2, 1] = y[:, 1], -y[:, 0]
    jac[:, :, 3:] = np.eye(3)
    return jac


def _maps(src: np.ndarray, dst: np.ndarray) -> list[_Map]:
    """The rigid map src -> dst, and the affine one when there are enough points for it."""
    rigid = _fit_map(src, dst, rigid=True)
    if len(src) < 7:
        return [rigid]
    affine = _fit_map(src, dst)
    return [rigid, affine] if affine.kind == "affine" else [rigid]


@functools.lru_cache(maxsize=8)
def _t3_const(nu: float) -> np.float64:
    """`_log_t3`'s normalising constant for one dof nu (the same floats as its array expression)."""
    v = np.asarray(nu, dtype=np.float64)
    return gammaln(0.5 * (v + 3.0)) - gammaln(0.5 * v) - 1.5 * np.log(v * math.pi)


def _log_t3(r2: np.ndarray, s: np.ndarray, nu: np.ndarray | float) -> np.ndarray:
    """log density (1/mm^3) of an isotropic 3-D Student t with per-axis scale s (mm) and nu dof at squared
    distance r2 (mm^2) (broadcast together)."""
    if isinstance(nu, int | float):  # one dof for all (the model checks'): its constant once per value
        nu = float(nu)
        const = _t3_const(nu)
    else:
        nu = np.asarray(nu, dtype=np.float64)
        const = gammaln(0.5 * (nu + 3.0)) - gammaln(0.5 * nu) - 1.5 * np.log(nu * math.pi)
    s2 = np.square(s)
    return const - 1.5 * np.log(s2) - 0.5 * (nu + 3.0) * np.log1p(r2 / (nu * s2))


def _posteriors(log_l: np.ndarray) -> np.ndarray:
    """(A, J) probability that point j is marker a, from log likelihood ratios (A, J) of "j is a" against "a is
    hidden and j a stray point": exp(l_aj) / (1 + sum_k exp(l_ak) + sum_{b != a} exp(l_bj)), the alternatives
    for the marker (another point, or none) and for the point (another marker)."""
    if log_l.size == 0:
        return np.zeros(log_l.shape)
    ll = np.clip(log_l, -_LOG_CLIP, _LOG_CLIP)
    top = max(float(ll.max()), 0.0)
    e = np.exp(ll - top)
    den = math.exp(-top) + e.sum(axis=1, keepdims=True) + e.sum(axis=0, keepdims=True) - e
    return e / den


def _assign(cost: np.ndarray, unassigned: float) -> np.ndarray:
    """Rows -> columns of a cost matrix (R, K) minimising the total (_BIG = not allowed), each row free to stay
    unassigned at cost `unassigned` (a dummy column per row). Returns (R,) column index or -1."""
    r, k = cost.shape
    full = np.full((r, k + r), _BIG)
    full[:, :k] = cost
    full[np.arange(r), k + np.arange(r)] = unassigned
    rows, cols = linear_sum_assignment(full)
    out = -np.ones(r, dtype=np.int64)
    ok = (cols < k) & (full[rows, cols] < _BIG)
    out[rows[ok]] = cols[ok]
    return out


def _best_assignment(log_l: np.ndarray) -> np.ndarray:
    """Rows -> columns maximising the summed log likelihood ratio over pairs with a positive one (a row may stay
    unassigned at 0). Returns (A,) column index or -1."""
    a, j = log_l.shape
    if a == 0 or j == 0:
        return -np.ones(a, dtype=np.int64)
    return _assign(np.where(log_l > 0, -np.minimum(log_l, _LOG_CLIP), _BIG), 0.0)


def _signature_z(sig: np.ndarray | None, mean: np.ndarray, sd: np.ndarray) -> np.ndarray | None:
    """(A, J) largest |z| over signature columns of points (J, S) against markers' mean/sd (A, S); NaN
    columns (unmeasured) count as agreeing. None without signatures."""
    if sig is None:
        return None
    z = np.abs(sig[None, :, :] - mean[:, None, :]) / sd[:, None, :]
    z = np.where(np.isfinite(z), z, 0.0)
    return z.max(axis=2)


# ------------------------------------------------------------------------------------------------ config


@dataclass(frozen=True)
class LabelConfig:
    """Tuning of breast-marker labelling. Distances mm; per-frame quantities per call of `label_markers`.

    Tracking (stage 1):
        gate_mm: assignment gate around a marker seen in the previous frame.
        strain_abs_mm, strain_rel: frame-to-frame distance check, |d - d_prev| <= abs + rel * d_prev (widened to
            8 sigma of the point noise when that is larger).
        jump_mm: a tracked marker whose point moved more than max(jump_mm, 6.5 sigma) relative to the others'
            rigid motion has been replaced by a nearby stray point.
        noise_mm: initial point-noise estimate (per axis); tracking re-estimates it from the rigid-fit residuals.
        constant_velocity: predict with the last frame-to-frame velocity.
    Drift check:
        drift_window, drift_block: a tracked marker is checked against where the others put it, from the mean of
            drift_block frames drift_window frames ago to the mean of the last drift_block frames.
        drift_every: the drift check (and the model re-check of established tracks) runs every this many frames.
        drift_mm, drift_factor: it is dropped when its point stayed put in the camera frame while the breast
            carried the marker on (a reflection fixed in the room), or when its studentized residual exceeds
            max(1.5 drift_mm, drift_factor x the others' median).
    Finding missing markers (stage 2) and the probability model:
        clutter_near_per_mm3, clutter_per_mm3: density of stray points, the alternative to "this point is the
            marker": near a marker's recent place (tracking, re-finding a marker from its last configuration;
            reflections and glints gather at the markers, and such a prediction is tight) and around a
            prediction from the model (a marker not measured since start-up: a wide region).
        tail_dof, track_dof, noise_dof: degrees of freedom of the Student-t prediction error (small = heavy
            tails) of a prediction from the model (deformation since the MRI makes some markers' much worse than
            the typical one), of one from the marker's configuration when last seen, and of a tracked marker's
            from the previous frame (Gaussian point noise).
        motion_mm: non-rigid motion of a marker between two frames allowed for besides the noise (per axis).
        deform_rate_mm: deformation rate assumed at start-up, mm per frame (then measured by the drift check):
            the uncertainty of a hidden marker predicted from its configuration when last seen grows by it per
            frame since (times its distance to the nearest marker seen both then and now over 30 mm).
        track_prior_odds: prior odds that a marker tracked last frame is still visible (not granted to a point
            that moved more than restart_sigma noise sigmas, unless it agrees as well with the marker's mean place
            over the last drift_block frames and no other point is nearly as likely there: its track starts
            again, as a young one).
        accept_probability, accept_frames: a missing marker takes a point only when the posterior of the point's
            mean evidence over the frames it has been a candidate (at most candidate_memory, matched within
            candidate_mm) reaches accept_probability over >= accept_frames frames, or persist_probability over
            >= persist_frames frames with no rival candidate (a marker the model predicts poorly, seen steadily),
            or at once when it reaches accept_now_probability; weaker candidates are reported ambiguous. accept_probability is also the re-acquisition's per-marker test.
        signature_floor: smallest relative spread of an image-signature component (e.g. 0.05 = 5 %; a marker
            not measured yet is compared with the others' at 1.5 times that).
        signature_veto: a point whose signature is more than this many spreads from the marker's is not it.
        confirm_frames: a track younger than this is "young": its confidence is bounded by the posterior it
            was found with and by its leave-one-out model posterior, and calibrated as such.
        swap_frames, swap_log_ratio: a free point whose model likelihood for a marker exceeds the holder's by
            this log ratio for swap_frames frames in a row takes the label.
        rival_log_ratio, rival_scale_mm: a missing marker takes a point only if no other point comes within this
            log likelihood ratio of it, judged at a prediction scale of at least rival_scale_mm (two stand-ins
            either side of a hidden marker: too close to choose); a new point within it of an established
            track's holder under the model check bounds the track's confidence.
        ban_frames, ban_mm: a point dropped by a check is not taken for that marker again within ban_mm of
            where it was for ban_frames frames.
        search_gate_mm: stage 2 runs only when a free point lies this close to where a missing marker was last
            put (or a candidate is pending).
        search_every: when a point appears that no marker takes, and every this many frames (0 = only then),
            the missing markers are searched by the model distances with the labelled ones fixed.
    Re-acquisition (start-up, lost track):
        model_abs_mm, model_rel: |d - d_model| <= abs + rel * d_model against the model distance matrix (covers
            the breast's deformation since the MRI).
        max_rigid_rms_mm: a re-acquired set whose proper rigid fit to the model is worse than this is rejected
            (mirror images, wrong interpretations).
        max_affine_loo_mm: drops a marker farther than this from its prediction by an affine fit of the model to
            the other markers (leave-one-out).
        outlier_factor, outlier_floor_mm: also drops a marker whose rms distance residual against the model
            exceeds outlier_factor x the median of the others' and outlier_floor_mm (0 = off).
        min_markers: fewest markers of a search by model distances (>= 3); re-acquisition from scratch needs at
            least 5 (and min_markers), each checkable against the others and no more than 3 spreads from the
            others' size.
        hold_markers: fewest markers that keep an established track (>= 2; at most min_markers): with fewer than
            3 the markers are followed by their frame-to-frame continuity alone (translation), which a
            re-acquisition from scratch cannot replace (4 markers cannot be labelled from scratch; a track
            followed through the few frames where only 2-3 are seen is right when they return).
        few_cap, few_frames: a re-acquisition that found fewer than 60 % of the model reports at most few_cap
            per marker (and for the frame) until its tracks have held few_frames frames with no search from
            scratch contradicting them (each contradiction restarts the count) or it has grown to 60 % of the model
            (a handful of points among clutter can match a few model distances by chance; real markers in the
            wrong places hold as long as they stay in view).
        min_confidence: when the established markers' joint confidence falls below this the track is lost (the
            next frame re-acquires).
        max_model_violation: fraction of the found markers' pairs allowed outside the model tolerance before the
            track is declared wrong and re-acquired.
        max_search_nodes: cap on search-tree nodes per frame (re-acquisition, permutation search).
        marker_log_odds: log odds one more marker explained is worth: an interpretation no proper motion
            reproduces (a mirror image) explaining k more markers than the one found leaves a confidence of
            1 / (1 + exp(k marker_log_odds)).
    Paper baselines: missing_penalty_mm (paper-permutation, a pair with a missing marker costs this squared),
        distance_accept_mm (paper-distance: a marker whose best mean row residual exceeds this is missing).
    Place probation (a stand-in that takes a marker's place as it hides):
        place_sigma, place_drop, place_frames: a tracked marker whose point is more than place_sigma scales off
            its recent place (the mean of its last drift_block frames, mapped rigidly by the others, leave-one-out),
            or a marker taken afresh whose last drift_block frames are in the history, is on probation for
            place_frames frames: the mean of its offsets since from that frozen place is tested against the
            place's own error shared by every frame (the block's noise, the map's error at the marker, the
            deformation since) plus the frame noise averaged over the frames (a random effect: a true marker's
            offsets do not average below its place's error, a stand-in's do not shrink at all). More than
            place_drop scales off: it is not the marker (dropped and banned); on its first frame more than
            place_drop_now scales off: left out for that frame. Not when the offset is accounted for otherwise
            (judged again with the place's shared error enlarged): its point is flagged (its blob touches
            another; a centre bias of place_flag_mm per axis), or the steady others' residuals about their
            rigid map exceed the noise (their deformation since the place, a push near the needle's entry).
    calibrated: report calibrated confidences (False: the raw posteriors, e.g. to fit the calibration).
    """

    gate_mm: float = 6.0
    strain_abs_mm: float = 2.0
    strain_rel: float = 0.02
    jump_mm: float = 2.0
    noise_mm: float = 0.3
    constant_velocity: bool = False
    drift_window: int = 20
    drift_every: int = 4
    drift_block: int = 5
    drift_mm: float = 1.2
    drift_factor: float = 3.5
    clutter_per_mm3: float = 1e-5
    clutter_near_per_mm3: float = 2e-4
    tail_dof: float = 4.0
    track_dof: float = 10.0
    noise_dof: float = 50.0
    motion_mm: float = 0.2
    deform_rate_mm: float = 0.02
    restart_sigma: float = 3.5
    track_prior_odds: float = 100.0
    accept_probability: float = 0.9
    accept_frames: int = 2
    accept_now_probability: float = 0.99
    persist_probability: float = 0.8
    persist_frames: int = 3
    candidate_mm: float = 2.5
    candidate_memory: int = 10
    signature_floor: float = 0.05
    signature_veto: float = 5.0
    confirm_frames: int = 15
    swap_frames: int = 3
    swap_log_ratio: float = 6.9
    rival_log_ratio: float = 4.5
    rival_scale_mm: float = 2.0
    ban_frames: int = 30
    search_gate_mm: float = 15.0
    marker_log_odds: float = 3.0
    few_cap: float = 0.1
    few_frames: int = 60
    search_every: int = 15
    ban_mm: float = 1.5
    model_abs_mm: float = 4.0
    model_rel: float = 0.12
    max_rigid_rms_mm: float = 8.0
    max_affine_loo_mm: float = 16.0
    outlier_factor: float = 3.0
    outlier_floor_mm: float = 1.5
    min_markers: int = 4
    min_confidence: float = 0.3
    max_model_violation: float = 0.5
    max_search_nodes: int = 200_000
    missing_penalty_mm: float = 10.0
    distance_accept_mm: float = 6.0
    calibrated: bool = True
    hold_markers: int = 2
    place_sigma: float = 3.5
    place_drop: float = 4.5
    place_drop_now: float = 5.0
    place_frames: int = 5
    place_flag_mm: float = 1.0

    def __post_init__(self) -> None:
        positive = (
            "gate_mm",
            "strain_abs_mm",
            "jump_mm",
            "noise_mm",
            "drift_mm",
            "drift_factor",
            "clutter_per_mm3",
            "clutter_near_per_mm3",
            "tail_dof",
            "track_dof",
            "noise_dof",
            "motion_mm",
            "deform_rate_mm",
            "restart_sigma",
            "track_prior_odds",
            "signature_floor",
            "signature_veto",
            "swap_log_ratio",
            "rival_log_ratio",
            "rival_scale_mm",
            "ban_mm",
            "candidate_mm",
            "search_gate_mm",
            "marker_log_odds",
            "model_abs_mm",
            "max_rigid_rms_mm",
            "max_affine_loo_mm",
            "outlier_floor_mm",
            "missing_penalty_mm",
            "distance_accept_mm",
            "place_sigma",
            "place_drop",
            "place_drop_now",
            "place_flag_mm",
        )
        for name in positive:
            v = getattr(self, name)
            if isinstance(v, bool) or not (isinstance(v, int | float) and math.isfinite(v) and v > 0):
                raise ValueError(f"LabelConfig.{name}: expected a finite number > 0, got {v!r}")
        for name in ("strain_rel", "model_rel", "outlier_factor"):
            v = getattr(self, name)
            if isinstance(v, bool) or not (isinstance(v, int | float) and math.isfinite(v) and v >= 0):
                raise ValueError(f"LabelConfig.{name}: expected a finite number >= 0, got {v!r}")
        probabilities = ("min_confidence", "max_model_violation", "accept_probability", "persist_probability")
        probabilities += ("accept_now_probability", "few_cap")
        for name in probabilities:
            v = getattr(self, name)
            if isinstance(v, bool) or not (isinstance(v, int | float) and 0 <= v <= 1):
                raise ValueError(f"LabelConfig.{name}: expected a number in [0, 1], got {v!r}")
        ints = {
            "min_markers": 3,
            "hold_markers": 2,
            "max_search_nodes": 1,
            "drift_window": 2,
            "drift_block": 1,
            "confirm_frames": 0,
        }
        ints |= {
            "swap_frames": 1,
            "ban_frames": 0,
            "accept_frames": 1,
            "persist_frames": 1,
            "candidate_memory": 1,
            "place_frames": 1,
        }
        for name, low in ints.items():
            v = getattr(self, name)
            if not isinstance(v, int) or isinstance(v, bool) or v < low:
                raise ValueError(f"LabelConfig.{name}: expected an int >= {low}, got {v!r}")
        if self.hold_markers > self.min_markers:
            raise ValueError(
                f"LabelConfig.hold_markers: expected at most min_markers ({self.min_markers}), got {self.hold_markers!r}"
            )
        for name in ("constant_velocity", "calibrated"):
            if not isinstance(getattr(self, name), bool):
                raise ValueError(f"LabelConfig.{name}: expected a bool, got {getattr(self, name)!r}")


# ------------------------------------------------------------------------------------------------ results


@dataclass(frozen=True)
class LabelResult:
    """Labels of the N model markers for one frame.

    labels: (N,) int, per MODEL marker: index into the points passed in, or -1 = missing.
    confidence: 0..1, the probability that every label is right (production: calibrated; the paper methods
        report their own heuristic score).
    marker_confidence: (N,) per labelled marker the probability that its point is that marker (NaN where
        missing).
    reacquired: labelling started from scratch this frame (production: re-acquisition ran; the paper methods
        label every frame from scratch and report True when no previous frame resolved discordant results).
    method: the method used.
    missing: model-marker indices labelled -1.
    search_nodes: nodes visited by a tree search this frame (0 when none ran).
    ambiguous: point indices that could be a missing marker but were not taken (not sure enough).
    uncertain_reason: why the labelling is not sure ("" when it is): ambiguous candidates, markers on
        probation, a re-acquisition, a low confidence.
    marker_age: (N,) frames each labelled marker has been followed (0 = found this frame; -1 missing); a track
        younger than LabelConfig.confirm_frames is "young".
    """

    labels: np.ndarray
    confidence: float
    reacquired: bool
    method: str
    missing: tuple[int, ...] = ()
    search_nodes: int = 0
    marker_confidence: np.ndarray = field(default_factory=lambda: np.zeros(0))
    ambiguous: tuple[int, ...] = ()
    uncertain_reason: str = ""
    marker_age: np.ndarray = field(default_factory=lambda: np.zeros(0, dtype=np.int64))


@dataclass(frozen=True)
class LabelState:
    """Carried from frame to frame (treat as opaque). Arrays are per model marker (N) unless said otherwise.

    positions_mm: (N, 3) measured positions, or for missing markers their prediction (camera frame);
    velocity_mm: (N, 3) per frame; ref_distances_mm: (N, N) distances of the last measured configuration (they
    follow the deformation); labels: (N,) last labels (into that frame's points); seen: measured last frame;
    measured: measured since the last re-acquisition; model_distances_mm, model_mm: the model the state belongs
    to (another model restarts the labelling); lost: the next frame must re-acquire; method: the method that made
    the state; frames: frames processed; noise_mm: running estimate of the point noise per axis.
    Production only:
    snap_mm: (N, N, 3) per marker, every marker's position in the frame it was last measured (NaN: not measured
        then), to predict it from the others when it is missing (snap_trusted: (N,) recorded while its track was
        established, not by a young track; snap_frame: (N,) the frame it was recorded in); acq_snap_mm: (N, N,
        3) the configuration in which each marker's current track started (a young track is checked against it); history_mm: (W, N, 3) the measured configuration
        of the last W frames, oldest first (NaN: not measured), for the drift check; age: (N,) frames since the
        marker's track started (-1: not tracked); sig_mean, sig_var: (N, S) running mean and variance of each
        marker's image signature (NaN: none yet); ban_mm, ban_cam_mm: (N, 3) a point dropped for this marker,
        carried with the breast and fixed in the camera frame, ban_frames: (N,) frames the ban still holds; challenger_mm: (N, 3) a free point that fits the marker's model
        prediction better than its holder, challenger_frames: (N,) in how many frames in a row; acq_p: (N,) the
        posterior each track was started with (it bounds a young track's confidence); cap: (N,) the reported
        confidence a young track may not exceed (a start-up with few markers); pending: the missing
        markers' candidate points and their evidence so far; n_free: points left unlabelled last frame;
        deform_rate: the deformation the tracked markers show beyond the noise, mm per frame (running mean);
        seed_mm, seed_frames: a point the seeded search proposed for a marker but did not take, and in how many
        searches in a row; probe_ref_mm: (N, N, 3) per marker on place probation the configuration its place is
        mapped from (the mean of its last drift_block frames before it), probe_sum_mm: (N, 3) its offsets from that
        place summed, probe_n: (N,) over how many frames (0: not on probation), probe_frame: (N,) the frame of the
        block's last row; rigid_scale_mm: the tracked markers' per-axis residual scale about the rigid map from the
        mean of their last drift_block frames onto the current one (running mean; NaN before it is measured): what
        the noise gives such a map, its scatter along the line of sight and the markers' small motions included;
        model_bound: (N,) the posterior of an established track's holder against the new points its last model
        re-check found nearly as likely the marker or likelier (within rival_log_ratio; NaN: none): it bounds the
        track's confidence until the next re-check, however long the track is established; known_mm, known_cam_mm: (N, Q, 3) the
        free points near each marker's point when its track started (carried with the breast, and fixed in the
        camera frame; NaN padded): alternatives its start already weighed; cap_hold: (N,) frames each track has
        held with no search from scratch contradicting it (-1: not tracked): a start-up's cap lifts when its
        tracks reach few_frames.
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
    noise_mm: float = 0.3
    model_mm: np.ndarray = field(default_factory=lambda: np.zeros((0, 3)))
    snap_mm: np.ndarray = field(default_factory=lambda: np.zeros((0, 0, 3)))
    snap_trusted: np.ndarray = field(default_factory=lambda: np.zeros(0, dtype=bool))
    snap_frame: np.ndarray = field(default_factory=lambda: np.zeros(0, dtype=np.int64))
    acq_snap_mm: np.ndarray = field(default_factory=lambda: np.zeros((0, 0, 3)))
    history_mm: np.ndarray = field(default_factory=lambda: np.zeros((0, 0, 3)))
    age: np.ndarray = field(default_factory=lambda: np.zeros(0, dtype=np.int64))
    sig_mean: np.ndarray | None = None
    sig_var: np.ndarray | None = None
    ban_mm: np.ndarray = field(default_factory=lambda: np.zeros((0, 3)))
    ban_frames: np.ndarray = field(default_factory=lambda: np.zeros(0, dtype=np.int64))
    ban_cam_mm: np.ndarray = field(default_factory=lambda: np.zeros((0, 3)))
    challenger_mm: np.ndarray = field(default_factory=lambda: np.zeros((0, 3)))
    challenger_frames: np.ndarray = field(default_factory=lambda: np.zeros(0, dtype=np.int64))
    acq_p: np.ndarray = field(default_factory=lambda: np.zeros(0))
    cap: np.ndarray = field(default_factory=lambda: np.zeros(0))
    pending: _Pending | None = None
    n_free: int = 0
    deform_rate: float = 0.02
    seed_mm: np.ndarray = field(default_factory=lambda: np.zeros((0, 3)))
    seed_frames: np.ndarray = field(default_factory=lambda: np.zeros(0, dtype=np.int64))
    probe_ref_mm: np.ndarray = field(default_factory=lambda: np.zeros((0, 0, 3)))
    probe_sum_mm: np.ndarray = field(default_factory=lambda: np.zeros((0, 3)))
    probe_n: np.ndarray = field(default_factory=lambda: np.zeros(0, dtype=np.int64))
    probe_frame: np.ndarray = field(default_factory=lambda: np.zeros(0, dtype=np.int64))
    rigid_scale_mm: float = float("nan")
    model_bound: np.ndarray = field(default_factory=lambda: np.zeros(0))
    known_mm: np.ndarray = field(default_factory=lambda: np.zeros((0, 0, 3)))
    known_cam_mm: np.ndarray = field(default_factory=lambda: np.zeros((0, 0, 3)))
    cap_hold: np.ndarray = field(default_factory=lambda: np.zeros(0, dtype=np.int64))


# ------------------------------------------------------------------------------------------------ re-acquisition


def _bits_of(mask: int):
    while mask:
        low = mask & -mask
        yield low.bit_length() - 1
        mask ^= low


def _reacquire(
    p: np.ndarray, model: np.ndarray, dm: np.ndarray, config: LabelConfig, *, fixed: np.ndarray | None = None
) -> tuple[np.ndarray, float, float, int, int]:
    """Maximum consistent set of model markers among candidate points p (K, 3) under the model strain tolerance.

    Interpretation tree over the markers (each either a point or missing) with pairwise-constraint forward
    checking on bitsets; maximises the number of markers found, then minimises the normalised squared distance
    residual; leaves must pass a proper rigid fit (<= max_rigid_rms_mm). `fixed` (N,) point per marker or -1:
    markers already labelled keep their point (a seeded search for the others). Returns (labels (N,) into p or
    -1, consistency 0..1, rigid rms mm, nodes, the most markers an interpretation explained that no proper rigid
    motion reproduces: a mirror image, when it is more than the answer's).
    """
    n = len(model)
    k = len(p)
    labels = -np.ones(n, dtype=np.int64)
    if k < config.min_markers:
        return labels, 0.0, math.inf, 0, 0
    dp = pairwise_distances(p)
    # seeded: the fixed markers constrain the others so much that a wider tolerance (more deformation) is safe
    widen = 1.5 if fixed is not None else 1.0
    tm = widen * (config.model_abs_mm + config.model_rel * dm)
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
        # nested lists of Python ints in one call (int() of each element: ~20x the time)
        bits = packed.tolist()
        unary_bits = (unary.astype(np.int64) * w).sum(axis=1).tolist()
    else:
        wobj = np.array([1 << i for i in range(k)], dtype=object)
        bits = [
            [[int(np.dot(comp[a, b, j].astype(object), wobj)) for j in range(k)] for b in range(n)]
            for a in range(n)
        ]
        unary_bits = [int(np.dot(unary[a].astype(object), wobj)) for a in range(n)]
    is_fixed = [False] * n
    if fixed is not None:
        for a in np.flatnonzero(fixed >= 0).tolist():
            unary_bits[a] = 1 << int(fixed[a])
            is_fixed[a] = True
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
        if count + nonempty >= best["count"] and not is_fixed[u]:
            dfs(depth + 1, count, cost, doms, used)

    dfs(0, 0, 0.0, {a: unary_bits[a] for a in range(n)}, 0)
    chosen = best if best["labels"] is not None else fallback
    if chosen["labels"] is None:
        return labels, 0.0, math.inf, nodes, max(fallback["count"], 0)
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
    return lab, consistency, chosen["rms"], nodes, max(fallback["count"], 0)


@functools.lru_cache(maxsize=64)
def _triu(n: int) -> tuple[np.ndarray, np.ndarray]:
    return np.triu_indices(n, 1)


def _gated_assignment(cost: np.ndarray) -> np.ndarray:
    """Rows -> columns of a cost matrix in units of the gate (> 1 = outside); each row may stay unassigned
    at cost 1 (a dummy "missing" column per row). Returns (R,) column index or -1."""
    return _assign(np.where(cost > 1.0, _BIG, cost), 1.0)


def _dist(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    d = a[:, None, :] - b[None, :, :]
    return np.sqrt(np.einsum("ijk,ijk->ij", d, d))


def _median0(a: np.ndarray) -> np.ndarray:
    """np.median(a, axis=0) of finite rows, the same floats, from one sort (np.median costs ~10 us a call)."""
    s = np.sort(a, axis=0)
    h = len(s) // 2
    return s[h] if len(s) % 2 else (s[h - 1] + s[h]) / 2.0


def _loo_medians(x: np.ndarray) -> np.ndarray:
    """(n,) np.median(np.delete(x, i)) for every i (n >= 2), the same floats, from one sort."""
    n = len(x)
    if not np.isfinite(x).all():  # NaN propagates in np.median: keep its rules
        return np.array([np.median(np.delete(x, i)) for i in range(n)])
    s = np.sort(x)
    rank = np.empty(n, np.int64)
    rank[np.argsort(x, kind="stable")] = np.arange(n)

    def kth(k: int) -> np.ndarray:  # the k-th smallest of x without x[i], for every i
        return np.where(k < rank, s[k], s[k + 1])

    m = n - 1
    return kth(m // 2) if m % 2 else (kth(m // 2 - 1) + kth(m // 2)) / 2.0


# ------------------------------------------------------------------------------------------------ production


@dataclass(frozen=True)
class _Points:
    """The candidate points of one call (tool points and NaN rows removed): p (K, 3) mm; sig (K, S) image
    signatures or None; flagged (K,) bool, blobs that touch another (their signature is not trusted)."""

    p: np.ndarray
    sig: np.ndarray | None
    flagged: np.ndarray


@dataclass(frozen=True)
class _SigModel:
    """Per-marker signature expectation: mean, sd (N, S); a marker without history gets the population's."""

    mean: np.ndarray
    sd: np.ndarray


def _signature_model(
    sig_mean: np.ndarray | None, sig_var: np.ndarray | None, config: LabelConfig
) -> _SigModel | None:
    if sig_mean is None or sig_var is None or not np.isfinite(sig_mean).any():
        return None
    mean = sig_mean.copy()
    floor = config.signature_floor * np.abs(mean)
    sd = np.sqrt(np.maximum(sig_var, 0.0))
    sd = np.maximum(sd, floor)
    known = np.isfinite(mean).all(axis=1)
    if (~known).any():
        # all breast markers are the same kind of sphere: an unmeasured marker should look like the others
        # the known rows are finite: np.median (np.nanmedian goes through masked arrays on small inputs, ~1 ms)
        pop = _median0(mean[known])
        spread = _median0(np.abs(mean[known] - pop)) * 1.4826 if known.sum() > 2 else 0.0
        mean[~known] = pop
        sd[~known] = np.maximum(1.5 * np.maximum(spread, config.signature_floor * np.abs(pop)), 1e-9)
    return _SigModel(mean, sd)


def _signature_terms(
    pts: _Points, model: _SigModel | None, markers: np.ndarray, config: LabelConfig
) -> np.ndarray:
    """(A, K) log-likelihood terms of the points' signatures for the given markers: -(z - 2.5)^2/2 beyond 2.5
    spreads, 0 within (no bonus for agreeing: stray reflections can look like markers), -inf beyond the veto; 0 for flagged points (a merged
    blob's size says nothing) and without signatures."""
    k = len(pts.p)
    if model is None or pts.sig is None:
        return np.zeros((len(markers), k))
    z = _signature_z(pts.sig, model.mean[markers], model.sd[markers])
    z[:, pts.flagged] = 0.0
    # no penalty within 2.5 spreads: the noise of a size estimate must not choose between two likely points
    return np.where(z > config.signature_veto, -np.inf, -0.5 * np.square(np.maximum(z - 2.5, 0.0)))


def _update_signatures(
    sig_mean: np.ndarray | None,
    sig_var: np.ndarray | None,
    pts: _Points,
    lab: np.ndarray,
    config: LabelConfig,
    established: np.ndarray | None = None,
) -> tuple[np.ndarray | None, np.ndarray | None]:
    """Running mean/variance (exponential, 10 % per frame) of each labelled marker's signature; with
    established (N,), only of those markers and of markers not measured yet (a young track may be a stand-in: a
    reflection 30 % smaller than the marker, taken 4.9 spreads off, taught the marker its own size in a few
    frames and kept the label for 21)."""
    if pts.sig is None:
        return sig_mean, sig_var
    n, s = len(lab), pts.sig.shape[1]
    mean = np.full((n, s), np.nan) if sig_mean is None or sig_mean.shape != (n, s) else sig_mean.copy()
    var = np.full((n, s), np.nan) if sig_var is None or sig_var.shape != (n, s) else sig_var.copy()
    sel = np.flatnonzero(lab >= 0)
    sel = sel[~pts.flagged[lab[sel]]]
    if established is not None:
        sel = sel[established[sel] | ~np.isfinite(mean[sel]).all(axis=1)]
    if sel.size == 0:
        return mean, var
    x = pts.sig[lab[sel]]
    m0, v0 = mean[sel], var[sel]
    fresh = ~np.isfinite(m0)
    d = x - m0
    alpha = 0.1
    m1 = np.where(fresh, x, m0 + alpha * d)
    v1 = np.where(fresh, (config.signature_floor * x) ** 2, (1 - alpha) * (v0 + alpha * d * d))
    ok = np.isfinite(x)
    mean[sel] = np.where(ok, m1, m0)
    var[sel] = np.where(ok, v1, v0)
    return mean, var


def _current(lab: np.ndarray, p: np.ndarray) -> np.ndarray:
    """(N, 3) positions of the labelled markers, NaN elsewhere."""
    cur = np.full((len(lab), 3), np.nan)
    ok = lab >= 0
    cur[ok] = p[lab[ok]]
    return cur


def _model_scale(m: _Map, noise: float) -> float:
    """Per-axis scale of a model map's leave-one-out error: robust (median norm / 1.54, a 3-D Gaussian's
    ratio), not below the fit's own residual scale or the noise."""
    rn = np.linalg.norm(m.loo, axis=1)
    return max(float(np.median(rn)) / 1.54, m.s, noise)


def _predict_missing(
    missing: np.ndarray,
    cur: np.ndarray,
    snap: np.ndarray,
    model: np.ndarray | None,
    noise: float,
    config: LabelConfig,
    snap_age: np.ndarray | None = None,
    rate: float = 0.0,
    cache: dict | None = None,
) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """Predictions (A, 3), per-axis scales (A,), tail degrees of freedom (A,) and whether each is near a recent
    place (A,) of missing markers from the markers labelled now (cur, NaN elsewhere): a marker's configuration
    when last measured (snap, snap_age frames ago) mapped onto the present by the markers in both (track_dof,
    near), or the model mapped by all markers labelled now (tail_dof), whichever predicts it more tightly. The
    first's uncertainty grows with the frames since and with how far the marker is from the markers that map it
    (the deformation meanwhile there is not seen): `rate` mm per frame (the deformation rate measured by the drift
    check), times the distance to the nearest of them over 30 mm when farther. `cache` (a dict kept for one frame)
    saves refitting the model maps for the same markers."""
    sel = np.isfinite(cur[:, 0])
    rkey = None
    if cache is not None:
        rkey = ("predict", missing.tobytes(), cur.tobytes(), snap is None or len(snap) == 0, model is None)
        if rkey in cache:
            return cache[rkey]
    mu = np.full((len(missing), 3), np.nan)
    sc = np.full(len(missing), np.inf)
    dof = np.full(len(missing), config.tail_dof)
    near = np.zeros(len(missing), dtype=bool)
    for i, a in enumerate(missing.tolist()):
        s_a = snap[a] if snap is not None and len(snap) else None
        if s_a is None or not np.isfinite(s_a[a, 0]):
            continue
        common = sel & np.isfinite(s_a[:, 0])
        common[a] = False
        if common.sum() < 3:
            continue
        age = 0.0 if snap_age is None else float(snap_age[a])
        reach = float(np.min(np.linalg.norm(s_a[common] - s_a[a], axis=1)))
        drift = rate * age * max(1.0, reach / _REACH_MM)
        # rigid: an affine of the few markers seen both then and now extrapolates their noise far out
        m = _fit_map(s_a[common], cur[common], rigid=True, loo=False)
        q, h = m.predict(s_a[a][None])
        var = max(m.s, math.sqrt(2.0) * noise) ** 2 * (1.0 + h[0]) + noise**2 + drift**2
        mu[i], sc[i], dof[i], near[i] = q[0], var, config.track_dof, True
    # the model mapped by all markers seen now, where that predicts better (a marker never measured, or whose
    # past configuration shares only a few markers with the present one): only fitted when some prediction is
    # looser than a typical model one could be
    if model is not None and sel.sum() >= 3 and np.any(sc > _MODEL_VAR_MIN_MM2):
        key = ("model", sel.tobytes(), cur[sel].tobytes())
        model_maps = None if cache is None else cache.get(key)
        if model_maps is None:
            model_maps = [(m, _model_scale(m, noise)) for m in _maps(model[sel], cur[sel])]
            if cache is not None:
                cache[key] = model_maps
        for i, a in enumerate(missing.tolist()):
            for m, ms in model_maps:
                q, h = m.predict(model[a][None])
                var = ms**2 * (1.0 + h[0]) + noise**2
                if var < sc[i]:
                    mu[i], sc[i], dof[i], near[i] = q[0], var, config.tail_dof, False
    sc = np.sqrt(sc)
    # "near": tight enough that a stray point at the marker's place is the alternative (reflections gather at
    # markers); a looser prediction spreads over a region where stray points are sparser
    near &= sc <= _NEAR_SD_MM
    if rkey is not None:
        cache[rkey] = (mu, sc, dof, near)
    return mu, sc, dof, near


def _log_ratio(
    mu: np.ndarray,
    s: np.ndarray,
    dof: np.ndarray | float,
    near: np.ndarray | bool,
    p: np.ndarray,
    prior_odds: float,
    config: LabelConfig,
) -> np.ndarray:
    """(A, K) log likelihood ratio "point k is marker a" against "a hidden and k a stray point", positions only:
    Student-t (dof) around the predictions mu (A, 3) with scales s (A,), stray points uniform at
    clutter_near_per_mm3 (near) or clutter_per_mm3."""
    a = len(mu)
    r2 = np.square(_dist(mu, p)) if len(p) else np.zeros((a, 0))
    nu = np.broadcast_to(np.asarray(dof, dtype=np.float64), (a,))[:, None]
    ll = _log_t3(r2, np.asarray(s, dtype=np.float64)[:, None], nu)
    lam = np.where(np.broadcast_to(near, (a,)), config.clutter_near_per_mm3, config.clutter_per_mm3)
    return ll - np.log(lam)[:, None] + math.log(prior_odds)


def _banned(
    state_ban_mm: np.ndarray, state_ban_frames: np.ndarray, markers: np.ndarray, p: np.ndarray, config
) -> np.ndarray:
    """(A, K) True where point k sits where a point dropped for marker a was (ban still holding)."""
    if len(state_ban_mm) == 0 or len(p) == 0:
        return np.zeros((len(markers), len(p)), dtype=bool)
    live = state_ban_frames[markers] > 0
    d = _dist(np.where(live[:, None], state_ban_mm[markers], 1e9), p)
    return d <= config.ban_mm


_KNOWN = 6  # free points remembered per track at its start
_FEW_REASON = "start-up with few markers not yet confirmed"  # the reason while a start-up's cap holds
_CANDIDATES = 4  # candidate points remembered per missing marker
_REACH_MM = 30.0  # typical distance between neighbouring markers: deformation is measured at this scale
_MODEL_VAR_MIN_MM2 = 0.5
_NEAR_SD_MM = 1.2  # a prediction from a marker's own configuration tighter than this (per axis) is "near"  # a prediction variance (per axis) below this a model prediction will not beat


@dataclass(frozen=True)
class _Pending:
    """Candidate points of the missing markers, remembered over frames so that evidence is judged on its mean,
    not on one frame's noise: mm (N, C, 3) where each was (carried with the breast), ll_sum (N, C) summed log
    likelihood ratios, n (N, C) frames seen (0 = empty slot); cam0_mm, anchor_mm (N, C, 3): where each was when
    first seen, fixed in the camera frame and carried with the breast (a point that stays at the first while the
    breast carries the second away is fixed in the room)."""

    mm: np.ndarray
    ll_sum: np.ndarray
    n: np.ndarray
    cam0_mm: np.ndarray
    anchor_mm: np.ndarray

    @classmethod
    def empty(cls, n: int) -> _Pending:
        return cls(
            np.full((n, _CANDIDATES, 3), np.nan),
            np.zeros((n, _CANDIDATES)),
            np.zeros((n, _CANDIDATES), np.int64),
            np.full((n, _CANDIDATES, 3), np.nan),
            np.full((n, _CANDIDATES, 3), np.nan),
        )

    def carried(self, r: np.ndarray, t: np.ndarray) -> _Pending:
        """The candidates carried with the breast's rigid motion (r, t) to the next frame."""
        return replace(self, mm=self.mm @ r.T + t, anchor_mm=self.anchor_mm @ r.T + t)


def _fixed_in_room(p: np.ndarray, cam0: np.ndarray, anchor: np.ndarray, noise: float, config) -> np.ndarray:
    """(...,) bool: points p (..., 3) that stayed where they were first seen in the camera frame (cam0) while the
    breast carried that place (anchor) clearly away: more than max(6 sd, 3 drift_mm), the point within max(3 sd,
    drift_mm) of cam0 (sd = sqrt(2) noise per axis, two single frames). NaN (no history) is False."""
    sd = math.sqrt(2.0) * noise
    tol = max(3.0 * sd, config.drift_mm)
    moved = np.linalg.norm(anchor - cam0, axis=-1)
    with np.errstate(invalid="ignore"):
        return (moved > max(6.0 * sd, 3.0 * config.drift_mm)) & (np.linalg.norm(p - cam0, axis=-1) < tol)


def _vanished_rivals(
    pend: _Pending, missing: np.ndarray, p: np.ndarray, config: LabelConfig
) -> dict[int, np.ndarray]:
    """{marker: point (3,)} for missing markers whose likeliest remembered candidate (seen >= accept_frames
    frames) has no point within candidate_mm now while another such candidate with positive evidence still has
    one: that point, the rival that stood beside the vanished one (the likelier of them, when several)."""
    out: dict[int, np.ndarray] = {}
    if len(p) == 0:
        return out
    for a in missing.tolist():
        ok = pend.n[a] >= config.accept_frames
        if int(ok.sum()) < 2:
            continue
        mean = np.where(ok, pend.ll_sum[a] / np.maximum(pend.n[a], 1), -np.inf)
        d = _dist(np.where(ok[:, None], pend.mm[a], 1e9), p)  # (C, K)
        near = d.min(axis=1) <= config.candidate_mm
        best = int(np.argmax(mean))
        if near[best]:
            continue
        rivals = np.flatnonzero(ok & near & (mean > 0.0))
        if rivals.size:
            c = int(rivals[np.argmax(mean[rivals])])
            out[a] = p[int(np.argmin(d[c]))].copy()
    return out


def _acquire(
    pts: _Points,
    lab: np.ndarray,
    missing: np.ndarray,
    snap: np.ndarray,
    model: np.ndarray,
    noise: float,
    sig_model: _SigModel | None,
    ban: np.ndarray | None,
    pending: _Pending,
    config: LabelConfig,
    snap_age: np.ndarray | None = None,
    rate: float = 0.0,
    cache: dict | None = None,
) -> tuple[np.ndarray, dict[int, float], set[int], _Pending]:
    """Stage 2: the missing markers among the free points, predicted from the markers labelled now.

    A point's evidence for a marker is the mean of its log likelihood ratios over the frames it has been a
    candidate (pending); a marker takes its best point when the posterior of that mean reaches
    accept_probability over >= accept_frames frames, or persist_probability over >= persist_frames. Two passes
    (markers found in the first improve the second's predictions). Returns (labels, {marker: posterior} of the
    markers taken, candidate points not taken = ambiguous, the new pending candidates)."""
    lab = lab.copy()
    taken: dict[int, float] = {}
    ambiguous: set[int] = set()
    k = len(pts.p)
    n = len(lab)
    # a missing marker not predicted this frame keeps its candidates (and their history) for the next
    new_pend = _Pending.empty(n)
    for name in ("mm", "ll_sum", "n", "cam0_mm", "anchor_mm"):
        getattr(new_pend, name)[missing] = getattr(pending, name)[missing]
    todo = missing.copy()
    for _ in range(2):
        if todo.size == 0:
            break
        used = np.zeros(k, dtype=bool)
        used[lab[lab >= 0]] = True
        free = np.flatnonzero(~used)
        if free.size == 0 or int((lab >= 0).sum()) < 3:
            break
        cur = _current(lab, pts.p)
        mu, s, dof, near = _predict_missing(todo, cur, snap, model, noise, config, snap_age, rate, cache)
        ok = np.isfinite(mu[:, 0])
        if not ok.any():
            break
        rows = todo[ok]
        pf = pts.p[free]
        ll = _log_ratio(mu[ok], s[ok], dof[ok], near[ok], pf, 1.0, config)
        sub = replace(pts, p=pf, sig=None if pts.sig is None else pts.sig[free], flagged=pts.flagged[free])
        sig_terms = _signature_terms(sub, sig_model, rows, config)
        ll += sig_terms
        # rivals judged at a scale of at least rival_scale_mm: a prediction is off by about a typical marker's
        # error at best, so two points a few mm apart around it cannot be told apart by it
        s_r = np.maximum(s[ok], config.rival_scale_mm)
        ll_r = _log_ratio(mu[ok], s_r, dof[ok], near[ok], pf, 1.0, config) + sig_terms
        blocked = ban[rows][:, free] if ban is not None else np.zeros(ll.shape, dtype=bool)
        # the same point's evidence in earlier frames (nearest remembered candidate within candidate_mm)
        frames = np.ones(ll.shape, dtype=np.int64)
        ll_mean = ll.copy()
        prev_sum = np.zeros(ll.shape)
        cam0 = np.broadcast_to(pf, ll.shape + (3,)).copy()
        anchor = cam0.copy()
        for i, a in enumerate(rows.tolist()):
            slots = np.flatnonzero(pending.n[a] > 0)
            if slots.size == 0:
                continue
            d = _dist(pending.mm[a, slots], pf)  # (C, F)
            c = np.argmin(d, axis=0)
            hit = d[c, np.arange(len(free))] <= config.candidate_mm
            js = np.flatnonzero(hit)
            cs = slots[c[js]]
            nn = np.minimum(pending.n[a, cs], config.candidate_memory)
            prev = pending.ll_sum[a, cs] * nn / np.maximum(pending.n[a, cs], 1)
            prev_sum[i, js] = prev
            frames[i, js] = nn + 1
            ll_mean[i, js] = (prev + ll[i, js]) / (nn + 1)
            cam0[i, js] = pending.cam0_mm[a, cs]
            anchor[i, js] = pending.anchor_mm[a, cs]
        # a candidate fixed in the room while the breast moved is no rival of a marker (a static reflection beside
        # a returning marker left it ambiguous for 40 frames)
        room = _fixed_in_room(pf[None], cam0, anchor, noise, config)
        # a banned point still counts as an alternative (it was a stand-in once), it just cannot be taken
        post = _posteriors(ll_mean)
        asg = _best_assignment(np.where(blocked | room, -np.inf, ll_mean))
        found_any = False
        for i, a in enumerate(rows.tolist()):
            j = int(asg[i])
            if j < 0:
                continue
            # a rival point nearly as likely: the marker is ambiguous, however likely the pair is together
            rival = np.delete(np.where(room[i], -np.inf, ll_r[i]), j).max(initial=-np.inf)
            clear = rival < ll_r[i, j] - config.rival_log_ratio
            sure = post[i, j] >= config.accept_probability and frames[i, j] >= config.accept_frames
            sure = sure and clear or (post[i, j] >= config.accept_now_probability and clear)
            # steady: a candidate placed only roughly (by the model, or by a configuration older than the drift
            # window: not tightly by a recent one of its own), seen for a while, and no other in sight
            tight = near[ok][i] and (snap_age is None or snap_age[a] <= config.drift_window)
            steady = (
                not tight
                and post[i, j] >= config.persist_probability
                and frames[i, j] >= config.persist_frames
                and clear
            )
            if sure or steady:
                lab[a] = free[j]
                taken[a] = float(post[i, j])
                found_any = True
        # remember the best candidates of the markers still missing
        for i, a in enumerate(rows.tolist()):
            if lab[a] >= 0:
                new_pend.n[a] = 0
                continue
            order = np.argsort(-ll_mean[i])[:_CANDIDATES]
            order = order[ll_mean[i, order] > -3.0]
            new_pend.mm[a] = np.nan
            new_pend.n[a] = 0
            new_pend.ll_sum[a] = 0.0
            new_pend.mm[a, : len(order)] = pf[order]
            new_pend.ll_sum[a, : len(order)] = prev_sum[i, order] + ll[i, order]
            new_pend.n[a, : len(order)] = frames[i, order]
            new_pend.cam0_mm[a] = np.nan
            new_pend.anchor_mm[a] = np.nan
            new_pend.cam0_mm[a, : len(order)] = cam0[i, order]
            new_pend.anchor_mm[a, : len(order)] = anchor[i, order]
        cand = np.flatnonzero((ll_mean > 0).any(axis=0))
        ambiguous.update(int(free[j]) for j in cand.tolist())
        todo = np.flatnonzero(lab < 0)
        todo = todo[np.isin(todo, missing)]
        if not found_any:
            break
    ambiguous -= set(int(x) for x in lab[lab >= 0])
    return lab, taken, ambiguous, new_pend


def _snapshot_agrees(
    pts: _Points,
    lab: np.ndarray,
    trial: np.ndarray,
    added: np.ndarray,
    snap: np.ndarray,
    trusted: np.ndarray,
    noise: float,
    config: LabelConfig,
    snap_age: np.ndarray | None = None,
    rate: float = 0.0,
) -> np.ndarray:
    """(N,) bool: for markers with a trusted configuration of their own, whether the point a search gave them
    (trial) is also the likeliest free point under the prediction from that configuration, with a posterior of
    at least persist_probability; True for the others. The model alone places a marker only roughly: it must
    not overrule the marker's own past (whose uncertainty grows with the time since and the distance to the
    markers that map it)."""
    out = np.ones(len(lab), dtype=bool)
    check = added[trusted[added]]
    if check.size == 0:
        return out
    used = np.zeros(len(pts.p), dtype=bool)
    used[lab[lab >= 0]] = True
    free = np.flatnonzero(~used)
    mu, s, dof, near = _predict_missing(
        check, _current(lab, pts.p), snap, None, noise, config, snap_age, rate
    )
    own = np.isfinite(mu[:, 0])  # predicted from its own configuration (no model here)
    # a stand-in at the marker's place is the alternative here, however loose the prediction: the near density
    ll = _log_ratio(
        np.where(own[:, None], mu, 0.0), np.where(own, s, 1.0), dof, True, pts.p[free], 1.0, config
    )
    post = _posteriors(ll)
    for i, a in enumerate(check.tolist()):
        if own[i]:
            j = int(np.argmax(ll[i]))
            # a tight prediction from a recent configuration needs what stage 2 needs of it (accept_probability,
            # no "steady" persist_probability): a marker-like stand-in a few sigma from a marker just hidden
            # reached 0.84 there, was refused by stage 2 and then taken by the search at 1.0
            recent = near[i] and (snap_age is None or snap_age[a] <= config.drift_window)
            need = config.accept_probability if recent else config.persist_probability
            out[a] = bool(free[j] == trial[a] and post[i, j] >= need)
    return out


def _loo_scores(
    pts: _Points, lab: np.ndarray, model: np.ndarray, noise: float, sig: _SigModel | None, cfg: LabelConfig
) -> tuple | None:
    """The leave-one-out model scores of the labelled markers' holders and the free points: (markers (L,), the map
    of the model onto them, its scale, free points (F,), columns (L, 1 + F) holder then free points, squared
    distances to the leave-one-out predictions (L, 1 + F), log likelihood ratios against a stray point (L, 1 + F),
    their signature terms (L, 1 + F) or None), or None with fewer than 5 labelled markers."""
    sel = np.flatnonzero(lab >= 0)
    if len(sel) < 5:
        return None
    cur = pts.p[lab[sel]]
    m = _fit_map(model[sel], cur)
    s = _model_scale(m, noise)
    mu = cur - m.loo
    k = len(pts.p)
    used = np.zeros(k, dtype=bool)
    used[lab[sel]] = True
    free = np.flatnonzero(~used)
    cols = np.concatenate([lab[sel][:, None], np.broadcast_to(free, (len(sel), len(free)))], axis=1)
    diff = pts.p[cols] - mu[:, None, :]
    r2 = np.einsum("ijk,ijk->ij", diff, diff)
    ll = _log_t3(r2, np.full((len(sel), 1), s), cfg.tail_dof) - math.log(cfg.clutter_per_mm3)
    stc = None
    if sig is not None and pts.sig is not None:
        # the signature terms of the columns, gathered once for both comparisons
        stc = np.take_along_axis(_signature_terms(pts, sig, sel, cfg), cols, axis=1)
        ll += stc
    return sel, m, s, free, cols, r2, ll, stc


def _model_posteriors(
    pts: _Points,
    lab: np.ndarray,
    model: np.ndarray,
    noise: float,
    sig_model: _SigModel | None,
    config: LabelConfig,
    loo: tuple | None = None,
) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray, np.ndarray] | None:
    """Leave-one-out model check of the labelled markers: for each, the posterior that its point is it given
    the model mapped by the others, against the free points and "hidden". Returns (markers (L,), posteriors
    (L,), best log ratio of a free point over the holder (L,), that free point (L,), -1 none, the same log ratio
    at a scale of at least rival_scale_mm (L,)) or None with fewer than 5 labelled markers. `loo`: the labels'
    `_loo_scores` when the caller has them."""
    if loo is None:
        loo = _loo_scores(pts, lab, model, noise, sig_model, config)
    if loo is None:
        return None
    sel, _, s, free, _, r2, ll, stc = loo
    e = np.exp(np.clip(ll, -_LOG_CLIP, _LOG_CLIP))
    post = e[:, 0] / (1.0 + e.sum(axis=1))
    best_free = -np.ones(len(sel), dtype=np.int64)
    gain = np.full(len(sel), -np.inf)
    rival = np.full(len(sel), -np.inf)
    if len(free):
        jf = np.argmax(ll[:, 1:], axis=1)
        top = ll[np.arange(len(sel)), 1 + jf]
        with np.errstate(invalid="ignore"):  # -inf - -inf: neither point can be the marker
            gain = np.where(np.isfinite(top), top - ll[:, 0], -np.inf)
        best_free = free[jf]
        # the same comparison at a scale of at least rival_scale_mm: the model's scale is a typical marker's,
        # and two points a few mm apart around a rough prediction cannot be told apart by it
        llr = _log_t3(r2, np.full((len(sel), 1), max(s, config.rival_scale_mm)), config.tail_dof)
        if stc is not None:
            llr += stc
        topr = llr[:, 1:].max(axis=1)
        with np.errstate(invalid="ignore"):
            rival = np.where(np.isfinite(topr), topr - llr[:, 0], -np.inf)
    return sel, post, gain, best_free, rival


def _challenge_posteriors(
    loo: tuple | None,
    pts: _Points,
    lab: np.ndarray,
    model: np.ndarray,
    sig_model: _SigModel | None,
    config: LabelConfig,
    weighed: np.ndarray | None = None,
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """The leave-one-out model check of the labelled markers (as `_model_posteriors`) with each point's other
    explanations weighed: a free point (or the holder) that a missing marker's model prediction explains is that
    much less likely the marker (the joint assignment, as in `_posteriors`: a returning marker beside another's
    poor prediction is not a rival of its holder). Returns (markers (L,), posteriors (L,), best log ratio of a
    free point over the holder (L,)), the posteriors against the other points only (the holder is followed: it is
    there); empty arrays with fewer than 5 labelled markers. `loo`: `_loo_scores` of the labels."""
    if loo is None:
        return np.zeros(0, dtype=np.int64), np.zeros(0), np.zeros(0)
    sel, m, s, free, cols, _, ll, _ = loo
    # every point's explanation as one of the missing markers, predicted by the same map (leverage-inflated)
    miss = np.flatnonzero(lab < 0)
    other = np.zeros(cols.shape)
    if miss.size:
        q, h = m.predict(model[miss])
        r2 = np.square(_dist(q, pts.p))
        llb = _log_t3(r2, (s * np.sqrt(1.0 + h))[:, None], config.tail_dof) - math.log(config.clutter_per_mm3)
        if sig_model is not None and pts.sig is not None:
            llb += _signature_terms(pts, sig_model, miss, config)
        alt = np.log1p(np.exp(np.clip(llb, -_LOG_CLIP, _LOG_CLIP)).sum(axis=0))  # (K,)
        other = alt[cols]
    w = np.clip(ll - other, -_LOG_CLIP, _LOG_CLIP)
    if weighed is not None and len(free):
        w[:, 1:][weighed[sel][:, free]] = -np.inf  # alternatives the track's start weighed already
    # against the other points only, not "hidden": the holder is a point followed frame to frame (the margin over
    # the second-best interpretation)
    e = np.exp(w - w.max(axis=1, keepdims=True))
    post = e[:, 0] / e.sum(axis=1)
    gain = np.full(len(sel), -np.inf)
    if len(free):
        gain = w[:, 1:].max(axis=1) - w[:, 0]
    return sel, post, gain


def _stage1(
    pts: _Points, state: LabelState, sig_model: _SigModel | None, config: LabelConfig
) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray, np.ndarray] | None:
    """The markers seen last frame, followed. Returns (labels, R, t of the others' rigid motion from the state's
    positions, residuals of the markers kept, (N,) bool markers whose point jumped) or None (< 3 kept)."""
    n = len(state.positions_mm)
    p = pts.p
    noise = state.noise_mm
    strain_abs = max(config.strain_abs_mm, 8.0 * noise)
    jump = max(config.jump_mm, 6.5 * noise)
    sig_all = _signature_terms(pts, sig_model, np.arange(n), config)
    # attempt 1: the markers seen last frame; attempt 2 (fewer than 3 of them left, e.g. the occluded set
    # changed): every marker at its carried position, checked by the rigid motion alone
    hold = None
    for attempt in (1, 2):
        lab = -np.ones(n, dtype=np.int64)
        tracked = np.flatnonzero(state.seen) if attempt == 1 else np.arange(n)
        pred = state.positions_mm[tracked]
        if config.constant_velocity:
            pred = pred + state.velocity_mm[tracked]
        cost = _dist(pred, p) / config.gate_mm
        cost[~np.isfinite(sig_all[tracked])] = _BIG  # does not look like that marker
        lab[tracked] = _gated_assignment(cost)
        while attempt == 1:  # (a) distances against the previous frame
            sel = np.flatnonzero(lab >= 0)
            if len(sel) < 2:
                break
            dref = state.ref_distances_mm[(sel[:, None], sel[None, :])]
            r = np.abs(pairwise_distances(p[lab[sel]]) - dref) / (strain_abs + config.strain_rel * dref)
            nv = (r > 1.0).sum(axis=1)
            if not nv.any():
                break
            worst = max(range(len(sel)), key=lambda i: (nv[i], r[i].sum()))  # most violations, worst residual
            lab[sel[worst]] = -1
        jumped = np.zeros(n, dtype=bool)
        while True:  # (b) positions against the others' rigid motion
            sel = np.flatnonzero(lab >= 0)
            if len(sel) < 3:
                break
            q = p[lab[sel]]
            r_, t_, _ = kabsch(q, state.positions_mm[sel])
            res = np.linalg.norm(q - (state.positions_mm[sel] @ r_.T + t_), axis=1)
            w = int(np.argmax(res))
            if res[w] <= jump or len(sel) <= 3:
                break
            jumped[sel[w]] = True
            lab[sel[w]] = -1
        if len(sel) >= 3 and (hold is None or len(sel) > 3 or _extends_hold(hold, lab, p, state, jump)):
            return lab, r_, t_, res, jumped
        if hold is None and len(sel) >= config.hold_markers:
            hold = lab.copy()
    if hold is None:
        return None
    # fewer than 3 (an established track through a few frames where most markers are hidden): the markers seen
    # last frame followed by continuity (their distance kept), the others carried by their mean displacement
    sel = np.flatnonzero(hold >= 0)
    dref = state.ref_distances_mm[(sel[:, None], sel[None, :])]
    r = np.abs(pairwise_distances(p[hold[sel]]) - dref) / (strain_abs + config.strain_rel * dref)
    if (r > 1.0).any():  # too few to tell which one moved
        return None
    t_ = (p[hold[sel]] - state.positions_mm[sel]).mean(axis=0)
    res = np.linalg.norm(p[hold[sel]] - (state.positions_mm[sel] + t_), axis=1)
    return hold, np.eye(3), t_, res, np.zeros(n, dtype=bool)


def _extends_hold(hold: np.ndarray, lab: np.ndarray, p: np.ndarray, state: LabelState, jump: float) -> bool:
    """Three markers at their carried positions (stage 1's second attempt), two of them the markers followed
    from the last frame (hold): too few for the rigid check to find a wrong one, so the others must keep the
    followed ones' points and lie within `jump` of where the followed ones' displacement carries them."""
    keep = hold >= 0
    if not np.array_equal(lab[keep], hold[keep]):
        return False
    t = (p[hold[keep]] - state.positions_mm[keep]).mean(axis=0)
    extra = np.flatnonzero((lab >= 0) & ~keep)
    return bool(np.all(np.linalg.norm(p[lab[extra]] - (state.positions_mm[extra] + t), axis=1) <= jump))


def _static_or_off(
    new: np.ndarray, old: np.ndarray, pred: np.ndarray, sd: float, off: float, off_max: float, floor_mm: float
) -> bool:
    """Is a point that the others put at pred (from old) a stand-in? Either it stayed where it was in the camera
    frame while the breast carried the marker away (the breast moved more than max(6 sd, 2 floor_mm), and the
    point is more than max(3 sd, floor_mm) off pred, nearer old than pred and within that of old: a reflection
    fixed in the room), or its misfit `off` exceeds off_max. sd: per-axis noise of the difference between the
    point and pred; floor_mm keeps the test to what a deformation the others do not show cannot explain when the
    noise is tiny. (A point half-way between old and pred has not stayed put: a true marker under 0.6 mm noise
    was dropped 2.02 mm off pred and 1.98 mm from old, then kept out by its ban for 8 frames.)"""
    to_pred = float(np.linalg.norm(new - pred))
    moved = float(np.linalg.norm(pred - old))
    tol = max(3.0 * sd, floor_mm)
    static = (
        moved > max(6.0 * sd, 2.0 * floor_mm)
        and to_pred > tol
        and float(np.linalg.norm(new - old)) < min(to_pred, tol)
    )
    return static or off > off_max


def _drift_check(
    pts: _Points, lab: np.ndarray, history: np.ndarray, noise: float, config: LabelConfig
) -> tuple[list[int], float | None]:
    """Tracked markers that do not move with the breast: the mean configuration of `drift_block` frames
    `drift_window` frames ago mapped onto the mean of the last `drift_block` (this one included) by the others
    (affine or rigid, leave-one-out). A marker is dropped when its point stayed put in the camera frame while the
    breast carried it on (`_static_or_off`), or when its studentized residual exceeds
    max(1.5 drift_mm, drift_factor x the others' median) (deformation alone moves a marker off the map of the
    others, but towards neither its old place nor far). Block means quiet the point noise. Needs 6 markers
    measured in every frame of both blocks."""
    nb = config.drift_block
    if history.shape[0] < config.drift_window + nb - 1:
        return [], None
    old = history[:nb].mean(axis=0)
    new = np.concatenate([history[len(history) - nb + 1 :], _current(lab, pts.p)[None]], axis=0).mean(axis=0)
    common = np.flatnonzero(np.isfinite(old[:, 0]) & np.isfinite(new[:, 0]))
    sd = math.sqrt(2.0 / nb) * noise  # two block means of nb frames
    out: list[int] = []
    rate = None
    while len(common) >= 6:
        m = _fit_map(old[common], new[common])
        st = m.studentized()
        if rate is None:  # the deformation the others show beyond the noise, per frame
            med = float(np.median(st))
            rate = math.sqrt(max(med**2 - 3.0 * sd**2, 0.0)) / config.drift_window
        pred = new[common] - m.loo
        others = _loo_medians(st).tolist()  # the others' median residual, for each marker
        bad = [
            i
            for i in range(len(common))
            if _static_or_off(
                new[common[i]],
                old[common[i]],
                pred[i],
                max(sd, m.s),
                float(st[i]),
                max(1.5 * config.drift_mm, config.drift_factor * others[i]),
                config.drift_mm,
            )
        ]
        if not bad:
            break
        w = max(bad, key=lambda i: st[i])
        out.append(int(common[w]))
        common = np.delete(common, w)
    return out, rate


def _seeded_search(
    pts: _Points,
    lab: np.ndarray,
    model: np.ndarray,
    dm: np.ndarray,
    noise: float,
    sig_model: _SigModel | None,
    ban: np.ndarray,
    snap: np.ndarray,
    trusted: np.ndarray,
    snap_age: np.ndarray,
    rate: float,
    config: LabelConfig,
) -> dict[int, tuple[int, float]]:
    """The missing markers searched by the model distances with the labelled ones fixed (an interpretation
    tree): finds a group returning together after the deformation changed, which their predictions one by one
    may miss. A marker it adds is taken only when its point is clearly the best explanation under the model
    mapped by the others (posterior >= accept_probability, no free point within rival_log_ratio) and the
    marker's own past configuration does not disagree (`_snapshot_agrees`; unless most of a group of three or
    more disagree: then the pasts older than the drift window are stale). Returns {marker: (point, posterior)}
    for those taken and {marker: (-1 - point, p)} for points it proposed that were not, p the posterior when it
    reached persist_probability with no rival (a candidate to take if proposed again), else 0."""
    lab2 = _reacquire(pts.p, model, dm, config, fixed=lab)[0]
    added = np.flatnonzero((lab2 >= 0) & (lab < 0))
    added = added[~ban[added, lab2[added]]]
    out: dict[int, tuple[int, float]] = {}
    if added.size == 0:
        return out
    trial = lab.copy()
    trial[added] = lab2[added]
    mp = _model_posteriors(pts, trial, model, noise, sig_model, config)
    if mp is None:
        return out
    post_by = dict(zip(mp[0].tolist(), mp[1].tolist(), strict=True))
    gain_by = dict(zip(mp[0].tolist(), mp[4].tolist(), strict=True))
    snap_ok = _snapshot_agrees(pts, lab, trial, added, snap, trusted, noise, config, snap_age, rate)
    if len(added) >= 3 and (~snap_ok[added]).sum() * 2 >= len(added):
        # a group that agrees among itself and with the model, most of it off its old configurations: those are
        # stale (the deformation changed while they were hidden), not a group of stand-ins; a recent one
        # (within the drift window) still vetoes its own
        old = added[snap_age[added] > config.drift_window]
        snap_ok[old] = True
    for a in added.tolist():
        clear = gain_by.get(a, 0.0) < -config.rival_log_ratio
        pa = float(post_by.get(a, 0.0))
        if pa >= config.accept_probability and snap_ok[a] and clear:
            out[a] = (int(trial[a]), pa)
        else:
            # not sure enough now; "steady" (the marker's own past may be stale): may be taken when proposed again
            steady = pa >= config.persist_probability and clear and snap_ok[a]
            out[a] = (-1 - int(trial[a]), pa if steady else 0.0)
    return out


def _young_drift_check(
    pts: _Points,
    lab: np.ndarray,
    acq_snap: np.ndarray,
    age: np.ndarray,
    noise: float,
    config: LabelConfig,
    snap: np.ndarray | None = None,
    trusted: np.ndarray | None = None,
    snap_age: np.ndarray | None = None,
    rate: float = 0.0,
) -> list[int]:
    """Young tracks (up to when the drift check covers them) that are not where the others put them: mapped
    from the configuration in which the track started (from 3 frames old: a stand-in that stayed put in the
    camera frame while the breast carried the marker on, or more than max(drift_mm, 4.5 sigma) off), and, from
    the first frame, from the marker's own trusted configuration of the last drift_window frames (a point that
    took over a hidden marker's track sits off where the marker was: more than max(drift_mm, 4.5 sigma)).
    Single frames at both ends; sigma that of the prediction."""
    out: list[int] = []
    cur = _current(lab, pts.p)
    sel = np.isfinite(cur[:, 0])
    horizon = config.drift_window + config.drift_block
    # every other frame is enough (a stand-in is dropped a frame later), and halves the cost
    young = np.flatnonzero(sel & (age + 1 >= 1) & (age + 1 < horizon) & ((age + 1) % 2 == 1))
    for a in young.tolist():
        # a flagged point (its blob touches another) may sit off its centre (LabelConfig.place_flag_mm)
        bias2 = config.place_flag_mm**2 if pts.flagged[lab[a]] else 0.0
        refs = []
        if age[a] + 1 >= 3:
            refs.append((acq_snap[a], float(age[a] + 1), True))
        if trusted is not None and trusted[a] and snap_age is not None and snap_age[a] <= config.drift_window:
            refs.append((snap[a], float(snap_age[a]), False))
        for ref, elapsed, static_test in refs:
            if not np.isfinite(ref[a, 0]):
                continue
            common = sel & np.isfinite(ref[:, 0])
            common[a] = False
            if common.sum() < 4:
                continue
            m = _fit_map(ref[common], cur[common], rigid=True, loo=False)
            q, h = m.predict(ref[a][None])
            reach = float(np.min(np.linalg.norm(ref[common] - ref[a], axis=1)))
            drift = rate * elapsed * max(1.0, reach / _REACH_MM)
            sd = math.sqrt(max(m.s, math.sqrt(2.0) * noise) ** 2 * (1.0 + h[0]) + noise**2 + drift**2 + bias2)
            off = float(np.linalg.norm(cur[a] - q[0]))
            off_max = max(config.drift_mm, 4.5 * sd)
            if (
                _static_or_off(cur[a], ref[a], q[0], sd, off, off_max, config.drift_mm)
                if static_test
                else off > off_max
            ):
                out.append(a)
                break
    return out


def _recent_place(
    history: np.ndarray, cur: np.ndarray, markers: np.ndarray, noise: float, config: LabelConfig
) -> tuple[np.ndarray, np.ndarray]:
    """Predictions (A, 3) and per-axis scales (A,) (inf: none) of markers from their mean configuration over the
    last drift_block frames of history (markers measured in all of them), mapped rigidly onto their current
    positions (cur, NaN where not labelled) by the others (at least 3): a tracked marker's place with the noise
    of one frame averaged out."""
    nb = config.drift_block
    mu = np.full((len(markers), 3), np.nan)
    sc = np.full(len(markers), np.inf)
    if len(history) < nb:
        return mu, sc
    block = history[-nb:]
    full = np.isfinite(block[:, :, 0]).all(axis=0)
    mean = block.mean(axis=0)
    for i, a in enumerate(markers.tolist()):
        common = full & np.isfinite(cur[:, 0])
        common[a] = False
        if not full[a] or common.sum() < 3:
            continue
        m = _fit_map(mean[common], cur[common], rigid=True, loo=False)
        q, h = m.predict(mean[a][None])
        var = max(m.s, noise * math.sqrt(1.0 + 1.0 / nb)) ** 2 * (1.0 + h[0]) + config.motion_mm**2
        mu[i], sc[i] = q[0], math.sqrt(var)
    return mu, sc


@dataclass(frozen=True)
class _Probation:
    """Place probation (see LabelConfig.place_sigma): ref (N, N, 3), sum (N, 3), n (N,), frame (N,) as in
    LabelState.probe_*."""

    ref: np.ndarray
    sum: np.ndarray
    n: np.ndarray
    frame: np.ndarray

    @classmethod
    def of(cls, state: LabelState, n: int) -> _Probation:
        if len(state.probe_n) != n:
            return cls(
                np.full((n, n, 3), np.nan), np.zeros((n, 3)), np.zeros(n, np.int64), np.zeros(n, np.int64)
            )
        return cls(
            state.probe_ref_mm.copy(),
            state.probe_sum_mm.copy(),
            state.probe_n.copy(),
            state.probe_frame.copy(),
        )


def _place_offset(
    ref: np.ndarray,
    cur: np.ndarray,
    steady: np.ndarray,
    a: int,
    noise: float,
    elapsed: int,
    rate: float,
    config: LabelConfig,
) -> tuple[np.ndarray, float, float, int] | None:
    """Marker a's offset (3,) from its place: configuration ref (N, 3) mapped rigidly onto the current one (cur,
    NaN where not labelled) by the others that are steady (N,) (not found afresh or on probation themselves: one
    stand-in among four others moved three true markers' places by 1-2 mm), and the variance (per axis) of that
    place's error, which every frame measured against it shares: the block's noise, the map's error at the
    marker, the deformation since; then the map's residual scale (mm) and how many others it fitted. None with
    fewer than 5 others (a rigid map of 3-4 markers moved by the noise and the deformation puts a true marker 3-4
    mm off)."""
    common = np.isfinite(ref[:, 0]) & steady
    common[a] = False
    if common.sum() < 5 or not np.isfinite(ref[a, 0]):
        return None
    nb = config.drift_block
    m = _fit_map(ref[common], cur[common], rigid=True, loo=False)
    q, h = m.predict(ref[a][None])
    tau2 = noise**2 / nb + max(m.s, noise * math.sqrt(1.0 + 1.0 / nb)) ** 2 * h[0] + (rate * elapsed) ** 2
    return cur[a] - q[0], tau2, m.s, int(common.sum())


def _place_explained(
    pts: _Points,
    lab: np.ndarray,
    a: int,
    noise: float,
    others_s: float,
    n_others: int,
    mean_off: np.ndarray,
    var: float,
    limit: float,
    rigid_scale: float,
    config: LabelConfig,
) -> bool:
    """Is marker a's offset from its rigidly mapped place (mean_off (3,), judged against the variance var per
    axis: the place's shared error and the frame noise over the frames) accounted for without another point
    having taken its place? Judged again within limit scales with the place's shared error enlarged by
    - a centre bias of place_flag_mm per axis when its point is flagged (its blob touches another, e.g. the
      needle's: a centre pulled 1 mm off, and the marker dropped and banned for 43 frames of the demo);
    - the others' deformation since the place: the residual scale others_s (mm) of the rigid map of the n_others
      (>= 5) steady others that placed it (`_place_offset`) beyond what the noise explains, once it is beyond it
      at the 99th percentile (the needle's push moves the markers near its entry 1-2 mm between the study's
      frames, and the others show it; a stand-in beside a hidden marker among others that moved rigidly gains
      nothing). What the noise explains is the larger of the noise's and the residual scale rigid_scale (mm) that
      the same kind of map shows from frame to frame (LabelState.rigid_scale_mm): the noise is estimated from
      norms and a stereo point scatters most in depth, so the others' residuals exceed it without any
      deformation (others at 0.15 mm under a 0.05 mm estimate counted, and a stand-in past place_drop was kept)."""
    extra = config.place_flag_mm**2 if pts.flagged[int(lab[a])] else 0.0
    dof = 3 * n_others - 6
    expected = noise**2 * (1.0 + 1.0 / config.drift_block)
    if math.isfinite(rigid_scale):
        expected = max(expected, rigid_scale**2)
    if others_s**2 > expected * _chi2_99(dof) / dof:
        extra += others_s**2 - expected
    if extra <= 0.0:
        return False
    return float(np.linalg.norm(mean_off)) <= limit * math.sqrt(var + extra)


@functools.lru_cache(maxsize=64)
def _chi2_99(dof: int) -> float:
    return float(chi2.ppf(0.99, dof))


def _place_probation(
    pts: _Points,
    lab: np.ndarray,
    fresh: np.ndarray,
    history: np.ndarray,
    probe: _Probation,
    frame: int,
    noise: float,
    rate: float,
    rigid_scale: float,
    config: LabelConfig,
) -> tuple[list[tuple[int, np.ndarray, int, int]], _Probation, float]:
    """Markers whose point is not where their recent place puts them, judged on the mean of their offsets since
    (LabelConfig.place_sigma): a tracked marker whose point is more than place_sigma scales off the place of its
    last drift_block frames, or a marker taken afresh (fresh (N,)) whose last drift_block frames before are in
    the history (W, N, 3) (the state's: this frame not included), starts probation; a marker on it is dropped
    when its mean offset is more than place_drop scales off (the place's shared error plus the frame noise over
    the frames; place_drop_now for the first frame), and ends it after place_frames frames. Returns (markers
    to drop, each with the configuration and frame of its place and the frames judged, the new probation, the
    running rigid residual scale rigid_scale (LabelState.rigid_scale_mm) updated by this frame's)."""
    n = len(lab)
    nb = config.drift_block
    # one frame's error per axis: the noise, not below the non-rigid motion allowed besides it (the noise is
    # estimated from norms, and a stereo point scatters most along the line of sight: 0.06 mm estimated for the
    # demo's defocused markers, which scatter more in depth, dropped true markers 29 times in 413 frames)
    frame_var = max(noise, config.motion_mm) ** 2
    cur = _current(lab, pts.p)
    labelled = np.isfinite(cur[:, 0])
    ref, tot, cnt, fr0 = probe.ref, probe.sum, probe.n, probe.frame
    gone = ~labelled | fresh
    ref[gone], tot[gone], cnt[gone] = np.nan, 0.0, 0
    steady = labelled & ~fresh & ~np.isfinite(ref[np.arange(n), np.arange(n), 0])
    start: list[tuple[int, np.ndarray, int]] = []
    triggered: set[int] = set()
    # taken afresh: its place is where its last frames put it (a stand-in taking the place of a marker as it hides)
    for a in np.flatnonzero(fresh & labelled).tolist():
        rows = np.flatnonzero(np.isfinite(history[:, a, 0]))[-nb:]
        if len(rows) == nb:
            # the mean configuration of the markers seen in all of those frames (a marker averaged over other
            # frames than the rest lags their motion)
            mean = history[rows].mean(axis=0)
            start.append((a, mean, frame - (len(history) - rows[-1])))
    # tracked: its point off the place of its last drift_block frames (one rigid fit, leave-one-out residuals)
    if len(history) >= nb:
        block = history[-nb:]
        full = np.isfinite(block[:, :, 0]).all(axis=0) & labelled & ~fresh
        common = np.flatnonzero(full)
        if len(common) >= 6 and (full & steady).sum() >= 6:
            mean = block.mean(axis=0)
            m = _fit_map(mean[common], cur[common], rigid=True)
            rigid_scale = m.s if not math.isfinite(rigid_scale) else 0.9 * rigid_scale + 0.1 * m.s
            _, h = m.predict(mean[common])
            scale2 = noise**2 / nb + frame_var + max(m.s, noise * math.sqrt(1.0 + 1.0 / nb)) ** 2 * h
            z = np.linalg.norm(m.loo, axis=1) / np.sqrt(scale2)
            for i in np.flatnonzero(z > config.place_sigma).tolist():
                start.append((int(common[i]), mean, frame - 1))
                triggered.add(int(common[i]))
    for a, r, f0 in start:
        # already on probation: its place and evidence stay (the last frames may be a stand-in's)
        if not np.isfinite(ref[a, a, 0]):
            ref[a], fr0[a], tot[a], cnt[a] = r, f0, 0.0, 0
        else:
            triggered.discard(a)
    out: list[tuple[int, np.ndarray, int, int]] = []
    for a in np.flatnonzero(np.isfinite(ref[np.arange(n), np.arange(n), 0])).tolist():
        res = _place_offset(ref[a], cur, steady, a, noise, frame - int(fr0[a]), rate, config)
        if res is None:  # too few others to judge it by this frame (for long: probation ends unjudged)
            if frame - int(fr0[a]) > config.drift_window:
                ref[a], tot[a], cnt[a] = np.nan, 0.0, 0
            continue
        x, tau2, others_s, n_others = res
        tot[a] += x
        cnt[a] += 1
        k = int(cnt[a])
        z = float(np.linalg.norm(tot[a] / k)) / math.sqrt(tau2 + frame_var / k)
        # one frame is judged less sharply than a mean (a true marker's single frame has heavier tails)
        limit = config.place_drop if k > 1 else config.place_drop_now
        if z > limit and _place_explained(
            pts,
            lab,
            a,
            noise,
            others_s,
            n_others,
            tot[a] / k,
            tau2 + frame_var / k,
            limit,
            rigid_scale,
            config,
        ):
            z = 0.0  # off its rigid place, but the others' deformation or its touching blob accounts for it
        if z > limit:
            out.append((a, ref[a].copy(), int(fr0[a]), k))
        if z > limit or k >= config.place_frames:
            ref[a], tot[a], cnt[a] = np.nan, 0.0, 0
        elif a in triggered:
            # the frame that started it was chosen for its offset: the mean is judged on the frames after it
            tot[a], cnt[a] = 0.0, 0
    return out, _Probation(ref, tot, cnt, fr0), rigid_scale


def _track(
    pts: _Points, state: LabelState, model: np.ndarray, dm: np.ndarray, config: LabelConfig
) -> tuple[np.ndarray, np.ndarray, LabelState, set[int], str, float] | None:
    """One tracking step. Returns (labels (N,) into pts.p, per-marker calibrated confidence (N,), new state,
    ambiguous point indices, reason, frame confidence) or None when the track is lost."""
    n = len(state.positions_mm)
    k = len(pts.p)
    if k == 0:
        return None
    p = pts.p
    sig_model = _signature_model(state.sig_mean, state.sig_var, config)
    out1 = _stage1(pts, state, sig_model, config)
    if out1 is None:
        return None
    lab, r_, t_, res, jumped = out1
    # point noise per axis from the residuals (median of a chi-3 norm of a two-frame difference ~ 2.18 sigma)
    noise = float(
        np.clip(
            0.9 * state.noise_mm + 0.1 * float(np.partition(res, len(res) // 2)[len(res) // 2]) / 2.18,
            0.05,
            3.0,
        )
    )
    tracked = lab >= 0
    carried = state.positions_mm @ r_.T + t_
    ban_mm = state.ban_mm @ r_.T + t_ if len(state.ban_mm) else np.full((n, 3), np.nan)
    ban_cam = state.ban_cam_mm.copy() if len(state.ban_cam_mm) else np.full((n, 3), np.nan)
    ban_frames = np.maximum(state.ban_frames - 1, 0) if len(state.ban_frames) else np.zeros(n, dtype=np.int64)
    snap = state.snap_mm.copy()
    trusted = state.snap_trusted.copy() if len(state.snap_trusted) else np.zeros(n, dtype=bool)
    frame = state.frames + 1
    snap_frame = state.snap_frame.copy() if len(state.snap_frame) else np.full(n, frame)
    snap_age = frame - snap_frame
    age = state.age.copy()

    def drop(a: int, *, established: bool = False) -> None:
        ban_mm[a] = ban_cam[a] = p[lab[a]]
        ban_frames[a] = config.ban_frames
        if established and np.isfinite(state.history_mm[0, a, 0]):
            # an established track that drifted off: its configuration before the drift window is the best left
            snap[a] = state.history_mm[0]
            snap_frame[a] = frame - len(state.history_mm)
            snap_age[a] = len(state.history_mm)
        elif not trusted[a]:
            snap[a] = np.nan  # its only configuration may be the stand-in's: predict it from the model
        lab[a] = -1

    for a in np.flatnonzero(jumped):  # the point that took a marker's place is not taken for it again soon
        ban_mm[a] = ban_cam[a] = carried[a]
        ban_frames[a] = min(config.ban_frames, 5)
    drifted, rate_seen = [], None
    if state.frames % config.drift_every == 0:
        drifted, rate_seen = _drift_check(pts, lab, state.history_mm, noise, config)
    for a in drifted:
        drop(a, established=True)
    rate = state.deform_rate if rate_seen is None else 0.9 * state.deform_rate + 0.1 * rate_seen
    acq_snap = state.acq_snap_mm.copy() if len(state.acq_snap_mm) else np.full((n, n, 3), np.nan)
    for a in _young_drift_check(pts, lab, acq_snap, age, noise, config, snap, trusted, snap_age, rate):
        drop(a)
    tracked &= lab >= 0
    # per-marker posterior of the tracked markers: the point against the other points near the prediction
    raw = np.full(n, np.nan)
    sel_t = np.flatnonzero(tracked)
    pred = carried[sel_t]
    s_track = math.sqrt(2.0 * noise**2 + config.motion_mm**2)
    ll = _log_ratio(pred, np.full(len(sel_t), s_track), config.noise_dof, True, p, 1.0, config)
    ll += _signature_terms(pts, sig_model, sel_t, config)
    # a point that moved more than restart_sigma noise sigmas may be another one that took the marker's place:
    # its track starts again (young), without the prior that a tracked marker stays visible
    z = np.linalg.norm(p[lab[sel_t]] - pred, axis=1) / s_track
    restart = z > config.restart_sigma
    if restart.any():
        # unless the jump was last frame's noise: where the others put the marker's mean place over the last
        # drift_block frames agrees with the point (one 3-sigma measurement under 0.6 mm noise, stored as the
        # marker's place, dropped it and biased its re-finding for 8 frames)
        i_r = np.flatnonzero(restart)
        mu_s, s_s = _recent_place(state.history_mm, _current(lab, p), sel_t[i_r], noise, config)
        ok = np.isfinite(s_s) & (
            np.linalg.norm(p[lab[sel_t[i_r]]] - mu_s, axis=1) <= config.restart_sigma * s_s
        )
        if ok.any():
            # ... and no other point nearly as likely there, judged at a scale of at least rival_scale_mm (two
            # glints 2.5 mm either side of a marker just hidden: one of them 3.6 sigma off, the other 4.2)
            ll_r = _log_ratio(
                mu_s[ok], np.maximum(s_s[ok], config.rival_scale_mm), config.noise_dof, True, p, 1.0, config
            )
            own = lab[sel_t[i_r[ok]]]
            mine = ll_r[np.arange(len(own)), own]
            ll_r[np.arange(len(own)), own] = -np.inf
            ok[ok] = ll_r.max(axis=1, initial=-np.inf) < mine - config.rival_log_ratio
        if ok.any():
            i_ok = i_r[ok]
            ll[i_ok] = _log_ratio(mu_s[ok], s_s[ok], config.noise_dof, True, p, 1.0, config)
            ll[i_ok] += _signature_terms(pts, sig_model, sel_t[i_ok], config)
            restart[i_ok] = False
    ll[~restart] += math.log(config.track_prior_odds)
    post = _posteriors(ll)
    raw[sel_t] = post[np.arange(len(sel_t)), lab[sel_t]]
    age[sel_t[restart]] = -1
    # a tracked marker whose point is not clearly it (moved too far for the noise, or another point as close)
    # is left to stage 2, which weighs the candidates over frames
    for a in sel_t[raw[sel_t] < config.accept_probability]:
        lab[a] = -1
        raw[a] = np.nan
    # followed: clearly the point at its carried place, within the noise (may hold a track with few markers)
    followed = np.zeros(n, dtype=bool)
    followed[sel_t[~restart]] = True
    followed &= lab >= 0
    # stage 2: the missing markers, predicted from the others now
    missing = np.flatnonzero(lab < 0)
    pend = state.pending if state.pending is not None else _Pending.empty(n)
    pend = pend.carried(r_, t_)
    # a missing marker's likeliest candidate vanished while a rival it stood beside stayed: the rival was not the
    # marker, and is not taken for it now that it is alone (a static reflection beside a marker that was in view
    # but ambiguous, taken at 0.9987 when the marker was hidden)
    for a, q in _vanished_rivals(pend, missing, p, config).items():
        ban_mm[a] = ban_cam[a] = q
        ban_frames[a] = config.ban_frames
    ban = _banned(ban_mm, ban_frames, np.arange(n), p, config) | _banned(
        ban_cam, ban_frames, np.arange(n), p, config
    )
    cache: dict = {}
    # stage 2 only when some free point is anywhere near where a missing marker was last put (the search by
    # model distances below looks farther)
    used = np.zeros(k, dtype=bool)
    used[lab[lab >= 0]] = True
    near_any = missing.size and (~used).any()
    if near_any:
        where = np.where(np.isfinite(carried[missing]), carried[missing], 1e9)
        near_any = bool((_dist(where, p[~used]) <= config.search_gate_mm).any())
    if near_any or (pend.n[missing] > 0).any():
        lab, taken, ambiguous, pend = _acquire(
            pts, lab, missing, snap, model, noise, sig_model, ban, pend, config, snap_age, rate, cache
        )
    else:
        taken, ambiguous, pend = {}, set(), _Pending.empty(n)
    for a, pa in taken.items():
        raw[a] = pa
        age[a] = -1  # a new track
    # more evidence (a point appeared and is not taken, or now and then): a search by the model distances for
    # the missing markers with the labelled ones fixed, which finds a group returning together after the
    # deformation changed; each marker it adds must be clearly its point under the model map of the others
    n_free = k - int((lab >= 0).sum())
    due = config.search_every > 0 and state.frames % config.search_every == 0
    seed_mm = state.seed_mm @ r_.T + t_ if len(state.seed_mm) else np.full((n, 3), np.nan)
    seed_n = state.seed_frames.copy() if len(state.seed_frames) else np.zeros(n, dtype=np.int64)
    again = bool((seed_n > 0).any())  # proposals not taken last frame: search again to see if they stay
    seen_seed = np.zeros(n, dtype=bool)
    if (lab < 0).any() and n_free and (n_free > state.n_free or due or again):
        found_by_search = _seeded_search(
            pts, lab, model, dm, noise, sig_model, ban, snap, trusted, snap_age, rate, config
        )
        for a, (j, pa) in found_by_search.items():
            if j >= 0:
                lab[a], raw[a], age[a] = j, pa, -1
                continue
            j = -j - 1
            ambiguous.add(j)
            if pa <= 0.0:
                continue
            # the same point proposed in persist_frames searches in a row, steadily probable: taken
            same = np.isfinite(seed_mm[a, 0]) and np.linalg.norm(p[j] - seed_mm[a]) <= config.candidate_mm
            seed_n[a] = seed_n[a] + 1 if same else 1
            seed_mm[a] = p[j]
            seen_seed[a] = True
            if seed_n[a] >= config.persist_frames:
                lab[a], raw[a], age[a] = j, pa, -1
                seen_seed[a] = False
        n_free = k - int((lab >= 0).sum())
    seed_n[~seen_seed] = 0
    seed_mm[~seen_seed] = np.nan
    # re-checks against the model: young tracks that became improbable; better points for a label (revision)
    chal_mm = state.challenger_mm @ r_.T + t_ if len(state.challenger_mm) else np.full((n, 3), np.nan)
    chal_frames = (
        state.challenger_frames.copy() if len(state.challenger_frames) else np.zeros(n, dtype=np.int64)
    )
    young_own = (lab >= 0) & (age + 1 < config.confirm_frames) & ~trusted
    # also when the frame has more evidence: a point appeared that no marker took (the marker a glint stands in
    # for, coming into view)
    recheck = young_own.any() or (chal_frames > 0).any() or state.frames % config.drift_every == 0
    recheck = recheck or n_free > state.n_free
    loo = _loo_scores(pts, lab, model, noise, sig_model, config) if recheck else None
    mp = _model_posteriors(pts, lab, model, noise, sig_model, config, loo) if loo is not None else None
    seen_chal = chal_frames > 0 if not recheck else np.zeros(n, dtype=bool)
    bound = state.model_bound.copy() if len(state.model_bound) == n else np.full(n, np.nan)
    challenged: list[int] = []
    if mp is not None:
        bound[:] = np.nan  # judged afresh
        sel_m, post_m, gain, best, _ = mp
        young = (age[sel_m] + 1) < config.confirm_frames
        for i, a in enumerate(sel_m.tolist()):
            if young[i] and not trusted[a]:
                # a young track with no earlier configuration of its own to vouch for it (start-up, or found by
                # the model) is only as sure as the model makes it (no proof of a stand-in, though)
                raw[a] = min(raw[a], post_m[i]) if np.isfinite(raw[a]) else post_m[i]
            elif gain[i] > -config.rival_log_ratio:
                # an established track with a rival: a free point that explains the marker nearly as well as its
                # holder or better under the model of the others (a glint adopted while the marker was hidden,
                # the marker now in view). The track's continuity says the point is the one followed, not that it
                # is the marker: the model posterior against that alternative bounds it (held until the next
                # re-check). No rival: the holder is the only explanation, however poorly the model predicts it.
                challenged.append(a)
            if best[i] >= 0 and gain[i] > config.swap_log_ratio and not ban[a, best[i]]:
                j = int(best[i])
                near = np.isfinite(chal_mm[a, 0]) and np.linalg.norm(p[j] - chal_mm[a]) <= max(
                    config.ban_mm, 3 * s_track
                )
                chal_frames[a] = chal_frames[a] + 1 if near else 1
                chal_mm[a] = p[j]
                seen_chal[a] = True
                if chal_frames[a] >= config.swap_frames:
                    drop(a)
                    followed[a] = False
                    lab[a] = j
                    raw[a] = float(1.0 / (1.0 + math.exp(-min(gain[i], _LOG_CLIP))))
                    age[a] = -1
                    chal_frames[a] = 0
                    seen_chal[a] = False
                    bound[a] = np.nan
                    loo = None  # the labels changed: scored again below if a track is challenged
    known = (
        state.known_mm @ r_.T + t_ if state.known_mm.shape[:1] == (n,) else np.full((n, _KNOWN, 3), np.nan)
    )
    known_cam = state.known_cam_mm.copy() if state.known_cam_mm.shape[:1] == (n,) else known.copy()
    if challenged:
        # a challenger present when the track started was weighed then, if the start was sure (a static reflection
        # beside a true marker whose model prediction degrades as the deformation grows): only new points challenge
        # such a track; a start that was not sure (a few-marker start-up, held under its cap) settled nothing
        weighed = np.zeros((n, k), dtype=bool)
        for kn in (known, known_cam):
            d = np.linalg.norm(p[None, None, :, :] - kn[:, :, None, :], axis=3)  # (n, Q, K)
            weighed |= np.nan_to_num(d, nan=np.inf).min(axis=1, initial=np.inf) <= config.candidate_mm
        sure_start = state.acq_p >= config.accept_probability if len(state.acq_p) == n else np.zeros(n, bool)
        weighed &= sure_start[:, None]
        if loo is None:
            loo = _loo_scores(pts, lab, model, noise, sig_model, config)
        sel_c, post_c, gain_c = _challenge_posteriors(loo, pts, lab, model, sig_model, config, weighed)
        for i, a in enumerate(sel_c.tolist()):
            if a in challenged and lab[a] >= 0 and gain_c[i] > -config.rival_log_ratio:
                bound[a] = post_c[i]
    bounded = np.isfinite(bound) & (lab >= 0)
    raw[bounded] = np.fmin(raw[bounded], bound[bounded])
    chal_frames[~seen_chal] = 0
    chal_mm[~seen_chal] = np.nan
    # place probation: a point that took a marker's place (as it hid, or when it was found again) is judged on
    # the mean of its offsets from where the marker's own last frames put it
    probe = _Probation.of(state, n)
    off_place, probe, rigid_scale = _place_probation(
        pts,
        lab,
        (lab >= 0) & (age < 0),
        state.history_mm,
        probe,
        frame,
        noise,
        rate,
        state.rigid_scale_mm,
        config,
    )
    history_before = state.history_mm.copy() if off_place else state.history_mm  # changed below only if so
    for a, ref_a, frame_a, judged in off_place:
        if judged > 1:  # off over frames: not the marker (banned)
            drop(a)
        else:  # one frame: left out for this frame only (a true marker's rare big error costs one frame)
            lab[a] = -1
        # its frames since its place may not be its own: a place found for it again is not made of them
        history_before[max(len(history_before) - (frame - 1 - frame_a), 0) :, a] = np.nan
        followed[a] = False
        raw[a] = np.nan
        # the marker is predicted from where it was before the point took its place
        snap[a], snap_frame[a], snap_age[a] = ref_a, frame_a, frame - frame_a
    found = lab >= 0
    nf = int(found.sum())
    # fewer than min_markers: held only by markers whose tracks were established or that were followed from where
    # they were just measured (hold_markers; one found afresh may be a stand-in that the others cannot check)
    capped = len(state.cap) == n and bool((state.cap[found] < 1.0).any())
    if nf < config.min_markers and (
        nf < config.hold_markers or capped or not (trusted | followed)[found].all()
    ):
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
    # ages, young tracks' confidence (the posterior they were found with bounds it) and calibration
    new_age = np.where(found, age + 1, -1)
    acq = state.acq_p.copy() if len(state.acq_p) else np.ones(n)
    fresh = found & (age < 0)
    acq[fresh] = raw[fresh]
    acq[~found] = np.nan
    young = found & (new_age < config.confirm_frames)
    raw[young] = np.minimum(raw[young], acq[young])
    conf_m = _calibrated(raw, young, config)
    cap = state.cap.copy() if len(state.cap) else np.ones(n)
    cap[fresh] = 1.0  # a new track is not under a start-up's cap
    # a start-up with few markers stays unsure until it has held for few_frames, or has grown to 60 % of the
    # model (more markers consistent with it: a chance match does not grow). Held means with no search from
    # scratch contradicting it since (`cap_hold`, restarted by `label_markers`): a chance match made of real
    # markers in the wrong places holds as long as they stay in view
    prev_hold = state.cap_hold if len(state.cap_hold) == n else state.age
    hold = np.where(found & ~fresh, prev_hold + 1, np.where(found, 0, -1))
    cap[hold >= config.few_frames] = 1.0
    if nf >= math.ceil(0.6 * n):
        cap[:] = 1.0
    ambiguous -= set(lab[found].tolist())
    evidence = _frame_confidence(conf_m, config)
    bound[~found | fresh] = np.nan
    # the free points near a track's point as it starts (or with no record, the first tracked frame)
    record = found & (fresh | (state.known_mm.shape[:1] != (n,)))
    known[~found] = np.nan
    known_cam[~found] = np.nan
    if record.any():
        taken_pts = np.zeros(k, dtype=bool)
        taken_pts[lab[found]] = True
        free_p = p[~taken_pts]
        for a in np.flatnonzero(record):
            d = np.linalg.norm(free_p - p[lab[a]], axis=1)
            near = np.argsort(d)[:_KNOWN]
            near = near[d[near] <= config.search_gate_mm]
            known[a] = np.nan
            known[a, : len(near)] = free_p[near]
            known_cam[a] = known[a]
    # on the evidence, not on a start-up's cap; a track bounded by its model check is one uncertain marker, not a
    # lost track
    lost = _lost(conf_m, young | np.isfinite(bound), config)
    conf_m = np.minimum(conf_m, cap)
    confidence = min(evidence, float(cap[found].min())) if found.any() else evidence
    if (found & np.isfinite(bound)).any():
        # every label right is no likelier than a challenged one (the frame table, fitted on tracks that were not
        # challenged, lifts a low product)
        confidence = min(confidence, float(conf_m[found & np.isfinite(bound)].min()))
    # the new state
    cur = _current(lab, p)
    sig_mean, sig_var = _update_signatures(
        state.sig_mean, state.sig_var, pts, lab, config, new_age >= config.confirm_frames
    )
    vel = np.zeros((n, 3))
    prev_seen = found & state.seen
    vel[prev_seen] = p[lab[prev_seen]] - state.positions_mm[prev_seen]
    # missing markers: carried along with the others' rigid motion (their prediction, when stage 2 made one for
    # this configuration, is better; it is made afresh whenever a point comes near anyway)
    pos = carried.copy()
    miss = np.flatnonzero(~found)
    if miss.size:
        for key, val in cache.items():
            if key[0] == "predict" and key[2] == cur.tobytes():
                ms = np.frombuffer(key[1], dtype=miss.dtype)
                ok = np.isfinite(val[0][:, 0]) & ~found[ms]
                pos[ms[ok]] = val[0][ok]
    pos[sel] = q
    # a marker's configuration is remembered once its track is established (or while it has no other): a young
    # track that turns out to be a stand-in falls back to where the marker was before
    keep = sel[(new_age[sel] >= config.confirm_frames) | ~trusted[sel]]
    snap[keep] = cur
    snap_frame[keep] = frame
    started = found & (new_age == 0)
    acq_snap[started] = cur
    acq_snap[~found] = np.nan
    trusted[sel[new_age[sel] >= config.confirm_frames]] = True
    history = np.concatenate([history_before, cur[None]], axis=0)[
        -(config.drift_window + config.drift_block - 1) :
    ]
    ref = state.ref_distances_mm.copy()
    ref[(sel[:, None], sel[None, :])] = dobs
    new_state = replace(
        state,
        positions_mm=pos,
        velocity_mm=vel,
        ref_distances_mm=ref,
        labels=lab.copy(),
        seen=found.copy(),
        lost=lost,
        frames=state.frames + 1,
        measured=state.measured | found,
        noise_mm=noise,
        snap_mm=snap,
        snap_trusted=trusted,
        snap_frame=snap_frame,
        acq_snap_mm=acq_snap,
        history_mm=history,
        age=new_age,
        sig_mean=sig_mean,
        sig_var=sig_var,
        ban_mm=np.where((ban_frames > 0)[:, None], ban_mm, np.nan),
        ban_cam_mm=np.where((ban_frames > 0)[:, None], ban_cam, np.nan),
        ban_frames=ban_frames,
        challenger_mm=chal_mm,
        challenger_frames=chal_frames,
        acq_p=acq,
        cap=cap,
        pending=pend,
        n_free=n_free,
        deform_rate=rate,
        seed_mm=seed_mm,
        seed_frames=seed_n,
        probe_ref_mm=probe.ref,
        probe_sum_mm=probe.sum,
        probe_n=probe.n,
        probe_frame=probe.frame,
        rigid_scale_mm=rigid_scale,
        model_bound=bound,
        known_mm=known,
        known_cam_mm=known_cam,
        cap_hold=hold,
    )
    reason = _reason(ambiguous, lab, conf_m, confidence, young, config)
    if (cap[found] < 1.0).any():
        reason += ("; " if reason else "") + _FEW_REASON
    if nf < config.min_markers:
        reason += ("; " if reason else "") + f"track held by {nf} markers followed frame to frame"
    return lab, conf_m, new_state, ambiguous, reason, confidence


def _lost(conf_m: np.ndarray, young: np.ndarray, config: LabelConfig) -> bool:
    """The track is lost when its established markers are not sure any more (young ones may just be left
    out): their product of confidences below min_confidence."""
    est = np.isfinite(conf_m) & ~young
    return bool(est.any() and float(np.prod(conf_m[est])) < config.min_confidence)


def _calibrated(raw: np.ndarray, young: np.ndarray, config: LabelConfig) -> np.ndarray:
    """Per-marker reported confidence (N,), NaN where raw is NaN (missing)."""
    if not config.calibrated:
        return raw.copy()
    if young.any():
        out = np.where(young, calibrate("young", raw), calibrate("tracked", raw))
    else:  # no young track (the steady case): np.where would take every value from the tracked table
        out = calibrate("tracked", raw)
    return np.where(np.isfinite(raw), out, np.nan)


def _frame_confidence(conf_m: np.ndarray, config: LabelConfig) -> float:
    """Probability that every label of the frame is right: the product of the markers' (then calibrated)."""
    ok = np.isfinite(conf_m)
    prod = float(np.prod(conf_m[ok])) if ok.any() else 0.0
    return float(calibrate("frame", prod)) if config.calibrated else prod


def _reason(
    ambiguous: set[int], lab: np.ndarray, conf_m: np.ndarray, confidence: float, young: np.ndarray, config
) -> str:
    parts = []
    if ambiguous:
        parts.append(f"{len(ambiguous)} ambiguous candidate point(s) for missing markers")
    low = np.flatnonzero((lab >= 0) & (np.where(np.isnan(conf_m), 1.0, conf_m) < config.accept_probability))
    if low.size:
        parts.append(f"marker(s) {low.tolist()} uncertain")
    if confidence < config.accept_probability:
        parts.append(f"labelling confidence {confidence:.2f}")
    return "; ".join(parts)


def _startup_min(n: int, config: LabelConfig) -> int:
    """Fewest markers a re-acquisition from scratch may report: 5 (each checkable against the others) and
    min_markers."""
    return max(config.min_markers, 5)


def _startup_check(
    pts: _Points, lab: np.ndarray, model: np.ndarray, noise: float, sig_model: _SigModel | None, config
) -> tuple[np.ndarray, np.ndarray]:
    """The re-acquired markers one by one against the model mapped by the others (leave-one-out) and against the
    free points: a marker whose point is not clearly the best explanation (posterior < accept_probability, or a
    free point within rival_log_ratio of it) is dropped, the least probable first. Returns (labels, raw
    posterior (N,), NaN where missing)."""
    lab = lab.copy()
    raw = np.full(len(lab), np.nan)
    while True:
        mp = _model_posteriors(pts, lab, model, noise, sig_model, config)
        if mp is None:
            sel = np.flatnonzero(lab >= 0)
            raw[sel] = 0.5  # too few markers to check one against the others: a coin toss, honestly
            return lab, raw
        sel, post, _, _, gain = mp
        raw[:] = np.nan
        raw[sel] = post
        # a free point nearly as good as the holder makes the marker ambiguous, however likely it is
        score = np.where(gain > -config.rival_log_ratio, -1.0, post)
        w = int(np.argmin(score))
        if score[w] >= config.accept_probability or len(sel) <= _startup_min(len(lab), config):
            if score[w] < 0:
                raw[sel[w]] = min(raw[sel[w]], 0.5)  # kept (too few to drop), but as ambiguous as it is
            return lab, raw
        lab[sel[w]] = -1


def _nothing(n: int, dm: np.ndarray, model: np.ndarray, reason: str, nodes: int):
    """A re-acquisition that labels nothing (see `_startup`'s return)."""
    return (
        -np.ones(n, dtype=np.int64),
        np.full(n, np.nan),
        _empty_state(n, "production", dm, model),
        set(),
        reason,
        nodes,
        0.0,
    )


def _startup(
    pts: _Points, model: np.ndarray, dm: np.ndarray, config: LabelConfig, frames: int
) -> tuple[np.ndarray, np.ndarray, LabelState, set[int], str, int, float]:
    """Re-acquisition from scratch. Returns (labels, per-marker confidence, state, ambiguous, reason, nodes,
    frame confidence)."""
    n = len(model)
    lab, _, _, nodes, alt_count = _reacquire(pts.p, model, dm, config)
    # from scratch, each marker must be checkable against the others (leave-one-out needs 5): fewer is a guess
    if int((lab >= 0).sum()) < _startup_min(n, config):
        return _nothing(n, dm, model, "too few markers found", nodes)
    sig_mean, sig_var = _update_signatures(None, None, pts, lab, config)
    sig_model = _signature_model(sig_mean, sig_var, config)
    # a stand-in whose size differs from the other markers' is not one
    if sig_model is not None and pts.sig is not None:
        sel = np.flatnonzero(lab >= 0)
        pop = _SigModel(
            np.broadcast_to(np.nanmedian(sig_model.mean[sel], axis=0), sig_model.mean.shape).copy(),
            sig_model.sd,
        )
        # stricter than when tracking (3 spreads, not signature_veto): from scratch the others' sizes are all
        # there is to tell a marker from, e.g., the tool's bigger spheres when the tool was not found
        st = _signature_terms(pts, pop, sel, replace(config, signature_veto=3.0))
        bad = sel[~np.isfinite(st[np.arange(len(sel)), lab[sel]])]
        if len(sel) - len(bad) >= config.min_markers:
            lab[bad] = -1
        sig_mean, sig_var = _update_signatures(None, None, pts, lab, config)
        sig_model = _signature_model(sig_mean, sig_var, config)
    lab, raw = _startup_check(pts, lab, model, config.noise_mm, sig_model, config)
    if int((lab >= 0).sum()) < _startup_min(n, config):
        return _nothing(n, dm, model, "too few markers are sure", nodes)
    missing = np.flatnonzero(lab < 0)
    empty_snap = np.full((n, n, 3), np.nan)
    lab, taken, ambiguous, pend = _acquire(
        pts, lab, missing, empty_snap, model, config.noise_mm, sig_model, None, _Pending.empty(n), config
    )
    for a, pa in taken.items():
        raw[a] = pa
    found = lab >= 0
    young = found.copy()
    conf_m = _calibrated(raw, young, config)
    nf = int(found.sum())
    # fewer than 60 % of the model from scratch: a handful of points among clutter can match a few model
    # distances by chance, however well they fit each other; not sure until the track has held for few_frames
    # frames or grown
    cap = np.ones(n)
    if nf < math.ceil(0.6 * n):
        cap[found] = config.few_cap
    confidence = _frame_confidence(conf_m, config)  # the evidence itself (decides whether the track holds)
    conf_m = np.minimum(conf_m, cap)
    reported = min(confidence, float(np.min(cap)))
    mirror = alt_count > nf
    if mirror:
        # an interpretation no proper motion reproduces (a mirror image) explains more markers than this one:
        # the scene is not what it seems; say so and start again next frame
        confidence *= 1.0 / (1.0 + math.exp(min(config.marker_log_odds * (alt_count - nf), _LOG_CLIP)))
    cur = _current(lab, pts.p)
    pos = cur.copy()
    if (~found).any():
        mu = _predict_missing(np.flatnonzero(~found), cur, empty_snap, model, config.noise_mm, config)[0]
        pos[~found] = mu
    pos = np.where(np.isfinite(pos), pos, 0.0)
    snap = empty_snap.copy()
    snap[found] = cur
    sig_mean, sig_var = _update_signatures(None, None, pts, lab, config)
    state = LabelState(
        positions_mm=pos,
        velocity_mm=np.zeros((n, 3)),
        uncertainty_mm=np.zeros(n),
        ref_distances_mm=pairwise_distances(pos),
        labels=lab.copy(),
        seen=found.copy(),
        lost=mirror or confidence < config.min_confidence,
        method="production",
        frames=frames,
        model_distances_mm=dm,
        model_mm=model,
        measured=found.copy(),
        noise_mm=config.noise_mm,
        snap_mm=snap,
        snap_trusted=np.zeros(n, dtype=bool),
        snap_frame=np.full(n, frames, dtype=np.int64),
        acq_snap_mm=snap.copy(),
        history_mm=cur[None].copy(),
        age=np.where(found, 0, -1),
        sig_mean=sig_mean,
        sig_var=sig_var,
        ban_mm=np.full((n, 3), np.nan),
        ban_cam_mm=np.full((n, 3), np.nan),
        ban_frames=np.zeros(n, dtype=np.int64),
        challenger_mm=np.full((n, 3), np.nan),
        challenger_frames=np.zeros(n, dtype=np.int64),
        acq_p=np.where(found, raw, np.nan),
        cap=cap,
        pending=pend,
        deform_rate=config.deform_rate_mm,
    )
    ambiguous -= set(int(x) for x in lab[found])
    reason = _reason(ambiguous, lab, conf_m, confidence, young, config)
    reason = "re-acquired" + (f"; {reason}" if reason else "")
    if mirror:
        reason += f"; a mirror-image interpretation explains {alt_count} markers, this one {nf}"
    if cap.min() < 1.0:
        reason += (
            f"; {nf} of {n} markers from scratch: not sure until tracked for {config.confirm_frames} frames"
        )
    return lab, conf_m, state, ambiguous, reason, nodes, (reported if not mirror else confidence)


def _revise_few(
    pts: _Points,
    lab: np.ndarray,
    before: LabelState,
    state: LabelState,
    model: np.ndarray,
    dm: np.ndarray,
    config,
):
    """A start-up with few markers still under its cap (in `before`, the state the frame started from, or in
    `state`, the one it leaves), checked by a re-acquisition from scratch when the frame has the points for a
    better one. Returns (the re-acquisition (`_startup`'s return) when it labels at least 60 % of the model and
    more markers than the track and the track is still capped: it replaces the track, else None; whether it
    contradicts the track: a marker on another point, or a point as another marker). (A chance match of five
    points, four of them markers in the wrong places, was kept at the cap for 24 frames after the other six
    markers came back into view; one of five real markers in the wrong places, under a deformation beyond the
    model's tolerance, held for the 60 frames that lifted its cap, then reported 1.0.)"""
    n = len(lab)
    found = lab >= 0

    def capped(st: LabelState) -> bool:
        return len(st.cap) == n and float(st.cap[found].min()) < 1.0

    if not found.any() or not (capped(state) or capped(before)):
        return None, False
    need = max(math.ceil(0.6 * n), int(found.sum()) + 1)
    if len(pts.p) < need:
        return None, False
    redo = _startup(pts, model, dm, config, state.frames)
    other = redo[0]
    both = found & (other >= 0)
    contradicts = bool((lab[both] != other[both]).any())
    if not contradicts:
        where = np.full(len(pts.p), -1)
        where[lab[found]] = np.flatnonzero(found)
        on = other >= 0
        contradicts = bool(((where[other[on]] >= 0) & (where[other[on]] != np.flatnonzero(on))).any())
    if not capped(state) or int((other >= 0).sum()) < need or float(redo[2].cap[other >= 0].min()) < 1.0:
        return None, contradicts
    return redo, contradicts


# ------------------------------------------------------------------------------------------------ entry point


def _recap(
    lab: np.ndarray, conf_m: np.ndarray, before: LabelState, state: LabelState, confidence: float, reason: str
):
    """A capped start-up contradicted by a search from scratch: its tracks' hold restarts and their cap (as it
    was when the frame started, if this frame lifted it) bounds the reported confidences again."""
    n = len(lab)
    found = lab >= 0
    old_cap = before.cap if len(before.cap) == n else np.ones(n)
    again = found & (np.minimum(state.cap, old_cap) < 1.0)
    cap = state.cap.copy()
    cap[again] = np.minimum(cap[again], old_cap[again])
    hold = state.cap_hold.copy()
    hold[again] = 0
    conf_m = np.minimum(conf_m, cap)
    confidence = min(confidence, float(cap[found].min()))
    if _FEW_REASON not in reason:
        reason += ("; " if reason else "") + _FEW_REASON
    return lab, conf_m, replace(state, cap=cap, cap_hold=hold), confidence, reason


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
    )


def _per_point(name: str, value: np.ndarray | None, m: int, *, dtype: type, ndim: int) -> np.ndarray | None:
    if value is None:
        return None
    arr = np.asarray(value)
    if ndim == 2 and arr.ndim == 1:
        arr = arr[:, None]
    ok = arr.ndim == ndim and len(arr) == m and (dtype is not bool or arr.dtype == bool)
    if not ok:
        shape = f"({m},)" if ndim == 1 else f"({m}, S)"
        raise ValueError(
            f"{name}: expected a {shape} {dtype.__name__} array, got shape {arr.shape} dtype {arr.dtype}"
        )
    return arr.astype(dtype)


def label_markers(
    points_mm: np.ndarray,
    model_markers_mm: np.ndarray,
    state: LabelState | None,
    config: LabelConfig,
    *,
    method: Method = "production",
    exclude: np.ndarray | None = None,
    signatures: np.ndarray | None = None,
    flagged: np.ndarray | None = None,
) -> tuple[LabelResult, LabelState]:
    """Label the N model (breast) markers among M reconstructed points.

    Args:
        points_mm: (M, 3) reconstructed points, camera frame, mm; NaN rows are ignored.
        model_markers_mm: (N, 3) model markers (MRI frame, mm), N >= 3; only their distances and shape are used.
        state: the previous frame's state, or None at start-up.
        config: LabelConfig.
        method: "production" | "paper-distance" | "paper-permutation".
        exclude: (M,) bool, points already claimed (e.g. the tool's); never labelled as breast markers.
        signatures: (M,) or (M, S) float, per point an image signature (e.g. the apparent sphere radius in mm,
            `tracking.pipeline.point_signatures`; NaN = not measured): a point takes a marker's label only if it
            looks like that marker did. None: positions only.
        flagged: (M,) bool, points whose blob touches another (`StereoPoints.flagged`): their signature is not
            trusted (the position may be biased too; the caller weighs that in the registration).
    Returns:
        (LabelResult with labels (N,) into points_mm or -1 and confidences, the new LabelState).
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
    sig = _per_point("signatures", signatures, m, dtype=float, ndim=2)
    flg = _per_point("flagged", flagged, m, dtype=bool, ndim=1)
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
        cp = _Points(
            p=p,
            sig=None if sig is None else sig[cand],
            flagged=np.zeros(len(cand), dtype=bool) if flg is None else flg[cand],
        )
        reacq = state is None or state.lost or state.method != "production" or len(state.snap_mm) != n
        out = None if reacq else _track(cp, state, model, dm, config)
        nodes = 0
        if out is None:
            reacq = True
            frames = 0 if state is None else state.frames + 1
            lab, conf_m, new_state, ambiguous, reason, nodes, confidence = _startup(
                cp, model, dm, config, frames
            )
        else:
            lab, conf_m, new_state, ambiguous, reason, confidence = out
            redo, contradicted = _revise_few(cp, lab, state, new_state, model, dm, config)
            if redo is not None:
                reacq = True
                lab, conf_m, new_state, ambiguous, reason, nodes, confidence = redo
            elif contradicted:
                # the search from scratch sees the frame another way: the start-up's cap holds again from now
                lab, conf_m, new_state, confidence, reason = _recap(
                    lab, conf_m, state, new_state, confidence, reason
                )
        labels = _to_point_indices(lab, cand)
        found = lab >= 0
        confidence = confidence if found.any() else 0.0
        missing = tuple(int(i) for i in np.flatnonzero(labels < 0))
        return (
            LabelResult(
                labels=labels,
                confidence=float(confidence),
                reacquired=reacq,
                method=method,
                missing=missing,
                search_nodes=nodes,
                marker_confidence=np.where(found, conf_m, np.nan),
                ambiguous=tuple(sorted(int(cand[j]) for j in ambiguous)),
                uncertain_reason=reason,
                marker_age=np.where(found, new_state.age, -1)
                if len(new_state.age)
                else -np.ones(n, np.int64),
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
            marker_confidence=np.where(
                labels >= 0, float(conf), np.nan
            ),  # the paper gives no per-marker score
        ),
        new_state,
    )


def _to_point_indices(lab: np.ndarray, cand: np.ndarray) -> np.ndarray:
    """Labels into the candidate subset -> labels into the points passed in (-1 stays)."""
    out = -np.ones(len(lab), dtype=np.int64)
    ok = lab >= 0
    out[ok] = cand[lab[ok]]
    return out
