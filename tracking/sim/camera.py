"""A simulated IR stereo camera: retro-reflective spheres rendered through a calibrated pair.

Each marker sphere (centre in the left-camera frame, mm) is projected into both cameras with their lens
distortion (`cv2.projectPoints`) and drawn as a bright spot whose radius follows the distance (`f * r / Z`),
centred on the projected sphere centre, so the rendered truth for a blob is `project(centre)` (a real sphere's
outline centre is shifted outwards by ~(r/Z)^2 of its offset from the principal point, < 0.1 px here).

Marker appearance (`RenderConfig.appearance`), one of a family so that no detector default is tuned to one look:
- "flat" (the default): a near-uniform disc with a soft edge (`edge_px` wide linear ramp, pixel values equal to
  the disc's area coverage) and a slight brightness fall-off towards the rim (`rim_falloff`);
- "saturated": the same disc overdriven into the sensor's 255 ceiling, a flat top with a 1-2 px rim;
- "soft": a soft-shouldered disc (the disc blurred by a Gaussian of `shoulder_frac * radius`) with a stronger
  fall-off towards the rim, peaking below saturation;
- "defocus": a Gaussian spot of standard deviation `defocus_frac * radius` (a defocused lens).
With `min_intensity` set, marker brightness falls with the distance from the ring light (1/Z^2 from 400 mm) and
differs per marker (retro-reflective film ages unevenly), between `min_intensity` and `marker_intensity`.

Nuisances combine with any appearance: motion blur (`motion_blur_px` long, in `motion_blur_deg` or a random
direction per marker), a background gradient and vignetting (grey levels added to everything, as IR glow from the
skin would be), Gaussian sensor noise, and per image, independent between the two cameras: hot pixels (single
saturated pixels), specular streaks (thin elongated bright lines), glare discs (large soft discs, some made of
merged lobes so they are not round), distractor blobs (marker-like spots seen by one camera only, e.g. a
reflection) and occlusions (a dark needle-like bar cutting a marker's disc). `MARKER_APPEARANCES` names a family
of looks (`appearance_config(name)`), `with_nuisances` adds the standard scene's nuisances to any of them, and
`render_stereo_info` returns the truth per marker (where it was drawn, its peak, whether a bar cuts it).

Only patches around the things drawn are computed; the noisy background is a window into a noise bank built
once per (size, background, sigma), so a 1280x720 pair renders in about a millisecond.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field, replace
from functools import lru_cache
from typing import Any, Literal

import cv2
import numpy as np
from scipy import special

from tracking.config import config_from_dict

APPEARANCES = ("flat", "saturated", "soft", "defocus")
# The ring light's reference distance for the brightness model (min_intensity set): peaks fall as (400 / Z)^2.
BRIGHTNESS_REF_MM = 400.0
# How far a "saturated" disc is overdriven: its unclipped amplitude is this times the room up to 255.
SATURATION_GAIN = 1.6


@dataclass(frozen=True)
class RenderConfig:
    """How the simulated IR images look (see the module docstring for the models).

    Attributes:
        background: mean background gray level 0..255.
        noise_sigma: Gaussian sensor noise, gray levels (std).
        marker_intensity: gray level of a marker's peak (the brightest peak when min_intensity is set).
        rim_falloff: fractional brightness drop from the centre to the rim ("flat", "soft").
        edge_px: width of the disc's soft edge, px (>= 0.5) ("flat", "saturated").
        appearance: "flat" | "saturated" | "soft" | "defocus" (APPEARANCES).
        min_intensity: None = every marker peaks at marker_intensity; a gray level = peaks fall with distance
            (marker_intensity * film * (400 mm / Z)^2, film 0.4..1 per marker) and are clipped to
            [min_intensity, marker_intensity].
        shoulder_frac: "soft": standard deviation of the shoulder, as a fraction of the disc radius.
        defocus_frac: "defocus": standard deviation of the Gaussian spot, as a fraction of the sphere's radius.
        motion_blur_px: length of the motion-blur streak, px (0 = none); the truth is the streak's midpoint.
        motion_blur_deg: direction of the blur in the image (degrees from +u); None = random per marker.
        background_gradient: gray levels added rising linearly across the image (0 = none).
        gradient_deg: direction of the gradient (degrees from +u).
        vignetting: gray levels by which the image centre is brighter than its corners (0 = none).
        hot_pixels: number of saturated single pixels per image.
        specular_blobs: number of specular streaks per image.
        glare_discs: number of glare discs per image (huge, or irregular merged lobes).
        distractor_blobs: number of marker-like discs per image seen by that camera only.
        occlusions: number of markers per image partly hidden by a dark needle-like bar (2-5 px wide).
        avoid_markers: place nuisances clear of the marker discs (so a test knows every marker is detectable);
            False lets glare and streaks cover markers.
    """

    background: float = 12.0
    noise_sigma: float = 2.0
    marker_intensity: float = 235.0
    rim_falloff: float = 0.08
    edge_px: float = 1.0
    appearance: Literal["flat", "saturated", "soft", "defocus"] = "flat"
    min_intensity: float | None = None
    shoulder_frac: float = 0.2
    defocus_frac: float = 0.5
    motion_blur_px: float = 0.0
    motion_blur_deg: float | None = None
    background_gradient: float = 0.0
    gradient_deg: float = 0.0
    vignetting: float = 0.0
    hot_pixels: int = 0
    specular_blobs: int = 0
    glare_discs: int = 0
    distractor_blobs: int = 0
    occlusions: int = 0
    avoid_markers: bool = True

    def __post_init__(self) -> None:
        for name in ("background", "noise_sigma", "marker_intensity", "background_gradient", "vignetting"):
            value = getattr(self, name)
            if not _is_number(value) or not 0 <= value <= 255:
                raise ValueError(f"RenderConfig.{name}: expected a number 0..255, got {value!r}")
        if self.appearance not in APPEARANCES:
            raise ValueError(
                f"RenderConfig.appearance: expected one of {APPEARANCES}, got {self.appearance!r}"
            )
        if self.min_intensity is not None and (
            not _is_number(self.min_intensity) or not 0 <= self.min_intensity <= self.marker_intensity
        ):
            raise ValueError(
                f"RenderConfig.min_intensity: expected None or a number 0..marker_intensity "
                f"({self.marker_intensity}), got {self.min_intensity!r}"
            )
        if not _is_number(self.rim_falloff) or not 0 <= self.rim_falloff < 1:
            raise ValueError(f"RenderConfig.rim_falloff: expected 0 <= value < 1, got {self.rim_falloff!r}")
        if not _is_number(self.edge_px) or not self.edge_px >= 0.5:
            raise ValueError(f"RenderConfig.edge_px: expected >= 0.5 px, got {self.edge_px!r}")
        for name in ("shoulder_frac", "defocus_frac"):
            value = getattr(self, name)
            if not _is_number(value) or not 0.05 <= value <= 2.0:
                raise ValueError(f"RenderConfig.{name}: expected a number 0.05..2, got {value!r}")
        if not _is_number(self.motion_blur_px) or not 0 <= self.motion_blur_px <= 50:
            raise ValueError(f"RenderConfig.motion_blur_px: expected 0..50 px, got {self.motion_blur_px!r}")
        for name in ("motion_blur_deg", "gradient_deg"):
            value = getattr(self, name)
            if not (value is None and name == "motion_blur_deg") and not _is_number(value):
                raise ValueError(f"RenderConfig.{name}: expected a finite number of degrees, got {value!r}")
        for name in ("hot_pixels", "specular_blobs", "glare_discs", "distractor_blobs", "occlusions"):
            value = getattr(self, name)
            if isinstance(value, bool) or not isinstance(value, (int, np.integer)) or value < 0:
                raise ValueError(f"RenderConfig.{name}: expected an integer >= 0, got {value!r}")

    @classmethod
    def from_dict(cls, values: dict) -> RenderConfig:
        return config_from_dict(cls, values)


def _is_number(value: Any) -> bool:
    return (
        isinstance(value, (int, float, np.integer, np.floating))
        and not isinstance(value, bool)
        and (math.isfinite(value))
    )


# The "standard test scene" nuisances: what the detector must reject without a single spurious point.
STANDARD_NUISANCES = RenderConfig(hot_pixels=30, specular_blobs=2, glare_discs=2)

# The family of marker looks the detector's defaults must hold on (`--marker-appearance NAME`). Each is an
# appearance model or one nuisance on top of the default look; "harsh" combines several. `with_nuisances` adds
# the standard scene's hot pixels, streaks and glare to any of them.
MARKER_APPEARANCES: dict[str, RenderConfig] = {
    "default": RenderConfig(),
    "saturated": RenderConfig(appearance="saturated", marker_intensity=255.0, edge_px=1.5, rim_falloff=0.0),
    "soft": RenderConfig(
        appearance="soft", marker_intensity=250.0, min_intensity=100.0, rim_falloff=0.35, noise_sigma=3.0
    ),
    "defocus": RenderConfig(
        appearance="defocus", marker_intensity=250.0, min_intensity=120.0, noise_sigma=2.0
    ),
    "blur": RenderConfig(motion_blur_px=6.0),
    "soft-blur": RenderConfig(
        appearance="soft", marker_intensity=250.0, min_intensity=100.0, rim_falloff=0.35, motion_blur_px=4.0
    ),
    "gradient": RenderConfig(background_gradient=60.0, gradient_deg=30.0),
    "vignette": RenderConfig(vignetting=60.0),
    "noisy": RenderConfig(noise_sigma=8.0),
    "occluded": RenderConfig(occlusions=2),
    "harsh": RenderConfig(
        appearance="soft",
        marker_intensity=250.0,
        min_intensity=100.0,
        rim_falloff=0.35,
        noise_sigma=5.0,
        motion_blur_px=3.0,
        background_gradient=30.0,
        gradient_deg=-60.0,
        vignetting=30.0,
    ),
    # Beyond what a centroid can do: dim soft spots (peaks down to 100) under noise sigma 8 carry too little
    # position information for 0.05 px (the Cramer-Rao bound of the dimmest is ~0.06 px); a stress case only.
    "soft-noisy": RenderConfig(
        appearance="soft", marker_intensity=250.0, min_intensity=100.0, rim_falloff=0.35, noise_sigma=8.0
    ),
}


def appearance_config(name: str, **overrides: Any) -> RenderConfig:
    """The RenderConfig of a named marker appearance (MARKER_APPEARANCES), with fields overridden.

    Raises:
        ValueError: unknown name (the message lists the names) or an invalid override.
    """
    if name not in MARKER_APPEARANCES:
        raise ValueError(f"marker appearance: expected one of {sorted(MARKER_APPEARANCES)}, got {name!r}")
    return replace(MARKER_APPEARANCES[name], **overrides) if overrides else MARKER_APPEARANCES[name]


def with_nuisances(config: RenderConfig, base: RenderConfig = STANDARD_NUISANCES) -> RenderConfig:
    """`config` with the per-image nuisances (hot pixels, streaks, glare, distractors) of `base` added."""
    return replace(
        config,
        hot_pixels=config.hot_pixels + base.hot_pixels,
        specular_blobs=config.specular_blobs + base.specular_blobs,
        glare_discs=config.glare_discs + base.glare_discs,
        distractor_blobs=config.distractor_blobs + base.distractor_blobs,
    )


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


@lru_cache(maxsize=8)
def _shading(h: int, w: int, gradient: float, gradient_deg: float, vignetting: float) -> np.ndarray:
    # Gray levels added to the whole image: a linear ramp 0..gradient along gradient_deg, and a radial
    # vignetting (centre brighter by `vignetting` than the corners).
    xs = np.arange(w, dtype=np.float32)[None, :]
    ys = np.arange(h, dtype=np.float32)[:, None]
    a = math.radians(gradient_deg)
    ramp = xs * math.cos(a) + ys * math.sin(a)
    ramp = (ramp - ramp.min()) / max(float(ramp.max() - ramp.min()), 1e-6)
    rho2 = ((xs - (w - 1) / 2) ** 2 + (ys - (h - 1) / 2) ** 2) / (((w - 1) / 2) ** 2 + ((h - 1) / 2) ** 2)
    shade = gradient * ramp + vignetting * (1.0 - rho2)
    out = np.clip(np.rint(shade), 0, 255).astype(np.uint8)
    out.setflags(write=False)
    return out


def _film(index: int) -> float:
    # Per-marker reflectivity 0.4..1, fixed per marker index so a marker keeps its brightness from frame to frame.
    return 0.4 + 0.6 * ((0.1 + 0.6180339887 * index) % 1.0)


def marker_peak(config: RenderConfig, z_mm: float, index: int) -> float:
    """The peak gray level of marker `index` at depth z_mm (the brightness model of `config`)."""
    if config.min_intensity is None:
        return float(config.marker_intensity)
    p = config.marker_intensity * _film(index) * (BRIGHTNESS_REF_MM / max(z_mm, 1.0)) ** 2
    return float(min(max(p, config.min_intensity), config.marker_intensity))


def _extent(radius: float, config: RenderConfig) -> float:
    """How far from its centre a marker's spot carries signal, px (the drawn patch's half-size)."""
    if config.appearance == "soft":
        return radius + 4.0 * config.shoulder_frac * radius + 1.0
    if config.appearance == "defocus":
        return 4.0 * config.defocus_frac * radius + 1.0
    return radius + config.edge_px + 1.0


def _core_radius(radius: float, config: RenderConfig) -> float:
    """The radius inside which a marker's spot is bright (>= ~15 % of its peak), px."""
    if config.appearance == "defocus":
        return 2.0 * config.defocus_frac * radius
    return radius


