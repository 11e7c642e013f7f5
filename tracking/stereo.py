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
"""

from __future__ import annotations

import math
import time
from dataclasses import dataclass, fields, replace

import cv2
import numpy as np
from scipy.optimize import linear_sum_assignment

from tracking.blobs import BlobConfig, Blobs, check_windows, detect_blobs, detect_in_windows
from tracking.calibration import StereoCalibration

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
        known = {f.name for f in fields(cls)}
        unknown = sorted(set(values) - known)
        if unknown:
            raise ValueError(f"StereoConfig: unknown key(s) {unknown}; expected some of {sorted(known)}")
        return cls(**values)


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
    uv_l, uv_r = left.centroids_px, right.centroids_px
    d = rl[li, 0] - rr[ri, 0]
    dy = rl[li, 1] - rr[ri, 1]
    z = -rig.P2[0, 3] / (d - (rig.P1[0, 2] - rig.P2[0, 2]))
    f, cx, cy = rig.P1[0, 0], rig.P1[0, 2], rig.P1[1, 2]
    y_mean = 0.5 * (rl[li, 1] + rr[ri, 1])
    p_rect = np.stack([(rl[li, 0] - cx) * z / f, (y_mean - cy) * z / rig.P1[1, 1], z], axis=1)
    points = p_rect @ rig.R1  # R1 maps original -> rectified; its transpose maps back (row vectors: @ R1)
    e_l = np.linalg.norm(rig.project(points, camera="left") - uv_l[li], axis=1)
    e_r = np.linalg.norm(rig.project(points, camera="right") - uv_r[ri], axis=1)
    reproj = np.sqrt(0.5 * (e_l**2 + e_r**2))
    keep = reproj <= config.max_reprojection_px
    return StereoPoints(
        points_mm=points[keep],
        reprojection_px=reproj[keep],
        uv_left=uv_l[li[keep]],
        uv_right=uv_r[ri[keep]],
        left_index=li[keep],
        right_index=ri[keep],
        disparity_px=d[keep],
        epipolar_px=dy[keep],
        flagged=(left.touching[li] | right.touching[ri])[keep],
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
        known = {f.name for f in fields(cls)}
        unknown = sorted(set(values) - known)
        if unknown:
            raise ValueError(f"WindowConfig: unknown key(s) {unknown}; expected some of {sorted(known)}")
        return cls(**values)


@dataclass(frozen=True)
class CameraTrack:
    """The tracked points as one camera sees them (arrays over the M points, in point order).

    Attributes:
        uv_px: (M, 2) centroids in the last frame, px.
        velocity_px: (M, 2) image velocities, px/frame.
        reach_px: (M,) how far their weighting discs and their neighbours' reach went, px (window size).
        weight_radius_px: (M,) their weighting-disc radii at the last full measurement, px.
        ref_weight: (M,) their light (sum of centroid weights) at the last full measurement.
        ref_area_px: (M,) their region's area at the last full measurement, px^2.
        background: (M, 5) their local background at the last full measurement: level at (u, v), slope (gu, gv).
        quick: (M,) bool: may be accepted from a quick re-measurement (not touching anything when last measured
            in full).
    """

    uv_px: np.ndarray
    velocity_px: np.ndarray
    reach_px: np.ndarray
    weight_radius_px: np.ndarray
    ref_weight: np.ndarray
    ref_area_px: np.ndarray
    background: np.ndarray
    quick: np.ndarray


@dataclass(frozen=True)
class StereoTrackState:
    """What `track_stereo` carries from one frame to the next (immutable; the caller passes it back).

    Attributes:
        left, right: the tracked points in each camera (CameraTrack, the same M points in the same order).
        noise_left, noise_right: the images' noise at the last full-frame search, gray levels.
        since_full: frames since the last full-frame search (0: this state comes from one).
        configs: the (BlobConfig, StereoConfig, WindowConfig) it was made with (a change forces a full search).
    """

    left: CameraTrack
    right: CameraTrack
    noise_left: float
    noise_right: float
    since_full: int
    configs: tuple = ()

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
    """

    blobs_left: Blobs
    blobs_right: Blobs
    points: StereoPoints
    state: StereoTrackState
    full_frame: bool
    reason: str
    detect_ms: float
    match_ms: float


