"""Lesion accuracy of every registration mode on two tissue models (point level, through `fit_breast`).

Two regimes, each a different model of the outside world:
- "small": the analytic model (`tracking.sim.tissue.AnalyticTissue`: Boussinesq/Cerruti needle push, gravity sag,
  chest-wall anchoring, small rigid motion), lesion displacements of a few mm as in the paper's phantom;
- "large": the hyperelastic simulator (`tracking.sim.hyperelastic`: heterogeneous neo-Hookean tissue under a
  change of gravity, plate compression, a rigid repositioning up to 20 deg and the needle's push), 3-25 mm.
Per trial: skin markers and a lesion on the phantom's breast, the tissue moved by the model, isotropic noise on
the tracked markers, and each mode maps the MRI lesion; the error is the distance to the true moved lesion. The
estimator's FE mesh is built from the phantom's MRI (segmentation body mask), never from the simulator.

`evaluate` returns the per-trial numbers; `compare` the paired Wilcoxon signed-rank tests between modes and the
Spearman correlation of error with lesion displacement; `format_tables` prints them.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass, field
from typing import Any

import numpy as np
from scipy import stats

from mri.tetmesh import TetMesh
from tracking.fem import FemBasis, build_fem_model, fem_basis
from tracking.geometry import spaced_points
from tracking.registration import FE_MODES, REGISTRATION_MODES, fit_breast
from tracking.sim.hyperelastic import HyperelasticTissue, random_room
from tracking.sim.tissue import AnalyticTissue, BreastBody, nonrigid_part, random_loads

EVAL_MODES = ("rigid", "tps", "ebs", "fem", "hybrid")


def sample_skin_markers(
    rng: np.random.Generator,
    body: BreastBody,
    n: int,
    *,
    offset_mm: float = 7.0,
    max_polar_deg: float = 70.0,
    min_separation_mm: float = 18.0,
    avoid_mm: np.ndarray | None = None,
    clearance_mm: float = 20.0,
) -> np.ndarray:
    """n marker centres `offset_mm` off the skin (capsule radius + wall), polar angle <= max_polar_deg from
    the apex, >= min_separation_mm apart and >= clearance_mm from `avoid_mm` (the needle entry). MRI mm."""
    e1 = unit_perp(body.anterior)
    e3 = np.cross(body.anterior, e1)

    def draw() -> np.ndarray | None:
        polar = math.acos(rng.uniform(math.cos(math.radians(max_polar_deg)), 1.0))
        az = rng.uniform(0.0, 2.0 * math.pi)
        d = math.cos(polar) * body.anterior + math.sin(polar) * (math.cos(az) * e1 + math.sin(az) * e3)
        p, nrm = body.skin_point(d * body.semi_axes_mm)
        p = p + offset_mm * nrm
        if (
            avoid_mm is not None
            and np.min(np.linalg.norm(np.reshape(avoid_mm, (-1, 3)) - p, axis=1)) < clearance_mm
        ):
            return None
        return p

    for _restart in range(50):
        points = spaced_points(draw, n, min_separation_mm, tries=4000)
        if points is not None:
            return points
    raise ValueError(f"n: cannot place {n} markers {min_separation_mm:g} mm apart on this breast")


def unit_perp(a: np.ndarray) -> np.ndarray:
    helper = np.array([1.0, 0.0, 0.0]) if abs(a[0]) < 0.9 else np.array([0.0, 0.0, 1.0])
    v = helper - (helper @ a) * a
    return v / np.linalg.norm(v)


def sample_lesion(
    rng: np.random.Generator, body: BreastBody, *, inner: float = 0.6, min_height_mm: float = 11.0
) -> np.ndarray:
    """A lesion centroid inside the inner `inner` of the breast, >= min_height_mm anterior of the chest wall."""
    d = rng.normal(size=3)
    d /= np.linalg.norm(d)
    p = body.centre_mm + body.semi_axes_mm * inner * d * rng.uniform() ** (1 / 3)
    h = (p - body.centre_mm) @ body.anterior
    return p + (abs(h) - h + min_height_mm) * body.anterior


@dataclass(frozen=True)
class EvalResult:
    """Per-trial results of one regime.

    Attributes:
        regime: "small" or "large". tissue: the tissue model's name.
        errors_mm: {mode: (T,)} lesion estimate error.
        displacement_mm: (T,) lesion displacement relative to the breast (the rigid motion removed).
        total_displacement_mm: (T,) lesion displacement including the rigid motion.
        expected_mm: {mode: (T,)} the registration's expected error (marker noise + model error).
        noise_mm: per-axis marker noise sigma. n_markers: markers per trial.
        rotation_deg: (T,) the tissue's local rotation at the lesion (hyperelastic; NaN for the analytic model).
        fem_build_s: (T,) seconds per FE model build (the basis is shared, see basis_s).
        basis_s: seconds for the FE basis (mesh assembly, factorisation, load responses).
        tissue_s: seconds spent simulating tissue.
    """

    regime: str
    tissue: str
    errors_mm: dict[str, np.ndarray]
    displacement_mm: np.ndarray
    total_displacement_mm: np.ndarray
    expected_mm: dict[str, np.ndarray]
    noise_mm: float
    n_markers: int
    rotation_deg: np.ndarray = field(default_factory=lambda: np.zeros(0))
    fem_build_s: np.ndarray = field(default_factory=lambda: np.zeros(0))
    basis_s: float = 0.0
    tissue_s: float = 0.0


@dataclass(frozen=True)
class LargeCase:
    """One hyperelastic scenario: the simulated tissue, its lesion, the needle entry and the (full) push."""

    tissue: HyperelasticTissue
    lesion_mm: np.ndarray
    contact_mm: np.ndarray
    push_mm: np.ndarray


def large_cases(body: BreastBody, n: int, *, seed: int = 0, sim_cell_mm: float = 7.0) -> list[LargeCase]:
    """n hyperelastic scenarios, drawn as `evaluate("large", seed=seed)` draws them (tens of seconds each;
    cache them with `HyperelasticTissue.save`): a lesion in the breast, a room set-up (`random_room`), a needle
    entry on the skin in front of the lesion (within ~20 deg) and a push of 8-17 mm into the skin plus up to 5 mm
    sideways."""
    return [_large_case(np.random.default_rng(seed * 100_003 + k), body, sim_cell_mm) for k in range(n)]


def _large_case(rng: np.random.Generator, body: BreastBody, sim_cell_mm: float) -> LargeCase:
    lesion = sample_lesion(rng, body)
    room = random_room(rng, body)
    direction = lesion - body.centre_mm + 0.3 * body.depth_mm * body.anterior
    direction = direction / np.linalg.norm(direction)
    direction = direction + rng.uniform(0.0, 0.35) * unit_perp(direction)
    contact, outward = body.skin_point(direction)
    push = -rng.uniform(8.0, 17.0) * outward + rng.uniform(0.0, 5.0) * unit_perp(outward)
    tissue = HyperelasticTissue.simulate(
        body, room, entry_mm=contact, push_mm=push, lesions_mm=lesion[None], cell_mm=sim_cell_mm
    )
    return LargeCase(tissue, lesion, contact, push)


def _trial_tissue_small(rng, body, lesion, markers_hint):
    loads = random_loads(rng, body=body, target_mm=lesion, avoid_mm=markers_hint)
    return AnalyticTissue(loads), loads.contact_mm, loads.push_mm, AnalyticTissue(nonrigid_part(loads))


def evaluate(
    regime: str,
    *,
    body: BreastBody,
    mesh: TetMesh,
    n_scenarios: int = 10,
    layouts_per_scenario: int = 3,
    n_markers: int = 10,
    noise_mm: float = 0.3,
    seed: int = 0,
    modes: Sequence[str] = EVAL_MODES,
    basis: FemBasis | None = None,
    sim_cell_mm: float = 7.0,
    smoothing: float = 0.0,
    cases: Sequence[LargeCase] | None = None,
) -> EvalResult:
    """Lesion error of each registration mode over simulated trials.

    Args:
        regime: "small" (analytic tissue) or "large" (hyperelastic tissue).
        body: the breast (truth geometry, e.g. `BreastBody.from_phantom(truth["body"])`): the simulators use it.
        mesh: the estimator's tetrahedral mesh (from the phantom's MRI).
        n_scenarios: tissue set-ups (each one simulation: loads, lesion, needle entry and push).
        layouts_per_scenario: marker layouts per set-up (trials = n_scenarios * layouts_per_scenario).
        n_markers, noise_mm: markers per trial and per-axis Gaussian noise on the tracked markers.
        seed: base seed. modes: registration modes to compare. basis: a prebuilt FE basis for `mesh`.
        sim_cell_mm: the hyperelastic simulator's grid (finer = slower).
        smoothing: the registrations' lambda.
        cases: precomputed hyperelastic scenarios ("large"; e.g. from `large_cases`, loaded from a cache): used
            instead of simulating `n_scenarios` new ones.
    Returns:
        EvalResult.
    """
    import time

    if regime not in ("small", "large"):
        raise ValueError(f"regime: expected 'small' or 'large', got {regime!r}")
    for m in modes:
        if m not in REGISTRATION_MODES:
            raise ValueError(f"modes: {m!r} is not one of {REGISTRATION_MODES}")
    if basis is None:
        basis = fem_basis(mesh)
    errors: dict[str, list[float]] = {m: [] for m in modes}
    expected: dict[str, list[float]] = {m: [] for m in modes}
    disp, total, builds, rot = [], [], [], []
    tissue_s = 0.0
    name = ""
    if cases is not None and regime != "large":
        raise ValueError("cases: only for the 'large' (hyperelastic) regime")
    n_sc = len(cases) if cases is not None else n_scenarios
    for sc in range(n_sc):
        rng = np.random.default_rng(seed * 100_003 + sc)
        t0 = time.perf_counter()
        if regime == "small":
            lesion = sample_lesion(rng, body)
            hint = sample_skin_markers(rng, body, n_markers)
            tissue, contact, push, nonrigid = _trial_tissue_small(rng, body, lesion, hint)
        else:
            case = cases[sc] if cases is not None else _large_case(rng, body, sim_cell_mm)
            tissue, lesion, contact, push = case.tissue, case.lesion_mm, case.contact_mm, case.push_mm
            nonrigid = tissue.without_rigid()
        tissue_s += time.perf_counter() - t0
        name = tissue.name
        l_def = tissue.deform(lesion, contact_mm=contact, push_mm=push)
        l_nr = nonrigid.deform(lesion, contact_mm=contact, push_mm=push)
        r_les = (
            float(tissue.local_rotation_deg(lesion, contact_mm=contact, push_mm=push)[0])
            if isinstance(tissue, HyperelasticTissue)
            else math.nan
        )
        for _lay in range(layouts_per_scenario):
            markers = sample_skin_markers(rng, body, n_markers, avoid_mm=contact)
            m_def = tissue.deform(markers, contact_mm=contact, push_mm=push)
            noisy = m_def + rng.normal(0.0, noise_mm, m_def.shape)
            disp.append(float(np.linalg.norm(l_nr - lesion)))
            rot.append(r_les)
            total.append(float(np.linalg.norm(l_def - lesion)))
            fem = None
            if any(m in FE_MODES for m in modes):
                t1 = time.perf_counter()
                fem = build_fem_model(basis, markers, lesions_mm=lesion[None])
                builds.append(time.perf_counter() - t1)
            for m in modes:
                reg = fit_breast(markers, noisy, mode=m, fem=fem, smoothing=smoothing, noise_mm=noise_mm)
                if reg.mode != m:
                    raise RuntimeError(f"{m} registration fell back to {reg.mode}: {reg.message}")
                errors[m].append(float(np.linalg.norm(reg.apply(lesion) - l_def)))
                expected[m].append(reg.total_error(markers, lesion, fle_mm=noise_mm * math.sqrt(3.0)))
    return EvalResult(
        regime=regime,
        tissue=name,
        errors_mm={m: np.asarray(v) for m, v in errors.items()},
        displacement_mm=np.asarray(disp),
        total_displacement_mm=np.asarray(total),
        expected_mm={m: np.asarray(v) for m, v in expected.items()},
        noise_mm=noise_mm,
        n_markers=n_markers,
        rotation_deg=np.asarray(rot),
        fem_build_s=np.asarray(builds),
        basis_s=basis.build_s,
        tissue_s=tissue_s,
    )


def compare(result: EvalResult) -> dict[str, Any]:
    """Summary, paired Wilcoxon signed-rank tests between every pair of modes, Spearman error vs displacement,
    and the calibration of the expected error (median actual / expected, fraction within 2x expected)."""
    modes = list(result.errors_mm)
    summary = {}
    for m in modes:
        e = result.errors_mm[m]
        x = result.expected_mm[m]
        rho, p = stats.spearmanr(result.displacement_mm, e) if len(e) > 2 else (math.nan, math.nan)
        rot = result.rotation_deg
        rho_r, p_r = (
            stats.spearmanr(rot, e)
            if len(rot) == len(e) and len(e) > 2 and np.all(np.isfinite(rot))
            else (math.nan, math.nan)
        )
        summary[m] = {
            "mean_mm": float(e.mean()),
            "median_mm": float(np.median(e)),
            "max_mm": float(e.max()),
            "spearman_rho": float(rho),
            "spearman_p": float(p),
            "spearman_rotation_rho": float(rho_r),
            "spearman_rotation_p": float(p_r),
            "expected_mean_mm": float(x.mean()),
            "ratio_median": float(np.median(e / np.maximum(x, 1e-9))),
            "within_2x": float(np.mean(e <= 2.0 * x)),
        }
    tests = {}
    for i, a in enumerate(modes):
        for b in modes[i + 1 :]:
            d = result.errors_mm[a] - result.errors_mm[b]
            p = float(stats.wilcoxon(result.errors_mm[a], result.errors_mm[b]).pvalue) if np.any(d) else 1.0
            tests[f"{a} vs {b}"] = {"median_diff_mm": float(np.median(d)), "p": p}
    return {
        "regime": result.regime,
        "tissue": result.tissue,
        "n_trials": int(len(result.displacement_mm)),
        "displacement_mm": {
            "mean": float(result.displacement_mm.mean()),
            "min": float(result.displacement_mm.min()),
            "max": float(result.displacement_mm.max()),
        },
        "total_displacement_mm": {
            "mean": float(result.total_displacement_mm.mean()),
            "max": float(result.total_displacement_mm.max()),
        },
        "rotation_deg": {
            "mean": float(np.mean(result.rotation_deg)) if len(result.rotation_deg) else math.nan,
            "max": float(np.max(result.rotation_deg)) if len(result.rotation_deg) else math.nan,
        },
        "modes": summary,
        "wilcoxon": tests,
    }


def format_tables(comparisons: Sequence[dict[str, Any]]) -> str:
    """Plain-text tables (one per regime): error per mode, Spearman, expected-error calibration, Wilcoxon."""
    lines = []
    for c in comparisons:
        d = c["displacement_mm"]
        lines.append(
            f"{c['regime']} deformations ({c['tissue']} tissue, {c['n_trials']} trials): lesion displacement in the "
            f"breast {d['mean']:.1f} mm (range {d['min']:.1f}-{d['max']:.1f}), with rigid motion "
            f"{c['total_displacement_mm']['mean']:.1f} mm"
        )
        lines.append(
            f"  {'mode':<6} {'mean':>6} {'median':>7} {'max':>6}  {'rho(disp)':>9} {'p':>8}  {'expected':>8} {'act/exp':>7} {'<=2x':>5}"
        )
        for m, s in c["modes"].items():
            lines.append(
                f"  {m:<6} {s['mean_mm']:6.2f} {s['median_mm']:7.2f} {s['max_mm']:6.2f}  {s['spearman_rho']:9.2f} "
                f"{s['spearman_p']:8.2g}  {s['expected_mean_mm']:8.2f} {s['ratio_median']:7.2f} {s['within_2x']:5.2f}"
            )
        if np.isfinite(c["rotation_deg"]["mean"]):
            rr = ", ".join(
                f"{m} rho {s['spearman_rotation_rho']:.2f} (p {s['spearman_rotation_p']:.2g})"
                for m, s in c["modes"].items()
            )
            lines.append(
                f"  local tissue rotation at the lesion {c['rotation_deg']['mean']:.1f} deg mean, "
                f"{c['rotation_deg']['max']:.1f} max; error vs rotation (Spearman): {rr}"
            )
        lines.append("  Wilcoxon signed-rank (paired, two-sided): median difference a - b, p")
        for k, t in c["wilcoxon"].items():
            lines.append(f"    {k:<14} {t['median_diff_mm']:+6.2f} mm  p = {t['p']:.2g}")
    return "\n".join(lines)
