"""A synthetic MRI of a silicone/PVC breast phantom with skin markers and lesions, and its ground truth.

Geometry (scanner RAS mm, volume centred on the origin): a flat chest-wall slab (tissue) at the posterior
side, y in [chest_back_mm, chest_wall_y_mm], spanning the whole x-z extent; on it a hemi-ellipsoid breast
centred at (0, chest_wall_y_mm, 0) with semi-axes (a_x, b_y, c_z) pointing anterior (+y). Skin markers are
bright spheres (vaseline capsules) outside the skin, their bright core `marker_gap_mm` off the skin (the
capsule's plastic wall is MRI-invisible). Lesions are bright, slightly blurred spheres deep inside the breast.

Image formation: analytic partial-volume edges (each voxel's inside fraction from the signed distance to the
surface), a smooth multiplicative bias field, Rician noise (magnitude of complex Gaussian noise), a faint
smooth fibroglandular texture. Deterministic per seed.
"""

from __future__ import annotations

import math
from typing import Any

import numpy as np

from mri.volume import Volume

TISSUE = 0.35
LESION = 0.65
MARKER = 1.0
NOISE_SIGMA = 0.015
BIAS_AMPLITUDE = 0.10  # the field spans 1 +- 0.10 over the field of view
TEXTURE_AMPLITUDE = 0.02


def _pv(signed_distance_mm: np.ndarray, voxel_mm: float) -> np.ndarray:
    """Inside fraction of a voxel from the signed distance (negative inside) of its centre to a surface."""
    out = signed_distance_mm * np.float32(-1.0 / voxel_mm)
    out += np.float32(0.5)
    return np.clip(out, 0.0, 1.0, out=out)


def _ellipsoid_sd(
    x: np.ndarray, y: np.ndarray, z: np.ndarray, axes: tuple[float, float, float]
) -> np.ndarray:
    """First-order signed distance (mm) to an ellipsoid centred at the origin (exact enough within a voxel)."""
    a, b, c = (float(s) for s in axes)
    q2 = (x / a) ** 2 + (y / b) ** 2 + (z / c) ** 2
    # |grad q^2| / 2 = |(x/a^2, y/b^2, z/c^2)|; sd ~ (q^2 - 1) / |grad q^2| near the surface
    grad = np.sqrt((x / a**2) ** 2 + (y / b**2) ** 2 + (z / c**2) ** 2)
    grad = np.maximum(grad, 1e-6)
    sd = (q2 - 1.0) / (2.0 * grad)
    return np.maximum(sd, -max(a, b, c))


def _surface_point(u: float, v: float, axes: tuple[float, float, float]) -> tuple[np.ndarray, np.ndarray]:
    """Point on the anterior half-ellipsoid at polar angle u from the apex (+y) and azimuth v; outward normal."""
    a, b, c = axes
    p = np.array([a * math.sin(u) * math.cos(v), b * math.cos(u), c * math.sin(u) * math.sin(v)])
    n = np.array([p[0] / a**2, p[1] / b**2, p[2] / c**2])
    return p, n / np.linalg.norm(n)