def _profile(rho2: np.ndarray, radius: float, config: RenderConfig) -> np.ndarray:
    # Unit-amplitude spot shape on squared distances rho2 (float32, modified in place and returned).
    r2 = np.float32(max(radius, 1e-6) ** 2)
    if config.appearance == "defocus":
        s2 = np.float32((config.defocus_frac * radius) ** 2)
        rho2 *= np.float32(-0.5) / s2
        return np.exp(rho2, out=rho2)
    rho = np.sqrt(rho2)
    if config.appearance == "soft":
        sigma = config.shoulder_frac * radius
        cover = 0.5 * special.erfc((rho - np.float32(radius)) * np.float32(1.0 / (math.sqrt(2.0) * sigma)))
    else:
        cover = rho * np.float32(-1.0 / config.edge_px)
        cover += np.float32(radius / config.edge_px + 0.5)
        np.clip(cover, 0.0, 1.0, out=cover)
    np.minimum(rho2, r2, out=rho2)
    rho2 *= np.float32(-config.rim_falloff) / r2
    rho2 += np.float32(1.0)
    cover *= rho2
    return cover.astype(np.float32, copy=False)


def _draw_marker(
    img: np.ndarray,
    cx: float,
    cy: float,
    radius: float,
    peak: float,
    config: RenderConfig,
    *,
    blur_dir: tuple[float, float] | None = None,
) -> None:
    """One marker spot of `config.appearance`, motion-blurred along blur_dir (unit) by config.motion_blur_px."""
    if config.appearance == "flat" and (blur_dir is None or config.motion_blur_px == 0):
        _draw_disc(img, cx, cy, radius, peak, config)
        return
    if config.appearance == "saturated":
        amplitude = SATURATION_GAIN * (255.0 - config.background)
    else:
        amplitude = peak - config.background
    length = config.motion_blur_px if blur_dir is not None else 0.0
    box = _patch(img, cx, cy, _extent(radius, config) + 0.5 * length)
    if box is None:
        return
    x0, x1, y0, y1 = box
    xs = np.arange(x0, x1, dtype=np.float32) - np.float32(cx)
    ys = np.arange(y0, y1, dtype=np.float32) - np.float32(cy)
    if length > 0:
        # The exposure integrates the spot along the streak: the mean of shifted spots (truth: the midpoint).
        n = int(math.ceil(2.0 * length)) + 1
        signal = np.zeros((len(ys), len(xs)), np.float32)
        for t in np.linspace(-0.5 * length, 0.5 * length, n):
            dx, dy = np.float32(t * blur_dir[0]), np.float32(t * blur_dir[1])
            signal += _profile((xs[None, :] - dx) ** 2 + (ys[:, None] - dy) ** 2, radius, config)
        signal *= np.float32(amplitude / n)
    else:
        signal = _profile(xs[None, :] ** 2 + ys[:, None] ** 2, radius, config)
        signal *= np.float32(amplitude)
    _composite(img, box, signal, config.background)


