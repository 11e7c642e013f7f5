"""Bench section `registration`: Kabsch, TPS fit, TPS lesion map, TPS surface warp (~20k vertices), expected
lesion error; plus the lesion-accuracy figures of TPS vs rigid on simulated tissue deformation.

Accuracy trials (`lesion_accuracy_trials`): per trial the simulated phantom (`app.sim.patient`: 10 skin
markers, one inner lesion) is deformed by `tracking.sim.tissue` (Boussinesq/Cerruti needle push + gravity sag + small rigid motion, not a
TPS), the deformed markers get isotropic Gaussian noise, and both registrations map the MRI lesion into the
deformed frame; the error is the distance to the true deformed lesion.
"""

from __future__ import annotations

from typing import Any

import numpy as np
from scipy.spatial.distance import cdist

from app.bench import summary, time_ms
from app.report import summary_stats
from app.sim.patient import phantom_patient
from tracking.registration import expected_lesion_error, fit_breast, fit_rigid
from tracking.sim.tissue import deform, nonrigid_part, random_loads


def lesion_accuracy_trials(
    n_trials: int = 30, *, noise_mm: float = 0.3, n_markers: int = 10, seed: int = 0, smoothing: float = 0.0
) -> dict[str, Any]:
    """TPS vs rigid lesion estimate error over simulated trials.

    Args:
        n_trials: trials (each its own markers, lesion and loads).
        noise_mm: per-axis standard deviation of the marker noise, mm.
        n_markers: skin markers per trial.
        seed: base seed.
        smoothing: TPS lambda.
    Returns:
        {"tps": summary_stats of the error norms (mm), "rigid": {...}, "lesion_displacement_mm": {"mean", "max",
        "min"} (total, as the paper's EM sensor sees it), "nonrigid_displacement_mm": {...} (after removing the
        rigid motion), "tps_better_fraction", "expected_error_mm_mean" (TPS, analytic), "n_trials", "noise_mm"}.
    """
    err: dict[str, list[float]] = {"tps": [], "rigid": []}
    disp, nonrigid, expected = [], [], []
    for k in range(n_trials):
        rng = np.random.default_rng(seed * 1000 + k)
        patient = phantom_patient(seed * 1000 + k, n_markers=n_markers, segment=False, surface_vertices=None)
        markers = patient.model.markers_mm
        lesion = patient.model.lesions[0].centroid_mm
        loads = random_loads(rng, body=patient.body, target_mm=lesion, avoid_mm=markers)
        m_def = deform(markers, loads)
        l_def = deform(lesion, loads)
        disp.append(float(np.linalg.norm(l_def - lesion)))
        nonrigid.append(float(np.linalg.norm(deform(lesion, nonrigid_part(loads)) - lesion)))
        noisy = m_def + rng.normal(0.0, noise_mm, m_def.shape)
        for mode in err:
            reg = fit_breast(markers, noisy, mode=mode, smoothing=smoothing)
            err[mode].append(float(np.linalg.norm(reg.apply(lesion) - l_def)))
        expected.append(
            expected_lesion_error(markers, noisy, lesion, fle_mm=noise_mm * np.sqrt(3), smoothing=smoothing)
        )

    return {
        "n_trials": n_trials,
        "noise_mm": noise_mm,
        "n_markers": n_markers,
        "tps": summary_stats(err["tps"]),
        "rigid": summary_stats(err["rigid"]),
        "tps_better_fraction": float(np.mean(np.array(err["tps"]) < np.array(err["rigid"]))),
        "lesion_displacement_mm": {
            "mean": float(np.mean(disp)),
            "min": float(np.min(disp)),
            "max": float(np.max(disp)),
        },
        "nonrigid_displacement_mm": {
            "mean": float(np.mean(nonrigid)),
            "min": float(np.min(nonrigid)),
            "max": float(np.max(nonrigid)),
        },
        "expected_error_mm_mean": float(np.mean(expected)),
    }


def run(*, repeats: int, seed: int) -> dict[str, Any]:
    """Per-frame registration timings (10 markers, 2 missing) and the accuracy trials."""
    patient = phantom_patient(seed, n_markers=10, segment=False, surface_vertices=20000)
    model = patient.model
    rng = np.random.default_rng(seed)
    loads = random_loads(rng, body=patient.body, target_mm=model.lesions[0].centroid_mm, avoid_mm=model.markers_mm)
    cam = deform(model.markers_mm, loads) + rng.normal(0, 0.3, model.markers_mm.shape)
    cam[[2, 6]] = np.nan
    lesion = model.lesions[0].centroid_mm
    vertices = model.surface.vertices_mm
    distances = cdist(vertices, model.markers_mm)
    reg = fit_breast(model.markers_mm, cam)
    tool = np.random.default_rng(seed + 1).uniform(-50, 50, (4, 3))
    tool_cam = tool + [10.0, 20.0, 400.0]
    stages = {
        "registration_kabsch": time_ms(lambda: fit_rigid(tool_cam, tool), repeats=repeats),
        "registration_tps_fit": time_ms(lambda: fit_breast(model.markers_mm, cam), repeats=repeats),
        "registration_tps_lesion": time_ms(lambda: reg.apply(lesion), repeats=repeats),
        "registration_tps_mesh": time_ms(
            lambda: reg.apply(vertices, distances_mm=distances), repeats=repeats
        ),
        "registration_tps_mesh_no_precompute": time_ms(
            lambda: reg.apply(vertices), repeats=max(1, repeats // 4)
        ),
        "registration_expected_error": time_ms(
            lambda: reg.lesion_error(model.markers_mm, lesion, fle_mm=0.3), repeats=repeats
        ),
    }
    return {
        "stages_ms": {k: summary(v) for k, v in stages.items()},
        "registration": {
            "mesh_vertices": int(len(vertices)),
            "accuracy": lesion_accuracy_trials(30, noise_mm=0.3, seed=seed),
        },
    }
