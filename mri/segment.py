"""Segment a breast MRI into the patient model: skin markers, lesions and the skin surface.

Method (all thresholds overridable in `SegmentationConfig`):
1. Intensity classes: three-class Otsu on a sub-sample gives the body threshold (air | tissue) and the bright
   threshold (tissue | enhancing: markers, lesions). The tissue level is the median between the two; the lesion
   threshold defaults to halfway between the tissue level and the bright threshold.
2. Bright components: one full-resolution connected-component pass at min(marker, lesion) threshold.
   Each component is examined in its own cropped ROI: components with air around them (a shell where
   intensity < body threshold) are skin-marker candidates, components wrapped in tissue are lesion candidates.
3. Marker filters: volume range from the diameter range (mm -> mm^3 of a sphere), sphericity (sqrt of the
   smallest / largest inertia eigenvalue, 1 for a sphere), fill of the bounding sphere, not touching the
   field-of-view edge. Centroid = background-subtracted intensity-weighted mean over the component grown by
   one voxel (captures the partial-volume rim symmetrically), in RAS mm.
4. Lesions: candidates inside the body within the lesion diameter range, largest first (lesion-1, ...), or
   the components at/near user seed points (RAS mm). Centroid weighted by intensity above the local tissue level.
5. Surface: `mri.surface.surface_mesh` on a coarse grid.
"""

from __future__ import annotations

import math
import time
from collections.abc import Callable
from dataclasses import asdict, dataclass, field
from typing import Any

import numpy as np
from scipy import ndimage

from mri.model import Lesion, PatientModel
from mri.volume import Volume

ProgressFn = Callable[[float], None]


@dataclass(frozen=True)
class SegmentationConfig:
    """Every segmentation parameter. Intensities are in the scan's units; None = automatic (Otsu-based).

    Attributes:
        body_threshold: air | tissue intensity; None = lower three-class Otsu threshold.
        marker_threshold: markers are brighter than this; None = upper three-class Otsu threshold.
        marker_diameter_mm: (min, max) marker diameter, mm; the volume filter is a sphere's volume range.
        marker_min_sphericity: sqrt(smallest / largest inertia eigenvalue), 0..1 (1 = sphere).
        marker_min_fill: fraction of the component's bounding sphere it fills, 0..1.
        marker_min_air_fraction: fraction of the 3-voxel shell around a marker that is air (skin markers sit
            outside the body); lower = inside the body (a lesion, not a marker).
        lesion_threshold: lesions are brighter than this; None = halfway between tissue and marker threshold.
        lesion_diameter_mm: (min, max) equivalent-sphere diameter of an automatically found lesion, mm.
        lesion_seeds_mm: seed points (RAS mm); when given, exactly one lesion per seed, in seed order.
        lesion_seed_search_mm: a seed may lie up to this far (mm) from its lesion's voxels.
        max_lesions: at most this many automatic lesions (largest first).
        surface: build the skin mesh.
        surface_voxel_mm: coarse grid for the body mask and marching cubes, mm.
        surface_smoothing_iterations: Taubin smoothing passes.
        max_faces: skin mesh face budget.
        tetmesh: build the tetrahedral mesh of the breast volume (FE registration; `mri.tetmesh`).
        tetmesh_cell_mm: its grid size, mm.
    """

    body_threshold: float | None = None
    marker_threshold: float | None = None
    marker_diameter_mm: tuple[float, float] = (3.0, 15.0)
    marker_min_sphericity: float = 0.6
    marker_min_fill: float = 0.35
    marker_min_air_fraction: float = 0.15
    lesion_threshold: float | None = None
    lesion_diameter_mm: tuple[float, float] = (4.0, 40.0)
    lesion_seeds_mm: tuple[tuple[float, float, float], ...] = ()
    lesion_seed_search_mm: float = 10.0
    max_lesions: int = 8
    surface: bool = True
    surface_voxel_mm: float = 2.0
    surface_smoothing_iterations: int = 10
    max_faces: int = 50_000
    tetmesh: bool = True
    tetmesh_cell_mm: float = 6.0

    def __post_init__(self) -> None:
        for name in ("body_threshold", "marker_threshold", "lesion_threshold"):
            value = getattr(self, name)
            if value is not None and not math.isfinite(value):
                raise ValueError(f"{name}: expected a finite intensity or None, got {value!r}")
        for name in ("marker_diameter_mm", "lesion_diameter_mm"):
            value = tuple(float(v) for v in getattr(self, name))
            if len(value) != 2 or not (0 < value[0] < value[1]) or not all(map(math.isfinite, value)):
                raise ValueError(
                    f"{name}: expected (min, max) with 0 < min < max mm, got {getattr(self, name)!r}"
                )
            object.__setattr__(self, name, value)
        for name in ("marker_min_sphericity", "marker_min_fill", "marker_min_air_fraction"):
            value = getattr(self, name)
            if not 0.0 <= value <= 1.0:
                raise ValueError(f"{name}: expected 0..1, got {value!r}")
        seeds = []
        for s in self.lesion_seeds_mm:
            seed = tuple(float(v) for v in s)
            if len(seed) != 3 or not all(map(math.isfinite, seed)):
                raise ValueError(
                    f"lesion_seeds_mm: each seed must be 3 finite numbers (x, y, z mm), got {s!r}"
                )
            seeds.append(seed)
        object.__setattr__(self, "lesion_seeds_mm", tuple(seeds))
        if not self.lesion_seed_search_mm > 0:
            raise ValueError(f"lesion_seed_search_mm: expected > 0 mm, got {self.lesion_seed_search_mm!r}")
        if self.max_lesions < 0:
            raise ValueError(f"max_lesions: expected >= 0, got {self.max_lesions!r}")
        if not self.surface_voxel_mm > 0:
            raise ValueError(f"surface_voxel_mm: expected > 0 mm, got {self.surface_voxel_mm!r}")
        if self.surface_smoothing_iterations < 0:
            raise ValueError(
                f"surface_smoothing_iterations: expected >= 0, got {self.surface_smoothing_iterations!r}"
            )
        if self.max_faces < 100:
            raise ValueError(f"max_faces: expected >= 100, got {self.max_faces!r}")
        if not self.tetmesh_cell_mm > 0:
            raise ValueError(f"tetmesh_cell_mm: expected > 0 mm, got {self.tetmesh_cell_mm!r}")