def _pick_markers(
    rng: np.random.Generator,
    n: int,
    axes: tuple[float, float, float],
    centre: np.ndarray,
    radii: np.ndarray,
    gap_mm: float,
    *,
    min_separation_mm: float = 15.0,
    min_distance_gap_mm: float = 2.0,
    max_polar_deg: float = 80.0,
    candidates: int = 64,
    iterations: int = 700,
    restarts: int = 1,
) -> tuple[np.ndarray, float]:
    """Random placement then stochastic local search: spread, non-coplanar, pairwise distances >= 2 mm apart.

    The penalty is the summed shortfall of the gaps between sorted pairwise distances below
    `min_distance_gap_mm` (plus a large term for markers closer than `min_separation_mm`). Each step moves one
    marker of the worst-violating pair of distances to the best of `candidates` nearby skin points.
    Up to 9 markers the 2 mm rule is met (checked for many seeds). With 10-12 markers spread >= 15 mm apart
    on a breast of this size it is practically infeasible (45-66 distances would have to tile the ~165 mm
    range of possible distances at 2 mm spacing; a beam search also fails at the 10th marker): then the best
    configuration found is returned with its achieved smallest gap (about 1.5 mm for 10, 0.6 mm for 12).

    Returns:
        (markers (n, 3) RAS mm, smallest gap between any two pairwise distances in mm).
    """
    a, b, c = axes
    inv_sq = np.array([1 / (a * a), 1 / (b * b), 1 / (c * c)])
    cos_max = math.cos(math.radians(max_polar_deg))

    def place(k: int, cu: np.ndarray, v: np.ndarray) -> np.ndarray:
        u = np.arccos(np.clip(cu, cos_max, 1.0))
        s = np.stack([a * np.sin(u) * np.cos(v), b * np.cos(u), c * np.sin(u) * np.sin(v)], axis=-1)
        nrm = s * inv_sq
        nrm /= np.linalg.norm(nrm, axis=-1, keepdims=True)
        return centre + s + nrm * (radii[k] + gap_mm)

    iu = np.triu_indices(n, 1)
    g = min_distance_gap_mm

    def penalty(d: np.ndarray) -> np.ndarray:  # d (..., P) pairwise distances
        gaps = np.diff(np.sort(d, axis=-1), axis=-1)
        return np.sum(np.maximum(g - gaps, 0.0), axis=-1) + 100.0 * np.sum(
            np.maximum(min_separation_mm - d, 0.0), axis=-1
        )

    best_pts, best_gap = None, -1.0
    for _restart in range(restarts):
        cu = rng.uniform(cos_max, 1.0, size=n)
        v = rng.uniform(0, 2 * math.pi, size=n)
        pts = np.array([place(k, cu[k], v[k]) for k in range(n)])
        for _it in range(iterations):
            d = np.linalg.norm(pts[:, None] - pts[None], axis=2)[iu]
            order = np.argsort(d)
            gaps = np.diff(d[order])
            if d.min() >= min_separation_mm and gaps.min() > best_gap:
                sv = np.linalg.svd(pts - pts.mean(axis=0), compute_uv=False)
                if sv[-1] / math.sqrt(n) > 5.0:  # RMS out-of-plane spread > 5 mm: not coplanar
                    best_pts, best_gap = pts.copy(), float(gaps.min())
                    if best_gap >= g:
                        return best_pts, best_gap
            bad = np.flatnonzero(gaps < g)
            j = int(rng.choice(bad)) if bad.size else int(np.argmin(d))
            pair = order[j : j + 2] if bad.size else order[:1]
            m = int(rng.choice(np.concatenate([iu[0][pair], iu[1][pair]])))
            step = rng.uniform(0.02, 0.3)
            ccu = np.concatenate([[cu[m]], cu[m] + step * rng.normal(size=candidates)])
            cv = np.concatenate([[v[m]], v[m] + 2 * step * rng.normal(size=candidates)])
            ccu = np.clip(ccu, cos_max, 1.0)
            cand = place(m, ccu, cv)  # (C, 3)
            trial = np.repeat(pts[None], len(cand), axis=0)
            trial[:, m] = cand
            dd = np.linalg.norm(trial[:, :, None] - trial[:, None, :], axis=3)[:, iu[0], iu[1]]
            pen = penalty(dd)
            best = int(np.argmin(pen[1:])) + 1 if rng.uniform() < 0.3 else int(np.argmin(pen))
            cu[m], v[m], pts[m] = ccu[best], cv[best], cand[best]
    if best_pts is None:
        raise ValueError(f"n_markers: could not place {n} separated, non-coplanar markers on this breast")
    return best_pts, best_gap