def _camera_track(blobs: Blobs, index: np.ndarray, velocity: np.ndarray) -> CameraTrack:
    """A CameraTrack of blobs[index] as just measured in full."""
    rw = blobs.weight_radius_px[index]
    r_half = np.sqrt(np.maximum(blobs.area_px[index], 1.0) / math.pi)
    reach = 2.0 * rw - r_half
    return CameraTrack(
        uv_px=blobs.centroids_px[index],
        velocity_px=velocity,
        reach_px=np.where(np.isfinite(reach), reach, 8.0),
        weight_radius_px=np.where(np.isfinite(rw), rw, r_half + 2.0),
        ref_weight=blobs.weight_sum[index],
        ref_area_px=blobs.area_px[index],
        background=np.column_stack(
            [blobs.background[index], blobs.centroids_px[index], blobs.background_slope[index]]
        ).reshape(-1, 5),
        quick=~blobs.touching[index] & np.isfinite(blobs.weight_sum[index]),
    )


def _state_from(
    points: StereoPoints,
    left: Blobs,
    right: Blobs,
    previous: StereoTrackState | None,
    configs: tuple,
    noise: tuple[float, float],
) -> StereoTrackState:
    """The state after a full-frame search."""
    uv_l, uv_r = points.uv_left, points.uv_right
    vel_l = np.zeros_like(uv_l)
    vel_r = np.zeros_like(uv_r)
    if previous is not None and len(previous) and len(uv_l):
        # Keep the velocity of a point that was tracked before (nearest prediction within a few px).
        pred = previous.left.uv_px + previous.left.velocity_px
        d = np.linalg.norm(uv_l[:, None] - pred[None], axis=2)
        j = d.argmin(axis=1)
        near = d[np.arange(len(uv_l)), j] < 6.0
        vel_l[near] = uv_l[near] - previous.left.uv_px[j[near]]
        vel_r[near] = uv_r[near] - previous.right.uv_px[j[near]]
    return StereoTrackState(
        left=_camera_track(left, points.left_index, vel_l),
        right=_camera_track(right, points.right_index, vel_r),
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
) -> TrackedFrame:
    """Blobs and 3-D points of one stereo pair, searching only windows around the known markers where possible.

    A window frame predicts each tracked point (last centroid plus velocity, in both images), refines the region
    found in a window around each prediction (`detect_in_windows`: the same tests as the full detector) and
    triangulates the pairs it already knows (epipolar, disparity, area and reprojection gates). Any point not
    found, rejected, found twice, too fast or failing a gate makes it a full-frame frame (`detect_blobs` +
    `match_and_triangulate`) instead, as do the schedule (`windows.full_every`, or `full_every_missing` while
    fewer than `expected_points` are tracked), a new config and the first frame.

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
    Returns:
        TrackedFrame.
    """
    blobs = BlobConfig() if blobs is None else blobs
    configs = (blobs, stereo, windows)
    reason = ""
    if state is None:
        reason = "start"
    elif state.configs != configs:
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
        elif (
            max(
                float(np.abs(state.left.velocity_px).max(initial=0.0)),
                float(np.abs(state.right.velocity_px).max(initial=0.0)),
            )
            > windows.max_speed_px
        ):
            reason = "fast"
    t0 = time.perf_counter()
    if not reason:
        frame = _window_frame(rig, left, right, state, blobs, stereo, windows, configs, hints_mm, t0)
        if frame is not None:
            return frame
    reason = reason or "lost"
    t0 = time.perf_counter()
    bl, br = detect_blobs(left, blobs), detect_blobs(right, blobs)
    t1 = time.perf_counter()
    points = match_and_triangulate(rig, bl, br, stereo)
    new = _state_from(points, bl, br, state, configs, (bl.noise_sigma, br.noise_sigma))
    t2 = time.perf_counter()
    return TrackedFrame(bl, br, points, new, True, reason, (t1 - t0) * 1e3, (t2 - t1) * 1e3)