def _occlude(
    img: np.ndarray,
    before: np.ndarray,
    box,
    cx: float,
    cy: float,
    angle: float,
    offset: float,
    width: float,
) -> None:
    # A dark bar (the needle's shaft, seen against the background) across the marker: inside the bar the image
    # shows what was there before the marker was drawn.
    x0, x1, y0, y1 = box
    xs = np.arange(x0, x1, dtype=np.float32)[None, :] - np.float32(cx)
    ys = np.arange(y0, y1, dtype=np.float32)[:, None] - np.float32(cy)
    dist = np.abs(xs * np.float32(-math.sin(angle)) + ys * np.float32(math.cos(angle)) - np.float32(offset))
    cover = np.clip(np.float32(0.5 * width + 0.5) - dist, 0.0, 1.0)
    patch = img[y0:y1, x0:x1]
    blended = patch * (1.0 - cover) + before * cover
    patch[...] = np.clip(np.rint(blended), 0, 255).astype(np.uint8)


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
    placed = np.zeros((0, 3)) if keep_out is None else keep_out
    for _ in range(config.distractor_blobs):
        radius = rng.uniform(4, 10)
        cx, cy = _position(img, rng, radius + 2, placed, margin=20.0)
        _draw_marker(img, cx, cy, radius, config.marker_intensity, config)
        if keep_out is not None:  # marker-like distractors also stay clear of each other
            placed = np.vstack([placed, [cx, cy, radius + config.edge_px]])
    if config.hot_pixels:
        ys = rng.integers(0, h, config.hot_pixels)
        xs = rng.integers(0, w, config.hot_pixels)
        img[ys, xs] = 255