def make_phantom(
    seed: int = 0,
    *,
    n_markers: int = 9,
    n_lesions: int = 1,
    shape: tuple[int, int, int] = (256, 256, 160),
    spacing_mm: float | tuple[float, float, float] = 1.0,
    distractors: bool = True,
    marker_gap_mm: float = 2.0,
    render: bool = True,
) -> tuple[Volume | None, dict[str, Any]]:
    """Build the phantom scan and its ground truth.

    Args:
        seed: random seed; the same seed gives the same volume and truth.
        n_markers: skin markers, 3..12 (the paper uses 8-12). All pairwise distances differ by >= 2 mm for up
            to 9 markers; beyond that truth["min_distance_gap_mm"] says how far apart they are (see _pick_markers).
        n_lesions: internal lesions, 0..4, diameters 5-15 mm.
        shape: (I, J, K) voxels along x (R), y (A), z (S).
        spacing_mm: voxel size in mm (one number or three).
        distractors: add bright non-marker objects in the air in front of the breast that segmentation must
            reject: a 1 mm bead (too small), a tube (not spherical) and a flat pad (too large), where they fit.
        marker_gap_mm: MRI-invisible capsule wall between a marker's bright core and the skin, mm (>= 0).
        render: synthesise the image; False returns (None, truth) with the same truth, ~20x faster (for the
            simulated world and tests that need the geometry only: `phantom_truth`).
    Returns:
        (Volume or None, truth) where truth = {"seed", "markers_mm" (N, 3) list, "marker_radii_mm", "lesions":
        [{"name", "centroid_mm", "radius_mm"}], "body": {...parameters to rebuild the skin surface...},
        "intensities": {...}, "shape", "spacing_mm"}. All coordinates scanner RAS mm.
    """
    if not 3 <= n_markers <= 12:
        raise ValueError(f"n_markers: expected 3..12, got {n_markers!r}")
    if not 0.0 <= marker_gap_mm <= 10.0:
        raise ValueError(f"marker_gap_mm: expected 0..10 mm, got {marker_gap_mm!r}")
    if not 0 <= n_lesions <= 4:
        raise ValueError(f"n_lesions: expected 0..4, got {n_lesions!r}")
    shape = tuple(int(s) for s in shape)  # type: ignore[assignment]
    if len(shape) != 3 or min(shape) < 32:
        raise ValueError(f"shape: expected 3 sizes >= 32 voxels, got {shape!r}")
    sp = np.broadcast_to(np.asarray(spacing_mm, dtype=np.float64), (3,)).copy()
    if not np.all(sp > 0):
        raise ValueError(f"spacing_mm: expected positive sizes, got {spacing_mm!r}")
    rng = np.random.default_rng(seed)
    extent = np.array(shape) * sp
    affine = np.diag([*sp, 1.0])
    affine[:3, 3] = -0.5 * (np.array(shape) - 1) * sp  # voxel centres symmetric about the origin

    # Body: sizes scale with the field of view so small test volumes still hold a plausible breast.
    half = 0.5 * extent
    margin = 14.0  # room for markers (r <= 6 mm + gap) inside the field of view
    a_x = float(min(0.66 * half[0], half[0] - margin) * rng.uniform(0.92, 1.0))
    c_z = float((half[2] - margin) * rng.uniform(0.92, 1.0))
    chest_back = float(-half[1] + 0.12 * extent[1])
    chest_wall = float(chest_back + 0.14 * extent[1])
    b_y = float(min(0.9 * (half[1] - margin - chest_wall), 1.1 * c_z) * rng.uniform(0.9, 1.0))
    axes = (a_x, b_y, c_z)
    centre = np.array([0.0, chest_wall, 0.0])
    body = {
        "kind": "hemi-ellipsoid-on-slab",
        "centre_mm": centre.tolist(),
        "semi_axes_mm": list(axes),
        "chest_wall_y_mm": chest_wall,
        "chest_back_y_mm": chest_back,
        "anterior_axis": [0.0, 1.0, 0.0],
        "description": "skin = boundary of (ellipsoid(centre, semi_axes) with y >= chest_wall_y) union "
        "(slab chest_back_y <= y <= chest_wall_y over the whole x-z field of view)",
    }

    radii = rng.uniform(4.0, 6.0, size=n_markers)
    gap = float(marker_gap_mm)
    markers, distance_gap = _pick_markers(rng, n_markers, axes, centre, radii, gap)

    lesions = []
    for li in range(n_lesions):
        for _ in range(1000):
            r_l = float(rng.uniform(2.5, 7.5))
            # uniform inside the breast's inner 60 % ellipsoid, anterior of the chest wall
            d = rng.normal(size=3)
            d /= np.linalg.norm(d)
            p = centre + np.array(axes) * 0.6 * d * rng.uniform(0, 1) ** (1 / 3)
            p[1] = centre[1] + abs(p[1] - centre[1]) + r_l + 6.0
            sd = float(_ellipsoid_sd(*(p - centre), axes))
            if sd > -(r_l + 10.0):
                continue
            if any(
                np.linalg.norm(p - np.asarray(o["centroid_mm"])) < o["radius_mm"] + r_l + 10.0
                for o in lesions
            ):
                continue
            lesions.append({"name": f"lesion-{li + 1}", "centroid_mm": p.tolist(), "radius_mm": r_l})
            break
        else:
            raise ValueError(f"n_lesions: could not place {n_lesions} lesions inside this breast")

    if not render:
        placed = _place_distractors(markers, centre[1] + b_y, half) if distractors else []
        return None, _truth(seed, shape, sp, affine, markers, radii, gap, distance_gap, lesions, placed, body)

    # ---- render
    xs = affine[0, 3] + sp[0] * np.arange(shape[0], dtype=np.float32)
    ys = affine[1, 3] + sp[1] * np.arange(shape[1], dtype=np.float32)
    zs = affine[2, 3] + sp[2] * np.arange(shape[2], dtype=np.float32)
    vox = float(np.mean(sp))
    X, Y, Z = xs[:, None, None], ys[None, :, None], zs[None, None, :]
    # chest-wall slab: a function of y only, broadcast over x and z
    slab_y = _pv(np.maximum(np.float32(chest_back) - ys, ys - np.float32(chest_wall)), vox)
    tissue = np.empty(shape, dtype=np.float32)
    tissue[...] = slab_y[None, :, None]
    # breast: the signed distance is only needed inside the ellipsoid's bounding box (+ 2 voxels)
    lo = [int(np.searchsorted(g, centre[i] - axes[i] - 2 * vox)) for i, g in enumerate((xs, ys, zs))]
    lo[1] = int(np.searchsorted(ys, chest_wall - 2 * vox))
    hi = [int(np.searchsorted(g, centre[i] + axes[i] + 2 * vox)) for i, g in enumerate((xs, ys, zs))]
    box = tuple(slice(a, b) for a, b in zip(lo, hi, strict=True))
    bx, by, bz = X[box[0]], Y[:, box[1]], Z[:, :, box[2]]
    sd_breast = _ellipsoid_sd(bx - float(centre[0]), by - float(centre[1]), bz - float(centre[2]), axes)
    breast = _pv(np.maximum(sd_breast, np.float32(chest_wall - 1.0) - by), vox)  # posterior half cut off
    np.maximum(tissue[box], breast, out=tissue[box])
    del sd_breast, breast

    # faint smooth texture (fibroglandular pattern): a few separable random low-frequency waves (cheap)
    texture = np.zeros(shape, dtype=np.float32)
    for _ in range(4):
        waves = []
        for ax_coords, h in ((xs, half[0]), (ys, half[1]), (zs, half[2])):
            k = rng.uniform(1.5, 5.0) * math.pi / h
            waves.append(np.cos(k * ax_coords + rng.uniform(0, 2 * math.pi)).astype(np.float32))
        texture += (waves[0][:, None] * waves[1][None, :])[:, :, None] * waves[2][None, None, :]
    texture *= TEXTURE_AMPLITUDE / 2.0
    texture += TISSUE
    img = tissue
    img *= texture
    del texture

    def paint(c: np.ndarray, r: float, value: float, blur_mm: float) -> None:
        lo = np.maximum(np.floor((c - r - 3 * blur_mm - 3 - affine[:3, 3]) / sp).astype(int), 0)
        hi = np.minimum(np.ceil((c + r + 3 * blur_mm + 3 - affine[:3, 3]) / sp).astype(int) + 1, shape)
        gx, gy, gz = (
            xs[lo[0] : hi[0], None, None],
            ys[None, lo[1] : hi[1], None],
            zs[None, None, lo[2] : hi[2]],
        )
        d = np.sqrt((gx - c[0]) ** 2 + (gy - c[1]) ** 2 + (gz - c[2]) ** 2) - r
        frac = _pv(d, max(vox, blur_mm))
        roi = img[lo[0] : hi[0], lo[1] : hi[1], lo[2] : hi[2]]
        roi[...] = roi * (1 - frac) + value * frac

    for les in lesions:
        paint(np.asarray(les["centroid_mm"]), les["radius_mm"], LESION, 2.0)
    for c, r in zip(markers, radii, strict=True):
        paint(c, float(r), MARKER, vox)

    placed = []
    if distractors:
        placed = _paint_distractors(img, xs, ys, zs, markers, centre[1] + b_y, half, vox)

    # smooth multiplicative bias field: random low-order polynomial over the normalised field of view
    u, v, w = xs / float(half[0]), ys / float(half[1]), zs / float(half[2])
    coef = rng.uniform(-1, 1, size=6).astype(np.float32)
    field_xy = coef[0] * u[:, None] + coef[1] * v[None, :] + coef[3] * u[:, None] * v[None, :]
    field_xy += coef[4] * (u[:, None] ** 2 - 0.33)
    field_z = coef[2] * w + coef[5] * w * w
    peak = float(np.max(np.abs(field_xy)) + np.max(np.abs(field_z)))  # bound of |field|
    field = field_xy[:, :, None] + field_z[None, None, :]
    field *= BIAS_AMPLITUDE / max(peak, 1e-6)
    field += 1.0
    img *= field
    del field
    n1 = rng.standard_normal(size=img.shape, dtype=np.float32)
    n1 *= NOISE_SIGMA
    img += n1
    n1 = rng.standard_normal(size=img.shape, dtype=np.float32)
    n1 *= NOISE_SIGMA
    np.square(img, out=img)
    img += np.square(n1)
    del n1
    np.sqrt(img, out=img)
    img *= 1000.0  # scanner-like integer range
    volume = Volume(img, affine, sp, f"phantom(seed={seed})")
    return volume, _truth(seed, shape, sp, affine, markers, radii, gap, distance_gap, lesions, placed, body)