@dataclass(frozen=True)
class Candidate:
    """One bright connected component and what the filters made of it.

    Attributes:
        centroid_mm: (3,) RAS mm (weighted centroid).
        volume_mm3: thresholded volume, mm^3.
        diameter_mm: equivalent-sphere diameter of the thresholded volume, mm.
        sphericity: sqrt(smallest / largest inertia eigenvalue), 1 = sphere.
        fill: fraction of the bounding sphere filled.
        air_fraction: fraction of the surrounding shell below the body threshold.
        kind: "marker" or "lesion" (which class it was tested as).
        reason: "" when accepted, else why it was rejected.
        radius_mm: partial-volume equivalent-sphere radius, mm.
    """

    centroid_mm: np.ndarray
    volume_mm3: float
    diameter_mm: float
    sphericity: float
    fill: float
    air_fraction: float
    kind: str
    reason: str = ""
    radius_mm: float = 0.0


@dataclass(frozen=True)
class SegmentationReport:
    """What segmentation found and why: thresholds, accepted and rejected candidates, stage timings (ms)."""

    thresholds: dict[str, float]
    markers: tuple[Candidate, ...]
    rejected: tuple[Candidate, ...]
    lesions: tuple[Candidate, ...]
    stage_ms: dict[str, float] = field(default_factory=dict)
    surface_faces: int = 0
    surface_error: str = ""  # why there is no surface although one was asked for

    def summary_lines(self, *, verbose: bool = False) -> list[str]:
        """Human-readable summary (one item per line)."""
        t = self.thresholds
        lines = [
            f"thresholds: body {t['body']:.4g}, marker {t['marker']:.4g}, lesion {t['lesion']:.4g}",
            f"markers: {len(self.markers)} found, {len(self.rejected)} candidate(s) rejected",
        ]
        if verbose:
            for i, m in enumerate(self.markers):
                c = np.round(m.centroid_mm, 2).tolist()
                lines.append(
                    f"  marker {i}: {c} mm, diameter {m.diameter_mm:.1f} mm, sphericity {m.sphericity:.2f}"
                )
            for r in self.rejected:
                c = np.round(r.centroid_mm, 1).tolist()
                lines.append(f"  rejected {r.kind} candidate at {c} mm ({r.volume_mm3:.0f} mm^3): {r.reason}")
        for les in self.lesions:
            c = np.round(les.centroid_mm, 2).tolist()
            lines.append(f"lesion: {c} mm, {les.volume_mm3:.0f} mm^3 (diameter {les.diameter_mm:.1f} mm)")
        if not self.lesions:
            lines.append("lesion: none found")
        if self.surface_error:
            lines.append(f"surface: none ({self.surface_error})")
        else:
            lines.append(f"surface: {self.surface_faces} faces")
        return lines