@dataclass(frozen=True)
class MarkerTruth:
    """Where the renderer drew each marker in one camera's image.

    Attributes:
        uv_px: (N, 2) true image centre (projected sphere centre; the streak's midpoint when blurred), px; NaN
            where not drawn.
        drawn: (N,) bool: drawn (visible, in front of the camera, at least partly inside the image).
        cut: (N,) bool: a dark occluder bar crosses the marker's spot (its centroid is not to be trusted).
        peak: (N,) gray level of the marker's peak (before noise and the background shading).
        radius_px: (N,) the sphere's image radius, px.
    """

    uv_px: np.ndarray
    drawn: np.ndarray
    cut: np.ndarray
    peak: np.ndarray
    radius_px: np.ndarray


@dataclass(frozen=True)
class RenderedPair:
    """A rendered stereo pair and, per camera, the truth about every marker."""

    left: np.ndarray
    right: np.ndarray
    truth_left: MarkerTruth
    truth_right: MarkerTruth


def render_stereo(calib: Any, centres_camera_mm: np.ndarray, radii_mm: np.ndarray, **kwargs: Any):
    """The (left, right) (H, W) uint8 images of `render_stereo_info` (same arguments), without the truth."""
    pair = render_stereo_info(calib, centres_camera_mm, radii_mm, **kwargs)
    return pair.left, pair.right


