"""Stereo matching and triangulation of blob centroids (not images).

1. Undistort and rectify the centroids of both images (`cv2.undistortPoints` with R1/P1, R2/P2 of
   `cv2.stereoRectify`): corresponding points then lie on the same row, disparity d = x_left - x_right > 0.
2. Candidate pairs: |y_left - y_right| <= max_epipolar_px and min_disparity_px <= d <= max_disparity_px, and
   (where both blobs have an area) areas within a factor max_area_ratio (both images of one sphere are about the
   same size; a reflection on the same epipolar line usually is not).
3. Global one-to-one assignment (`scipy.optimize.linear_sum_assignment`) minimising the squared epipolar
   error, infeasible pairs gated out; then ties on the same epipolar band (crossing pairs whose swap fits the rows
   as well, within `ordering_tie_px`) are resolved by the ordering constraint (points on a smooth surface keep
   their left-right order in both images), which the epipolar cost alone cannot see.
4. Triangulation in the rectified frame (Z = -P2[0,3] / d, rows averaged), rotated back into the left-camera
   frame; each point is reprojected into both original (distorted) images and dropped if its RMS reprojection
   error exceeds max_reprojection_px.

Window tracking (`track_stereo`): once markers are known they are re-measured where they are expected, quickly
(`tracking.blobs.check_windows`, accepted when the spot's light, spread, anisotropy and coma match its last full
measurement) or in full in a window (`detect_in_windows`); the known pairs are triangulated without a new
assignment. A full-frame search comes every `WindowConfig.full_every` frames (and when a marker is lost or missing):
it re-uses the quick measurements of the tracked markers and refines only the candidates they do not explain (new
and returning markers, nuisances), then matches everything found.
"""

from __future__ import annotations

import math
import time
from dataclasses import dataclass, field, fields, replace

import cv2
import numpy as np
from scipy.optimize import linear_sum_assignment

from tracking.blobs import (
    BLOB_FIELDS,
    BlobConfig,
    Blobs,
    WindowCheck,
    check_windows,
    detect_frames,
    detect_in_windows,
    window_contrast,
)
from tracking.calibration import StereoCalibration
from tracking.config import config_from_dict

_UNDISTORT_CRITERIA = (cv2.TERM_CRITERIA_COUNT | cv2.TERM_CRITERIA_EPS, 40, 1e-8)
_INFEASIBLE = 1e9


@dataclass(frozen=True)
class StereoRig:
    """A calibration plus its rectification (built once, used every frame).

    Attributes:
        calib: the StereoCalibration.
        R1, R2: (3, 3) rectifying rotations of the left/right camera (original -> rectified camera frame).
        P1, P2: (3, 4) projection matrices of the rectified cameras, px.
        Q: (4, 4) disparity-to-depth matrix.
        focal_px: rectified focal length, px.
        baseline_mm: rectified baseline (|T|), mm.
        rvec_right: (3,) Rodrigues vector of calib.R (for reprojection).
    """

    calib: StereoCalibration
    R1: np.ndarray
    R2: np.ndarray
    P1: np.ndarray
    P2: np.ndarray
    Q: np.ndarray
    focal_px: float
    baseline_mm: float
    rvec_right: np.ndarray

    @classmethod
    def from_calibration(cls, calib: StereoCalibration) -> StereoRig:
        """Rectify a horizontal stereo pair (right camera roughly along +x of the left).

        Raises:
            ValueError: the pair is vertical (rectified baseline along y), which this matcher does not handle.
        """
        R1, R2, P1, P2, Q, _, _ = cv2.stereoRectify(
            calib.K_left,
            calib.dist_left,
            calib.K_right,
            calib.dist_right,
            tuple(calib.image_size),
            calib.R,
            calib.T.reshape(3, 1),
            flags=cv2.CALIB_ZERO_DISPARITY,
            alpha=-1,
        )
        if abs(P2[1, 3]) > abs(P2[0, 3]):
            raise ValueError(
                f"calibration T: expected a horizontal stereo pair (baseline along x), got T={calib.T}"
            )
        return cls(
            calib=calib,
            R1=R1,
            R2=R2,
            P1=P1,
            P2=P2,
            Q=Q,
            focal_px=float(P1[0, 0]),
            baseline_mm=float(abs(P2[0, 3]) / P2[0, 0]),
            rvec_right=cv2.Rodrigues(calib.R)[0].ravel(),
        )

    def rectify(self, uv_px: np.ndarray, *, camera: str) -> np.ndarray:
        """(N, 2) original-image pixels -> (N, 2) rectified pixels of `camera` ("left" or "right")."""
        uv = np.asarray(uv_px, dtype=np.float64).reshape(-1, 1, 2)
        if len(uv) == 0:
            return np.zeros((0, 2))
        if camera == "left":
            K, d, R, P = self.calib.K_left, self.calib.dist_left, self.R1, self.P1
        elif camera == "right":
            K, d, R, P = self.calib.K_right, self.calib.dist_right, self.R2, self.P2
        else:
            raise ValueError(f"camera: expected 'left' or 'right', got {camera!r}")
        return cv2.undistortPoints(uv, K, d, R=R, P=P, criteria=_UNDISTORT_CRITERIA).reshape(-1, 2)

    def project(self, points_mm: np.ndarray, *, camera: str) -> np.ndarray:
        """(N, 3) left-camera-frame points, mm -> (N, 2) original (distorted) pixels of `camera`."""
        pts = np.asarray(points_mm, dtype=np.float64).reshape(-1, 3)
        if len(pts) == 0:
            return np.zeros((0, 2))
        if camera == "left":
            uv, _ = cv2.projectPoints(pts, np.zeros(3), np.zeros(3), self.calib.K_left, self.calib.dist_left)
        elif camera == "right":
            uv, _ = cv2.projectPoints(
                pts, self.rvec_right, self.calib.T, self.calib.K_right, self.calib.dist_right
            )
        else:
            raise ValueError(f"camera: expected 'left' or 'right', got {camera!r}")
        return uv.reshape(-1, 2)

    def disparity_for_depth(self, z_mm: float) -> float:
        """Rectified disparity (px) of a point at depth z_mm (rectified frame ~ left-camera frame)."""
        return float(-self.P2[0, 3] / z_mm + (self.P1[0, 2] - self.P2[0, 2]))