# ----------------------------------------------------------------------------------------------- thresholds


def auto_thresholds(volume: Volume, config: SegmentationConfig) -> dict[str, float]:
    """Body, marker and lesion thresholds and the tissue level (config values where given, else Otsu).

    Returns:
        {"body", "marker", "lesion", "tissue"} in the scan's intensity units.
    """
    from skimage.filters import threshold_multiotsu

    data = volume.data
    step = max(1, round((data.size / 2e6) ** (1 / 3)))
    sample = data[::step, ::step, ::step].ravel()
    lo, hi = float(sample.min()), float(sample.max())
    if not hi > lo:
        raise ValueError(f"{volume.source or 'volume'}: constant intensity {lo!r}, nothing to segment")
    body = config.body_threshold
    marker = config.marker_threshold
    if body is None or marker is None:
        try:
            t = threshold_multiotsu(sample, classes=3, nbins=256)
        except ValueError:
            n_values = int(np.unique(sample[:1_000_000]).size)
            raise ValueError(
                f"{volume.source or 'volume'}: cannot split the intensities into 3 classes (air, tissue, bright) "
                f"for automatic thresholds ({n_values} distinct values); set body and marker thresholds"
            ) from None
        body = float(t[0]) if body is None else body
        marker = float(t[1]) if marker is None else marker
    mid = sample[(sample > body) & (sample < marker)]
    tissue = float(np.median(mid)) if mid.size else float(body)
    lesion = config.lesion_threshold
    if lesion is None:
        lesion = tissue + 0.5 * (marker - tissue)
    return {"body": float(body), "marker": float(marker), "lesion": float(lesion), "tissue": tissue}


# ----------------------------------------------------------------------------------------------- components


def _roi(sl: tuple[slice, ...], shape: tuple[int, ...], margin: int) -> tuple[slice, ...]:
    return tuple(
        slice(max(s.start - margin, 0), min(s.stop + margin, n)) for s, n in zip(sl, shape, strict=True)
    )


def _shape_stats(mask: np.ndarray, spacing: np.ndarray) -> tuple[float, float, float]:
    """(volume mm^3, sphericity, fill) of a binary component, physical units."""
    idx = np.argwhere(mask).astype(np.float64) * spacing
    n = len(idx)
    vol = n * float(np.prod(spacing))
    if n < 4:
        return vol, 0.0, 0.0
    c = idx.mean(axis=0)
    cov = np.cov((idx - c).T) + np.diag(spacing**2 / 12.0)  # + a voxel's own spread
    ev = np.clip(np.linalg.eigvalsh(cov), 1e-12, None)
    sphericity = float(math.sqrt(ev[0] / ev[-1]))
    r_bound = float(np.max(np.linalg.norm(idx - c, axis=1))) + 0.5 * float(np.mean(spacing))
    fill = vol / (4.0 / 3.0 * math.pi * r_bound**3)
    return vol, sphericity, min(fill, 1.0)


_CROSS = ndimage.generate_binary_structure(3, 1)


def _weighted_centroid(
    volume: Volume, roi: tuple[slice, ...], mask: np.ndarray, floor: float, grow: int
) -> tuple[np.ndarray, float]:
    """Centroid (RAS mm) weighted by intensity above `floor` over `mask` grown by `grow` voxels (6-connected);
    also the total weight (intensity above floor summed)."""
    region = ndimage.binary_dilation(mask, _CROSS, iterations=grow) if grow else mask
    vals = volume.data[roi][region].astype(np.float64) - floor
    w = np.clip(vals, 0.0, None)
    idx = np.argwhere(region).astype(np.float64) + np.array([s.start for s in roi], dtype=np.float64)
    total = float(w.sum())
    if total <= 0:
        centre = idx.mean(axis=0)
    else:
        centre = (idx * w[:, None]).sum(axis=0) / total
    return volume.voxel_to_mm(centre), total