def _truth(
    seed, shape, sp, affine, markers, radii, gap, distance_gap, lesions, placed, body
) -> dict[str, Any]:
    return {
        "format": "breastnav-phantom-truth",
        "seed": int(seed),
        "shape": list(shape),
        "spacing_mm": sp.tolist(),
        "affine": affine.tolist(),
        "markers_mm": markers.tolist(),
        "marker_radii_mm": radii.tolist(),
        "marker_gap_mm": gap,
        "min_distance_gap_mm": distance_gap,  # smallest gap between any two pairwise marker distances
        "lesions": lesions,
        "distractors": placed,
        "body": body,
        "intensities": {
            "tissue": TISSUE * 1000,
            "lesion": LESION * 1000,
            "marker": MARKER * 1000,
            "noise_sigma": NOISE_SIGMA * 1000,
            "bias_amplitude": BIAS_AMPLITUDE,
        },
    }


def phantom_truth(seed: int = 0, **phantom_kwargs: Any) -> dict[str, Any]:
    """The phantom's ground truth without synthesising its image: `make_phantom(seed, render=False)[1]`, the
    same truth `make_phantom(seed)` returns."""
    return make_phantom(seed, render=False, **phantom_kwargs)[1]


_DISTRACTOR_SPECS = (
    ("bead", "too small", (-0.45, 0.4)),
    ("tube", "not spherical", (0.0, -0.35)),
    ("pad", "too large / flat", (0.35, 0.35)),
)