@dataclass(frozen=True)
class StereoConfig:
    """Matching gates.

    Attributes:
        min_disparity_px: smallest rectified disparity accepted, px (far limit: Z_max = f B / d_min).
        max_disparity_px: largest rectified disparity accepted, px (near limit).
        max_epipolar_px: largest |y_left - y_right| in the rectified images, px.
        max_reprojection_px: largest RMS reprojection error over the two original images, px.
        ordering: resolve same-row ambiguities with the ordering constraint.
        ordering_tie_px: two crossing matches are swapped to restore the order only when the swapped pairs'
            total epipolar error is within this many px of the original's (a tie at the detector's noise level).
        max_area_ratio: largest ratio of the two blobs' areas for a pair (ignored where an area is unknown).
    """

    min_disparity_px: float = 10.0
    max_disparity_px: float = 600.0
    max_epipolar_px: float = 2.0
    max_reprojection_px: float = 1.5
    ordering: bool = True
    ordering_tie_px: float = 0.1
    max_area_ratio: float = 1.6

    def __post_init__(self) -> None:
        for f in fields(self):
            if f.name == "ordering":
                continue
            value = getattr(self, f.name)
            if isinstance(value, bool) or not isinstance(value, (int, float)) or not math.isfinite(value):
                raise ValueError(f"StereoConfig.{f.name}: expected a finite number, got {value!r}")
        if self.min_disparity_px < 0:
            raise ValueError(f"StereoConfig.min_disparity_px: expected >= 0, got {self.min_disparity_px!r}")
        if self.max_disparity_px <= self.min_disparity_px:
            raise ValueError(
                f"StereoConfig.max_disparity_px: expected > min_disparity_px ({self.min_disparity_px}), "
                f"got {self.max_disparity_px!r}"
            )
        if self.max_epipolar_px <= 0:
            raise ValueError(f"StereoConfig.max_epipolar_px: expected > 0, got {self.max_epipolar_px!r}")
        if self.max_area_ratio < 1:
            raise ValueError(f"StereoConfig.max_area_ratio: expected >= 1, got {self.max_area_ratio!r}")
        if self.ordering_tie_px < 0:
            raise ValueError(f"StereoConfig.ordering_tie_px: expected >= 0, got {self.ordering_tie_px!r}")
        if self.max_reprojection_px <= 0:
            raise ValueError(
                f"StereoConfig.max_reprojection_px: expected > 0, got {self.max_reprojection_px!r}"
            )

    @classmethod
    def for_depth_range(cls, rig: StereoRig, near_mm: float, far_mm: float, **kwargs) -> StereoConfig:
        """Disparity gates from a working depth range [near_mm, far_mm] (left-camera z, mm)."""
        if not 0 < near_mm < far_mm:
            raise ValueError(f"depth range: expected 0 < near_mm < far_mm, got {(near_mm, far_mm)!r}")
        return cls(
            min_disparity_px=rig.disparity_for_depth(far_mm),
            max_disparity_px=rig.disparity_for_depth(near_mm),
            **kwargs,
        )

    @classmethod
    def from_dict(cls, values: dict) -> StereoConfig:
        return config_from_dict(cls, values)


@dataclass(frozen=True)
class StereoPoints:
    """Triangulated matches.

    Attributes:
        points_mm: (M, 3) left-camera frame, mm.
        reprojection_px: (M,) RMS reprojection error over the two original images, px.
        uv_left, uv_right: (M, 2) the matched original-image centroids, px.
        left_index, right_index: (M,) int indices into the left/right Blobs.
        disparity_px: (M,) rectified disparity, px.
        epipolar_px: (M,) rectified y_left - y_right, px.
        flagged: (M,) bool: the point's blob touches another blob (or is partly hidden) in either image
            (`Blobs.touching`), so its position may be biased.
    """

    points_mm: np.ndarray
    reprojection_px: np.ndarray
    uv_left: np.ndarray
    uv_right: np.ndarray
    left_index: np.ndarray
    right_index: np.ndarray
    disparity_px: np.ndarray | None = None
    epipolar_px: np.ndarray | None = None
    flagged: np.ndarray | None = None

    def __post_init__(self) -> None:
        pts = np.asarray(self.points_mm, dtype=np.float64).reshape(-1, 3)
        m = len(pts)
        object.__setattr__(self, "points_mm", pts)
        object.__setattr__(self, "uv_left", np.asarray(self.uv_left, dtype=np.float64).reshape(m, 2))
        object.__setattr__(self, "uv_right", np.asarray(self.uv_right, dtype=np.float64).reshape(m, 2))
        object.__setattr__(self, "left_index", np.asarray(self.left_index, dtype=np.int64).reshape(m))
        object.__setattr__(self, "right_index", np.asarray(self.right_index, dtype=np.int64).reshape(m))
        for name in ("reprojection_px", "disparity_px", "epipolar_px"):
            value = getattr(self, name)
            arr = np.full(m, np.nan) if value is None else np.asarray(value, dtype=np.float64).reshape(m)
            object.__setattr__(self, name, arr)
        flagged = np.zeros(m, dtype=bool) if self.flagged is None else np.asarray(self.flagged, dtype=bool)
        object.__setattr__(self, "flagged", flagged.reshape(m))

    def __len__(self) -> int:
        return len(self.points_mm)

    @classmethod
    def trusted(cls, **values) -> StereoPoints:
        """StereoPoints from arrays already of the right types and shapes (every field given), without the
        constructor's checks (the per-frame triangulation)."""
        out = object.__new__(cls)
        for f in fields(cls):
            object.__setattr__(out, f.name, values[f.name])
        return out

    @classmethod
    def empty(cls) -> StereoPoints:
        z = np.zeros(0)
        return cls(
            np.zeros((0, 3)), z, np.zeros((0, 2)), np.zeros((0, 2)), z.astype(int), z.astype(int), z, z
        )


def _resolve_ordering(
    li: np.ndarray,
    ri: np.ndarray,
    xl: np.ndarray,
    xr: np.ndarray,
    dy: np.ndarray,
    feasible: np.ndarray,
    tie_px: float,
) -> None:
    """Swap partners of matched pairs that cross (violate left-right order) when the swap is feasible and
    explains the rows as well (total |dy| within tie_px): a genuine tie the epipolar cost cannot break."""
    for _ in range(len(li)):
        a_xl, a_xr = xl[li], xr[ri]
        cross = (a_xl[:, None] - a_xl[None, :]) * (a_xr[:, None] - a_xr[None, :]) < 0
        swap_ok = feasible[li[:, None], ri[None, :]] & feasible[li[None, :], ri[:, None]]
        e_now = np.abs(dy[li, ri])
        e_swap = np.abs(dy[li[:, None], ri[None, :]]) + np.abs(dy[li[None, :], ri[:, None]])
        tie = e_swap <= e_now[:, None] + e_now[None, :] + tie_px
        cand = np.argwhere(np.triu(cross & swap_ok & tie, 1))
        if len(cand) == 0:
            return
        a, b = cand[0]
        ri[a], ri[b] = ri[b], ri[a]


def match_and_triangulate(
    rig: StereoRig, left: Blobs, right: Blobs, config: StereoConfig = StereoConfig()
) -> StereoPoints:
    """Match left/right blobs and triangulate them into left-camera 3-D points.

    Args:
        rig: rectified stereo rig.
        left, right: blobs of the left and right original images.
        config: gates.
    Returns:
        StereoPoints (M <= min(len(left), len(right))), in left-blob order.
    """
    uv_l = np.asarray(left.centroids_px, dtype=np.float64).reshape(-1, 2)
    uv_r = np.asarray(right.centroids_px, dtype=np.float64).reshape(-1, 2)
    if len(uv_l) == 0 or len(uv_r) == 0:
        return StereoPoints.empty()
    rl = rig.rectify(uv_l, camera="left")
    rr = rig.rectify(uv_r, camera="right")
    dy = rl[:, 1:2] - rr[None, :, 1]
    disp = rl[:, 0:1] - rr[None, :, 0]
    feasible = (
        (np.abs(dy) <= config.max_epipolar_px)
        & (disp >= config.min_disparity_px)
        & (disp <= config.max_disparity_px)
    )
    ratio = np.abs(np.log(left.area_px[:, None] / right.area_px[None, :]))
    feasible &= ~(ratio > math.log(config.max_area_ratio))  # NaN (area unknown) passes
    rows = np.flatnonzero(feasible.any(axis=1))
    if len(rows) == 0:
        return StereoPoints.empty()
    cols = np.flatnonzero(feasible.any(axis=0))
    sub = feasible[np.ix_(rows, cols)]
    cost = np.where(sub, (dy[np.ix_(rows, cols)] / config.max_epipolar_px) ** 2, _INFEASIBLE)
    r_idx, c_idx = linear_sum_assignment(cost)
    ok = sub[r_idx, c_idx]
    li, ri = rows[r_idx[ok]], cols[c_idx[ok]]
    if len(li) == 0:
        return StereoPoints.empty()
    if config.ordering and len(li) > 1:
        _resolve_ordering(li, ri, rl[:, 0], rr[:, 0], dy, feasible, config.ordering_tie_px)
    order = np.argsort(li)
    li, ri = li[order], ri[order]

    return _triangulate_assigned(rig, left, right, li, ri, rl, rr, config)