def _air_fraction(data_roi: np.ndarray, mask: np.ndarray, body_threshold: float) -> float:
    shell = ndimage.binary_dilation(mask, _CROSS, iterations=3) & ~ndimage.binary_dilation(
        mask, _CROSS, iterations=1
    )
    if not shell.any():
        return 0.0
    return float(np.mean(data_roi[shell] < body_threshold))


def segment_volume(
    volume: Volume, config: SegmentationConfig | None = None, progress: ProgressFn | None = None
) -> tuple[PatientModel, SegmentationReport]:
    """Segment markers, lesions and the skin surface.

    Args:
        volume: the scan (any orientation; results are in RAS mm via its affine).
        config: parameters (defaults: automatic thresholds, 3-15 mm markers).
        progress: optional callback(fraction 0..1).
    Returns:
        (PatientModel, SegmentationReport).
    Raises:
        ValueError: a constant volume, a lesion seed outside the volume or with no bright voxel near it.
    """
    config = config or SegmentationConfig()
    stage_ms: dict[str, float] = {}
    t_start = t0 = time.perf_counter()

    def lap(name: str) -> None:
        nonlocal t0
        now = time.perf_counter()
        stage_ms[name] = (now - t0) * 1e3
        t0 = now

    report_progress = progress or (lambda _f: None)
    th = auto_thresholds(volume, config)
    lap("thresholds")
    report_progress(0.05)

    data = volume.data
    spacing = volume.spacing_mm
    shape = data.shape
    voxel_mm3 = float(np.prod(spacing))
    t_low = min(th["marker"], th["lesion"])
    labels, n_labels = ndimage.label(data > t_low)
    objects = ndimage.find_objects(labels)
    lap("components")
    report_progress(0.25)

    dmin, dmax = config.marker_diameter_mm
    vmin, vmax = math.pi / 6 * dmin**3, math.pi / 6 * dmax**3
    ldmin, ldmax = config.lesion_diameter_mm
    lvmin, lvmax = math.pi / 6 * ldmin**3, math.pi / 6 * ldmax**3
    markers: list[Candidate] = []
    rejected: list[Candidate] = []
    lesion_cands: list[tuple[Candidate, int]] = []
    margin = 5
    tiny = min(vmin, lvmin) / voxel_mm3  # below both size limits: rejected without looking closer (fast)
    for lab, sl in enumerate(objects, start=1):
        if sl is None:
            continue
        if math.prod(s.stop - s.start for s in sl) < tiny:  # even its bounding box is too small
            count = int(np.count_nonzero(labels[sl] == lab))
            vol = float(count) * voxel_mm3
            centre = volume.voxel_to_mm(np.array([(s.start + s.stop - 1) / 2 for s in sl]))
            diam = (6 * vol / math.pi) ** (1 / 3)
            reason = f"too small: {vol:.1f} mm^3 < {min(vmin, lvmin):.1f} mm^3 (diameter {diam:.1f} mm)"
            rejected.append(Candidate(centre, vol, diam, 0.0, 0.0, 0.0, "marker", reason))
            continue
        roi = _roi(sl, shape, margin)
        comp = labels[roi] == lab
        n_vox = int(comp.sum())
        droi = data[roi]
        touches_edge = any(s.start == 0 or s.stop == n for s, n in zip(sl, shape, strict=True))
        if n_vox * voxel_mm3 > 4.0 * max(vmax, lvmax):
            big = Candidate(
                volume.voxel_to_mm(np.array([(s.start + s.stop - 1) / 2 for s in sl])),
                n_vox * voxel_mm3,
                (6 * n_vox * voxel_mm3 / math.pi) ** (1 / 3),
                0.0,
                0.0,
                0.0,
                "marker",
                f"too large: {n_vox * voxel_mm3:.0f} mm^3 > {max(vmax, lvmax):.0f} mm^3",
            )
            rejected.append(big)
            continue
        air = _air_fraction(droi, comp, th["body"])
        if air >= config.marker_min_air_fraction:
            # skin-marker candidate: re-threshold at the marker threshold inside this component
            core = comp & (droi > th["marker"])
            if not core.any():
                continue
            core_lab, n_core = ndimage.label(core)
            if n_core > 1:
                sizes = np.bincount(core_lab.ravel())
                sizes[0] = 0
                core = core_lab == int(np.argmax(sizes))
            vol, sph, fill = _shape_stats(core, spacing)
            diam = (6 * vol / math.pi) ** (1 / 3)
            floor = float(np.median(droi[~ndimage.binary_dilation(comp, _CROSS, iterations=2)]))
            floor = min(floor, th["body"])
            centre, total = _weighted_centroid(volume, roi, core, floor, grow=1)
            peak = float(np.percentile(droi[core], 75))
            radius = (3 * total / max(peak - floor, 1e-12) * voxel_mm3 / (4 * math.pi)) ** (1 / 3)
            reason = ""
            if touches_edge:
                reason = "touches the edge of the field of view"
            elif vol < vmin:
                reason = f"too small: {vol:.1f} mm^3 < {vmin:.1f} mm^3 (diameter {diam:.1f} < {dmin:g} mm)"
            elif vol > vmax:
                reason = f"too large: {vol:.1f} mm^3 > {vmax:.1f} mm^3 (diameter {diam:.1f} > {dmax:g} mm)"
            elif sph < config.marker_min_sphericity:
                reason = f"not spherical: sphericity {sph:.2f} < {config.marker_min_sphericity:g}"
            elif fill < config.marker_min_fill:
                reason = f"fills {fill:.2f} of its bounding sphere < {config.marker_min_fill:g}"
            cand = Candidate(centre, vol, diam, sph, fill, air, "marker", reason, radius)
            (rejected if reason else markers).append(cand)
        else:
            vol, sph, fill = _shape_stats(comp, spacing)
            diam = (6 * vol / math.pi) ** (1 / 3)
            cand = _lesion_candidate(volume, roi, comp, th, vol, sph, fill, air)
            reason = ""
            if not config.lesion_seeds_mm:
                if vol < lvmin:
                    reason = f"too small for a lesion: diameter {diam:.1f} < {ldmin:g} mm"
                elif vol > lvmax:
                    reason = f"too large for a lesion: diameter {diam:.1f} > {ldmax:g} mm"
                elif touches_edge:
                    reason = "touches the edge of the field of view"
            if reason:
                reason += f" (and inside the body: {air:.0%} of its shell is air, so not a skin marker)"
                rejected.append(Candidate(cand.centroid_mm, vol, diam, sph, fill, air, "lesion", reason))
            else:
                lesion_cands.append((cand, lab))
    lap("markers")
    report_progress(0.5)

    lesions: list[Candidate] = []
    if config.lesion_seeds_mm:
        for seed in config.lesion_seeds_mm:
            lesions.append(_seeded_lesion(volume, labels, objects, th, np.array(seed), config))
    else:
        lesion_cands.sort(key=lambda cl: -cl[0].volume_mm3)
        lesions = [c for c, _lab in lesion_cands[: config.max_lesions]]
        for c, _lab in lesion_cands[config.max_lesions :]:
            rejected.append(
                Candidate(
                    c.centroid_mm,
                    c.volume_mm3,
                    c.diameter_mm,
                    c.sphericity,
                    c.fill,
                    c.air_fraction,
                    "lesion",
                    f"more than max_lesions={config.max_lesions}",
                )
            )
    lap("lesions")
    report_progress(0.6)

    surface = None
    surface_error = ""
    if config.surface:
        from mri.surface import surface_mesh

        try:
            surface = surface_mesh(
                volume,
                th["body"],
                voxel_mm=config.surface_voxel_mm,
                smoothing_iterations=config.surface_smoothing_iterations,
                max_faces=config.max_faces,
                progress=(lambda f: report_progress(0.6 + 0.4 * f)) if progress else None,
            )
        except ValueError as exc:  # e.g. a single slice: markers and lesions still count
            surface_error = str(exc)
    lap("surface")
    tetmesh = None
    if config.tetmesh:
        from mri.tetmesh import tetmesh_from_volume

        try:
            tetmesh = tetmesh_from_volume(
                volume, th["body"], cell_mm=config.tetmesh_cell_mm, voxel_mm=config.surface_voxel_mm
            )
        except ValueError as exc:  # e.g. no chest wall in view: no FE model, the rest still counts
            surface_error = (surface_error + "; " if surface_error else "") + f"tetmesh: {exc}"
    lap("tetmesh")
    stage_ms["total"] = (time.perf_counter() - t_start) * 1e3

    marker_arr = np.array([m.centroid_mm for m in markers]).reshape(-1, 3)
    model = PatientModel(
        markers_mm=marker_arr,
        lesions=tuple(Lesion(f"lesion-{i + 1}", c.centroid_mm, c.volume_mm3) for i, c in enumerate(lesions)),
        surface=surface,
        tetmesh=tetmesh,
        marker_radii_mm=np.array([m.radius_mm for m in markers]),
        provenance={
            "source": volume.source,
            "shape": list(shape),
            "spacing_mm": [round(float(s), 6) for s in spacing],
            "affine": np.round(volume.affine, 6).tolist(),
            "segmentation": _config_dict(config),
            "thresholds": {k: round(v, 6) for k, v in th.items()},
            "rejected_candidates": len(rejected),
        },
    )
    report = SegmentationReport(
        thresholds=th,
        markers=tuple(markers),
        rejected=tuple(rejected),
        lesions=tuple(lesions),
        stage_ms=stage_ms,
        surface_faces=0 if surface is None else len(surface.faces),
        surface_error=surface_error,
    )
    report_progress(1.0)
    return model, report