# A marker re-measured quickly is accepted when its light and area are this close to its last full measurement
# (a needle creeping in front of it, a neighbour moving close or a change of brightness makes them differ, and the
# marker is measured in full again).
_QUICK_WEIGHT = 0.05
_QUICK_AREA = 0.08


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
) -> TrackedFrame | None:
    """The window frame of `track_stereo`, or None when a tracked point is lost (a full-frame search follows).

    Each tracked point is first re-measured quickly in both images (`check_windows`); those whose light or area
    moved from their last full measurement, that were touching something, fail a test, and the hinted markers
    are measured in full (`detect_in_windows`), all in one batch."""
    m = len(state)
    cams = (state.left, state.right)
    pred = [c.uv_px + c.velocity_px for c in cams]
    search = [windows.search_px + 0.5 * np.linalg.norm(c.velocity_px, axis=1) for c in cams]
    reach = [c.reach_px for c in cams]
    slope = [c.background[:, 3:5] for c in cams]  # the background's tilt from the last full measurement
    noise = (state.noise_left, state.noise_right)
    n_hint = 0
    if hints_mm is not None and len(hints_mm):
        # Hinted markers: windows at their projections, clear of the tracked ones, inside both images.
        hp = [
            rig.project(np.asarray(hints_mm, dtype=np.float64).reshape(-1, 3), camera=c)
            for c in ("left", "right")
        ]
        w, h = (float(v) for v in rig.calib.image_size)
        inside = np.all((hp[0] >= 0) & (hp[0] < (w, h)) & (hp[1] >= 0) & (hp[1] < (w, h)), axis=1)
        typical = float(np.median(np.concatenate(reach))) if m else 12.0
        if m:
            for k in (0, 1):
                inside &= np.linalg.norm(hp[k][:, None] - pred[k][None], axis=2).min(axis=1) > typical
        n_hint = int(inside.sum())
        if n_hint:
            for k in (0, 1):
                pred[k] = np.vstack([pred[k], hp[k][inside]])
                reach[k] = np.concatenate([reach[k], np.full(n_hint, typical)])
                search[k] = np.concatenate([search[k], np.full(n_hint, 2.0 * windows.search_px)])
                typical_slope = np.median(slope[k], axis=0) if m else np.zeros(2)
                slope[k] = np.vstack([slope[k], np.tile(typical_slope, (n_hint, 1))])
    n = m + n_hint
    images = (left, right)

    # Quick re-measurement of the tracked points (both images in one batch).
    fields_ = (
        "centroid",
        "area",
        "circularity",
        "fill",
        "radius",
        "peak",
        "background",
        "inertia",
        "rw",
        "asym",
        "ws",
    )
    table = {f: np.full((2, n) if f != "centroid" else (2, n, 2), np.nan) for f in fields_}
    table["slope"] = np.zeros((2, n, 2))
    have = np.zeros((2, n), bool)
    touching = np.zeros((2, n), bool)
    fresh = np.zeros((2, n), bool)  # measured in full this frame (new references)
    if m:
        q = check_windows(
            images,
            np.repeat([0, 1], m),
            np.vstack([pred[0][:m], pred[1][:m]]),
            np.concatenate([cams[0].weight_radius_px, cams[1].weight_radius_px]),
            np.vstack([cams[0].background, cams[1].background]),
            blobs,
            search_px=np.concatenate([search[0][:m], search[1][:m]]),
            noise_sigmas=noise,
        )
        for k in (0, 1):
            sl = slice(k * m, (k + 1) * m)
            c = cams[k]
            same = (
                q.ok[sl]
                & c.quick
                & (np.abs(q.weight_sum[sl] / c.ref_weight - 1.0) <= _QUICK_WEIGHT)
                & (np.abs(q.area_px[sl] / c.ref_area_px - 1.0) <= _QUICK_AREA)
            )
            idx = np.flatnonzero(same)
            have[k, idx] = True
            table["centroid"][k, idx] = q.centroids_px[sl][idx]
            for f, src in (
                ("area", q.area_px),
                ("circularity", q.circularity),
                ("fill", q.fill),
                ("radius", q.radius_px),
                ("peak", q.peak),
                ("background", q.background),
                ("inertia", q.inertia_ratio),
                ("ws", q.weight_sum),
            ):
                table[f][k, idx] = src[sl][idx]
            table["rw"][k, idx] = c.weight_radius_px[idx]
    # Full measurement of the rest and of the hinted markers.
    todo = [np.flatnonzero(~have[k]) for k in (0, 1)]
    if len(todo[0]) or len(todo[1]):
        (b0, i0), (b1, i1) = detect_in_windows(
            images,
            np.concatenate([np.zeros(len(todo[0]), np.int64), np.ones(len(todo[1]), np.int64)]),
            np.vstack([pred[0][todo[0]], pred[1][todo[1]]]),
            np.concatenate([reach[0][todo[0]], reach[1][todo[1]]]),
            blobs,
            search_px=np.concatenate([search[0][todo[0]], search[1][todo[1]]]),
            noise_sigmas=noise,
            slopes=np.vstack([slope[0][todo[0]], slope[1][todo[1]]]),
        )
        for k, (b, ix) in enumerate(((b0, i0), (b1, i1 - len(todo[0])))):
            win = todo[k][ix]
            have[k, win] = True
            fresh[k, win] = True
            touching[k, win] = b.touching
            table["centroid"][k, win] = b.centroids_px
            table["slope"][k, win] = b.background_slope
            for f, src in (
                ("area", b.area_px),
                ("circularity", b.circularity),
                ("fill", b.fill),
                ("radius", b.radius_px),
                ("peak", b.peak),
                ("background", b.background),
                ("inertia", b.inertia_ratio),
                ("rw", b.weight_radius_px),
                ("asym", b.asymmetry),
                ("ws", b.weight_sum),
            ):
                table[f][k, win] = src
    t1 = time.perf_counter()
    if not have[:, :m].all():
        return None
    # each region near its prediction (tracked points must be; hinted ones are dropped otherwise)
    near = np.ones((2, n), bool)
    for k in (0, 1):
        d = np.linalg.norm(table["centroid"][k] - pred[k], axis=1)
        near[k] = have[k] & (d <= search[k] + 2.0)
    if not near[:, :m].all():
        return None
    win = np.flatnonzero(near[0] & near[1])
    blobs_lr = []
    for k in (0, 1):
        blobs_lr.append(
            Blobs(
                centroids_px=table["centroid"][k, win],
                area_px=table["area"][k, win],
                circularity=table["circularity"][k, win],
                fill=table["fill"][k, win],
                radius_px=table["radius"][k, win],
                touching=touching[k, win],
                peak=table["peak"][k, win],
                background=table["background"][k, win],
                inertia_ratio=table["inertia"][k, win],
                weight_radius_px=table["rw"][k, win],
                asymmetry=table["asym"][k, win],
                weight_sum=table["ws"][k, win],
                background_slope=table["slope"][k, win],
                noise_sigma=noise[k],
            )
        )
    bl, br = blobs_lr
    if not (_distinct(bl.centroids_px) and _distinct(br.centroids_px)):
        return None
    li = ri = np.arange(len(win))
    rl = rig.rectify(bl.centroids_px, camera="left")
    rr = rig.rectify(br.centroids_px, camera="right")
    dy = rl[:, 1] - rr[:, 1]
    disp = rl[:, 0] - rr[:, 0]
    ratio = np.abs(np.log(bl.area_px / br.area_px))
    gates = (
        (np.abs(dy) <= stereo.max_epipolar_px)
        & (disp >= stereo.min_disparity_px)
        & (disp <= stereo.max_disparity_px)
        & ~(ratio > math.log(stereo.max_area_ratio))
    )
    if not np.all(gates[win < m]):
        return None
    points = _triangulate_assigned(rig, bl, br, li[gates], ri[gates], rl, rr, stereo)
    kept = win[points.left_index]  # window of each point
    if not np.isin(np.arange(m), kept).all():
        return None
    # New state: velocities of the tracked points (hinted newcomers start at rest); references from the last
    # full measurement, renewed where this frame measured in full.
    tracks = []
    for k, b, bidx in ((0, bl, points.left_index), (1, br, points.right_index)):
        c = cams[k]
        old = kept < m
        prev_uv = np.where(old[:, None], c.uv_px[np.minimum(kept, m - 1)] if m else 0.0, b.centroids_px[bidx])
        new_track = _camera_track(b, bidx, b.centroids_px[bidx] - prev_uv)
        keep_ref = old & ~fresh[k, kept]
        if m and keep_ref.any():
            src = np.minimum(kept, m - 1)
            changes = {}
            for f in ("ref_weight", "ref_area_px", "weight_radius_px", "reach_px", "quick", "background"):
                cur = getattr(new_track, f)
                sel = keep_ref if cur.ndim == 1 else keep_ref[:, None]
                changes[f] = np.where(sel, getattr(c, f)[src], cur)
            new_track = replace(new_track, **changes)
        tracks.append(new_track)
    new = StereoTrackState(
        left=tracks[0],
        right=tracks[1],
        noise_left=state.noise_left,
        noise_right=state.noise_right,
        since_full=state.since_full + 1,
        configs=configs,
    )
    t2 = time.perf_counter()
    return TrackedFrame(bl, br, points, new, False, "", (t1 - t0) * 1e3, (t2 - t1) * 1e3)


def _distinct(uv: np.ndarray, min_px: float = 1.0) -> bool:
    if len(uv) < 2:
        return True
    d = np.linalg.norm(uv[:, None] - uv[None], axis=2)
    d[np.diag_indices(len(uv))] = np.inf
    return bool(d.min() > min_px)