def _place_distractors(markers: np.ndarray, apex_y: float, half: np.ndarray) -> list[dict[str, Any]]:
    """Where the bright non-marker objects go: in the air anterior of the breast, >= 25 mm from every marker
    (where the field of view allows)."""
    y = apex_y + 14.0
    if y + 4.0 > half[1] - 2.0:
        return []
    placed = []
    for name, why, (fx, fz) in _DISTRACTOR_SPECS:
        c = np.array([fx * half[0], y, fz * half[2]])
        if np.min(np.linalg.norm(markers - c, axis=1)) < 25.0:
            continue
        placed.append({"kind": name, "centre_mm": c.tolist(), "expected_rejection": why})
    return placed


def _paint_distractors(
    img: np.ndarray,
    xs: np.ndarray,
    ys: np.ndarray,
    zs: np.ndarray,
    markers: np.ndarray,
    apex_y: float,
    half: np.ndarray,
    vox: float,
) -> list[dict[str, Any]]:
    """Paint the objects `_place_distractors` places (a 1 mm bead, a 3 x 40 mm tube, a 30 x 4 x 30 mm pad)."""
    X, Y, Z = xs[:, None, None], ys[None, :, None], zs[None, None, :]
    placed = _place_distractors(markers, apex_y, half)
    for item in placed:
        name, c = item["kind"], np.asarray(item["centre_mm"])
        lo = [int(np.searchsorted(g, c[i] - 25.0)) for i, g in enumerate((xs, ys, zs))]
        hi = [int(np.searchsorted(g, c[i] + 25.0)) for i, g in enumerate((xs, ys, zs))]
        sl = tuple(slice(a, b) for a, b in zip(lo, hi, strict=True))
        gx, gy, gz = X[sl[0]] - c[0], Y[:, sl[1]] - c[1], Z[:, :, sl[2]] - c[2]
        if name == "bead":
            sd = np.sqrt(gx**2 + gy**2 + gz**2) - 1.0
        elif name == "tube":  # 3 mm wide, 40 mm long along x
            sd = np.maximum(np.sqrt(gy**2 + gz**2) - 1.5, np.abs(gx) - 20.0)
        else:  # 30 x 4 x 30 mm pad
            sd = np.maximum(np.maximum(np.abs(gx) - 15.0, np.abs(gy) - 2.0), np.abs(gz) - 15.0)
        frac = _pv(sd.astype(np.float32), vox)
        roi = img[sl]
        roi[...] = np.maximum(roi, MARKER * frac)
    return placed