def _config_dict(config: SegmentationConfig) -> dict[str, Any]:
    d = asdict(config)
    return {
        k: (list(map(list, v)) if k == "lesion_seeds_mm" else list(v) if isinstance(v, tuple) else v)
        for k, v in d.items()
    }


def _lesion_candidate(
    volume: Volume,
    roi: tuple[slice, ...],
    comp: np.ndarray,
    th: dict[str, float],
    vol: float,
    sph: float,
    fill: float,
    air: float,
) -> Candidate:
    """Centroid weighted by intensity above the local tissue level; partial-volume volume estimate."""
    droi = volume.data[roi]
    grown = ndimage.binary_dilation(comp, _CROSS, iterations=2)
    shell = ndimage.binary_dilation(grown, _CROSS, iterations=2) & ~grown
    tissue = float(np.median(droi[shell])) if shell.any() else th["tissue"]
    centre, total = _weighted_centroid(volume, roi, comp, tissue, grow=2)
    peak = float(np.percentile(droi[comp], 75))
    pv_volume = total / max(peak - tissue, 1e-12) * float(np.prod(volume.spacing_mm))
    diam = (6 * vol / math.pi) ** (1 / 3)
    return Candidate(
        centre, pv_volume, diam, sph, fill, air, "lesion", "", (3 * pv_volume / (4 * math.pi)) ** (1 / 3)
    )