def _triangulate_assigned(
    rig: StereoRig,
    left: Blobs,
    right: Blobs,
    li: np.ndarray,
    ri: np.ndarray,
    rl: np.ndarray,
    rr: np.ndarray,
    config: StereoConfig,
) -> StereoPoints:
    """Triangulate the assigned pairs (left blob li[m] with right blob ri[m]; rl, rr: all rectified centroids)
    in the rectified frame and keep those that reproject within max_reprojection_px."""
    uv_l, uv_r = left.centroids_px[li], right.centroids_px[ri]
    xl, yl = rl[li, 0], rl[li, 1]
    xr, yr = rr[ri, 0], rr[ri, 1]
    d = xl - xr
    dy = yl - yr
    P1, P2 = rig.P1, rig.P2  # noqa: N806
    z = -P2[0, 3] / (d - (P1[0, 2] - P2[0, 2]))
    p_rect = np.empty((len(li), 3))
    p_rect[:, 0] = (xl - P1[0, 2]) * z / P1[0, 0]
    p_rect[:, 1] = (0.5 * (yl + yr) - P1[1, 2]) * z / P1[1, 1]
    p_rect[:, 2] = z
    points = p_rect @ rig.R1  # R1 maps original -> rectified; its transpose maps back (row vectors: @ R1)
    e_l = rig.project(points, camera="left") - uv_l
    e_r = rig.project(points, camera="right") - uv_r
    reproj = np.sqrt(0.5 * (np.einsum("ij,ij->i", e_l, e_l) + np.einsum("ij,ij->i", e_r, e_r)))
    keep = reproj <= config.max_reprojection_px
    flagged = left.touching[li] | right.touching[ri]
    if not keep.all():
        points, reproj, uv_l, uv_r, li, ri = (
            points[keep],
            reproj[keep],
            uv_l[keep],
            uv_r[keep],
            li[keep],
            ri[keep],
        )
        d, dy, flagged = d[keep], dy[keep], flagged[keep]
    return StereoPoints.trusted(
        points_mm=points,
        reprojection_px=reproj,
        uv_left=uv_l,
        uv_right=uv_r,
        left_index=np.asarray(li, np.int64),
        right_index=np.asarray(ri, np.int64),
        disparity_px=d,
        epipolar_px=dy,
        flagged=flagged,
    )


def triangulate_pairs(rig: StereoRig, uv_left: np.ndarray, uv_right: np.ndarray) -> np.ndarray:
    """Triangulate known correspondences: (N, 2) + (N, 2) original pixels -> (N, 3) left-camera mm (DLT)."""
    rl = rig.rectify(uv_left, camera="left")
    rr = rig.rectify(uv_right, camera="right")
    if len(rl) == 0:
        return np.zeros((0, 3))
    X = cv2.triangulatePoints(rig.P1, rig.P2, rl.T, rr.T)
    p_rect = (X[:3] / X[3]).T
    return p_rect @ rig.R1


# ----------------------------------------------------------------------------------------------------------------
# window tracking: known markers are searched where they are expected, not in the whole frame


@dataclass(frozen=True)
class WindowConfig:
    """When and how `track_stereo` searches windows instead of whole frames.

    Attributes:
        enabled: False = every frame is a full-frame search (detect_blobs + match_and_triangulate).
        full_every: a full-frame search at least every this many frames (new and returning markers are found
            within this many frames).
        full_every_missing: ... or every this many frames while fewer points are tracked than expected (a
            caller that knows how many markers there should be passes `expected_points`).
        search_px: how far from its predicted position (last position plus velocity) a marker may be found, px,
            plus half its speed (px/frame).
        max_speed_px: a marker predicted to move more than this (px/frame) forces a full-frame search.
    """

    enabled: bool = True
    full_every: int = 10
    full_every_missing: int = 3
    search_px: float = 3.0
    max_speed_px: float = 40.0

    def __post_init__(self) -> None:
        if not isinstance(self.enabled, (bool, np.bool_)):
            raise ValueError(f"WindowConfig.enabled: expected true or false, got {self.enabled!r}")
        for name in ("full_every", "full_every_missing"):
            value = getattr(self, name)
            if isinstance(value, bool) or not isinstance(value, (int, np.integer)) or value < 1:
                raise ValueError(f"WindowConfig.{name}: expected an integer >= 1, got {value!r}")
        for name in ("search_px", "max_speed_px"):
            value = getattr(self, name)
            if (
                isinstance(value, bool)
                or not isinstance(value, (int, float))
                or not math.isfinite(value)
                or value <= 0
            ):
                raise ValueError(f"WindowConfig.{name}: expected a number > 0, got {value!r}")

    @classmethod
    def from_dict(cls, values: dict) -> WindowConfig:
        return config_from_dict(cls, values)


@dataclass(frozen=True)
class CameraTrack:
    """The tracked points as one camera sees them (arrays over the M points, in point order).

    Attributes:
        uv_px: (M, 2) centroids in the last frame, px.
        velocity_px: (M, 2) image velocities, px/frame.
        reach_px: (M,) how far their weighting discs and their neighbours' reach went, px (full-window size).
        weight_radius_px: (M,) their weighting-disc radii at the last full measurement, px.
        background: (M, 5) their local background at the last full measurement: level at (u, v), slope (gu, gv).
        quick: (M,) bool: may be accepted from a quick re-measurement (`tracking.blobs.check_windows`): not
            touching anything when last measured in full, and the quick measurement of that frame agreed with
            the full one.
        reference: (M, 4) the quick measurement on the frame of the last full one: light (weight sum), spread
            (px^2), |anisotropy| and coma; a later quick measurement is accepted when it matches these.
        measured: (M, 7) the last full measurement's area, circularity, fill, enclosing radius, inertia ratio,
            asymmetry and peak (reported for markers accepted from a quick re-measurement).
    """

    uv_px: np.ndarray
    velocity_px: np.ndarray
    reach_px: np.ndarray
    weight_radius_px: np.ndarray
    background: np.ndarray
    quick: np.ndarray
    reference: np.ndarray
    measured: np.ndarray

    def __len__(self) -> int:
        return len(self.uv_px)