def skin_signed_distance(points_mm: np.ndarray, body: dict[str, Any]) -> np.ndarray:
    """Approximate signed distance (mm, negative inside) of RAS points to the phantom's breast skin.

    Args:
        points_mm: (K, 3) RAS mm.
        body: truth["body"] from `make_phantom`.
    Returns:
        (K,) signed distances to the hemi-ellipsoid part of the skin (first order, accurate near the skin).
    """
    p = np.asarray(points_mm, dtype=np.float64) - np.asarray(body["centre_mm"])
    return _ellipsoid_sd(p[:, 0], p[:, 1], p[:, 2], tuple(body["semi_axes_mm"]))


def phantom_model(seed: int = 0, *, config=None, progress=None, **phantom_kwargs):
    """Make a phantom and run the real segmentation on it.

    Args:
        seed: phantom seed.
        config: optional mri.segment.SegmentationConfig.
        progress: optional callback(fraction 0..1).
        **phantom_kwargs: passed to `make_phantom` (n_markers, n_lesions, shape, spacing_mm).
    Returns:
        (PatientModel, truth) - the model is what `breastnav segment` would produce for the phantom scan.
    """
    from mri.segment import SegmentationConfig, segment_volume

    volume, truth = make_phantom(seed, **phantom_kwargs)
    model, _report = segment_volume(volume, config or SegmentationConfig(), progress=progress)
    return model, truth
