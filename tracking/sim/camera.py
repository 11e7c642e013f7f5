"""A simulated IR stereo camera: retro-reflective spheres rendered through a calibrated pair.

Each marker sphere (centre in the left-camera frame, mm) is projected into both cameras with their lens
distortion (`cv2.projectPoints`) and drawn as an anti-aliased, near-uniform bright disc whose radius follows the
distance (`f * r / Z`), with a soft edge (`edge_px` wide linear ramp, which makes the pixel values equal to the
disc's area coverage) and a slight brightness fall-off towards the rim. The disc is centred on the projected
sphere centre, so the rendered truth for a blob is `project(centre)` (a real sphere's outline centre is shifted
outwards by ~(r/Z)^2 of its offset from the principal point, < 0.1 px here).

Only patches around the things drawn are computed; the noisy background is a window into a noise bank built
once per (size, background, sigma), so a 1280x720 pair renders in about a millisecond.

Nuisances (per image, independent between the two cameras): hot pixels (single saturated pixels), specular
streaks (thin elongated bright lines), glare discs (large soft discs, some made of merged lobes so they are not
round) and distractor blobs (marker-like discs seen by one camera only, e.g. a reflection).
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field, fields
from functools import lru_cache
from typing import Any

import cv2
import numpy as np


@dataclass(frozen=True)
class RenderConfig:
    """How the simulated IR images look.

    Attributes:
        background: mean background gray level 0..255.
        noise_sigma: Gaussian sensor noise, gray levels (std).
        marker_intensity: gray level of a marker disc's centre.
        rim_falloff: fractional brightness drop from disc centre to rim (retro-reflectors are near-uniform).
        edge_px: width of the disc's soft edge, px (>= 0.5).
        hot_pixels: number of saturated single pixels per image.
        specular_blobs: number of specular streaks per image.
        glare_discs: number of glare discs per image (huge, or irregular merged lobes).
        distractor_blobs: number of marker-like discs per image seen by that camera only.
        avoid_markers: place nuisances clear of the marker discs (so a test knows every marker is detectable);
            False lets glare and streaks cover markers.
    """

    background: float = 12.0
    noise_sigma: float = 2.0
    marker_intensity: float = 235.0
    rim_falloff: float = 0.08
    edge_px: float = 1.0
    hot_pixels: int = 0
    specular_blobs: int = 0
    glare_discs: int = 0
    distractor_blobs: int = 0
    avoid_markers: bool = True

    def __post_init__(self) -> None:
        for name in ("background", "noise_sigma", "marker_intensity"):
            value = getattr(self, name)
            if not isinstance(value, (int, float)) or not math.isfinite(value) or not 0 <= value <= 255:
                raise ValueError(f"RenderConfig.{name}: expected a number 0..255, got {value!r}")
        if not 0 <= self.rim_falloff < 1:
            raise ValueError(f"RenderConfig.rim_falloff: expected 0 <= value < 1, got {self.rim_falloff!r}")
        if not self.edge_px >= 0.5:
            raise ValueError(f"RenderConfig.edge_px: expected >= 0.5 px, got {self.edge_px!r}")
        for name in ("hot_pixels", "specular_blobs", "glare_discs", "distractor_blobs"):
            value = getattr(self, name)
            if isinstance(value, bool) or not isinstance(value, (int, np.integer)) or value < 0:
                raise ValueError(f"RenderConfig.{name}: expected an integer >= 0, got {value!r}")

    @classmethod
    def from_dict(cls, values: dict) -> RenderConfig:
        known = {f.name for f in fields(cls)}
        unknown = sorted(set(values) - known)
        if unknown:
            raise ValueError(f"RenderConfig: unknown key(s) {unknown}; expected some of {sorted(known)}")
        return cls(**values)


# The "standard test scene" nuisances: what the detector must reject without a single spurious point.
STANDARD_NUISANCES = RenderConfig(hot_pixels=30, specular_blobs=2, glare_discs=2)


@dataclass(frozen=True)
class SimScene:
    """What a simulated stereo camera sees at one instant (see app.runtime.sources.SimulatedSource).

    Attributes:
        centres_mm: (N, 3) sphere centres, left-camera frame, mm.
        radii_mm: (N,) sphere radii, mm.
        visible: (N,) bool (both cameras) or (N, 2) bool (left, right) visibility; occluded spheres are not drawn.
        truth: anything the consumer wants back with the frame (ground truth poses, lesion, ...).
    """

    centres_mm: np.ndarray
    radii_mm: np.ndarray
    visible: np.ndarray | None = None
    truth: dict[str, Any] = field(default_factory=dict)

    def __post_init__(self) -> None:
        c = np.asarray(self.centres_mm, dtype=np.float64).reshape(-1, 3)
        r = np.broadcast_to(np.asarray(self.radii_mm, dtype=np.float64), (len(c),)).copy()
        object.__setattr__(self, "centres_mm", c)
        object.__setattr__(self, "radii_mm", r)
        if self.visible is None:
            object.__setattr__(self, "visible", np.ones(len(c), dtype=bool))
        else:
            v = np.asarray(self.visible, dtype=bool)
            if v.shape not in ((len(c),), (len(c), 2)):
                raise ValueError(f"SimScene.visible: expected ({len(c)},) or ({len(c)}, 2), got {v.shape}")
            object.__setattr__(self, "visible", v)


def project_points(calib: Any, points_mm: np.ndarray, *, camera: str = "left") -> np.ndarray:
    """Project left-camera-frame points into one camera's original (distorted) image.

    Args:
        calib: StereoCalibration.
        points_mm: (N, 3) mm, left-camera frame.
        camera: "left" or "right".
    Returns:
        (N, 2) float64 pixel coordinates.
    """
    pts = np.asarray(points_mm, dtype=np.float64).reshape(-1, 3)
    if len(pts) == 0:
        return np.zeros((0, 2))
    if camera == "left":
        rvec, tvec, K, dist = np.zeros(3), np.zeros(3), calib.K_left, calib.dist_left
    elif camera == "right":
        rvec, tvec, K, dist = cv2.Rodrigues(calib.R)[0].ravel(), calib.T, calib.K_right, calib.dist_right
    else:
        raise ValueError(f"camera: expected 'left' or 'right', got {camera!r}")
    uv, _ = cv2.projectPoints(pts, rvec, np.asarray(tvec, dtype=np.float64), K, dist)
    return uv.reshape(-1, 2)


@lru_cache(maxsize=8)
def _noise_bank(h: int, w: int, background: float, sigma: float) -> np.ndarray:
    # 1.5 frames of noisy background; a frame is a window at a random offset into it (fixed seed: the offset is
    # what the caller's rng decides, so frames stay deterministic per rng).
    rng = np.random.default_rng(0x5EED)
    n = h * w + h * w // 2
    bank = background + sigma * rng.standard_normal(n, dtype=np.float32)
    bank = np.clip(np.rint(bank), 0, 255).astype(np.uint8)
    bank.setflags(write=False)
    return bank


def _background(h: int, w: int, config: RenderConfig, rng: np.random.Generator) -> np.ndarray:
    if config.noise_sigma == 0:
        return np.full((h, w), int(round(config.background)), dtype=np.uint8)
    bank = _noise_bank(h, w, float(config.background), float(config.noise_sigma))
    offset = int(rng.integers(0, len(bank) - h * w))
    return bank[offset : offset + h * w].reshape(h, w).copy()


def _patch(img: np.ndarray, cx: float, cy: float, half: float):
    h, w = img.shape
    x0, x1 = max(int(math.floor(cx - half)), 0), min(int(math.ceil(cx + half)) + 1, w)
    y0, y1 = max(int(math.floor(cy - half)), 0), min(int(math.ceil(cy + half)) + 1, h)
    if x0 >= x1 or y0 >= y1:
        return None
    return x0, x1, y0, y1


def _composite(img: np.ndarray, box, signal: np.ndarray, background: float) -> None:
    # signal: float32 intensity above background; the noisy background stays underneath, saturating at 255.
    x0, x1, y0, y1 = box
    patch = img[y0:y1, x0:x1]
    signal += patch
    np.minimum(signal, 255.0, out=signal)
    np.maximum(patch, signal.astype(np.uint8), out=patch)


def _draw_disc(
    img: np.ndarray,
    cx: float,
    cy: float,
    radius: float,
    peak: float,
    config: RenderConfig,
    *,
    edge: float | None = None,
) -> None:
    edge = config.edge_px if edge is None else edge
    box = _patch(img, cx, cy, radius + edge + 1.0)
    if box is None:
        return
    x0, x1, y0, y1 = box
    xs = np.arange(x0, x1, dtype=np.float32) - np.float32(cx)
    ys = np.arange(y0, y1, dtype=np.float32) - np.float32(cy)
    rho2 = xs[None, :] ** 2 + ys[:, None] ** 2
    # coverage = clip((radius - rho) / edge + 0.5, 0, 1), shade = 1 - falloff * min(rho / radius, 1)^2,
    # signal = (peak - background) * coverage * shade; in place on float32 to keep per-disc overhead low.
    signal = np.sqrt(rho2)
    signal *= np.float32(-1.0 / edge)
    signal += np.float32(radius / edge + 0.5)
    np.clip(signal, 0.0, 1.0, out=signal)
    r2 = np.float32(max(radius, 1e-6) ** 2)
    np.minimum(rho2, r2, out=rho2)
    rho2 *= np.float32(-config.rim_falloff * (peak - config.background) / r2)
    rho2 += np.float32(peak - config.background)
    signal *= rho2
    _composite(img, box, signal, config.background)


def _position(
    img: np.ndarray, rng: np.random.Generator, extent: float, keep_out: np.ndarray | None, margin: float = 0.0
) -> tuple[float, float]:
    # keep_out: (K, 3) u, v, radius px of marker discs to stay clear of (a few tries, then anywhere).
    h, w = img.shape
    for _ in range(30):
        cx, cy = rng.uniform(margin, w - margin), rng.uniform(margin, h - margin)
        if keep_out is None or len(keep_out) == 0:
            break
        gap = np.hypot(keep_out[:, 0] - cx, keep_out[:, 1] - cy) - keep_out[:, 2] - extent
        if gap.min() > 4.0:
            break
    return cx, cy


def _draw_streak(img: np.ndarray, rng: np.random.Generator, config: RenderConfig, keep_out) -> None:
    length, half_width = rng.uniform(25, 70), rng.uniform(1.0, 2.0)
    cx, cy = _position(img, rng, length / 2 + 3, keep_out)
    angle = rng.uniform(0, math.pi)
    dx, dy = math.cos(angle), math.sin(angle)
    box = _patch(img, cx, cy, length / 2 + half_width + 2)
    if box is None:
        return
    x0, x1, y0, y1 = box
    xs = np.arange(x0, x1, dtype=np.float32)[None, :] - np.float32(cx)
    ys = np.arange(y0, y1, dtype=np.float32)[:, None] - np.float32(cy)
    along = np.clip(xs * dx + ys * dy, -length / 2, length / 2)
    dist = np.hypot(xs - along * dx, ys - along * dy)
    coverage = np.clip((half_width - dist) / 1.0 + 0.5, 0.0, 1.0)
    _composite(img, box, (255.0 - config.background) * coverage, config.background)


def _draw_glare(img: np.ndarray, rng: np.random.Generator, config: RenderConfig, keep_out) -> None:
    peak = rng.uniform(220, 255)
    if rng.random() < 0.5:
        # A huge soft disc: too large for max_area_px.
        radius, edge = rng.uniform(40, 80), rng.uniform(3, 8)
        cx, cy = _position(img, rng, radius + edge, keep_out)
        _draw_disc(img, cx, cy, radius, peak, config, edge=edge)
    else:
        # A disc with two or three lobes sticking out (a reflection off a curved wet surface): large, neither round
        # nor filling its enclosing circle.
        r = rng.uniform(8, 16)
        cx, cy = _position(img, rng, 3 * r + 2, keep_out)
        a0 = rng.uniform(0, 2 * math.pi)
        n_lobes = int(rng.integers(2, 4))
        for k in range(n_lobes):
            a = a0 + 2 * math.pi * k / n_lobes + rng.uniform(-0.3, 0.3)
            for step in (1.0, 2.0):
                _draw_disc(
                    img,
                    cx + step * r * math.cos(a),
                    cy + step * r * math.sin(a),
                    0.75 * r,
                    peak,
                    config,
                    edge=2.0,
                )
        _draw_disc(img, cx, cy, r, peak, config, edge=2.0)


def _draw_nuisances(img: np.ndarray, rng: np.random.Generator, config: RenderConfig, keep_out) -> None:
    h, w = img.shape
    keep_out = keep_out if config.avoid_markers else None
    for _ in range(config.glare_discs):
        _draw_glare(img, rng, config, keep_out)
    for _ in range(config.specular_blobs):
        _draw_streak(img, rng, config, keep_out)
    for _ in range(config.distractor_blobs):
        radius = rng.uniform(4, 10)
        cx, cy = _position(img, rng, radius + 2, keep_out, margin=20.0)
        _draw_disc(img, cx, cy, radius, config.marker_intensity, config)
    if config.hot_pixels:
        ys = rng.integers(0, h, config.hot_pixels)
        xs = rng.integers(0, w, config.hot_pixels)
        img[ys, xs] = 255


def render_stereo(
    calib: Any,
    centres_camera_mm: np.ndarray,
    radii_mm: np.ndarray,
    *,
    rng: np.random.Generator,
    config: RenderConfig = RenderConfig(),
    visible: np.ndarray | None = None,
) -> tuple[np.ndarray, np.ndarray]:
    """Render the marker spheres through both cameras of `calib`.

    Args:
        calib: StereoCalibration (image_size, intrinsics, distortion, R, T).
        centres_camera_mm: (N, 3) sphere centres in the left-camera frame, mm.
        radii_mm: (N,) or scalar sphere radii, mm.
        rng: the frame's random generator (noise offset, nuisances); same rng state -> same images.
        config: appearance and nuisances.
        visible: (N,) bool for both cameras or (N, 2) bool (left, right); None = all visible.
    Returns:
        (left, right): (H, W) uint8 images.
    """
    centres = np.asarray(centres_camera_mm, dtype=np.float64).reshape(-1, 3)
    n = len(centres)
    radii = np.broadcast_to(np.asarray(radii_mm, dtype=np.float64), (n,))
    if visible is None:
        vis = np.ones((n, 2), dtype=bool)
    else:
        v = np.asarray(visible, dtype=bool)
        if v.shape == (n,):
            vis = np.stack([v, v], axis=1)
        elif v.shape == (n, 2):
            vis = v
        else:
            raise ValueError(f"visible: expected ({n},) or ({n}, 2) bool, got {v.shape}")
    w, h = (int(s) for s in calib.image_size)
    images = []
    for k, camera in enumerate(("left", "right")):
        img = _background(h, w, config, rng)
        discs = np.zeros((0, 3))
        if n:
            if camera == "left":
                pc, K = centres, calib.K_left
            else:
                pc = centres @ np.asarray(calib.R).T + np.asarray(calib.T).reshape(3)
                K = calib.K_right
            uv = project_points(calib, centres, camera=camera)
            f = 0.5 * (K[0, 0] + K[1, 1])
            z = pc[:, 2]
            ok = vis[:, k] & (z > radii * 1.5)
            r_px = f * radii[ok] / np.sqrt(z[ok] ** 2 - radii[ok] ** 2)
            discs = np.column_stack([uv[ok], r_px])
        _draw_nuisances(img, rng, config, discs)
        for u, v, r_px in discs:
            _draw_disc(img, u, v, r_px, config.marker_intensity, config)
        images.append(img)
    return images[0], images[1]


def marker_scene(
    n: int,
    *,
    rng: np.random.Generator,
    depth_mm: float = 400.0,
    spread_mm: float = 70.0,
    radius_mm: float = 4.0,
    min_separation_mm: float = 14.0,
) -> tuple[np.ndarray, np.ndarray]:
    """A breast-like marker layout: n sphere centres on a dome facing the camera, well separated.

    Args:
        n: number of markers.
        rng: random generator.
        depth_mm: distance of the dome's apex from the left camera, mm.
        spread_mm: lateral half-extent of the layout, mm.
        radius_mm: sphere radius, mm.
        min_separation_mm: minimum centre distance, mm.
    Returns:
        (centres_mm (n, 3) left-camera frame, radii_mm (n,)).
    """
    pts: list[np.ndarray] = []
    dome_r = 110.0
    tries = 0
    while len(pts) < n:
        tries += 1
        if tries > 20000:
            raise ValueError(
                f"marker_scene: cannot place {n} markers {min_separation_mm} mm apart in {spread_mm} mm"
            )
        xy = rng.uniform(-spread_mm, spread_mm, 2)
        if np.hypot(*xy) > spread_mm:
            continue
        # Dome bulging towards the camera; centre shifted by half the baseline so both cameras see it centred.
        z = depth_mm + dome_r - math.sqrt(max(dome_r**2 - float(xy @ xy), 0.0))
        p = np.array([xy[0] + 32.0, xy[1], z])
        if all(np.linalg.norm(p - q) >= min_separation_mm for q in pts):
            pts.append(p)
    return np.array(pts).reshape(-1, 3), np.full(n, float(radius_mm))