@dataclass(frozen=True)
class StereoTrackState:
    """What `track_stereo` carries from one frame to the next (immutable; the caller passes it back).

    Attributes:
        left, right: the tracked points in each camera (CameraTrack, the same M points in the same order).
        noise_left, noise_right: the images' noise at the last full-frame search, gray levels.
        since_full: frames since the last full-frame search (0: this state comes from one).
        configs: the (BlobConfig, StereoConfig, WindowConfig) it was made with (a change forces a full search).
        hint_misses: (H, 3) hinted windows refined in vain: (u, v) in the left image and how many more window
            frames a hint there is not refined again (markers merged into one region, say, stay so for a while;
            the full-frame searches still look everywhere).
    """

    left: CameraTrack
    right: CameraTrack
    noise_left: float
    noise_right: float
    since_full: int
    configs: tuple = ()
    hint_misses: np.ndarray = field(default_factory=lambda: np.zeros((0, 3)))

    def __len__(self) -> int:
        return len(self.left.uv_px)

    @property
    def uv_left(self) -> np.ndarray:
        return self.left.uv_px

    @property
    def uv_right(self) -> np.ndarray:
        return self.right.uv_px


@dataclass(frozen=True)
class TrackedFrame:
    """One frame of `track_stereo`.

    Attributes:
        blobs_left, blobs_right: the blobs found (window frames: only the tracked markers' windows).
        points: the triangulated points.
        state: the state to pass with the next frame.
        full_frame: this frame was a full-frame search.
        reason: why it was ("" for a window frame): "start", "config", "schedule", "missing", "lost", ...
        detect_ms, match_ms: wall time of detection and of matching + triangulation.
        quick: markers (both images counted) accepted from the quick re-measurement this frame.
        deferred: a window frame whose due full-frame search was put off (`track_stereo(defer=True)`): why it was
            due ("schedule" or "missing"); run it with `finish_deferred` on the same images ("": none put off).
    """

    blobs_left: Blobs
    blobs_right: Blobs
    points: StereoPoints
    state: StereoTrackState
    full_frame: bool
    reason: str
    detect_ms: float
    match_ms: float
    quick: int = 0
    deferred: str = ""
    # what finish_deferred needs: the state this frame started from and its quick re-measurement
    _pending: tuple | None = field(default=None, repr=False, compare=False)


# A marker re-measured quickly (`check_windows`) is accepted when its light, spread, anisotropy and coma are this
# close to their values on the frame of its last full measurement; otherwise (a needle creeping in front of it, a
# neighbour moving close, a change of brightness or of shape) it is measured in full again. Measured on every
# appearance (`python -m app.bench.optics quick --seeds 3`, 234 intact markers moved by up to 1 mm and 54 cut by a
# bar 2-5 px wide per appearance): the intact ones change by at most 0.037 light, 0.038 spread, 0.039 anisotropy
# and 0.018 coma (soft-noisy; at most 0.023, 0.021, 0.026 and 0.016 on the others) and 0-4 % of them are measured
# in full; of the 648 cut markers 1 passes these limits (0.30 px off), where the full detector leaves 29 unflagged
# (up to 0.44 px off).
_QUICK_WEIGHT = 0.04
_QUICK_SPREAD = 0.05
_QUICK_ANISOTROPY = 0.02
_QUICK_COMA = 0.025
# A marker may be accepted quickly only if the quick measurement on the frame of its full measurement agrees with
# the full one this closely, px (isolated spots agree to ~0.001 px).
_QUICK_AGREE_PX = 0.02
# A hinted window refined in vain is not refined again for this many window frames.
_HINT_WAIT = 5.0


def _measured(blobs: Blobs, index: np.ndarray) -> np.ndarray:
    return np.column_stack(
        [
            blobs.area_px[index],
            blobs.circularity[index],
            blobs.fill[index],
            blobs.radius_px[index],
            blobs.inertia_ratio[index],
            blobs.asymmetry[index],
            blobs.peak[index],
        ]
    ).reshape(-1, 7)


def _references(
    images: tuple[np.ndarray, np.ndarray],
    uv: tuple[np.ndarray, np.ndarray],
    rw: tuple[np.ndarray, np.ndarray],
    background: tuple[np.ndarray, np.ndarray],
    touching: tuple[np.ndarray, np.ndarray],
    config: BlobConfig,
    noise: tuple[float, float],
) -> tuple[tuple[np.ndarray, np.ndarray], tuple[np.ndarray, np.ndarray]]:
    """Quick measurements of just-measured markers at their centroids, both images in one batch: per image the
    (n, 4) references (light, spread, |anisotropy|, coma) and (n,) whether they may be accepted quickly later."""
    n0, n1 = len(uv[0]), len(uv[1])
    if n0 + n1 == 0:
        return (np.zeros((0, 4)), np.zeros((0, 4))), (np.zeros(0, bool), np.zeros(0, bool))
    q = check_windows(
        images,
        np.repeat(np.array([0, 1]), (n0, n1)),
        np.vstack([uv[0], uv[1]]),
        np.concatenate([rw[0], rw[1]]),
        np.vstack([background[0], background[1]]),
        config,
        noise_sigmas=noise,
    )
    ref = np.column_stack([q.weight_sum, q.spread_px2, np.hypot(*q.anisotropy.T), q.coma])
    agree = np.hypot(*(q.centroids_px - np.vstack([uv[0], uv[1]])).T) <= _QUICK_AGREE_PX
    ok = q.whole & agree & ~np.concatenate([touching[0], touching[1]]) & (q.weight_sum > 0)
    return (ref[:n0], ref[n0:]), (ok[:n0], ok[n0:])


def _camera_tracks(
    images: tuple[np.ndarray, np.ndarray],
    blobs: tuple[Blobs, Blobs],
    index: tuple[np.ndarray, np.ndarray],
    velocity: tuple[np.ndarray, np.ndarray],
    config: BlobConfig,
    noise: tuple[float, float],
) -> tuple[CameraTrack, CameraTrack]:
    """CameraTracks of blobs[k][index[k]] as just measured in full (with their quick references)."""
    uv, rws, bgs, touch, reach = [], [], [], [], []
    for b, ix in zip(blobs, index, strict=True):
        rw = b.weight_radius_px[ix]
        r_half = np.sqrt(np.maximum(b.area_px[ix], 1.0) / math.pi)
        rw = np.where(np.isfinite(rw), rw, r_half + 2.0)
        reach.append(np.maximum(2.0 * rw - r_half, rw))
        uv.append(b.centroids_px[ix])
        rws.append(rw)
        bgs.append(
            np.column_stack([b.background[ix], b.centroids_px[ix], b.background_slope[ix]]).reshape(-1, 5)
        )
        touch.append(b.touching[ix] | ~np.isfinite(b.weight_sum[ix]))
    refs, quick = _references(
        images, (uv[0], uv[1]), (rws[0], rws[1]), (bgs[0], bgs[1]), (touch[0], touch[1]), config, noise
    )
    return tuple(  # type: ignore[return-value]
        CameraTrack(
            uv_px=uv[k],
            velocity_px=velocity[k],
            reach_px=reach[k],
            weight_radius_px=rws[k],
            background=bgs[k],
            quick=quick[k],
            reference=refs[k],
            measured=_measured(blobs[k], index[k]),
        )
        for k in (0, 1)
    )


