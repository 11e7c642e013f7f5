"""Bright-marker blob detection in one IR image: the paper's threshold + shape filters + weighted centroids.

Per image: one global intensity threshold, `cv2.findContours` on the binary image, and per region
- a size range (pixel area, `min_area_px`..`max_area_px`), which drops hot pixels and glare discs;
- a circularity range, `4 * pi * A / P^2` of the region's contour (1 for a disc, ~0.3 for a specular streak);
- a black-white ratio ("fill"): the fraction of the region's minimum enclosing circle that is bright (~1 for a
  retro-reflective disc, small for streaks and irregular glare);
and for the survivors a sub-pixel centroid from the intensity-weighted moments of the region's bounding box
(grown by `margin_px` so the soft edge below the threshold counts too), weighted by the intensity above the
background plus `weight_floor`: the frame's level (median of a sparse pixel grid), or the window's darkest
pixel where that is brighter (a non-uniform background). When another bright region
reaches into that window, only the region itself (dilated by `margin_px`) is weighted.

The work is dominated by one threshold and one contour pass over the frame (~0.5 ms at 1280x720); the
per-region cost is a handful of small OpenCV calls.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, fields

import cv2
import numpy as np

_KERNELS = {m: cv2.getStructuringElement(cv2.MORPH_ELLIPSE, (2 * m + 1, 2 * m + 1)) for m in range(1, 51)}


@dataclass(frozen=True)
class BlobConfig:
    """Detector parameters; every field can be changed live (construct a new config, it validates itself).

    Attributes:
        threshold: intensity threshold 0..255; pixels >= threshold are bright.
        min_area_px: smallest region area (bright pixels) kept, px^2.
        max_area_px: largest region area kept, px^2 (glare discs are larger).
        min_circularity: smallest 4*pi*A/P^2 kept (A, P of the region contour through its boundary pixels).
        max_circularity: largest circularity kept (digital discs reach ~1.0-1.1).
        min_fill: smallest fraction of the region's minimum enclosing circle that is bright, 0..1 (single
            simulated marker discs measured >= 0.82, two overlapping markers <= 0.78, so merged pairs are dropped
            rather than triangulated at a point between the two).
        margin_px: the centroid window is the region's bounding box grown by this many pixels.
        weight_floor: gray levels subtracted from every pixel above the local background before weighting, so
            background noise carries (almost) no weight.
        reject_border: drop regions touching the image border (cut-off blobs have biased centroids and shapes).
        max_blobs: at most this many regions are examined (largest contours first); guards against a frame full
            of noise.
    """

    threshold: int = 200
    min_area_px: float = 6.0
    max_area_px: float = 4000.0
    min_circularity: float = 0.75
    max_circularity: float = 1.3
    min_fill: float = 0.78
    margin_px: int = 2
    weight_floor: float = 6.0
    reject_border: bool = True
    max_blobs: int = 500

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
        if not 0 <= int(self.threshold) <= 255:
            raise ValueError(f"BlobConfig.threshold: expected 0..255, got {self.threshold!r}")
        for name in (
            "min_area_px",
            "max_area_px",
            "min_circularity",
            "max_circularity",
            "min_fill",
            "weight_floor",
        ):
            value = getattr(self, name)
            if (
                not isinstance(value, (int, float, np.floating, np.integer))
                or not math.isfinite(value)
                or value < 0
            ):
                raise ValueError(f"BlobConfig.{name}: expected a finite number >= 0, got {value!r}")
        if self.max_area_px < self.min_area_px:
            raise ValueError(
                f"BlobConfig.max_area_px: expected >= min_area_px ({self.min_area_px}), got {self.max_area_px!r}"
            )
        if self.max_circularity < self.min_circularity:
            raise ValueError(
                f"BlobConfig.max_circularity: expected >= min_circularity ({self.min_circularity}), "
                f"got {self.max_circularity!r}"
            )
        if self.min_fill > 1:
            raise ValueError(f"BlobConfig.min_fill: expected 0..1, got {self.min_fill!r}")
        if not 0 <= self.margin_px <= 50:
            raise ValueError(f"BlobConfig.margin_px: expected an integer 0..50, got {self.margin_px!r}")
        if self.max_blobs < 1:
            raise ValueError(f"BlobConfig.max_blobs: expected an integer >= 1, got {self.max_blobs!r}")
        if not isinstance(self.reject_border, (bool, np.bool_)):
            raise ValueError(f"BlobConfig.reject_border: expected true or false, got {self.reject_border!r}")

    @classmethod
    def from_dict(cls, values: dict) -> BlobConfig:
        """A config from a plain dict (e.g. a TOML table); unknown keys are rejected by name."""
        known = {f.name for f in fields(cls)}
        unknown = sorted(set(values) - known)
        if unknown:
            raise ValueError(f"BlobConfig: unknown key(s) {unknown}; expected some of {sorted(known)}")
        return cls(**values)


@dataclass(frozen=True)
class Blobs:
    """The blobs found in one image, in contour order (top of the image first, roughly).

    Attributes:
        centroids_px: (K, 2) float64 (u, v) px, sub-pixel, image coordinates (pixel centres are integers).
        area_px: (K,) float64 bright-pixel area of each region, px^2.
        circularity: (K,) float64 4*pi*A/P^2 of each region contour.
        fill: (K,) float64 bright fraction of each region's minimum enclosing circle.
        radius_px: (K,) float64 radius of the minimum enclosing circle, px (to pixel edges).
        touching: (K,) bool: the region touches or overlaps another bright region, or is cut by something in
            front of it, so its centroid may be biased (downstream fits must not trust it at full weight).
    """

    centroids_px: np.ndarray
    area_px: np.ndarray
    circularity: np.ndarray
    fill: np.ndarray
    radius_px: np.ndarray | None = None
    touching: np.ndarray | None = None

    def __post_init__(self) -> None:
        c = np.asarray(self.centroids_px, dtype=np.float64).reshape(-1, 2)
        object.__setattr__(self, "centroids_px", c)
        for name in ("area_px", "circularity", "fill", "radius_px"):
            value = getattr(self, name)
            if value is None:
                value = np.full(len(c), np.nan)
            arr = np.asarray(value, dtype=np.float64).reshape(-1)
            if len(arr) != len(c):
                raise ValueError(f"Blobs.{name}: expected {len(c)} values (one per centroid), got {len(arr)}")
            object.__setattr__(self, name, arr)
        t = np.zeros(len(c), dtype=bool) if self.touching is None else np.asarray(self.touching, dtype=bool)
        if t.shape != (len(c),):
            raise ValueError(f"Blobs.touching: expected {len(c)} flags (one per centroid), got {t.shape}")
        object.__setattr__(self, "touching", t)

    def __len__(self) -> int:
        return len(self.centroids_px)

    @classmethod
    def empty(cls) -> Blobs:
        return cls(np.zeros((0, 2)), np.zeros(0), np.zeros(0), np.zeros(0), np.zeros(0))

    @classmethod
    def from_points(cls, centroids_px: np.ndarray) -> Blobs:
        """Blobs with only centroids (area/circularity/fill NaN), e.g. for geometry tests."""
        c = np.asarray(centroids_px, dtype=np.float64).reshape(-1, 2)
        nan = np.full(len(c), np.nan)
        return cls(c, nan, nan, nan, nan)


def detect_blobs(image: np.ndarray, config: BlobConfig = BlobConfig()) -> Blobs:
    """Find bright, round, filled blobs and their intensity-weighted sub-pixel centroids.

    Args:
        image: (H, W) uint8 grayscale IR image.
        config: thresholds and filters.
    Returns:
        Blobs (K entries) that passed every filter.
    Raises:
        ValueError: image is not a 2-D uint8 array.
    """
    if not isinstance(image, np.ndarray) or image.ndim != 2 or image.dtype != np.uint8:
        shape = getattr(image, "shape", None)
        dtype = getattr(image, "dtype", type(image).__name__)
        raise ValueError(f"image: expected a (H, W) uint8 array, got shape {shape} dtype {dtype}")
    h, w = image.shape
    _, binary = cv2.threshold(image, int(config.threshold) - 1, 255, cv2.THRESH_BINARY)
    contours, _ = cv2.findContours(binary, cv2.RETR_EXTERNAL, cv2.CHAIN_APPROX_NONE)
    if len(contours) > config.max_blobs:
        contours = sorted(contours, key=len, reverse=True)[: config.max_blobs]

    min_area, max_area = config.min_area_px, config.max_area_px
    min_circ, max_circ, min_fill = config.min_circularity, config.max_circularity, config.min_fill
    margin, floor = int(config.margin_px), float(config.weight_floor)
    reject_border = bool(config.reject_border)
    top = float(config.threshold) - 1.0
    out_c: list[tuple[float, float]] = []
    out_a: list[float] = []
    out_circ: list[float] = []
    out_fill: list[float] = []
    out_r: list[float] = []
    base: float | None = None
    for contour in contours:
        n_boundary = len(contour)
        # Cheap pre-gate before any arithmetic: a region of n boundary pixels has at most ~n^2/(4 pi) + n px.
        if n_boundary * n_boundary / 12.0 + n_boundary < min_area:
            continue
        poly_area = cv2.contourArea(contour)
        # Pick's theorem: pixel count = polygon area (through pixel centres) + boundary / 2 + 1.
        area = poly_area + 0.5 * n_boundary + 1.0
        if area < min_area or area > max_area:
            continue
        perimeter = cv2.arcLength(contour, True)
        # The contour runs through boundary-pixel centres; its pixel-edge outline is ~pi longer and larger, so
        # measure circularity on that outline (a digital disc then scores ~1 at every size).
        circ = 4.0 * math.pi * area / (perimeter + math.pi) ** 2
        if circ < min_circ or circ > max_circ:
            continue
        (_, _), radius = cv2.minEnclosingCircle(contour)
        radius += 0.5
        fill = area / (math.pi * radius * radius)
        if fill < min_fill:
            continue
        x, y, bw, bh = cv2.boundingRect(contour)
        if reject_border and (x == 0 or y == 0 or x + bw == w or y + bh == h):
            continue
        x0, y0 = max(x - margin, 0), max(y - margin, 0)
        x1, y1 = min(x + bw + margin, w), min(y + bh + margin, h)
        if base is None:
            # The frame's background level (median of a sparse grid, ~10 us once per frame) ...
            base = float(np.median(image[::32, ::32])) + floor
        roi = image[y0:y1, x0:x1]
        # ... raised locally where the window's darkest pixel says the background is brighter (glowing skin).
        level = min(max(base, cv2.minMaxLoc(roi)[0] + floor), top)
        weights = cv2.subtract(roi, level)  # saturating: intensity above background, >= 0
        if cv2.countNonZero(binary[y0:y1, x0:x1]) > area + 0.5:
            # Another bright region reaches into this window: weight only this region (grown by the margin).
            mask = np.zeros(weights.shape, np.uint8)
            cv2.drawContours(mask, [contour], -1, 255, thickness=-1, offset=(-x0, -y0))
            if margin:
                mask = cv2.dilate(mask, _KERNELS[margin])
            weights = cv2.bitwise_and(weights, mask)
        m = cv2.moments(weights)
        if m["m00"] <= 0:
            continue
        out_c.append((x0 + m["m10"] / m["m00"], y0 + m["m01"] / m["m00"]))
        out_a.append(area)
        out_circ.append(circ)
        out_fill.append(min(fill, 1.0))
        out_r.append(radius)
    if not out_c:
        return Blobs.empty()
    return Blobs(
        centroids_px=np.array(out_c, dtype=np.float64),
        area_px=np.array(out_a),
        circularity=np.array(out_circ),
        fill=np.array(out_fill),
        radius_px=np.array(out_r),
    )