def render_stereo_info(
    calib: Any,
    centres_camera_mm: np.ndarray,
    radii_mm: np.ndarray,
    *,
    rng: np.random.Generator,
    config: RenderConfig = RenderConfig(),
    visible: np.ndarray | None = None,
) -> RenderedPair:
    """Render the marker spheres through both cameras of `calib`, with the truth per marker and camera.

    Args:
        calib: StereoCalibration (image_size, intrinsics, distortion, R, T).
        centres_camera_mm: (N, 3) sphere centres in the left-camera frame, mm.
        radii_mm: (N,) or scalar sphere radii, mm.
        rng: the frame's random generator (noise offset, nuisances); same rng state -> same images.
        config: appearance and nuisances.
        visible: (N,) bool for both cameras or (N, 2) bool (left, right); None = all visible.
    Returns:
        RenderedPair: left and right (H, W) uint8 images and their MarkerTruth.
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
    blur = config.motion_blur_px > 0
    if blur and config.motion_blur_deg is None:
        angles = rng.uniform(0.0, math.pi, n)  # one direction per marker, the same in both cameras
    else:
        angles = np.full(n, math.radians(config.motion_blur_deg or 0.0))
    shaded = config.background_gradient > 0 or config.vignetting > 0
    images, truths = [], []
    for k, camera in enumerate(("left", "right")):
        img = _background(h, w, config, rng)
        if shaded:
            shading = _shading(h, w, config.background_gradient, config.gradient_deg, config.vignetting)
            cv2.add(img, shading, dst=img)
        truth_uv = np.full((n, 2), np.nan)
        drawn = np.zeros(n, dtype=bool)
        cut = np.zeros(n, dtype=bool)
        peaks = np.zeros(n)
        r_all = np.zeros(n)
        spot_reach = np.zeros(n)  # how far each spot carries signal, its motion blur included, px
        discs = np.zeros((0, 3))
        ok_idx = np.zeros(0, dtype=np.int64)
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
            ok_idx = np.flatnonzero(ok)
            r_px = f * radii[ok] / np.sqrt(z[ok] ** 2 - radii[ok] ** 2)
            discs = np.column_stack([uv[ok], r_px])
            for i, (u, v, r) in zip(ok_idx, discs, strict=True):
                peaks[i] = marker_peak(config, float(z[i]), int(i))
                r_all[i] = r
                spot_reach[i] = e = _extent(r, config) + 0.5 * config.motion_blur_px
                drawn[i] = -e < u < w - 1 + e and -e < v < h - 1 + e
                truth_uv[i] = (u, v)
        keep_out = discs
        if len(discs) and (config.appearance != "flat" or config.motion_blur_px > 0):
            # Nuisances stay clear of the whole spot (a soft or defocused spot reaches beyond the sphere's radius).
            keep_out = np.column_stack([discs[:, :2], spot_reach[ok_idx]])
        _draw_nuisances(img, rng, config, keep_out)
        bars: dict[int, tuple[float, float, float]] = {}
        candidates = ok_idx[drawn[ok_idx]] if len(ok_idx) else ok_idx
        if config.occlusions and len(candidates):
            chosen = rng.choice(candidates, size=min(config.occlusions, len(candidates)), replace=False)
            for i in chosen:
                width = float(rng.uniform(2.0, 5.0))
                reach = _core_radius(float(r_all[i]), config) + 0.5 * width - 0.5
                bars[int(i)] = (float(rng.uniform(0.0, math.pi)), float(rng.uniform(-reach, reach)), width)
                cut[i] = True
        for i, (u, v, r_px) in zip(ok_idx, discs, strict=True):
            direction = (math.cos(angles[i]), math.sin(angles[i])) if blur else None
            bar = bars.get(int(i))
            if bar is None:
                _draw_marker(img, u, v, r_px, peaks[i], config, blur_dir=direction)
                continue
            box = _patch(img, u, v, spot_reach[i] + 1.0)
            before = img[box[2] : box[3], box[0] : box[1]].astype(np.float32) if box is not None else None
            _draw_marker(img, u, v, r_px, peaks[i], config, blur_dir=direction)
            if box is not None:
                _occlude(img, before, box, u, v, *bar)
        images.append(img)
        truths.append(
            MarkerTruth(
                uv_px=np.where(drawn[:, None], truth_uv, np.nan),
                drawn=drawn,
                cut=cut,
                peak=peaks,
                radius_px=r_all,
            )
        )
    return RenderedPair(images[0], images[1], truths[0], truths[1])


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