def _state_from(
    images: tuple[np.ndarray, np.ndarray],
    points: StereoPoints,
    left: Blobs,
    right: Blobs,
    previous: StereoTrackState | None,
    configs: tuple,
    noise: tuple[float, float],
    src: list[np.ndarray] | None = None,
) -> StereoTrackState:
    """The state after a full-frame search. src: per image, the tracked point (row of `previous`) each blob was
    carried over from, -1 for one measured in full this frame; a carried blob keeps its row's references."""
    uv = (points.uv_left, points.uv_right)
    index = (points.left_index, points.right_index)
    vel = [np.zeros_like(uv[0]), np.zeros_like(uv[1])]
    if previous is not None and len(previous) and len(uv[0]):
        # Keep the velocity of a point that was tracked before (nearest prediction within a few px).
        pred = previous.left.uv_px + previous.left.velocity_px
        d = np.linalg.norm(uv[0][:, None] - pred[None], axis=2)
        j = d.argmin(axis=1)
        near = d[np.arange(len(uv[0])), j] < 6.0
        vel[0][near] = uv[0][near] - previous.left.uv_px[j[near]]
        vel[1][near] = uv[1][near] - previous.right.uv_px[j[near]]
    if src is None or previous is None:
        src = [np.full(len(left), -1, np.int64), np.full(len(right), -1, np.int64)]
    rows = [src[k][index[k]] for k in (0, 1)]  # per point: its tracked row in each image, -1 if new
    fresh = [np.flatnonzero(rows[k] < 0) for k in (0, 1)]
    tracks = list(
        _camera_tracks(
            images,
            (left, right),
            (index[0][fresh[0]], index[1][fresh[1]]),
            (vel[0][fresh[0]], vel[1][fresh[1]]),
            configs[0],
            noise,
        )
    )
    if previous is not None:
        cams = (previous.left, previous.right)
        for k in (0, 1):
            old = np.flatnonzero(rows[k] >= 0)
            if len(old) == 0:
                continue
            r = rows[k][old]
            c, t = cams[k], tracks[k]
            n = len(uv[k])

            def place(new_rows, old_values, dtype=None, _old=old, _n=n, _fresh=fresh[k]):
                out = np.zeros((_n,) + old_values.shape[1:], dtype or old_values.dtype)
                out[_old] = old_values
                out[_fresh] = new_rows
                return out

            tracks[k] = CameraTrack(
                uv_px=uv[k],
                velocity_px=place(t.velocity_px, uv[k][old] - c.uv_px[r]),
                reach_px=place(t.reach_px, c.reach_px[r]),
                weight_radius_px=place(t.weight_radius_px, c.weight_radius_px[r]),
                background=place(t.background, c.background[r]),
                quick=place(t.quick, c.quick[r]),
                reference=place(t.reference, c.reference[r]),
                measured=place(t.measured, c.measured[r]),
            )
    return StereoTrackState(
        left=tracks[0],
        right=tracks[1],
        noise_left=float(noise[0]),
        noise_right=float(noise[1]),
        since_full=0,
        configs=configs,
    )


def track_stereo(
    rig: StereoRig,
    left: np.ndarray,
    right: np.ndarray,
    state: StereoTrackState | None,
    *,
    blobs: BlobConfig | None = None,
    stereo: StereoConfig = StereoConfig(),
    windows: WindowConfig = WindowConfig(),
    expected_points: int | None = None,
    hints_mm: np.ndarray | None = None,
    defer: bool = False,
) -> TrackedFrame:
    """Blobs and 3-D points of one stereo pair, searching only windows around the known markers where possible.

    A window frame predicts each tracked point (last centroid plus velocity, in both images) and re-measures it
    quickly there (`check_windows`: the weighted centroid over its last weighting disc, accepted when its light,
    size and shape match its last full measurement); the others, and markers expected where hints put them, are
    refined in full in windows (`detect_in_windows`: the same tests as the full detector). The pairs it already
    knows are triangulated (epipolar, disparity, area and reprojection gates). Any point not found, rejected, found
    twice, too fast or failing a gate makes it a full-frame frame (`detect_blobs` + `match_and_triangulate`)
    instead, as do the schedule (`windows.full_every`, or `full_every_missing` while fewer than `expected_points`
    are tracked), a new config and the first frame.

    Args:
        rig: the stereo rig.
        left, right: (H, W) uint8 images.
        state: the previous frame's `TrackedFrame.state`, or None.
        blobs, stereo, windows: detector (None: BlobConfig()), matcher and tracking settings.
        expected_points: how many points the caller expects (None: unknown); while fewer are tracked and no
            hints are given, full-frame searches come every `windows.full_every_missing` frames.
        hints_mm: (H, 3) where markers not tracked now are expected (left-camera frame, mm; e.g. missing breast
            markers mapped by the last registration): window frames also search windows at their projections
            and add those found in both images; a hint not found does not force a full-frame search.
        defer: a full-frame search due only by the schedule ("schedule", "missing") on its first due frame is put
            off when the window frame succeeds: the window frame is returned (`deferred` says why the search was
            due) and `finish_deferred` runs the search on the same images later (e.g. once the frame's results
            are out), giving the state the search would have given. New and returning markers then join one
            frame later. A search not finished is due again on the next frame, and then not put off.
    Returns:
        TrackedFrame.
    """
    blobs = BlobConfig() if blobs is None else blobs
    configs = (blobs, stereo, windows)
    reason = ""
    may_defer = False
    if state is None:
        reason = "start"
    elif not _same_configs(state.configs, configs):
        reason = "config"
    elif not windows.enabled:
        reason = "disabled"
    elif len(state) == 0:
        reason = "nothing tracked"
    else:
        missing = expected_points is not None and len(state) < expected_points and hints_mm is None
        every = windows.full_every_missing if missing else windows.full_every
        if state.since_full + 1 >= every:
            reason = "missing" if missing else "schedule"
            may_defer = defer and state.since_full + 1 == every
        elif (
            max(
                float(np.abs(state.left.velocity_px).max(initial=0.0)),
                float(np.abs(state.right.velocity_px).max(initial=0.0)),
            )
            > windows.max_speed_px
        ):
            reason = "fast"
    t0 = time.perf_counter()
    images = (left, right)
    quick = None
    if not reason or reason in ("schedule", "missing"):
        quick = _quick(images, state, blobs, windows)
    if not reason or may_defer:
        frame = _window_frame(rig, left, right, state, blobs, stereo, windows, configs, hints_mm, t0, quick)
        if frame is not None:
            if may_defer:
                return replace(frame, deferred=reason, _pending=(state, quick, configs))
            return frame
    reason = reason or "lost"
    return _full_frame(rig, images, state, quick, blobs, stereo, configs, reason, t0)


def finish_deferred(rig: StereoRig, left: np.ndarray, right: np.ndarray, frame: TrackedFrame) -> TrackedFrame:
    """The full-frame search `track_stereo(defer=True)` put off on this frame (`frame.deferred`), run on the
    frame's own images: the TrackedFrame the search would have returned then; its `state` is the one to pass with
    the next frame. A frame with nothing put off is returned as it is."""
    if frame._pending is None:
        return frame
    state, quick, configs = frame._pending
    blobs, stereo, _ = configs
    t0 = time.perf_counter()
    return _full_frame(rig, (left, right), state, quick, blobs, stereo, configs, frame.deferred, t0)


