"""Bright-marker blob detection in one IR image: candidates, a cut at a fraction of each region's own height,
shape tests that do not depend on how ragged the cut is, and intensity-weighted centroids above a local background.

Per image (`detect_blobs`):
1. Frame statistics from a sparse pixel grid: the background level and the sensor noise (from differences of
   neighbouring pixels, so a background gradient does not count as noise); a coarse background map (median of
   the grid) where the background is not flat (vignetting, a glowing skin gradient).
2. Candidates: pixels at least `seed_contrast` (or `seed_sigmas` noise sigmas, whichever is larger) above the
   background map, grouped by `cv2.findContours`; single hot pixels and huge glare are dropped here.
3. Every candidate is refined in a window around it (`_refine`, vectorised over all windows of one size):
   local background = a plane through the medians of the window's four sides; peak = the largest 3x3 mean; the
   region = the connected pixels above background + `cut_fraction` * (peak - background) (threshold mode
   "auto": a dim far marker and a saturated near one are cut at the same fraction of their height) or above the
   fixed `threshold` (mode "fixed").
4. Shape tests on that region, all area-based (integrals over the region, not its outline, so edge noise barely
   moves them): area; inertia ratio (smallest / largest eigenvalue of the second moments, 1 for a disc);
   circularity A / (2 pi (mu20 + mu02)) (the polar moment of a disc of the same area over the region's, 1 for a
   disc and less for anything else); fill (the region's share of its enclosing circle about the centroid).
5. Centroid: intensity-weighted over a disc sized from the region (its radius plus three times its edge width,
   measured between the 50 % and 80 % cuts, plus 1.5 px: the whole soft edge), weights = intensity above the
   local background minus a floor of `weight_sigmas` noise sigmas; re-centred twice. Pixels of other bright
   regions are left out; a region with another bright region that close is `touching` (flagged, its centroid
   may be biased); so is a region whose spot is cut by something dark in front of it (its bright core's centroid
   and the weighted centroid of its whole spot disagree, or the spot's halo is lopsided).

Rejected regions are kept with a reason (`Blobs.rejected`) for the GUI and `locate -v`.

`detect_frames` runs this on several images at once (a stereo pair: each image's candidates found on its own, all
of them refined together, one batch per window class), and can skip candidates that spots measured elsewhere
explain (`known`: the window tracker's markers in its full-frame searches).

`detect_blobs_in_windows` / `detect_in_windows` run steps 3-5 only, in windows around predicted positions: the
window tracker of `tracking.stereo.track_stereo` (markers already known are searched where they are expected, not
in the frame). `check_windows` is the tracker's quick re-measurement of a known marker: the weighted centroid over
its last weighting disc above its last background plane, with the light, spread, anisotropy and coma of that
weight image, all from its moments up to third order (two matrix products per batch, about a dozen whole-window
passes instead of the refinement's hundred); the tracker accepts it when those match the marker's last full
measurement, and refines the marker in full otherwise.

The camera check (the app's engineering view) shows each blob's cut (`cut_levels`) and where candidates start
(`FrameStats.candidate_level`), and its "Auto-tune" proposes a config from one frame (`tune_from_frame`: area
limits from the frame's blobs with margin, a fixed threshold only in mode "fixed", shape limits only loosened,
checked on the frame so that every blob is kept and nothing new comes in).

Default shape limits, measured on every appearance of `tracking.sim.camera.MARKER_APPEARANCES` with the standard
scene's hot pixels, streaks and glare (`python -m app.bench.optics shapes`: 4 scenes of 20 markers per appearance,
sphere radii 3-5 mm at 400-440 mm, i.e. 7-11 px; both images):

| measure | markers, all appearances | nuisances (area 6..4000 px, contrast >= 40) | default |
|---|---|---|---|
| inertia ratio | 0.80 (defocus) .. 1.00 | 0.002 .. 0.88 | min_inertia_ratio 0.5 |
| circularity | 0.968 (defocus) .. 0.998 | 0.07 .. 0.69 | min_circularity 0.92, max 1.1 |
| fill | 0.68 (soft-noisy) .. 0.95 | 0.05 .. 0.42 | min_fill 0.6 |
| asymmetry (flag) | 0.005 .. 0.59 (soft-noisy) | - | max_asymmetry 0.8 |
| coma (flag) | 0 .. 0.005 (defocus) | - | max_coma 0.006 |

Every nuisance fails circularity and fill by a margin; inertia (0.5) rejects streaks and two merged markers whose
centres are more than a radius apart. A dark bar cutting a marker (appearance "occluded", and occlusions=4 on
every appearance): ~94 % of the cut regions flagged or rejected; the rest lie within 0.38 px of the truth.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, fields, replace
from functools import lru_cache
from typing import Literal

import cv2
import numpy as np

from tracking.config import config_from_dict

THRESHOLD_MODES = ("auto", "fixed")
# Window sizes (px) the refinement is batched in; a candidate goes into the smallest that holds it.
_SIZES = (15, 19, 23, 27, 31, 35, 39, 43, 47, 55, 63, 79, 95, 127)
# Full-frame candidates are batched in fewer, coarser classes (fewer batches; most candidates are markers).
_FULL_SIZES = (23, 31, 39, 47, 63, 95, 127)
_LARGEST = _SIZES[-1]
_RING = np.array([[1, 1, 1], [1, 0, 1], [1, 1, 1]], np.uint8)
_SQUARE2 = np.ones((2, 2), np.uint8)
_NB = np.array([(dy, dx) for dy in (-1, 0, 1) for dx in (-1, 0, 1)], np.int64)

# Rejection reasons (RejectedRegions.reason).
REASONS = (
    "small",  # fewer bright pixels than min_area_px (hot pixels, noise)
    "large",  # more than max_area_px, or too big for any window (glare)
    "faint",  # peak less than min_peak_contrast above the local background
    "inertia",  # elongated: inertia ratio below min_inertia_ratio (streaks, merged or motion-smeared pairs)
    "circularity",  # polar-moment circularity outside [min_circularity, max_circularity]
    "fill",  # the region fills too little of its enclosing circle (irregular glare, crescents)
    "border",  # touches the image border (cut-off spot)
    "no region",  # nothing above the cut at the expected place (window search)
)


@dataclass(frozen=True)
class BlobConfig:
    """Detector parameters; every field can be changed live (construct a new config, it validates itself).

    Attributes:
        threshold_mode: "auto" (each region cut at `cut_fraction` of its own height above its local background)
            or "fixed" (cut at the gray level `threshold`).
        threshold: the fixed cut, gray level 0..255 (mode "fixed"; pixels >= threshold are bright).
        cut_fraction: mode "auto": the region is the pixels above background + cut_fraction * (peak - background).
        seed_contrast: candidates are pixels at least this many gray levels above the background map ...
        seed_sigmas: ... and at least this many noise sigmas above it.
        min_peak_contrast: smallest peak above the local background (3x3 mean), gray levels.
        min_area_px: smallest region area (pixels above the cut), px^2.
        max_area_px: largest region area kept, px^2 (glare discs are larger).
        min_inertia_ratio: smallest ratio of the second moments' eigenvalues (1 = disc; streaks ~0.01).
        min_circularity, max_circularity: range of the polar-moment circularity (1 = disc).
        min_fill: smallest fraction of the region's enclosing circle (about its centroid) that is bright.
        max_coma: a region whose third-moment lopsidedness |sum |z|^2 z| / (A r^3) exceeds this is flagged
            `touching` (a dark occluder cuts its core; 0 for point-symmetric spots).
        max_asymmetry: a spot whose weights differ from their point reflection by more than this (squared, over
            the noise and an edge allowance) is flagged `touching` (an occluder cuts its soft edge).
        weight_sigmas: centroid weights are the intensity above the local background minus this many noise
            sigmas (so background noise carries no weight) ...
        weight_floor: ... and minus at least this many gray levels.
        reject_border: drop regions touching the image border (cut-off blobs have biased centroids and shapes).
        max_blobs: at most this many candidates are refined (largest first); guards against a frame full of noise.
        margin_px: extra pixels around every refinement window.
    """

    threshold_mode: Literal["auto", "fixed"] = "auto"
    threshold: int = 200
    cut_fraction: float = 0.5
    seed_contrast: float = 20.0
    seed_sigmas: float = 6.0
    min_peak_contrast: float = 40.0
    min_area_px: float = 6.0
    max_area_px: float = 4000.0
    min_inertia_ratio: float = 0.5
    min_circularity: float = 0.92
    max_circularity: float = 1.1
    min_fill: float = 0.6
    max_coma: float = 0.006
    max_asymmetry: float = 0.8
    weight_sigmas: float = 3.0
    weight_floor: float = 4.0
    reject_border: bool = True
    max_blobs: int = 500
    margin_px: int = 2

    def __post_init__(self) -> None:
        # Integer fields accept integral floats (GUI sliders deliver 200.0) and are stored as int.
        for name in ("threshold", "margin_px", "max_blobs"):
            value = getattr(self, name)
            if isinstance(value, (float, np.floating)) and math.isfinite(value) and float(value).is_integer():
                object.__setattr__(self, name, int(value))
            elif isinstance(value, bool) or not isinstance(value, (int, np.integer)):
                raise ValueError(f"BlobConfig.{name}: expected an integer, got {value!r}")
            else:
                object.__setattr__(self, name, int(value))
        if self.threshold_mode not in THRESHOLD_MODES:
            raise ValueError(
                f"BlobConfig.threshold_mode: expected one of {THRESHOLD_MODES}, got {self.threshold_mode!r}"
            )
        if not 0 <= int(self.threshold) <= 255:
            raise ValueError(f"BlobConfig.threshold: expected 0..255, got {self.threshold!r}")
        for name in (
            "cut_fraction",
            "seed_contrast",
            "seed_sigmas",
            "min_peak_contrast",
            "min_area_px",
            "max_area_px",
            "min_inertia_ratio",
            "min_circularity",
            "max_circularity",
            "min_fill",
            "max_coma",
            "max_asymmetry",
            "weight_sigmas",
            "weight_floor",
        ):
            value = getattr(self, name)
            if (
                isinstance(value, bool)
                or not isinstance(value, (int, float, np.floating, np.integer))
                or not math.isfinite(value)
                or value < 0
            ):
                raise ValueError(f"BlobConfig.{name}: expected a finite number >= 0, got {value!r}")
        if not 0.05 <= self.cut_fraction <= 0.95:
            raise ValueError(f"BlobConfig.cut_fraction: expected 0.05..0.95, got {self.cut_fraction!r}")
        if self.max_area_px < self.min_area_px:
            raise ValueError(
                f"BlobConfig.max_area_px: expected >= min_area_px ({self.min_area_px}), got {self.max_area_px!r}"
            )
        if self.max_circularity < self.min_circularity:
            raise ValueError(
                f"BlobConfig.max_circularity: expected >= min_circularity ({self.min_circularity}), "
                f"got {self.max_circularity!r}"
            )
        for name in ("min_fill", "min_inertia_ratio"):
            if getattr(self, name) > 1:
                raise ValueError(f"BlobConfig.{name}: expected 0..1, got {getattr(self, name)!r}")
        if not 0 <= self.margin_px <= 50:
            raise ValueError(f"BlobConfig.margin_px: expected an integer 0..50, got {self.margin_px!r}")
        if self.max_blobs < 1:
            raise ValueError(f"BlobConfig.max_blobs: expected an integer >= 1, got {self.max_blobs!r}")
        if not isinstance(self.reject_border, (bool, np.bool_)):
            raise ValueError(f"BlobConfig.reject_border: expected true or false, got {self.reject_border!r}")

    @classmethod
    def from_dict(cls, values: dict) -> BlobConfig:
        """A config from a plain dict (e.g. a TOML table); unknown keys are rejected by name."""
        return config_from_dict(cls, values)


def _column(value, n: int, name: str, owner: str) -> np.ndarray:
    arr = np.full(n, np.nan) if value is None else np.asarray(value, dtype=np.float64).reshape(-1)
    if len(arr) != n:
        raise ValueError(f"{owner}.{name}: expected {n} values (one per centroid), got {len(arr)}")
    return arr


@dataclass(frozen=True)
class RejectedRegions:
    """Regions the detector looked at and dropped, with the reason (for the GUI and `locate -v`).

    Attributes:
        centroids_px: (R, 2) where the region is (its centroid, or the candidate's centre), px.
        reason: (R,) one of REASONS each.
        area_px, peak, radius_px, inertia_ratio, circularity, fill: (R,) the measures (NaN where not measured,
            e.g. for a hot pixel dropped before refinement).
    """

    centroids_px: np.ndarray
    reason: tuple[str, ...]
    area_px: np.ndarray | None = None
    peak: np.ndarray | None = None
    radius_px: np.ndarray | None = None
    inertia_ratio: np.ndarray | None = None
    circularity: np.ndarray | None = None
    fill: np.ndarray | None = None

    def __post_init__(self) -> None:
        c = np.asarray(self.centroids_px, dtype=np.float64).reshape(-1, 2)
        object.__setattr__(self, "centroids_px", c)
        reason = tuple(str(r) for r in self.reason)
        if len(reason) != len(c):
            raise ValueError(f"RejectedRegions.reason: expected {len(c)} reasons, got {len(reason)}")
        object.__setattr__(self, "reason", reason)
        for name in ("area_px", "peak", "radius_px", "inertia_ratio", "circularity", "fill"):
            object.__setattr__(self, name, _column(getattr(self, name), len(c), name, "RejectedRegions"))

    def __len__(self) -> int:
        return len(self.centroids_px)

    def counts(self) -> dict[str, int]:
        """{reason: how many regions were rejected for it}."""
        out: dict[str, int] = {}
        for r in self.reason:
            out[r] = out.get(r, 0) + 1
        return out

    @classmethod
    def empty(cls) -> RejectedRegions:
        return cls(np.zeros((0, 2)), ())


@dataclass(frozen=True)
class Blobs:
    """The blobs found in one image.

    Attributes:
        centroids_px: (K, 2) float64 (u, v) px, sub-pixel, image coordinates (pixel centres are integers).
        area_px: (K,) float64 area of each region (pixels above its cut), px^2.
        circularity: (K,) float64 polar-moment circularity A / (2 pi (mu20 + mu02)) of each region (1 = disc).
        fill: (K,) float64 bright fraction of each region's enclosing circle.
        radius_px: (K,) float64 radius of the region's enclosing circle about its centroid, px (to pixel edges).
        touching: (K,) bool: the region touches or overlaps another bright region, or is cut by something in
            front of it, so its centroid may be biased (downstream fits must not trust it at full weight).
        peak: (K,) peak gray level (3x3 mean) of each region.
        background: (K,) local background gray level under each region.
        inertia_ratio: (K,) smallest / largest eigenvalue of the region's second moments (1 = disc).
        weight_radius_px: (K,) radius of the disc the centroid was weighted over, px.
        asymmetry: (K,) point-reflection asymmetry of the spot's weights (large: cut by an occluder).
        weight_sum: (K,) sum of the centroid weights: the spot's light above the weight floor, gray levels x px.
        background_slope: (K, 2) gradient of the local background plane, gray levels per px (u, v).
        rejected: the regions looked at and dropped (None: not recorded).
        noise_sigma: the image's noise estimate, gray levels (NaN: not measured).
    """

    centroids_px: np.ndarray
    area_px: np.ndarray
    circularity: np.ndarray
    fill: np.ndarray
    radius_px: np.ndarray | None = None
    touching: np.ndarray | None = None
    peak: np.ndarray | None = None
    background: np.ndarray | None = None
    inertia_ratio: np.ndarray | None = None
    weight_radius_px: np.ndarray | None = None
    asymmetry: np.ndarray | None = None
    weight_sum: np.ndarray | None = None
    background_slope: np.ndarray | None = None
    rejected: RejectedRegions | None = None
    noise_sigma: float = math.nan

    def __post_init__(self) -> None:
        c = np.asarray(self.centroids_px, dtype=np.float64).reshape(-1, 2)
        object.__setattr__(self, "centroids_px", c)
        object.__setattr__(self, "noise_sigma", float(self.noise_sigma))
        for name in _FLOAT_COLUMNS:
            object.__setattr__(self, name, _column(getattr(self, name), len(c), name, "Blobs"))
        t = np.zeros(len(c), dtype=bool) if self.touching is None else np.asarray(self.touching, dtype=bool)
        if t.shape != (len(c),):
            raise ValueError(f"Blobs.touching: expected {len(c)} flags (one per centroid), got {t.shape}")
        object.__setattr__(self, "touching", t)
        g = (
            np.zeros((len(c), 2))
            if self.background_slope is None
            else np.asarray(self.background_slope, float)
        )
        object.__setattr__(self, "background_slope", g.reshape(len(c), 2))

    def __len__(self) -> int:
        return len(self.centroids_px)

    @classmethod
    def empty(cls) -> Blobs:
        return cls(np.zeros((0, 2)), np.zeros(0), np.zeros(0), np.zeros(0), np.zeros(0))

    @classmethod
    def trusted(cls, **values) -> Blobs:
        """Blobs from arrays already of the right types and shapes (every field given except rejected), without
        the checks of the constructor: the window tracker's per-frame assembly (~0.5 us instead of ~20 us)."""
        out = object.__new__(cls)
        for name in BLOB_FIELDS:
            object.__setattr__(out, name, values[name])
        object.__setattr__(out, "rejected", values.get("rejected"))
        return out

    @classmethod
    def from_points(cls, centroids_px: np.ndarray) -> Blobs:
        """Blobs with only centroids (area/circularity/fill NaN), e.g. for geometry tests."""
        c = np.asarray(centroids_px, dtype=np.float64).reshape(-1, 2)
        nan = np.full(len(c), np.nan)
        return cls(c, nan, nan, nan, nan)


# Every per-blob column of Blobs (and noise_sigma), in order: what subsets and copies carry over.
BLOB_FIELDS = (
    "centroids_px",
    "area_px",
    "circularity",
    "fill",
    "radius_px",
    "touching",
    "peak",
    "background",
    "inertia_ratio",
    "weight_radius_px",
    "asymmetry",
    "weight_sum",
    "background_slope",
    "noise_sigma",
)
# ... of which the (K,) float64 columns (the constructor checks their lengths)
_FLOAT_COLUMNS = tuple(
    f for f in BLOB_FIELDS if f not in ("centroids_px", "touching", "background_slope", "noise_sigma")
)


@dataclass(frozen=True)
class FrameStats:
    """What `detect_blobs` measures of a whole frame first.

    Attributes:
        background: median gray level of a sparse pixel grid.
        noise_sigma: sensor noise, gray levels (from neighbouring-pixel differences on the grid).
        seed_level: candidates are pixels >= background map + seed_level.
        background_span: max - min of the coarse background map (0 for a flat background).
        surface: (6,) coefficients of the fitted quadratic background a + b x + c y + d x^2 + e y^2 + f x y on
            grid coordinates x, y scaled to -1..1 (see `slope_at`); scale: (du/dx, dv/dy) of that scaling, px.
    """

    background: float
    noise_sigma: float
    seed_level: float
    background_span: float
    surface: tuple = (0.0, 0.0, 0.0, 0.0, 0.0, 0.0)
    origin: tuple = (0.0, 0.0)
    scale: tuple = (1.0, 1.0)

    @property
    def candidate_level(self) -> float:
        """The gray level candidates start at (mode "auto"): background + seed_level, raised by the background's
        span where that is flat enough for one level (as `_candidates` does); where the background map is used,
        this is the level at the median background (the map moves it up and down with the background)."""
        flat = self.background_span <= 0.25 * self.seed_level
        return float(min(self.background + self.seed_level + (self.background_span if flat else 0.0), 255.0))

    def slope_at(self, uv_px: np.ndarray) -> np.ndarray:
        """(N, 2) the fitted background's gradient (d/du, d/dv) at image points (N, 2), gray levels per px: a
        precise tilt for a local background (from thousands of grid points, not one window's noisy sides)."""
        uv = np.asarray(uv_px, dtype=np.float64).reshape(-1, 2)
        _, b, c, d, e, f = self.surface
        x = (uv[:, 0] - self.origin[0]) / self.scale[0]
        y = (uv[:, 1] - self.origin[1]) / self.scale[1]
        return np.stack(
            [(b + 2 * d * x + f * y) / self.scale[0], (c + 2 * e * y + f * x) / self.scale[1]], axis=1
        )


def _check_image(image: np.ndarray) -> None:
    if not isinstance(image, np.ndarray) or image.ndim != 2 or image.dtype != np.uint8:
        shape = getattr(image, "shape", None)
        dtype = getattr(image, "dtype", type(image).__name__)
        raise ValueError(f"image: expected a (H, W) uint8 array, got shape {shape} dtype {dtype}")


@lru_cache(maxsize=8)
def _grid_design(gh: int, gw: int) -> tuple[np.ndarray, np.ndarray]:
    # Quadratic surface a + b x + c y + d x^2 + e y^2 + f x y on the grid (x, y scaled to -1..1): a linear
    # gradient and a radial vignetting are both exactly of this form. Returned with its transpose (contiguous).
    y, x = np.mgrid[0:gh, 0:gw].astype(np.float64)
    x = 2.0 * x / max(gw - 1, 1) - 1.0
    y = 2.0 * y / max(gh - 1, 1) - 1.0
    x, y = x.ravel(), y.ravel()
    out = np.stack([np.ones_like(x), x, y, x * x, y * y, x * y], axis=1)
    out_t = np.ascontiguousarray(out.T)
    out.setflags(write=False)
    out_t.setflags(write=False)
    return out, out_t


_RIDGE = 1e-9 * np.eye(6)  # keeps the normal equations of frame_stats' surface fit regular


def _int_median(values: np.ndarray) -> float:
    """np.median of non-negative integers below 65536 (gray levels, their differences), from their histogram."""
    v = values.ravel()
    counts = np.cumsum(np.bincount(v))
    n = len(v)
    lo, hi = np.searchsorted(counts, [(n - 1) // 2 + 1, n // 2 + 1])
    return 0.5 * float(lo + hi)


def frame_stats(image: np.ndarray, config: BlobConfig = BlobConfig()) -> tuple[FrameStats, np.ndarray | None]:
    """Background level, noise and candidate cut of a frame, and its coarse background map.

    The background is a quadratic surface fitted to a sparse pixel grid, twice, the second time without the grid
    points well above the first fit (markers, glare): so gradients and vignetting are followed and bright things
    are not taken for background.

    Returns:
        (FrameStats, the background map as a full-size uint8 image, or None where the background is flat enough
        for one level: its span is below a quarter of the seed level).
    """
    _check_image(image)
    h, w = image.shape
    step = 16 if min(h, w) >= 64 else max(1, min(h, w) // 8)
    grid = image[step // 2 :: step, step // 2 :: step]
    nxt = image[step // 2 :: step, step // 2 + 1 :: step]
    k = min(grid.shape[1], nxt.shape[1])
    diff = grid[:, :k].astype(np.int16) - nxt[:, :k]
    # Neighbouring-pixel differences: sigma * sqrt(2) for noise, ~0 for a smooth background, large only on the
    # few grid points that fall on a marker's edge (the median ignores them).
    sigma = max(_int_median(np.abs(diff)) * 1.4826 / math.sqrt(2.0), 0.5) if diff.size else 0.5
    seed = max(float(config.seed_contrast), float(config.seed_sigmas) * sigma)
    gh, gw = grid.shape
    if gh >= 4 and gw >= 4:
        design, design_t = _grid_design(gh, gw)
        g = grid.astype(np.float64).ravel()
        keep = g <= _int_median(grid) + 3.0 * sigma + 0.5 * seed
        for _ in range(2):
            wt = design_t * keep  # the normal equations of the points kept (no copy of the design)
            coef = np.linalg.solve(wt @ design + _RIDGE, wt @ g)
            fit = design @ coef
            keep = g <= fit + 3.0 * sigma + 0.25 * seed
        coarse = fit.reshape(gh, gw)
        mid = np.partition(fit, ((len(fit) - 1) // 2, len(fit) // 2))
        background = float(0.5 * (mid[(len(fit) - 1) // 2] + mid[len(fit) // 2]))  # the median
        span = float(coarse.max() - coarse.min())
    else:
        coarse, background, span = None, _int_median(grid), 0.0
    shape_info = {}
    if coarse is not None:
        # grid index i <-> pixel step/2 + step*i; x = 2 i / (gw - 1) - 1
        shape_info = {
            "surface": tuple(float(v) for v in coef),
            "origin": (step // 2 + 0.5 * step * (gw - 1), step // 2 + 0.5 * step * (gh - 1)),
            "scale": (0.5 * step * max(gw - 1, 1), 0.5 * step * max(gh - 1, 1)),
        }
    flat = coarse is None or span <= 0.25 * seed
    if flat and coarse is not None:
        background = float(coarse.min())
    stats = FrameStats(
        background=background, noise_sigma=sigma, seed_level=seed, background_span=span, **shape_info
    )
    if flat:
        return stats, None
    small = np.clip(np.rint(coarse), 0, 255).astype(np.uint8)
    return stats, cv2.resize(small, (w, h), interpolation=cv2.INTER_LINEAR)


@dataclass
class _Refined:
    """Per-window results of `_refine` (arrays of length K, window order)."""

    centroid: np.ndarray  # (K, 2) absolute px (the weighted centroid; the region's centroid where rejected)
    area: np.ndarray
    peak: np.ndarray  # absolute gray level
    contrast: np.ndarray  # peak above the local background
    background: np.ndarray
    radius: np.ndarray  # enclosing radius about the centroid (to pixel edges)
    inertia: np.ndarray
    circularity: np.ndarray
    fill: np.ndarray
    window_radius: np.ndarray  # radius of the centroid weighting disc
    touching: np.ndarray  # bool
    border: np.ndarray  # bool: the region touches the image border
    too_small: np.ndarray  # bool: the region or its weighting disc reaches the window's edge (retry larger)
    found: np.ndarray  # bool: a region at the expected place
    coma: np.ndarray  # third-moment lopsidedness of the region
    asymmetry: np.ndarray  # point-reflection asymmetry of the weights
    weight_sum: np.ndarray  # sum of the centroid weights (the spot's light above the floor)
    slope: np.ndarray  # (K, 2) the local background's gradient, gray levels per px

    def take(self, keep: np.ndarray) -> _Refined:
        return _Refined(**{name: v[keep] for name, v in vars(self).items()})


def _pair(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """(K, 2) float64 [a, b] columns (np.stack's result, without its per-call cost on small arrays)."""
    out = np.empty((len(a), 2))
    out[:, 0] = a
    out[:, 1] = b
    return out


def _windows_of(image: np.ndarray, size: int) -> np.ndarray:
    """(H - S + 1, W - S + 1, S, S) view of every S x S window of `image` (no copy)."""
    h, w = image.shape
    s0, s1 = image.strides
    shape = (h - size + 1, w - size + 1, size, size)
    if image.flags.c_contiguous:
        return np.ndarray(shape, image.dtype, image, 0, (s0, s1, s0, s1))  # 0.5 us, sliding_window_view 9 us
    return np.lib.stride_tricks.as_strided(image, shape, (s0, s1, s0, s1), writeable=False)


def _origins(centres: np.ndarray, size: int, h: int, w: int) -> tuple[np.ndarray, np.ndarray]:
    """Origins (x0, y0) of the S x S windows centred (as near as the image allows) on `centres`."""
    half = size // 2
    x0 = np.minimum(np.maximum(np.rint(centres[:, 0]).astype(np.int64) - half, 0), w - size)
    y0 = np.minimum(np.maximum(np.rint(centres[:, 1]).astype(np.int64) - half, 0), h - size)
    return x0, y0


def _gather(image: np.ndarray, centres: np.ndarray, size: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(K, S, S) uint8 windows of `image` centred (as near as the image allows) on `centres`, and their origins."""
    x0, y0 = _origins(centres, size, *image.shape)
    return _windows_of(image, size)[y0, x0], x0, y0


def _wide(stack: np.ndarray, pad: int = 0) -> np.ndarray:
    """(K, S, S) -> (S, K * (S + pad)) mosaic, the windows side by side (pad zero columns after each): OpenCV's
    filters run several times faster on one wide image than on K small or one tall one."""
    k, s, _ = stack.shape
    if pad == 0:
        return np.ascontiguousarray(stack.transpose(1, 0, 2)).reshape(s, k * s)
    out = np.zeros((s, k, s + pad), stack.dtype)
    out[:, :, :s] = stack.transpose(1, 0, 2)
    return out.reshape(s, k * (s + pad))


def _unwide(mosaic: np.ndarray, k: int, pad: int = 0) -> np.ndarray:
    s = mosaic.shape[0]
    return np.ascontiguousarray(mosaic.reshape(s, k, s + pad)[:, :, :s].transpose(1, 0, 2))


def _asymmetry(ww: np.ndarray, ux: np.ndarray, uy: np.ndarray, sigma: np.ndarray) -> np.ndarray:
    """(K,) point-reflection asymmetry of weights ww (K, S, S) about (ux, uy) (window px), see `_refine`."""
    k, size, _ = ww.shape
    # ww reflected about c: w(2c - p). With 2c = n + f (n integer), that is the flipped window shifted by n,
    # interpolated by f; a padded flipped copy and one gather of (S+1)^2 per window do it for all windows.
    nx, ny = np.floor(2.0 * ux).astype(np.int64), np.floor(2.0 * uy).astype(np.int64)
    fx, fy = (2.0 * ux - nx).astype(np.float32), (2.0 * uy - ny).astype(np.float32)
    pad = int(max(np.abs(nx - (size - 1)).max(initial=0), np.abs(ny - (size - 1)).max(initial=0))) + 2
    side = size + 2 * pad
    padded = np.zeros((k, side, side), np.float32)
    padded[:, pad : pad + size, pad : pad + size] = ww[:, ::-1, ::-1]
    s0, s1, s2 = padded.strides
    views = np.ndarray(
        (k, side - size, side - size, size + 1, size + 1), np.float32, padded, 0, (s0, s1, s2, s1, s2)
    )
    g = views[np.arange(k), size + pad - 2 - ny, size + pad - 2 - nx]  # g[i + 1, j + 1] = w(n - (i, j))
    # bilinear, along x then along y: ref = top + fy (bottom - top), top/bottom = a + fx (b - a)
    hx = g[:, :, :-1] - g[:, :, 1:]
    hx *= fx[:, None, None]
    hx += g[:, :, 1:]
    ref = hx[:, :-1, :] - hx[:, 1:, :]
    ref *= fy[:, None, None]
    ref += hx[:, 1:, :]
    ref -= ww
    diff2 = np.einsum("kij,kij->k", ref, ref)
    ref += ww
    gx = ww[:, :, 2:] - ww[:, :, :-2]
    gy = ww[:, 2:, :] - ww[:, :-2, :]
    grad2 = np.einsum("kij,kij->k", gx, gx) + np.einsum("kij,kij->k", gy, gy)
    ref += ww
    active = np.count_nonzero(ref.reshape(k, -1), axis=1)
    allowance = (2.0 * sigma * sigma) * active + np.float32(0.05) * grad2
    return diff2 / np.maximum(allowance, 1e-6)


def _despeckle(raw: np.ndarray, sigma: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(windows with hot pixels removed, their 3x3 means), both (K, S, S) uint8.

    A hot pixel is one brighter than all eight neighbours by more than 6 noise sigmas (and 30 gray levels); it
    takes the brightest neighbour's value (a hot pixel on a dim spot would otherwise pull its centroid)."""
    k, size, _ = raw.shape
    mosaic = _wide(raw)
    ring = cv2.dilate(mosaic, _RING)
    spike_level = np.minimum(np.maximum(6.0 * sigma, 30.0), 255.0).astype(np.uint8)
    spike = cv2.subtract(mosaic, ring).reshape(size, k, size) > spike_level[None, :, None]
    cv2.copyTo(ring, spike.reshape(size, -1).view(np.uint8), mosaic)
    smooth = cv2.blur(mosaic, (3, 3), borderType=cv2.BORDER_REPLICATE)  # 3x3 means (rounded to gray levels)
    return _unwide(mosaic, k), _unwide(smooth, k)


@dataclass
class _Shape:
    """Area-based shape of regions given as (K, S, S) float masks (see `_shape`)."""

    area: np.ndarray
    cx: np.ndarray
    cy: np.ndarray
    edges: np.ndarray  # (K, 4) bool: the region reaches the window's left, right, top, bottom edge
    ex: np.ndarray  # (K, S) column offsets from the centroid
    ey: np.ndarray  # (K, S) row offsets
    inertia: np.ndarray
    circularity: np.ndarray
    radius: np.ndarray
    fill: np.ndarray
    coma: np.ndarray  # |sum |z|^2 z| / (A r^3), r = sqrt(A / pi): third-moment lopsidedness (0 if symmetric)


def _shape(mask: np.ndarray, coord: np.ndarray, ones: np.ndarray, bool_mask: np.ndarray) -> _Shape:
    """Area, centroid, second moments (+1/12 per pixel: pixels are squares), inertia ratio, polar-moment
    circularity, enclosing radius about the centroid (to pixel edges), fill and coma of (K, S, S) float masks.

    The moments up to third order come from two matrix products with the powers of the (centred) pixel
    coordinates: sum_x m x^a for every row, then sum_y of those times y^b."""
    k, size, _ = mask.shape
    mid = 0.5 * (size - 1)
    pw = _powers(size)
    per_row = (mask.reshape(k * size, size) @ pw).reshape(k, size, 4)
    m = np.matmul(per_row.transpose(0, 2, 1), pw).astype(np.float64)
    area = m[:, 0, 0].copy()
    safe = np.maximum(area, 1.0)
    m /= safe[:, None, None]
    ux, uy = m[:, 1, 0], m[:, 0, 1]  # about the window's middle
    sxx = m[:, 2, 0] - ux * ux + 1.0 / 12.0
    syy = m[:, 0, 2] - uy * uy + 1.0 / 12.0
    sxy = m[:, 1, 1] - ux * uy
    tr = sxx + syy
    disc = np.sqrt(np.maximum((sxx - syy) ** 2 + 4.0 * sxy * sxy, 0.0))
    inertia = np.where(tr > 0, (tr - disc) / np.maximum(tr + disc, 1e-9), 0.0)
    circularity = area / np.maximum(2.0 * math.pi * tr, 1e-9)
    # sum |z|^2 z about the centroid, per unit area: (mu30 + mu12, mu21 + mu03)
    r2 = ux * ux + uy * uy
    mx = (
        m[:, 3, 0] + m[:, 1, 2] - ux * (3.0 * m[:, 2, 0] + m[:, 0, 2]) - 2.0 * uy * m[:, 1, 1] + 2.0 * ux * r2
    )
    my = (
        m[:, 0, 3] + m[:, 2, 1] - uy * (3.0 * m[:, 0, 2] + m[:, 2, 0]) - 2.0 * ux * m[:, 1, 1] + 2.0 * uy * r2
    )
    r_half = np.sqrt(area / math.pi)
    coma = np.hypot(mx, my) / np.maximum(r_half, 1.0) ** 3
    cx = (ux + mid).astype(np.float32)
    cy = (uy + mid).astype(np.float32)
    ex = coord[None, :] - cx[:, None]
    ey = coord[None, :] - cy[:, None]
    # Enclosing radius: the farthest pixel of each row is its first or last one (x^2 grows with |x|), so the
    # largest squared distance needs only those two per row, not a distance image (the same float32 values).
    rows = per_row[:, :, 0] > 0  # (K, S) rows holding region pixels
    first = bool_mask.argmax(axis=2)
    last = (size - 1) - bool_mask[:, :, ::-1].argmax(axis=2)
    at = np.arange(k)[:, None]
    x_first = ex[at, first]
    x_last = ex[at, last]
    d2_row = np.maximum(x_first * x_first, x_last * x_last) + ey * ey
    radius = np.sqrt(np.where(rows, d2_row, np.float32(0.0)).max(axis=1)) + 0.5
    fill = np.minimum(area / (math.pi * radius * radius), 1.0)
    edges = np.empty((k, 4), bool)
    edges[:, 0] = (rows & (first == 0)).any(axis=1)
    edges[:, 1] = (rows & (last == size - 1)).any(axis=1)
    edges[:, 2] = rows[:, 0]
    edges[:, 3] = rows[:, -1]
    return _Shape(
        area.astype(np.float32),
        cx,
        cy,
        edges,
        ex,
        ey,
        inertia.astype(np.float32),
        circularity.astype(np.float32),
        radius.astype(np.float32),
        fill.astype(np.float32),
        coma,
    )


def _weighted_mean(
    ww: np.ndarray, coord: np.ndarray, ones: np.ndarray, ux: np.ndarray, uy: np.ndarray
) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """Weighted centroids of (K, S, S) weights: (u, v, total weight, any weight); (ux, uy) where there is none."""
    m0 = ww.reshape(len(ww), -1).sum(axis=1)
    ok = m0 > 0
    m0 = np.where(ok, m0, 1.0)
    return (
        np.where(ok, (ones @ ww) @ coord / m0, ux),
        np.where(ok, (ww @ ones) @ coord / m0, uy),
        np.where(ok, m0, 0.0),
        ok,
    )


def _refine(
    raw: np.ndarray,
    x0: np.ndarray,
    y0: np.ndarray,
    image_hw: tuple[int, int],
    guess: np.ndarray,
    search_px: np.ndarray,
    config: BlobConfig,
    sigma: np.ndarray,
    spawn: list | None = None,
    slope: np.ndarray | None = None,
    tags: np.ndarray | None = None,
) -> _Refined:
    """Measure the region nearest each expected centre in its window (vectorised over windows of one size).

    Args:
        raw: (K, S, S) uint8 windows; x0, y0: (K,) their origins in the image; image_hw: the image's (H, W).
        guess: (K, 2) expected centres (u, v), image px.
        search_px: (K,) how far from the expected centre the region's peak may be (a soft preference), px.
        config: detector settings.
        sigma: (K,) the image noise, gray levels.
        slope: (K, 2) the background's gradient at each window (from the frame's fitted surface), gray levels per
            px; None: from the window's sides (noisier).
        spawn: if a list, the other regions in the windows (at their own window's cut, at least min_area_px)
            are appended to it as (u, v, half-extent, tag) rows in image px: candidates of their own (two markers
            whose soft edges merged into one candidate region); tag: tags[window] (e.g. its image), 0 if None.
    """
    k, size, _ = raw.shape
    h, w = image_hw
    coord = np.arange(size, dtype=np.float32)
    ones = np.ones(size, np.float32)
    mid = np.float32(0.5 * (size - 1))
    sigma = np.asarray(sigma, np.float32)
    idx = np.arange(k)

    win, s3 = _despeckle(raw, sigma)

    # Local background: a plane through the lower quartiles of the four sides (spots only add light, so a
    # neighbour covering up to three quarters of a side does not lift it), raised by the quartile's offset for
    # Gaussian noise (0.674 sigma). Its tilt is the frame's fitted surface's where given (thousands of grid
    # points, not one window's noisy sides), and the sides are levelled by it before their quartiles are taken.
    if slope is not None:
        gx, gy = np.asarray(slope[:, 0], np.float32), np.asarray(slope[:, 1], np.float32)
        along = coord - mid
        # (K, 4, S) top, bottom, left, right sides levelled by the tilt along them
        sides = np.empty((k, 4, size), np.float32)
        tilt_x, tilt_y = gx[:, None] * along[None, :], gy[:, None] * along[None, :]
        np.subtract(win[:, 0, :], tilt_x, out=sides[:, 0])
        np.subtract(win[:, -1, :], tilt_x, out=sides[:, 1])
        np.subtract(win[:, :, 0], tilt_y, out=sides[:, 2])
        np.subtract(win[:, :, -1], tilt_y, out=sides[:, 3])
    else:
        sides = np.stack([win[:, 0, :], win[:, -1, :], win[:, :, 0], win[:, :, -1]], axis=1)  # (K, 4, S)
    sides = np.sort(sides, axis=2)
    q = sides[:, :, size // 4].astype(np.float32) + (np.float32(0.674) * sigma)[:, None]
    top, bottom, left, right = q[:, 0], q[:, 1], q[:, 2], q[:, 3]
    b0 = 0.25 * (top + bottom + left + right)
    if slope is None:
        gx = (right - left) / np.float32(size - 1)
        gy = (bottom - top) / np.float32(size - 1)
    plane = (
        (b0 - gx * mid - gy * mid)[:, None, None]
        + (gx[:, None] * coord[None, :])[:, None, :]
        + (gy[:, None] * coord[None, :])[:, :, None]
    )
    sub = win - plane  # float32: intensity above the local background

    # Peak: the largest 3x3 mean, preferring the expected place (a brighter neighbour further off loses).
    gu = (guess[:, 0] - x0).astype(np.float32)
    gv = (guess[:, 1] - y0).astype(np.float32)
    inv = np.float32(-0.5) / np.asarray(search_px, np.float32) ** 2
    pref_x = np.exp(inv[:, None] * (coord[None, :] - gu[:, None]) ** 2)
    pref_y = np.exp(inv[:, None] * (coord[None, :] - gv[:, None]) ** 2)
    s3 = s3 - plane
    score = np.maximum(s3, 0.0)
    score *= pref_y[:, :, None] * pref_x[:, None, :]
    flat = score.reshape(k, -1).argmax(axis=1)
    py, px = np.divmod(flat, size)
    contrast = s3.reshape(k, -1)[idx, flat]

    if config.threshold_mode == "fixed":
        bright = win >= np.float32(config.threshold)
    else:
        bright = sub >= (np.float32(config.cut_fraction) * np.maximum(contrast, 1.0))[:, None, None]
    # Connected regions of all windows at once, side by side with an empty column between windows
    # (4-connected, so a thin dark bar across a spot splits it).
    # (Labels only: OpenCV's per-component statistics cost several times the labelling; the few windows that
    # need other regions' sizes label those again with statistics, below.)
    n_labels, labels = cv2.connectedComponents(_wide(bright.view(np.uint8), pad=1), connectivity=4)
    labels = _unwide(labels, k, pad=1)
    # The region is the one at the peak (any labelled pixel of its 3x3 neighbourhood).
    nby = np.minimum(np.maximum(py[:, None] + _NB[None, :, 0], 0), size - 1)
    nbx = np.minimum(np.maximum(px[:, None] + _NB[None, :, 1], 0), size - 1)
    own_label = labels[idx[:, None], nby, nbx].max(axis=1)
    found = own_label > 0
    own = labels == np.where(found, own_label, -1)[:, None, None]  # no region: no label matches
    ownf = own.astype(np.float32)

    # Shape of the region: area, second moments, enclosing radius.
    sh = _shape(ownf, coord, ones, own)
    area, cx, cy = sh.area, sh.cx, sh.cy
    inertia, circularity, radius, fill = sh.inertia, sh.circularity, sh.radius, sh.fill
    ex, ey = sh.ex, sh.ey
    img_left, img_right = x0 == 0, x0 + size == w
    img_top, img_bottom = y0 == 0, y0 + size == h
    e_left, e_right, e_top, e_bottom = sh.edges.T
    border = found & (
        (e_left & img_left) | (e_right & img_right) | (e_top & img_top) | (e_bottom & img_bottom)
    )
    cut_by_window = found & (
        (e_left & ~img_left) | (e_right & ~img_right) | (e_top & ~img_top) | (e_bottom & ~img_bottom)
    )
    bg_c = b0 + gx * (cx - mid) + gy * (cy - mid)
    nan = np.full(k, np.nan)
    out = _Refined(
        centroid=_pair(x0 + cx.astype(np.float64), y0 + cy.astype(np.float64)),
        area=area.astype(np.float64),
        peak=(bg_c + contrast).astype(np.float64),
        contrast=contrast.astype(np.float64),
        background=bg_c.astype(np.float64),
        radius=radius.astype(np.float64),
        inertia=inertia.astype(np.float64),
        circularity=circularity.astype(np.float64),
        fill=fill.astype(np.float64),
        window_radius=np.sqrt(area / math.pi).astype(np.float64) + 2.0,
        touching=np.zeros(k, bool),
        border=border,
        too_small=cut_by_window,
        found=found,
        coma=nan.copy(),
        asymmetry=nan.copy(),
        weight_sum=nan,
        slope=_pair(gx, gy),
    )
    # The centroid stage only for regions that pass the shape tests (and are whole in their window).
    passing = _passes(out, config) & ~cut_by_window
    # Windows holding another region: bright pixels that are not their own region's (every bright pixel is
    # labelled, and no region spans two windows).
    has_other = np.count_nonzero(bright.reshape(k, -1), axis=1) > area  # area: the own region's pixel count
    if spawn is not None and n_labels > k + 1 and passing.any() and (has_other & passing).any():
        # Other regions in the windows of regions that pass (two markers merged into one candidate; glare's
        # lobes are not candidates of their own): their sizes and centroids, from the components' statistics
        # (those windows labelled again, side by side in the same order, so the regions come in the same order).
        sel = np.flatnonzero(has_other & passing)
        _, lab_s, cc_stats, cc_centres = cv2.connectedComponentsWithStats(
            _wide(bright[sel].view(np.uint8), pad=1), connectivity=4
        )
        label_window = sel[cc_stats[:, cv2.CC_STAT_LEFT] // (size + 1)]  # the window each region is in
        area_of = cc_stats[:, cv2.CC_STAT_AREA]
        # the label of each window's own region in the new labelling (0 where it has none)
        own_s = np.zeros(len(cc_stats), bool)
        lab_s = _unwide(lab_s, len(sel), pad=1)
        own_s[lab_s[own[sel]]] = True
        own_s[0] = True  # the dark pixels and the columns between windows
        for lb in np.flatnonzero(~own_s & (area_of >= max(config.min_area_px, 1.0))):
            win = int(label_window[lb])
            wx = cc_centres[lb, 0] - int(np.searchsorted(sel, win)) * (size + 1)
            wy = cc_centres[lb, 1]
            r = math.sqrt(area_of[lb] / math.pi)
            if r + 1.0 <= min(wx, wy, size - 1 - wx, size - 1 - wy):  # whole in its window, not a slice
                spawn.append((x0[win] + wx, y0[win] + wy, r + 2.0, 0 if tags is None else int(tags[win])))
    go = np.flatnonzero(passing)
    if len(go) == 0:
        return out
    if len(go) < k:
        sh = _Shape(**{f: v[go] for f, v in vars(sh).items()})
        sub, own, ownf, labels = sub[go], own[go], ownf[go], labels[go]
        ex, ey, cx, cy = ex[go], ey[go], cx[go], cy[go]
        contrast, area, sigma = contrast[go], area[go], sigma[go]
        b0, gx, gy = b0[go], gx[go], gy[go]
    kk = len(go)
    r_half = np.sqrt(area / np.float32(math.pi))
    # Edge width between the 50 % and 80 % cuts: how far the soft edge reaches beyond the region.
    core = (sub >= (np.float32(0.8) * contrast)[:, None, None]) & own
    r_core = np.sqrt(np.count_nonzero(core.reshape(kk, -1), axis=1) / np.float32(math.pi))
    edge = np.maximum(r_half - r_core, 0.3)
    rw = r_half + 3.0 * edge + 1.5
    halo = rw - r_half
    reach = rw + halo
    floor = np.maximum(np.float32(config.weight_floor), np.float32(config.weight_sigmas) * sigma)

    # Other bright regions, specks of noise aside (a 2x2 opening removes them), and how near the nearest is
    # (only windows that hold another region at all pay for this).
    crowded = np.flatnonzero(has_other[go])
    other = np.zeros_like(own)
    near_other = np.full(kk, np.inf, np.float32)
    other_big = np.zeros_like(own)
    if len(crowded):
        other[crowded] = (labels[crowded] > 0) ^ own[crowded]
        ob = _unwide(
            cv2.morphologyEx(_wide(other[crowded].view(np.uint8)), cv2.MORPH_OPEN, _SQUARE2), len(crowded)
        )
        other_big[crowded] = ob.view(bool)
        near_other[crowded] = np.sqrt(
            (
                (ex[crowded] * ex[crowded])[:, None, :]
                + (ey[crowded] * ey[crowded])[:, :, None]
                + (~other_big[crowded]) * np.float32(1e9)
            )
            .reshape(len(crowded), -1)
            .min(axis=1)
        )

    # The rest works on a crop around the region that holds its weighting disc.
    crop = int(min(size, 2 * math.ceil(float(rw.max()) + 1.0) + 1))
    if crop < size:
        ox = np.minimum(np.maximum(np.rint(cx).astype(np.int64) - crop // 2, 0), size - crop)
        oy = np.minimum(np.maximum(np.rint(cy).astype(np.int64) - crop // 2, 0), size - crop)
        ii = np.arange(kk)

        def cut(a: np.ndarray) -> np.ndarray:
            # (K, S - C + 1, S - C + 1, C, C) view of every C x C crop of every window (no copy), then one gather
            a = np.ascontiguousarray(a)
            s0, s1, s2 = a.strides
            n = size - crop + 1
            return np.ndarray((kk, n, n, crop, crop), a.dtype, a, 0, (s0, s1, s2, s1, s2))[ii, oy, ox]

        sub_c, other_c, other_big_c = cut(sub), cut(other), cut(other_big)
    else:
        ox = oy = np.zeros(kk, np.int64)
        sub_c, other_c, other_big_c = sub, other, other_big
    cc = np.arange(crop, dtype=np.float32)
    ones_c = np.ones(crop, np.float32)
    lx, ly = cx - ox, cy - oy  # the region's centroid in crop coordinates
    d2c = ((cc[None, :] - lx[:, None]) ** 2)[:, None, :] + ((cc[None, :] - ly[:, None]) ** 2)[:, :, None]

    # The weighting disc stops where a neighbour's light above the weight floor (assumed to reach as far beyond
    # its region as this spot's does) would begin, so the neighbour adds no weight. The region is `touching`
    # when the two spots' 20 % contours would overlap.
    touching = np.zeros(kk, bool)
    near = np.flatnonzero(near_other < reach + 1.0)
    if len(near):
        within = (d2c[near] < (rw[near] * rw[near])[:, None, None]) & ~other_c[near]
        s_n = sub_c[near]
        r_floor = np.sqrt(
            np.count_nonzero((within & (s_n >= floor[near][:, None, None])).reshape(len(near), -1), axis=1)
            / np.float32(math.pi)
        )
        lvl20 = (np.float32(0.2) * contrast[near])[:, None, None]
        r_20 = np.sqrt(
            np.count_nonzero((within & (s_n >= lvl20)).reshape(len(near), -1), axis=1) / np.float32(math.pi)
        )
        rw[near] = np.minimum(rw[near], near_other[near] - np.maximum(r_floor - r_half[near], 0.5))
        touching[near] = near_other[near] < 2.0 * np.maximum(r_20, r_half[near]) - r_half[near] + 0.5
    rw = np.maximum(rw, r_half + 0.5).astype(np.float32)

    # Weighted centroid: intensity above the background minus the floor (other regions' pixels left out), over
    # a soft-edged disc about the region's centroid.
    weight = sub_c - floor[:, None, None]
    np.maximum(weight, 0.0, out=weight)
    if len(crowded):
        weight *= ~other_big_c
    rho = np.sqrt(d2c)
    np.subtract((rw + np.float32(0.5))[:, None, None], rho, out=rho)
    np.maximum(rho, 0.0, out=rho)
    np.minimum(rho, 1.0, out=rho)
    ww = weight * rho
    lux, luy, m0, ok = _weighted_mean(ww, cc, ones_c, lx, ly)
    ux, uy = lux + ox, luy + oy

    # A dark occluder (the needle) cutting the spot makes it lopsided, which no model of an unhidden marker is.
    # Two measures, both zero for any point-symmetric spot (disc, Gaussian, motion streak):
    # - coma: the region's third moments, |sum |z|^2 z| / (A r^3) (z = offset from its centroid as a complex
    #   number): a cut through the bright core;
    # - asymmetry: the weights against their point reflection about the centroid (bilinear), squared
    #   differences over the noise (2 sigma^2 per pixel) plus an allowance for interpolating across steep edges
    #   (0.2 |grad w|^2): a cut through the soft edge only, where the core stays whole.
    coma = sh.coma
    asymmetry = _asymmetry(ww, lux, luy, sigma)
    touching |= (coma > config.max_coma) | (asymmetry > config.max_asymmetry)

    # The weighting disc, and any neighbour whose soft edge could reach into it (out to rw + halo), must lie in
    # the window (unless the window's edge is the image's): else refine again in a larger window.
    xg, yg = x0[go], y0[go]
    too_small = (
        ((np.floor(ux - reach) < 0) & (xg > 0))
        | ((np.ceil(ux + reach) > size - 1) & (xg + size < w))
        | ((np.floor(uy - reach) < 0) & (yg > 0))
        | ((np.ceil(uy + reach) > size - 1) & (yg + size < h))
    )
    bg_u = b0 + gx * (ux - mid) + gy * (uy - mid)
    out.centroid[go, 0] = xg + ux.astype(np.float64)
    out.centroid[go, 1] = yg + uy.astype(np.float64)
    out.background[go] = bg_u
    out.peak[go] = bg_u + contrast
    out.window_radius[go] = rw
    out.touching[go] = touching
    out.too_small[go] = too_small
    out.coma[go] = coma
    out.asymmetry[go] = asymmetry
    out.weight_sum[go] = m0
    return out


def _size_class(extent: np.ndarray) -> np.ndarray:
    """Index into _SIZES of the smallest window side >= extent (len(_SIZES) where none is large enough)."""
    return np.searchsorted(np.asarray(_SIZES), np.ceil(extent), side="left")


def _candidates(image: np.ndarray, config: BlobConfig, stats: FrameStats, bg_map: np.ndarray | None):
    """Bright regions of the frame: (centres (N, 2), half extents (N,), pixel counts (N,)), largest first."""
    if config.threshold_mode == "fixed":
        _, binary = cv2.threshold(image, int(config.threshold) - 1, 255, cv2.THRESH_BINARY)
    elif bg_map is None:
        level = min(stats.background + stats.background_span + stats.seed_level, 255.0)
        _, binary = cv2.threshold(image, int(math.ceil(level)) - 1, 255, cv2.THRESH_BINARY)
    else:
        seed = cv2.add(bg_map, int(math.ceil(stats.seed_level)))
        binary = cv2.compare(image, seed, cv2.CMP_GE)
    contours, _ = cv2.findContours(binary, cv2.RETR_EXTERNAL, cv2.CHAIN_APPROX_SIMPLE)
    if not contours:
        return np.zeros((0, 2)), np.zeros(0), np.zeros(0), binary
    lengths = np.fromiter((len(c) for c in contours), dtype=np.int64, count=len(contours))
    pts = np.concatenate(contours).reshape(-1, 2).astype(np.float64)
    starts = np.concatenate([[0], np.cumsum(lengths)[:-1]])
    lo = np.minimum.reduceat(pts, starts, axis=0)
    hi = np.maximum.reduceat(pts, starts, axis=0)
    # Shoelace area of each contour polygon (through boundary-pixel centres) ...
    nxt = np.empty_like(pts)
    nxt[:-1] = pts[1:]
    nxt[starts + lengths - 1] = pts[starts]
    cross = pts[:, 0] * nxt[:, 1] - nxt[:, 0] * pts[:, 1]
    poly = 0.5 * np.abs(np.add.reduceat(cross, starts))
    # ... plus about half a pixel all round (the pixel-edge outline): the region's pixel count, roughly.
    perim = np.add.reduceat(np.hypot(*(nxt - pts).T), starts)
    count = poly + 0.5 * perim + 1.0
    centres = 0.5 * (lo + hi)
    half = 0.5 * (hi - lo).max(axis=1) + 0.5
    order = np.argsort(-count, kind="stable")
    return centres[order], half[order], count[order], binary


def _shape_tests(r: _Refined, config: BlobConfig) -> tuple[tuple[np.ndarray, str], ...]:
    """The tests a refined region must pass, in order: ((K,) bool failed, name) each."""
    return (
        (r.border & bool(config.reject_border), "border"),
        (r.area < config.min_area_px, "small"),
        (r.area > config.max_area_px, "large"),
        (r.contrast < config.min_peak_contrast, "faint"),
        (r.inertia < config.min_inertia_ratio, "inertia"),
        ((r.circularity < config.min_circularity) | (r.circularity > config.max_circularity), "circularity"),
        (r.fill < config.min_fill, "fill"),
    )


def _reasons(r: _Refined, config: BlobConfig) -> np.ndarray:
    """(K,) object array: why each refined region fails ("" = it passes every test); the first failed test."""
    reason = np.full(len(r.found), "", dtype=object)
    reason[~r.found] = "no region"
    for failed, name in _shape_tests(r, config):
        reason[(reason == "") & failed] = name
    return reason


def _passes(r: _Refined, config: BlobConfig) -> np.ndarray:
    """(K,) bool: the refined region passes every test of `_reasons` (the same tests, without the reasons)."""
    ok = r.found.copy()
    for failed, _name in _shape_tests(r, config):
        ok &= ~failed
    return ok


def _assemble(
    parts: list[tuple[np.ndarray, _Refined]],
    config: BlobConfig,
    rejected: list,
    noise_sigma: float = math.nan,
) -> tuple[Blobs, np.ndarray]:
    """(Blobs of the regions passing every test, in candidate order, with the image's noise_sigma; (K,) their
    candidate indices)."""
    kept: list[tuple[np.ndarray, _Refined, np.ndarray]] = []
    for sel, r in parts:
        reason = _reasons(r, config)
        bad = reason != ""
        if bad.any():
            rejected.append(
                (
                    r.centroid[bad],
                    tuple(reason[bad]),
                    r.area[bad],
                    r.peak[bad],
                    r.radius[bad],
                    r.inertia[bad],
                    r.circularity[bad],
                    r.fill[bad],
                )
            )
        if (~bad).any():
            kept.append((sel[~bad], r, ~bad))
    rej = _rejected_from(rejected)
    if not kept:
        return replace(Blobs.empty(), rejected=rej, noise_sigma=noise_sigma), np.zeros(0, np.int64)
    index = np.concatenate([s for s, _, _ in kept])
    perm = np.argsort(index, kind="stable")
    # One region reached from two candidates (a noisy spot's seed split in two) is one blob: keep the first.
    cents = np.concatenate([r.centroid[m] for _, r, m in kept])[perm]
    if len(cents) > 1:
        d = np.linalg.norm(cents[:, None] - cents[None], axis=2)
        dup = np.any(np.triu(d < 1.0, 1), axis=0)
        perm = perm[~dup]

    columns = {
        field: np.concatenate([getattr(r, name)[m] for _, r, m in kept])[perm]
        for field, name in _BLOB_OF_REFINED
    }
    # every column is already a float64 (bool for touching) array of its final shape: no checks needed
    return Blobs.trusted(**columns, noise_sigma=float(noise_sigma), rejected=rej), index[perm]


# Blobs field <- _Refined field, for every per-blob column of Blobs.
_BLOB_OF_REFINED = (
    ("centroids_px", "centroid"),
    ("area_px", "area"),
    ("circularity", "circularity"),
    ("fill", "fill"),
    ("radius_px", "radius"),
    ("touching", "touching"),
    ("peak", "peak"),
    ("background", "background"),
    ("inertia_ratio", "inertia"),
    ("weight_radius_px", "window_radius"),
    ("weight_sum", "weight_sum"),
    ("background_slope", "slope"),
    ("asymmetry", "asymmetry"),
)


def _of_image(parts: list[tuple[np.ndarray, _Refined]], which: np.ndarray, i: int) -> list:
    """The (candidate indices, refined regions) of `parts` that are in image i (parts without any left out)."""
    out = []
    for sel, r in parts:
        mine = which[sel] == i
        if mine.any():
            out.append((sel[mine], r.take(mine)))
    return out


def _rejected_from(rows: list) -> RejectedRegions:
    if not rows:
        return RejectedRegions.empty()
    cols = list(zip(*rows, strict=True))
    return RejectedRegions(
        centroids_px=np.concatenate(cols[0]),
        reason=tuple(r for part in cols[1] for r in part),
        area_px=np.concatenate(cols[2]),
        peak=np.concatenate(cols[3]),
        radius_px=np.concatenate(cols[4]),
        inertia_ratio=np.concatenate(cols[5]),
        circularity=np.concatenate(cols[6]),
        fill=np.concatenate(cols[7]),
    )


def _refine_all(
    images: tuple[np.ndarray, ...],
    which: np.ndarray,
    centres: np.ndarray,
    extent: np.ndarray,
    search: np.ndarray,
    config: BlobConfig,
    sigmas: tuple[float, ...],
    spawn: list | None = None,
    coarse: bool = False,
    slopes: np.ndarray | None = None,
) -> list[tuple[np.ndarray, _Refined]]:
    """Refine every centre (in image `which`, all images the same size) in the smallest window class that holds
    `extent` (full window side, px), all windows of a class in one batch whatever their image; regions that turn
    out larger than their window are refined again in a larger class. Returns [(candidate indices, _Refined)].
    With `spawn`, other regions seen in the windows are appended to it, tagged with their image (see `_refine`).
    slopes: (N, 2) the background's gradient at each centre (None: from the windows)."""
    parts: list[tuple[np.ndarray, _Refined]] = []
    hw = images[0].shape
    largest = int(min(hw)) if min(hw) % 2 else int(min(hw)) - 1
    ids = np.arange(len(centres))
    if coarse:
        full = np.asarray(_FULL_SIZES)
        pick = full[np.minimum(np.searchsorted(full, np.ceil(extent), side="left"), len(full) - 1)]
        cls = np.searchsorted(np.asarray(_SIZES), pick)
    else:
        cls = np.minimum(_size_class(extent), len(_SIZES) - 1)
    cls = _merge_classes(cls)
    sig = np.asarray(sigmas, np.float32)
    for _attempt in range(3):
        retry: list[tuple[np.ndarray, np.ndarray, np.ndarray]] = []
        for c in np.unique(cls):
            sel = np.flatnonzero(cls == c)
            size = min(_SIZES[int(c)], largest)
            order, raws, xs, ys = [], [], [], []
            for i, img in enumerate(images):
                mine = sel[which[ids[sel]] == i]
                if len(mine):
                    raw, x0, y0 = _gather(img, centres[mine], size)
                    order.append(mine)
                    raws.append(raw)
                    xs.append(x0)
                    ys.append(y0)
            sel = np.concatenate(order)
            image_of = which[ids[sel]]
            raw = np.concatenate(raws) if len(raws) > 1 else raws[0]
            x0 = np.concatenate(xs) if len(xs) > 1 else xs[0]
            y0 = np.concatenate(ys) if len(ys) > 1 else ys[0]
            r = _refine(
                raw,
                x0,
                y0,
                hw,
                centres[sel],
                search[sel],
                config,
                sig[image_of],
                spawn,
                None if slopes is None else slopes[ids[sel]],
                image_of,
            )
            again = r.too_small & (c + 1 < len(_SIZES)) & (size < largest)
            if again.any():
                # the next class that holds the weighting disc and its neighbours' reach about the centroid found
                need = 2.0 * (2.0 * r.window_radius[again] + 2.0) + 1.0
                retry.append((ids[sel][again], r.centroid[again], np.maximum(_size_class(need), c + 1)))
                r = r.take(~again)
                sel = sel[~again]
            parts.append((ids[sel], r))
        if not retry:
            break
        ids = np.concatenate([t[0] for t in retry])
        centres = np.concatenate([t[1] for t in retry])
        search = np.full(len(ids), 2.0)
        cls = np.minimum(np.concatenate([t[2] for t in retry]), len(_SIZES) - 1)
    return parts


# A refinement batch costs about as much in fixed overhead (a few hundred numpy calls) as this many window pixels
# do in passes over them (measured: ~0.4 ms per batch, ~70 ns per window pixel).
_BATCH_PIXELS = 5000


def _merge_classes(cls: np.ndarray) -> np.ndarray:
    """Window classes with few windows moved up into the next class used, when refining them in larger windows
    costs less than a batch of their own (see _BATCH_PIXELS)."""
    cls = np.asarray(cls).copy()
    used = np.unique(cls)
    for a, b in zip(used[:-1], used[1:], strict=True):
        mine = cls == a
        if int(mine.sum()) * (_SIZES[int(b)] ** 2 - _SIZES[int(a)] ** 2) < _BATCH_PIXELS:
            cls[mine] = b
    return cls


def detect_blobs(image: np.ndarray, config: BlobConfig = BlobConfig()) -> Blobs:
    """Find bright, round, filled blobs and their intensity-weighted sub-pixel centroids (the whole frame).

    Args:
        image: (H, W) uint8 grayscale IR image.
        config: thresholds and filters.
    Returns:
        Blobs (K entries, largest region first) that passed every filter, with `rejected` filled.
    Raises:
        ValueError: image is not a 2-D uint8 array.
    """
    return detect_frames((image,), config)[0]


def detect_frames(
    images: tuple[np.ndarray, ...],
    config: BlobConfig = BlobConfig(),
    *,
    known: tuple[np.ndarray, ...] | None = None,
) -> tuple[Blobs, ...]:
    """`detect_blobs` on several images (e.g. a stereo pair) at once: each image's candidates are found on its
    own, and all images' candidates refined together (one batch per window class instead of one per image).

    Args:
        images: (H, W) uint8 images of one size.
        config: thresholds and filters.
        known: per image, (N_i, 3) spots measured elsewhere as (u, v, reach px) rows (e.g. markers the window
            tracker has just re-measured): a candidate region centred on one and no larger than its reach is that
            spot, and is not refined (nor returned); None: none known.
    Returns:
        Per image, Blobs (largest region first) that passed every filter, with `rejected` filled.
    Raises:
        ValueError: an image is not a 2-D uint8 array, or the images differ in size.
    """
    if len({getattr(img, "shape", None) for img in images}) > 1:
        raise ValueError(f"images: expected the same size, got {[getattr(i, 'shape', None) for i in images]}")
    n_img = len(images)
    sigmas, slopes, rejected, all_stats = [], [], [[] for _ in images], []
    cand_c, cand_e, cand_s, cand_w = [], [], [], []
    for i, image in enumerate(images):
        stats, bg_map = frame_stats(image, config)
        all_stats.append(stats)
        sigmas.append(stats.noise_sigma)
        centres, half, count, _ = _candidates(image, config, stats, bg_map)
        if len(centres) == 0:
            continue
        # Hot pixels and noise specks (far below the smallest area) and huge glare are dropped unrefined.
        small = count < 0.5 * config.min_area_px
        extent = 2.0 * (1.3 * half + 2.0 + config.margin_px) + 1.0
        large = (count > 4.0 * config.max_area_px) | (extent > _LARGEST)
        # A seed region filling less than a quarter of the disc its size spans (a streak, a spray of glare) cannot
        # hold a marker's 50 % region filling min_fill of its circle: dropped before refinement.
        sparse = (count < 0.25 * math.pi * half * half) & (
            min(config.min_fill, config.min_inertia_ratio) > 0.3
        )
        sparse &= ~small & ~large
        for mask, name in ((small, "small"), (large & ~small, "large"), (sparse, "fill")):
            if mask.any():
                nan = np.full(int(mask.sum()), np.nan)
                rejected[i].append(
                    (centres[mask], (name,) * int(mask.sum()), count[mask], nan, half[mask], nan, nan, nan)
                )
        go = ~small & ~large & ~sparse
        if known is not None and len(known[i]) and go.any():
            go &= ~_explained(centres, half, np.asarray(known[i], dtype=np.float64).reshape(-1, 3))
        keep = np.flatnonzero(go)[: config.max_blobs]
        cand_c.append(centres[keep])
        cand_e.append(extent[keep])
        cand_s.append(half[keep] + 2.0)
        cand_w.append(np.full(len(keep), i, np.int64))
        slopes.append(stats.slope_at(centres[keep]))
    if not cand_c or sum(len(c) for c in cand_c) == 0:
        return tuple(_assemble([], config, rejected[i], sigmas[i])[0] for i in range(n_img))
    centres = np.concatenate(cand_c)
    which = np.concatenate(cand_w)
    spawn: list = []
    parts = _refine_all(
        tuple(images),
        which,
        centres,
        np.concatenate(cand_e),
        np.concatenate(cand_s),
        config,
        tuple(sigmas),
        spawn,
        coarse=True,
        slopes=np.concatenate(slopes),
    )
    # Regions a candidate's window showed beside its own (e.g. two markers merged at the candidate cut) that no
    # candidate has found: candidates of their own, refined once more.
    if spawn:
        extra = np.array(spawn, dtype=np.float64)
        keep_e = np.ones(len(extra), bool)
        for i in range(n_img):
            mine = extra[:, 3] == i
            if not mine.any():
                continue
            hit = [(r, r.found & (which[sel] == i)) for sel, r in parts]  # regions found in image i
            found = [r.centroid[h] for r, h in hit]
            found_r = [np.sqrt(r.area[h] / math.pi) for r, h in hit]
            spots = [np.concatenate(found)] if found else []
            radii = [np.concatenate(found_r)] if found_r else []
            if known is not None and len(known[i]):
                kn = np.asarray(known[i], dtype=np.float64).reshape(-1, 3)
                spots.append(kn[:, :2])
                radii.append(kn[:, 2])
            idx = np.flatnonzero(mine)
            if spots and sum(len(a) for a in spots):
                f, fr = np.concatenate(spots), np.concatenate(radii)
                d = np.linalg.norm(extra[idx, None, :2] - f[None], axis=2) - fr[None]
                keep_e[idx[d.min(axis=1) <= 0.0]] = False  # inside a region already found or known
            # one candidate per region seen from several windows
            idx = idx[keep_e[idx]]
            idx = idx[np.lexsort((extra[idx, 1], extra[idx, 0]))]
            for a, j in enumerate(idx):
                if keep_e[j]:
                    close = np.linalg.norm(extra[idx[a + 1 :], :2] - extra[j, :2], axis=1) < 2.0
                    keep_e[idx[a + 1 :][close]] = False
        extra = extra[keep_e]
        if len(extra):
            n0 = len(centres)
            ew = extra[:, 3].astype(np.int64)
            slope_e = np.zeros((len(extra), 2))
            for i in range(n_img):
                mine = ew == i
                if mine.any():
                    slope_e[mine] = all_stats[i].slope_at(extra[mine, :2])
            more = _refine_all(
                tuple(images),
                ew,
                extra[:, :2],
                2.0 * (1.4 * extra[:, 2] + 3.0 + config.margin_px) + 1.0,
                extra[:, 2],
                config,
                tuple(sigmas),
                slopes=slope_e,
            )
            parts += [(sel + n0, r) for sel, r in more]
            which = np.concatenate([which, ew])
    return tuple(
        _assemble(_of_image(parts, which, i), config, rejected[i], sigmas[i])[0] for i in range(n_img)
    )


def _explained(centres: np.ndarray, half: np.ndarray, known: np.ndarray) -> np.ndarray:
    """(N,) bool: candidate regions (centres, half extents) that are one of the known spots (u, v, reach): centred
    on it (within a quarter of its reach plus 1.5 px) and no larger than its reach plus 2 px (a known marker merged
    with a new neighbour is larger, or centred between them, and is refined)."""
    d = np.linalg.norm(centres[:, None, :] - known[None, :, :2], axis=2)
    reach = known[None, :, 2]
    return np.any((d <= 0.25 * reach + 1.5) & (half[:, None] <= reach + 2.0), axis=1)


@dataclass(frozen=True)
class WindowCheck:
    """A quick re-measurement of known spots in windows (`check_windows`), for the window tracker.

    Everything comes from the moments (orders 0-3) of one weight image per window: the intensity above the spot's
    last background plane minus the weight floor, over its last weighting disc about the centroid.

    Attributes:
        centroids_px: (K, 2) weighted centroids, px.
        weight_sum: (K,) sum of the weights (the spot's light above the floor).
        spread_px2: (K,) weighted mean squared distance from the centroid, px^2 (the spot's size).
        anisotropy: (K, 2) ((mu20 - mu02), 2 mu11) / spread of the weighted second moments (0 for a round spot;
            its length is 1 - 2 / (1 + 1 / elongation) ... i.e. grows as the spot gets longer).
        coma: (K,) |sum w |z|^2 z| / (sum w * spread^1.5): third-moment lopsidedness of the weights (0 for any
            point-symmetric spot).
        peak, background: (K,) the brightest 3x3 mean within 2 px of the centroid, and the background plane there.
        whole: (K,) bool: light in the disc, and the disc inside its window and the image.
    """

    centroids_px: np.ndarray
    weight_sum: np.ndarray
    spread_px2: np.ndarray
    anisotropy: np.ndarray
    coma: np.ndarray
    peak: np.ndarray
    background: np.ndarray
    whole: np.ndarray

    def __len__(self) -> int:
        return len(self.centroids_px)


@lru_cache(maxsize=32)
def _powers(size: int) -> np.ndarray:
    """(S, 4) float32 [1, t, t^2, t^3] of the window's pixel coordinates t, centred on the window's middle."""
    t = np.arange(size, dtype=np.float64) - 0.5 * (size - 1)
    out = np.stack([np.ones_like(t), t, t * t, t * t * t], axis=1).astype(np.float32)
    out.setflags(write=False)
    return out


def _gather_wide(
    images: tuple[np.ndarray, ...], which: np.ndarray, centres: np.ndarray, size: int
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """The S x S windows of images[which[k]] about centres[k] (clamped inside the image) side by side in one wide
    (S, K, S) uint8 array (window k in [:, k, :]), and their origins x0, y0 (K,)."""
    n = len(centres)
    h, w = images[0].shape
    x0, y0 = _origins(centres, size, h, w)
    if len(images) == 1:
        return np.ascontiguousarray(_windows_of(images[0], size)[y0, x0].transpose(1, 0, 2)), x0, y0
    if (which[1:] >= which[:-1]).all():  # in image order (the tracker's): one slice per image
        bounds = np.searchsorted(which, np.arange(len(images) + 1)).tolist()
        parts = [
            _windows_of(img, size)[y0[a:b], x0[a:b]].transpose(1, 0, 2)
            for img, a, b in zip(images, bounds[:-1], bounds[1:], strict=True)
            if b > a
        ]
        return np.concatenate(parts, axis=1), x0, y0
    wide = np.empty((size, n, size), np.uint8)
    for i, img in enumerate(images):
        mine = np.flatnonzero(which == i)
        wide[:, mine, :] = _windows_of(img, size)[y0[mine], x0[mine]].transpose(1, 0, 2)
    return wide, x0, y0


def window_contrast(
    images: tuple[np.ndarray, ...],
    which: np.ndarray,
    centres_px: np.ndarray,
    size: int,
    background: np.ndarray | None = None,
) -> np.ndarray:
    """(K,) how far the brightest 3x3 mean of each S x S window rises above `background` (K,) gray levels (None:
    above the window's darkest 3x3 mean): a cheap test whether there is anything to refine in a window at all."""
    c = np.asarray(centres_px, dtype=np.float64).reshape(-1, 2)
    n = len(c)
    if n == 0:
        return np.zeros(0)
    h, w = images[0].shape
    size = int(min(size, min(h, w) - 1 + min(h, w) % 2))
    wide, _, _ = _gather_wide(images, np.asarray(which, np.int64).reshape(n), c, size)
    s3 = cv2.blur(wide.reshape(size, n * size), (3, 3), borderType=cv2.BORDER_REPLICATE).reshape(
        size, n, size
    )
    peak = s3.max(axis=(0, 2)).astype(np.float64)
    return peak - (s3.min(axis=(0, 2)) if background is None else np.asarray(background, np.float64))


# How far (px) a spot may be from its prediction for the quick re-measurement (its window holds the weighting
# disc anywhere within this); farther, it is measured in full.
QUICK_MARGIN_PX = 1.5


def check_windows(
    images: tuple[np.ndarray, ...],
    which: np.ndarray,
    centres_px: np.ndarray,
    weight_radius_px: np.ndarray,
    background: np.ndarray,
    config: BlobConfig,
    *,
    noise_sigmas: tuple[float, ...],
    margin_px: float = QUICK_MARGIN_PX,
) -> WindowCheck:
    """Re-measure known spots quickly, all images' windows in one batch: the window tracker accepts a marker from
    this when its light, size and shape also match its last full measurement, and refines it in full
    (`detect_in_windows`) otherwise.

    A few whole-window passes (gather, hot pixels, the weights, the disc, one product with the coordinate powers)
    instead of the full refinement's hundred: no connected components, no region, no neighbour search. The disc is
    centred on the prediction, and once more on the centroid when that is more than 0.2 px away (the disc's edge
    lies where the spot's light is below the floor, so a small offset moves nothing).

    Args:
        images: (H, W) uint8 images of one size; which: (K,) the image of each window.
        centres_px: (K, 2) where the spots are expected (their predictions), px.
        weight_radius_px: (K,) their weighting-disc radii (from the last full measurement), px.
        background: (K, 5) their last local background: level at (u, v), slope (gu, gv) gray levels per px.
        config: detector settings (weight floor, hot-pixel rule).
        noise_sigmas: each image's noise, gray levels.
        margin_px: how far the spot may be from its prediction with its disc still inside the window, px.
    """
    c = np.asarray(centres_px, dtype=np.float64).reshape(-1, 2)
    n = len(c)
    if n == 0:
        z = np.zeros(0)
        return WindowCheck(np.zeros((0, 2)), z, z, np.zeros((0, 2)), z, z, z, np.zeros(0, bool))
    which = np.asarray(which, dtype=np.int64).reshape(-1)
    which = which if len(which) == n else np.broadcast_to(which, (n,))
    rw = np.asarray(weight_radius_px, dtype=np.float64).reshape(-1)
    rw = rw if len(rw) == n else np.broadcast_to(rw, (n,))
    bg = np.asarray(background, dtype=np.float64).reshape(n, 5)
    return _check_batch(images, which, c, rw, bg, config, noise_sigmas, margin_px)


def _check_batch(
    images: tuple[np.ndarray, ...],
    which: np.ndarray,
    c: np.ndarray,
    rw: np.ndarray,
    bg: np.ndarray,
    config: BlobConfig,
    noise_sigmas: tuple[float, ...],
    margin_px: float,
) -> WindowCheck:
    """`check_windows` on windows of one size (the largest disc's), all images in one batch (two batches for
    windows of different sizes cost more than the pixels they save)."""
    n = len(c)
    h, w = images[0].shape
    size = int(min(2 * math.ceil(float(rw.max()) + margin_px) + 1, min(h, w) - 1 + min(h, w) % 2))
    wide, x0, y0 = _gather_wide(images, which, c, size)
    flat = wide.reshape(size, n * size)  # OpenCV's filters are fast on one wide image; a 3x3 filter mixes
    # neighbouring windows only in their first and last columns, outside every disc
    sigma = np.asarray(noise_sigmas, np.float64)[which]

    # Hot pixels (brighter than all eight neighbours by 6 sigma and 30 gray levels) take their brightest
    # neighbour's value.
    ring = cv2.dilate(flat, _RING)
    spike = cv2.subtract(flat, ring)
    level = np.minimum(np.maximum(6.0 * sigma, 30.0), 255.0).astype(np.uint8)
    if (level == level[0]).all():
        hot = cv2.compare(spike, int(level[0]), cv2.CMP_GT)
        if cv2.countNonZero(hot):
            cv2.copyTo(ring, hot, flat)
    else:
        hot = spike.reshape(size, n, size) > level[None, :, None]
        if hot.any():
            np.copyto(wide, ring.reshape(size, n, size), where=hot)

    # Weights: intensity above the last background plane minus the floor (window coordinates t about the middle).
    pw = _powers(size)
    t = pw[:, 1].astype(np.float64)
    mid = 0.5 * (size - 1)
    gx, gy = bg[:, 3], bg[:, 4]
    at_mid = bg[:, 0] + gx * (x0 + mid - bg[:, 1]) + gy * (y0 + mid - bg[:, 2])  # the plane at the middle
    floor = np.maximum(config.weight_floor, config.weight_sigmas * sigma)
    along_x = ((at_mid + floor)[:, None] + gx[:, None] * t[None, :]).astype(np.float32).reshape(1, n * size)
    weight = np.subtract(flat, along_x, dtype=np.float32)
    if float(np.abs(gy).max()) * mid > 0.05:  # the plane's tilt along y (a twentieth of a gray level: none)
        weight.reshape(size, n, size)[...] -= (gy[None, :] * t[:, None]).astype(np.float32)[:, :, None]
    cv2.threshold(weight, 0.0, 0.0, cv2.THRESH_TOZERO, dst=weight)

    # The soft-edged disc (rw^2 - d^2) / (2 rw) + 1/2, clipped to 0..1 (1/2 at d = rw, a ramp about a px wide).
    ux = c[:, 0] - x0 - mid
    uy = c[:, 1] - y0 - mid
    inv = 0.5 / rw
    top = 0.5 * rw + 0.5
    for _pass in range(2):
        ex = t[None, :] - ux[:, None]
        ey = t[:, None] - uy[None, :]
        disc = np.subtract(  # (S, K, S): along x per window minus along y per row (broadcast, not repeated)
            (top[:, None] - inv[:, None] * ex * ex).astype(np.float32)[None, :, :],
            (inv[None, :] * ey * ey).astype(np.float32)[:, :, None],
        ).reshape(size, n * size)
        cv2.threshold(disc, 0.0, 0.0, cv2.THRESH_TOZERO, dst=disc)
        cv2.min(disc, 1.0, dst=disc)
        disc *= weight
        # sum over x of w x^a for every row and window, then over y with y^b: (K, 4, 4) = sum w x^a y^b
        per_row = (disc.reshape(size * n, size) @ pw).reshape(size, n * 4)
        m = (per_row.T @ pw).reshape(n, 4, 4).astype(np.float64)
        m00 = m[:, 0, 0].copy()
        lit = m00 > 0
        safe = np.where(lit, m00, 1.0)
        cx = np.where(lit, m[:, 1, 0] / safe, ux)
        cy = np.where(lit, m[:, 0, 1] / safe, uy)
        moved = float(np.max(np.abs(cx - ux) + np.abs(cy - uy)))
        ux, uy = cx, cy
        if moved <= 0.2:
            break
    # Central moments about the centroid (of the last pass's weights).
    m /= safe[:, None, None]
    mu20 = m[:, 2, 0] - cx * cx
    mu02 = m[:, 0, 2] - cy * cy
    mu11 = m[:, 1, 1] - cx * cy
    m21, m12 = m[:, 2, 1], m[:, 1, 2]
    coma_x = (
        m[:, 3, 0]
        + m12
        - cx * (3.0 * m[:, 2, 0] + m[:, 0, 2])
        - 2.0 * cy * m[:, 1, 1]
        + 2.0 * cx * (cx * cx + cy * cy)
    )
    coma_y = (
        m[:, 0, 3]
        + m21
        - cy * (3.0 * m[:, 0, 2] + m[:, 2, 0])
        - 2.0 * cx * m[:, 1, 1]
        + 2.0 * cy * (cx * cx + cy * cy)
    )
    spread = np.maximum(mu20 + mu02, 1e-9)

    # Peak: the 3x3 mean at the centroid's pixel (from the despeckled windows).
    px = np.minimum(np.maximum(np.rint(mid + cx).astype(np.int64), 1), size - 2)
    py = np.minimum(np.maximum(np.rint(mid + cy).astype(np.int64), 1), size - 2)
    three = np.arange(-1, 2)
    peak = wide[
        (py[:, None] + three)[:, :, None], np.arange(n)[:, None, None], (px[:, None] + three)[:, None, :]
    ]
    u, v = x0 + mid + cx, y0 + mid + cy
    whole = (
        lit
        & (np.abs(cx) + rw <= mid)
        & (np.abs(cy) + rw <= mid)
        & (u >= rw + 1.0)
        & (v >= rw + 1.0)
        & (u + rw + 1.0 <= w - 1.0)
        & (v + rw + 1.0 <= h - 1.0)
    )
    return WindowCheck(
        centroids_px=_pair(u, v),
        weight_sum=m00,
        spread_px2=spread,
        anisotropy=_pair(mu20 - mu02, 2.0 * mu11) / spread[:, None],
        coma=np.hypot(coma_x, coma_y) / spread**1.5,
        peak=peak.reshape(n, 9).mean(axis=1),
        background=at_mid + gx * cx + gy * cy,
        whole=whole,
    )


def detect_in_windows(
    images: tuple[np.ndarray, ...],
    which: np.ndarray,
    centres_px: np.ndarray,
    reach_px: np.ndarray,
    config: BlobConfig = BlobConfig(),
    *,
    search_px: np.ndarray | float = 4.0,
    noise_sigmas: tuple[float, ...] | None = None,
    slopes: np.ndarray | None = None,
) -> tuple[tuple[Blobs, np.ndarray], ...]:
    """Refine the regions expected at `centres_px` only (no full-frame search), all images' windows in one
    batch: the window tracker's detector (`tracking.stereo.track_stereo`).

    Args:
        images: (H, W) uint8 images, all the same size (e.g. the left and right image of a pair).
        which: (K,) int: the image each window is in.
        centres_px: (K, 2) predicted centres, px.
        reach_px: (K,) how far from its centre a region's weighting disc and its neighbours' reach went last
            time, px (the window is sized from it).
        config: detector settings (the same tests as `detect_blobs`).
        search_px: how far from the prediction the region may be, px (scalar or (K,)).
        noise_sigmas: each image's noise, gray levels (None: measured on a sparse grid of each image).
        slopes: (K, 2) the background's gradient at each window, gray levels per px (e.g. from the last full
            measurement); None: from each image's fitted background surface.
    Returns:
        Per image: (Blobs of its windows whose region passed every test, in window order; (K_i,) int index into
        the K windows of each blob). Regions rejected (or not found) are in each `Blobs.rejected`.
    """
    for img in images:
        _check_image(img)
    if len({img.shape for img in images}) > 1:
        raise ValueError(f"images: expected the same size, got {[img.shape for img in images]}")
    c = np.asarray(centres_px, dtype=np.float64).reshape(-1, 2)
    n = len(c)
    which = np.broadcast_to(np.asarray(which, dtype=np.int64), (n,))
    reach = np.broadcast_to(np.asarray(reach_px, dtype=np.float64), (n,))
    search = np.broadcast_to(np.asarray(search_px, dtype=np.float64), (n,))
    if n == 0:
        return tuple(_assemble([], config, []) for _ in images)
    if noise_sigmas is None or slopes is None:
        stats = [frame_stats(img, config)[0] for img in images]
        noise_sigmas = tuple(st.noise_sigma for st in stats) if noise_sigmas is None else noise_sigmas
        if slopes is None:
            slopes = np.zeros((n, 2))
            for i, st in enumerate(stats):
                slopes[which == i] = st.slope_at(c[which == i])
    extent = 2.0 * (reach + search + 1.0 + config.margin_px) + 1.0
    parts = _refine_all(
        tuple(images), which, c, extent, search + 1.0, config, tuple(noise_sigmas), slopes=np.asarray(slopes)
    )
    return tuple(
        _assemble(_of_image(parts, which, i), config, [], float(noise_sigmas[i])) for i in range(len(images))
    )


def detect_blobs_in_windows(
    image: np.ndarray,
    centres_px: np.ndarray,
    reach_px: np.ndarray,
    config: BlobConfig = BlobConfig(),
    *,
    search_px: np.ndarray | float = 4.0,
    noise_sigma: float | None = None,
) -> tuple[Blobs, np.ndarray]:
    """`detect_in_windows` on one image: (Blobs in window order, (K',) window index of each blob)."""
    c = np.asarray(centres_px, dtype=np.float64).reshape(-1, 2)
    return detect_in_windows(
        (image,),
        np.zeros(len(c), np.int64),
        c,
        reach_px,
        config,
        search_px=search_px,
        noise_sigmas=None if noise_sigma is None else (float(noise_sigma),),
    )[0]


# ----------------------------------------------------------------------------------------------------------------
# The camera check: the cut each blob was taken at, and a detector proposed from one frame


def cut_levels(blobs: Blobs, config: BlobConfig) -> np.ndarray:
    """(K,) the gray level each blob's region was cut at: the fixed `threshold` (mode "fixed"), or its local
    background + cut_fraction * (peak - background) (mode "auto": one level per blob)."""
    if config.threshold_mode == "fixed":
        return np.full(len(blobs), float(config.threshold))
    bg, peak = np.asarray(blobs.background, float), np.asarray(blobs.peak, float)
    return bg + float(config.cut_fraction) * (peak - bg)


# Margins of `tune_from_frame`: areas may be this factor smaller or larger than the frame's blobs (a marker
# 1.6x farther or nearer), and shape limits stay this far outside the frame's blobs' measures.
TUNE_AREA_FACTOR = 2.5
TUNE_SHAPE_MARGIN = 0.05
# In mode "fixed", how many threshold levels `tune_from_frame` tries (see `_fixed_threshold`).
TUNE_THRESHOLD_STEPS = 16
TUNE_THRESHOLD_CHECKS = 8  # ... and checks with the full refinement, at most
TUNE_MATCH_PX = 1.5  # a blob found again within this of where it was is the same blob


@dataclass(frozen=True)
class TuneReport:
    """What `tune_from_frame` did.

    Attributes:
        changes: (field, old value, new value) of every BlobConfig field it changed.
        blobs: per image, how many blobs of the frame the proposal was fitted to.
        notes: anything the user should know (a blob the proposal still misses, a threshold held up by the noise).
    """

    changes: tuple[tuple[str, object, object], ...]
    blobs: tuple[int, ...]
    notes: tuple[str, ...] = ()

    def text(self) -> str:
        """One line: what changed (or that nothing did), then the notes."""
        if self.changes:
            parts = [f"{name} {_short(old)} -> {_short(new)}" for name, old, new in self.changes]
            head = "changed " + ", ".join(parts)
        else:
            head = "no change"
        out = f"from {'/'.join(str(n) for n in self.blobs)} blobs: {head}"
        return out + "".join(f"; {n}" for n in self.notes)


def _short(value: object) -> str:
    return f"{value:.4g}" if isinstance(value, float) else str(value)


def _near(a: np.ndarray, b: np.ndarray, tol: float) -> np.ndarray:
    """(len(a),) bool: each point of a has a point of b within tol px."""
    if len(a) == 0:
        return np.zeros(0, bool)
    if len(b) == 0:
        return np.zeros(len(a), bool)
    return np.linalg.norm(a[:, None, :] - b[None, :, :], axis=2).min(axis=1) <= tol


def _open_limits(config: BlobConfig) -> BlobConfig:
    """`config` with every area and shape limit open (to measure regions, not to judge them)."""
    return replace(
        config,
        min_area_px=1.0,
        max_area_px=max(config.max_area_px, 1e6),
        min_inertia_ratio=0.0,
        min_circularity=0.0,
        max_circularity=1e3,
        min_fill=0.0,
    )


def _own_regions(image: np.ndarray, spots: np.ndarray, level: int) -> int:
    """How many of `spots` (N, 2) lie in a region of pixels >= level of their own (8-connected, no other spot in
    it) centred within TUNE_MATCH_PX of them: the cheap test of a fixed cut (no refinement)."""
    if len(spots) == 0:
        return 0
    n, labels, _, centres = cv2.connectedComponentsWithStats(
        cv2.compare(image, level, cv2.CMP_GE), connectivity=8
    )
    h, w = image.shape
    uv = np.rint(spots).astype(np.int64)
    lab = labels[np.clip(uv[:, 1], 0, h - 1), np.clip(uv[:, 0], 0, w - 1)]
    alone = np.bincount(lab, minlength=n)[lab] == 1
    close = np.linalg.norm(centres[lab] - spots, axis=1) <= TUNE_MATCH_PX
    return int(np.sum((lab > 0) & alone & close))


def _fixed_threshold(
    images: tuple[np.ndarray, ...], config: BlobConfig, ref: tuple[Blobs, ...], spots: list, notes: list
) -> int:
    """The fixed threshold of `tune_from_frame`: of TUNE_THRESHOLD_STEPS levels from the frame's candidate level
    (its brightest background + span + seed level: the noise margin) up to 90 % of the dimmest blob's height,
    those that give the most blobs a region of their own (a low cut merges the soft shoulders of neighbours, a
    high one misses dim blobs), the middle of the longest run of them first (the most head room either way);
    the first of those (at most TUNE_THRESHOLD_CHECKS) with which the refinement finds every blob again."""
    stats = [frame_stats(img, config)[0] for img in images]
    floor = int(min(math.ceil(max(st.background + st.background_span + st.seed_level for st in stats)), 255))
    bg = np.concatenate([b.background for b in ref])
    peak = np.concatenate([b.peak for b in ref])
    top = int(math.floor(float(np.min(bg + 0.9 * (peak - bg)))))
    if top <= floor:
        notes.append(
            f"the dimmest blob's 90% level ({top}) is not above the noise margin ({floor}): threshold held at "
            f"{floor}; mode auto cuts every blob at its own height"
        )
        return floor
    levels = np.unique(np.rint(np.linspace(floor, top, TUNE_THRESHOLD_STEPS)).astype(int))
    score = [
        sum(_own_regions(img, s, int(lv)) for img, s in zip(images, spots, strict=True)) for lv in levels
    ]
    best = max(score)
    runs: list[list[int]] = []
    for k, sc in enumerate(score):
        if sc == best:
            if runs and runs[-1][-1] == k - 1:
                runs[-1].append(k)
            else:
                runs.append([k])
    run = max(runs, key=len)
    mid = run[len(run) // 2]
    # The region test is a cheap stand-in for the refinement (which also weighs neighbours' light): the best
    # levels, the run's middle first, are checked with it, and the first that keeps every blob is taken.
    order = sorted(range(len(levels)), key=lambda k: (-score[k], abs(k - mid)))[:TUNE_THRESHOLD_CHECKS]
    open_cfg = _open_limits(config)
    kept = []
    for k in order:
        got = detect_frames(images, replace(open_cfg, threshold=int(levels[k])))
        kept.append(
            sum(int(_near(s, b.centroids_px, TUNE_MATCH_PX).sum()) for s, b in zip(spots, got, strict=True))
        )
        if kept[-1] == sum(len(s) for s in spots):
            break
    return int(levels[order[int(np.argmax(kept))]])


def tune_from_frame(
    images: tuple[np.ndarray, ...], config: BlobConfig = BlobConfig()
) -> tuple[BlobConfig, TuneReport]:
    """A detector configuration fitted to one frame (the camera check's "Auto-tune"), and what changed.

    The frame's blobs are those the detector finds with `config` in mode "auto" (each region cut at its own
    height, so the shape tests see every spot as it is; in mode "fixed", blobs only the fixed cut accepts are
    named in a note, not kept). From them:
    - mode "fixed" only: `threshold`: of the levels between the frame's noise margin and 90 % of the dimmest
      blob's height, one in the middle of those that give the most blobs a region of their own (`_fixed_threshold`);
    - area limits: the blobs' areas at the proposed cut, divided and multiplied by TUNE_AREA_FACTOR;
    - shape limits (inertia, circularity, fill): loosened only where a blob lies within TUNE_SHAPE_MARGIN of
      them (never tightened: the shape tests are set for every marker appearance, not this frame's).
    The proposal is then checked on the frame: every blob is found again (else the limits are widened, at most
    twice, and a note says what is still missed) and no new blob appears (else the shape margins shrink).

    Args:
        images: (H, W) uint8 images of one size (a stereo pair, or one image).
        config: the detector settings to start from (its threshold mode is kept).
    Returns:
        (the proposed BlobConfig, TuneReport). With no blob in the frame, `config` unchanged and a note.
    """
    images = tuple(images)
    auto = replace(config, threshold_mode="auto")
    ref = detect_frames(images, auto)
    spots = [b.centroids_px for b in ref]
    counts = tuple(len(s) for s in spots)
    notes: list[str] = []
    if config.threshold_mode == "fixed":
        cur = detect_frames(images, config)
        only = sum(
            int((~_near(c.centroids_px, s, TUNE_MATCH_PX)).sum()) for c, s in zip(cur, spots, strict=True)
        )
        if only:
            notes.append(
                f"{only} blob(s) the fixed cut accepts fail the shape tests at their own half height (glare?): "
                "not kept"
            )
    if sum(counts) == 0:
        return config, TuneReport((), counts, (*notes, "no blob in the frame: nothing to tune from"))
    proposal = config
    if config.threshold_mode == "fixed":
        proposal = replace(proposal, threshold=_fixed_threshold(images, config, ref, spots, notes))
    probe = _open_limits(proposal)  # the blobs' measures at the proposed cut
    measured = detect_frames(images, probe)
    rows = []
    for s, b in zip(spots, measured, strict=True):
        if len(s) and len(b):
            d = np.linalg.norm(s[:, None, :] - b.centroids_px[None, :, :], axis=2)
            j = d.argmin(axis=1)
            ok = d[np.arange(len(s)), j] <= TUNE_MATCH_PX
            rows.append(
                np.stack([b.area_px[j[ok]], b.inertia_ratio[j[ok]], b.circularity[j[ok]], b.fill[j[ok]]], 1)
            )
    m = np.concatenate(rows) if rows else np.zeros((0, 4))
    if len(m) < sum(counts):
        notes.append(f"{sum(counts) - len(m)} blob(s) have no region at the proposed cut")
    if len(m) == 0:
        return config, TuneReport((), counts, tuple(notes))
    area, inertia, circ, fill = m.T
    best = None
    for widen in (1.0, 2.0, 4.0):
        for margin in (TUNE_SHAPE_MARGIN, 0.02, 0.0):
            cand = replace(
                proposal,
                min_area_px=float(max(1.0, math.floor(area.min() / (TUNE_AREA_FACTOR * widen)))),
                max_area_px=float(math.ceil(area.max() * TUNE_AREA_FACTOR * widen)),
                min_inertia_ratio=float(
                    min(config.min_inertia_ratio, max(inertia.min() - margin * widen, 0.0))
                ),
                min_circularity=float(min(config.min_circularity, max(circ.min() - margin * widen, 0.0))),
                max_circularity=float(max(config.max_circularity, circ.max() + margin * widen)),
                min_fill=float(min(config.min_fill, max(fill.min() - margin * widen, 0.0))),
            )
            got = detect_frames(images, cand)
            missed = sum(
                int((~_near(s, b.centroids_px, TUNE_MATCH_PX)).sum()) for s, b in zip(spots, got, strict=True)
            )
            extra = sum(
                int((~_near(b.centroids_px, s, TUNE_MATCH_PX)).sum()) for s, b in zip(spots, got, strict=True)
            )
            key = (missed, extra)
            if best is None or key < best[0]:
                best = (key, cand)
            if extra == 0:
                break  # a smaller shape margin only matters when something new came in
        if best[0] == (0, 0):
            break
    (missed, extra), proposal = best
    if missed:
        notes.append(f"{missed} blob(s) of this frame are still not found with the proposal")
    if extra:
        notes.append(f"{extra} blob(s) not in this frame's set are found with the proposal")
    changes = tuple(
        (f.name, getattr(config, f.name), getattr(proposal, f.name))
        for f in fields(BlobConfig)
        if getattr(config, f.name) != getattr(proposal, f.name)
    )
    return proposal, TuneReport(changes, counts, tuple(notes))