def _seeded_lesion(
    volume: Volume,
    labels: np.ndarray,
    objects: list,
    th: dict[str, float],
    seed_mm: np.ndarray,
    config: SegmentationConfig,
) -> Candidate:
    """The bright component at (or within lesion_seed_search_mm of) a seed point."""
    ijk = volume.mm_to_voxel(seed_mm)
    shape = np.array(volume.shape)
    if np.any(ijk < -0.5) or np.any(ijk > shape - 0.5):
        raise ValueError(
            f"lesion seed {np.round(seed_mm, 2).tolist()} mm: outside the volume "
            f"(voxel {np.round(ijk, 1).tolist()}, shape {volume.shape})"
        )
    centre = np.clip(np.round(ijk).astype(int), 0, shape - 1)
    lab = int(labels[tuple(centre)])
    if lab == 0:
        r = np.ceil(config.lesion_seed_search_mm / volume.spacing_mm).astype(int)
        lo, hi = np.maximum(centre - r, 0), np.minimum(centre + r + 1, shape)
        sub = labels[lo[0] : hi[0], lo[1] : hi[1], lo[2] : hi[2]]
        idx = np.argwhere(sub > 0)
        if idx.size:
            d = np.linalg.norm((idx + lo - ijk) * volume.spacing_mm, axis=1)
            k = int(np.argmin(d))
            if d[k] <= config.lesion_seed_search_mm:
                lab = int(sub[tuple(idx[k])])
    if lab == 0:
        raise ValueError(
            f"lesion seed {np.round(seed_mm, 2).tolist()} mm: no voxel above the lesion threshold "
            f"{th['lesion']:.4g} within {config.lesion_seed_search_mm:g} mm"
        )
    sl = objects[lab - 1]
    roi = _roi(sl, volume.shape, 5)
    comp = labels[roi] == lab
    vol, sph, fill = _shape_stats(comp, volume.spacing_mm)
    air = _air_fraction(volume.data[roi], comp, th["body"])
    return _lesion_candidate(volume, roi, comp, th, vol, sph, fill, air)