def _same_configs(a: tuple, b: tuple) -> bool:
    """a == b; the common case (the same config objects every frame) without comparing them field by field."""
    return (len(a) == len(b) and all(x is y for x, y in zip(a, b, strict=True))) or a == b


def _full_frame(
    rig: StereoRig,
    images: tuple[np.ndarray, np.ndarray],
    state: StereoTrackState | None,
    quick: _Quick | None,
    blobs: BlobConfig,
    stereo: StereoConfig,
    configs: tuple,
    reason: str,
    t0: float,
) -> TrackedFrame:
    """The full-frame search of `track_stereo`: every candidate region of both images refined, matched and
    triangulated. Tracked points re-measured quickly this frame (`quick`) are not measured again: the candidates
    they explain are skipped (`detect_frames(known=...)`), they join the matching with their quick centroids and
    keep their references; everything else (new and returning markers, the lost ones, nuisances) is refined in
    full."""
    carried: list[np.ndarray] = [np.zeros(0, np.int64), np.zeros(0, np.int64)]
    known = None
    if quick is not None and state is not None and quick.accept.any():
        cams = (state.left, state.right)
        for k in (0, 1):
            rows = np.flatnonzero(quick.accept[k])
            uv = quick.check.centroids_px[rows + k * len(state)]
            if len(rows) > 1:  # two windows that converged onto one spot carry neither
                d = np.linalg.norm(uv[:, None] - uv[None], axis=2)
                np.fill_diagonal(d, np.inf)
                clear = d.min(axis=1) > 1.0
                rows, uv = rows[clear], uv[clear]
            carried[k] = rows
        known = tuple(
            np.column_stack(
                [quick.check.centroids_px[carried[k] + k * len(state)], cams[k].weight_radius_px[carried[k]]]
            )
            for k in (0, 1)
        )
    found = detect_frames(images, blobs, known=known)
    noise = (found[0].noise_sigma, found[1].noise_sigma)
    if known is not None:
        cams = (state.left, state.right)
        merged, src = [], []
        for k in (0, 1):
            new = found[k]
            if len(new) and len(
                carried[k]
            ):  # a region already measured, reached again from a candidate nearby
                d = np.linalg.norm(new.centroids_px[:, None] - known[k][None, :, :2], axis=2).min(axis=1)
                new = _take(new, np.flatnonzero(d > 1.0))
            old = _quick_blobs(quick, cams, k, carried[k], noise[k])
            merged.append(_concat(old, new))
            src.append(np.concatenate([carried[k], np.full(len(new), -1, np.int64)]))
        bl, br = merged
    else:
        bl, br = found
        src = [np.full(len(bl), -1, np.int64), np.full(len(br), -1, np.int64)]
    t1 = time.perf_counter()
    points = match_and_triangulate(rig, bl, br, stereo)
    new_state = _state_from(images, points, bl, br, state, configs, noise, src)
    t2 = time.perf_counter()
    return TrackedFrame(
        bl,
        br,
        points,
        new_state,
        True,
        reason,
        (t1 - t0) * 1e3,
        (t2 - t1) * 1e3,
        quick=sum(len(c) for c in carried),
    )


def _take(b: Blobs, rows: np.ndarray) -> Blobs:
    """Blobs rows of b (its rejected regions kept)."""
    return Blobs.trusted(
        **{f: getattr(b, f)[rows] if f != "noise_sigma" else b.noise_sigma for f in BLOB_FIELDS},
        rejected=b.rejected,
    )


def _concat(a: Blobs, b: Blobs) -> Blobs:
    """a's blobs then b's (b's rejected regions and noise)."""
    return Blobs.trusted(
        **{
            f: np.concatenate([getattr(a, f), getattr(b, f)]) if f != "noise_sigma" else b.noise_sigma
            for f in BLOB_FIELDS
        },
        rejected=b.rejected,
    )


# Columns of a window frame's per-marker table (see _window_frame).
_C_U, _C_V, _C_AREA, _C_CIRC, _C_FILL, _C_RAD, _C_INERTIA, _C_ASYM, _C_PEAK, _C_BG, _C_RW, _C_WS = range(12)


@dataclass(frozen=True)
class _Quick:
    """The quick re-measurement of every tracked point in both images (`_quick`)."""

    check: WindowCheck  # 2M windows: the left image's M, then the right's
    accept: np.ndarray  # (2, M) bool: matches its last full measurement
    pred: list  # per image (M, 2) predictions
    search: list  # per image (M,) search radii, px


def _quick(
    images: tuple[np.ndarray, np.ndarray], state: StereoTrackState, blobs: BlobConfig, windows: WindowConfig
) -> _Quick:
    """Re-measure every tracked point quickly at its prediction (both images in one batch) and accept those whose
    light, spread, anisotropy and coma match their last full measurement."""
    m = len(state)
    cams = (state.left, state.right)
    pred = [c.uv_px + c.velocity_px for c in cams]
    search = [windows.search_px + 0.5 * np.hypot(*c.velocity_px.T) for c in cams]
    q = check_windows(
        images,
        np.repeat(np.array([0, 1]), m),
        np.vstack(pred),
        np.concatenate([cams[0].weight_radius_px, cams[1].weight_radius_px]),
        np.vstack([cams[0].background, cams[1].background]),
        blobs,
        noise_sigmas=(state.noise_left, state.noise_right),
    )
    ref = np.vstack([cams[0].reference, cams[1].reference])
    with np.errstate(divide="ignore", invalid="ignore"):
        accept = (
            q.whole
            & np.concatenate([cams[0].quick, cams[1].quick])
            & (np.abs(q.weight_sum / ref[:, 0] - 1.0) <= _QUICK_WEIGHT)
            & (np.abs(q.spread_px2 / ref[:, 1] - 1.0) <= _QUICK_SPREAD)
            & (np.abs(np.hypot(*q.anisotropy.T) - ref[:, 2]) <= _QUICK_ANISOTROPY)
            & (np.abs(q.coma - ref[:, 3]) <= _QUICK_COMA)
            & (q.peak - q.background >= blobs.min_peak_contrast)
        )
    return _Quick(q, accept.reshape(2, m), pred, search)


def _quick_blobs(
    quick: _Quick, cams: tuple[CameraTrack, CameraTrack], k: int, rows: np.ndarray | None, noise: float
) -> Blobs:
    """Blobs of tracked points `rows` (None: all) of image k as re-measured quickly (shape fields from their last
    full measurement)."""
    m = len(cams[0])
    q, c = quick.check, cams[k]
    if rows is None:  # all of them: views, no copies
        sel: slice | np.ndarray = slice(k * m, (k + 1) * m)
        rows = slice(None)  # type: ignore[assignment]
        n = m
    else:
        sel = rows + k * m
        n = len(rows)
    meas = c.measured[rows]
    return Blobs.trusted(
        centroids_px=q.centroids_px[sel],
        area_px=meas[:, 0],
        circularity=meas[:, 1],
        fill=meas[:, 2],
        radius_px=meas[:, 3],
        touching=np.zeros(n, bool),
        peak=q.peak[sel],
        background=q.background[sel],
        inertia_ratio=meas[:, 4],
        weight_radius_px=c.weight_radius_px[rows],
        asymmetry=meas[:, 5],
        weight_sum=q.weight_sum[sel],
        background_slope=c.background[rows, 3:5],
        noise_sigma=noise,
    )


def _median(x: np.ndarray) -> float:
    """float(np.median(x)) of a 1-D array, the same float, from one sort when x is finite (np.median costs ~10 us
    a call on a few values; NaN keeps its rules)."""
    if not np.isfinite(x).all() or len(x) == 0:
        return float(np.median(x))
    s = np.sort(x)
    h = len(s) // 2
    return float(s[h] if len(s) % 2 else (s[h - 1] + s[h]) / 2.0)


def _window_frame(
    rig: StereoRig,
    left: np.ndarray,
    right: np.ndarray,
    state: StereoTrackState,
    blobs: BlobConfig,
    stereo: StereoConfig,
    windows: WindowConfig,
    configs: tuple,
    hints_mm: np.ndarray | None,
    t0: float,
    quick: _Quick,
) -> TrackedFrame | None:
    """The window frame of `track_stereo`, or None when a tracked point is lost (a full-frame search follows).

    The tracked points were re-measured quickly (`quick`); those that do not match their last full measurement,
    and the hinted markers, are measured in full (`detect_in_windows`, one batch), and get new quick
    references."""
    m = len(state)
    cams = (state.left, state.right)
    images = (left, right)
    noise = (state.noise_left, state.noise_right)
    q, accept, pred, search = quick.check, quick.accept, quick.pred, quick.search

    # Hinted markers: windows at their projections, clear of the tracked ones, inside both images.
    n_hint = 0
    hint_uv = [np.zeros((0, 2)), np.zeros((0, 2))]
    typical = 0.0
    if hints_mm is not None and len(hints_mm):
        typical = _median(np.concatenate([cams[0].reach_px, cams[1].reach_px]))
        hp = [
            rig.project(np.asarray(hints_mm, dtype=np.float64).reshape(-1, 3), camera=c)
            for c in ("left", "right")
        ]
        w, h = (float(v) for v in rig.calib.image_size)
        inside = np.all((hp[0] >= 0) & (hp[0] < (w, h)) & (hp[1] >= 0) & (hp[1] < (w, h)), axis=1)
        for k in (0, 1):
            inside &= np.linalg.norm(hp[k][:, None] - pred[k][None], axis=2).min(axis=1) > typical
        misses = state.hint_misses
        if len(misses):  # a hint where one was refined in vain a few frames ago waits
            d = np.linalg.norm(hp[0][:, None] - misses[None, :, :2], axis=2)
            inside &= ~np.any(d <= 3.0, axis=1)
        if inside.any():
            # only where something bright rises above the tracked markers' background within the hint's search
            # radius (a hidden marker's empty window needs no refinement)
            k_in = int(inside.sum())
            lit = window_contrast(
                images,
                np.repeat(np.array([0, 1]), k_in),
                np.vstack([hp[0][inside], hp[1][inside]]),
                2 * int(math.ceil(2.0 * windows.search_px)) + 1,
                np.repeat(
                    [_median(cams[0].background[:, 0]), _median(cams[1].background[:, 0])],
                    k_in,
                ),
            ).reshape(2, -1)
            keep = np.flatnonzero(inside)[(lit >= blobs.min_peak_contrast).all(axis=0)]
            n_hint = len(keep)
            hint_uv = [hp[0][keep], hp[1][keep]]

    fresh: list[tuple[Blobs, np.ndarray]] = []
    if n_hint == 0 and accept.all():
        # Every tracked point accepted from its quick re-measurement (the common case): no table.
        t1 = time.perf_counter()
        win = np.arange(m)
        bl, br = (_quick_blobs(quick, cams, k, None, noise[k]) for k in (0, 1))
    else:
        bl, br, win, fresh = _measure_rest(
            images, rig, q, accept, cams, pred, search, hint_uv, typical, blobs, windows, noise
        )
        t1 = time.perf_counter()
        if win is None:
            return None
    if not (_distinct(bl.centroids_px) and _distinct(br.centroids_px)):
        return None
    rl = rig.rectify(bl.centroids_px, camera="left")
    rr = rig.rectify(br.centroids_px, camera="right")
    dy = rl[:, 1] - rr[:, 1]
    disp = rl[:, 0] - rr[:, 0]
    with np.errstate(divide="ignore", invalid="ignore"):
        ratio = np.abs(np.log(bl.area_px / br.area_px))
    gates = (
        (np.abs(dy) <= stereo.max_epipolar_px)
        & (disp >= stereo.min_disparity_px)
        & (disp <= stereo.max_disparity_px)
        & ~(ratio > math.log(stereo.max_area_ratio))
    )
    if not np.all(gates[win < m]):
        return None
    idx = np.flatnonzero(gates)
    points = _triangulate_assigned(rig, bl, br, idx, idx, rl, rr, stereo)
    kept = win[points.left_index]  # window of each point
    if len(kept) < m or not (kept[:m] == np.arange(m)).all():
        return None
    misses = state.hint_misses
    misses = misses[misses[:, 2] > 1] - [0.0, 0.0, 1.0] if len(misses) else misses
    lost_hints = np.setdiff1d(m + np.arange(len(hint_uv[0])), kept) - m if len(hint_uv[0]) else ()
    if len(lost_hints):
        misses = np.vstack(
            [misses, np.column_stack([hint_uv[0][lost_hints], np.full(len(lost_hints), _HINT_WAIT)])]
        )
    # New state: tracked points keep their references from the last full measurement unless measured in full
    # now; hinted newcomers start at rest, with references from this frame.
    if not fresh and len(kept) == m:  # every point accepted quickly: the references stay
        tracks = []
        for c, b, bidx in ((cams[0], bl, points.left_index), (cams[1], br, points.right_index)):
            uv = b.centroids_px[bidx]
            tracks.append(replace(c, uv_px=uv, velocity_px=uv - c.uv_px))
    else:
        tracks = _window_tracks(images, cams, bl, br, points, kept, fresh, blobs, noise)
    new = StereoTrackState(
        left=tracks[0],
        right=tracks[1],
        noise_left=state.noise_left,
        noise_right=state.noise_right,
        since_full=state.since_full + 1,
        configs=configs,
        hint_misses=misses,
    )
    t2 = time.perf_counter()
    return TrackedFrame(
        bl, br, points, new, False, "", (t1 - t0) * 1e3, (t2 - t1) * 1e3, quick=int(accept.sum())
    )


def _window_tracks(
    images: tuple[np.ndarray, np.ndarray],
    cams: tuple[CameraTrack, CameraTrack],
    bl: Blobs,
    br: Blobs,
    points: StereoPoints,
    kept: np.ndarray,
    fresh: list,
    blobs: BlobConfig,
    noise: tuple[float, float],
) -> list[CameraTrack]:
    """The CameraTracks after a window frame in which some points were measured in full (new references) or
    hinted markers joined (at rest, references from this frame)."""
    m = len(cams[0])
    tracks = []
    # points measured in full this frame
    redo = [np.flatnonzero(np.isin(kept, fresh[k][1])) if fresh else np.zeros(0, np.int64) for k in (0, 1)]
    for k, b in ((0, bl), (1, br)):
        c = cams[k]
        bidx = points.left_index if k == 0 else points.right_index
        uv = b.centroids_px[bidx]
        prev = np.vstack([c.uv_px, uv[m:]])
        extra = len(kept) - m
        tracks.append(
            CameraTrack(
                uv_px=uv,
                velocity_px=uv - prev,
                reach_px=np.concatenate([c.reach_px, np.zeros(extra)]),
                weight_radius_px=np.concatenate([c.weight_radius_px, np.zeros(extra)]),
                background=np.vstack([c.background, np.zeros((extra, 5))]),
                quick=np.concatenate([c.quick, np.zeros(extra, bool)]),
                reference=np.vstack([c.reference, np.zeros((extra, 4))]),
                measured=np.vstack([c.measured, np.zeros((extra, 7))]),
            )
        )
    if len(redo[0]) or len(redo[1]):
        sub = _camera_tracks(
            images,
            (bl, br),
            (points.left_index[redo[0]], points.right_index[redo[1]]),
            (np.zeros((len(redo[0]), 2)), np.zeros((len(redo[1]), 2))),
            blobs,
            noise,
        )
        for k in (0, 1):
            r = redo[k]
            if len(r):
                t, s = tracks[k], sub[k]
                tracks[k] = replace(
                    t,
                    reach_px=_put(t.reach_px, r, s.reach_px),
                    weight_radius_px=_put(t.weight_radius_px, r, s.weight_radius_px),
                    background=_put(t.background, r, s.background),
                    quick=_put(t.quick, r, s.quick),
                    reference=_put(t.reference, r, s.reference),
                    measured=_put(t.measured, r, s.measured),
                )
    return tracks


def _measure_rest(
    images: tuple[np.ndarray, np.ndarray],
    rig: StereoRig,
    q,
    accept: np.ndarray,
    cams: tuple[CameraTrack, CameraTrack],
    pred: list[np.ndarray],
    search: list[np.ndarray],
    hint_uv: list[np.ndarray],
    typical: float,
    blobs: BlobConfig,
    windows: WindowConfig,
    noise: tuple[float, float],
):
    """The window frame's full measurements: the tracked points not accepted quickly and the hinted markers, in
    one batch (`detect_in_windows`). Returns (left Blobs, right Blobs, (n',) window of each blob, per image the
    (Blobs, windows) measured in full), or (.., None, ..) when a tracked point is lost."""
    m = len(cams[0])
    n_hint = len(hint_uv[0])
    n = m + n_hint
    # The table of this frame's measurements: (2 images, n markers, columns).
    table = np.full((2, n, 12), np.nan)
    slope = np.zeros((2, n, 2))
    touching = np.zeros((2, n), bool)
    have = np.zeros((2, n), bool)
    qc = q.centroids_px.reshape(2, m, 2)
    for k in (0, 1):
        a = np.flatnonzero(accept[k])
        sl = slice(k * m, (k + 1) * m)
        table[k, a, _C_U : _C_V + 1] = qc[k, a]
        table[k, a, _C_AREA : _C_PEAK + 1] = cams[k].measured[a]
        table[k, a, _C_PEAK] = q.peak[sl][a]
        table[k, a, _C_BG] = q.background[sl][a]
        table[k, a, _C_RW] = cams[k].weight_radius_px[a]
        table[k, a, _C_WS] = q.weight_sum[sl][a]
        slope[k, a] = cams[k].background[a, 3:5]
        have[k, a] = True

    # Per image, every marker's window: its prediction (tracked) or projection (hinted), and search radius.
    at = [np.vstack([pred[k], hint_uv[k]]) for k in (0, 1)]
    radius = [np.concatenate([search[k], np.full(n_hint, 2.0 * windows.search_px)]) for k in (0, 1)]
    todo = [np.concatenate([np.flatnonzero(~accept[k]), m + np.arange(n_hint)]) for k in (0, 1)]
    centre = [at[k][todo[k]] for k in (0, 1)]
    reach = [np.concatenate([cams[k].reach_px, np.full(n_hint, typical)])[todo[k]] for k in (0, 1)]
    srch = [radius[k][todo[k]] for k in (0, 1)]
    typical_slope = [np.median(cams[k].background[:, 3:5], axis=0) for k in (0, 1)]
    slp = [
        np.vstack([cams[k].background[:, 3:5], np.tile(typical_slope[k], (n_hint, 1))])[todo[k]]
        for k in (0, 1)
    ]
    (b0, i0), (b1, i1) = detect_in_windows(
        images,
        np.repeat(np.array([0, 1]), (len(todo[0]), len(todo[1]))),
        np.vstack(centre),
        np.concatenate(reach),
        blobs,
        search_px=np.concatenate(srch),
        noise_sigmas=noise,
        slopes=np.vstack(slp),
    )
    fresh = [(b0, todo[0][i0]), (b1, todo[1][i1 - len(todo[0])])]
    for k, (b, win) in enumerate(fresh):
        have[k, win] = True
        touching[k, win] = b.touching
        table[k, win, _C_U] = b.centroids_px[:, 0]
        table[k, win, _C_V] = b.centroids_px[:, 1]
        table[k, win, _C_AREA : _C_PEAK + 1] = _measured(b, np.arange(len(b)))
        table[k, win, _C_BG] = b.background
        table[k, win, _C_RW] = b.weight_radius_px
        table[k, win, _C_WS] = b.weight_sum
        slope[k, win] = b.background_slope
    if not have[:, :m].all():
        return Blobs.empty(), Blobs.empty(), None, fresh
    # each region near its prediction (tracked points must be; hinted ones are dropped otherwise)
    near = have.copy()
    for k in (0, 1):
        near[k] &= np.hypot(*(table[k, :, _C_U : _C_V + 1] - at[k]).T) <= radius[k] + 2.0
    if not near[:, :m].all():
        return Blobs.empty(), Blobs.empty(), None, fresh
    win = np.flatnonzero(near[0] & near[1])
    bl, br = (
        Blobs.trusted(
            centroids_px=table[k, win, _C_U : _C_V + 1],
            area_px=table[k, win, _C_AREA],
            circularity=table[k, win, _C_CIRC],
            fill=table[k, win, _C_FILL],
            radius_px=table[k, win, _C_RAD],
            touching=touching[k, win],
            peak=table[k, win, _C_PEAK],
            background=table[k, win, _C_BG],
            inertia_ratio=table[k, win, _C_INERTIA],
            weight_radius_px=table[k, win, _C_RW],
            asymmetry=table[k, win, _C_ASYM],
            weight_sum=table[k, win, _C_WS],
            background_slope=slope[k, win],
            noise_sigma=noise[k],
        )
        for k in (0, 1)
    )
    return bl, br, win, fresh


def _put(a: np.ndarray, rows: np.ndarray, values: np.ndarray) -> np.ndarray:
    out = a.copy()
    out[rows] = values
    return out


def _distinct(uv: np.ndarray, min_px: float = 1.0) -> bool:
    """No two of the points (N, 2) closer than min_px."""
    if len(uv) < 2:
        return True
    du = uv[:, 0:1] - uv[:, 0]
    dv = uv[:, 1:2] - uv[:, 1]
    d2 = du * du + dv * dv
    d2.flat[:: len(uv) + 1] = np.inf
    return bool(d2.min() > min_px * min_px)
