"""Bench section `registration`: Kabsch, TPS fit, TPS lesion map, TPS surface warp (~20k vertices), expected
lesion error; the elastic body spline and the FE registration per frame (fit, lesion, surface warp, model
error) and the FE model's one-off costs on the phantom (tetrahedral mesh from the MRI, FE basis, per-marker
attachment); plus the lesion-accuracy figures of TPS vs rigid on simulated tissue deformation.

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
from tracking.fem import NEEDLE_QUANTUM_MM, build_fem_model, fem_basis, push_reference_step
from tracking.geometry import apply_transform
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
    loads = random_loads(
        rng, body=patient.body, target_mm=model.lesions[0].centroid_mm, avoid_mm=model.markers_mm
    )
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
    fem_stages, fem_info = fem_timings(model, cam, distances, repeats=repeats, seed=seed)
    stages.update(fem_stages)
    return {
        "stages_ms": {k: summary(v) for k, v in stages.items()},
        "registration": {
            "fem": fem_info,
            "mesh_vertices": int(len(vertices)),
            "accuracy": lesion_accuracy_trials(30, noise_mm=0.3, seed=seed),
        },
    }


def fem_timings(
    model, cam: np.ndarray, distances: np.ndarray, *, repeats: int, seed: int
) -> tuple[dict, dict]:
    """Per-frame EBS / FE timings on the bench model (10 markers, 2 missing), and the FE one-off costs: the
    tetrahedral mesh from the phantom MRI's body mask, the FE basis (assembly, factorisation, load responses)
    and the per-patient attachment (markers, lesion, surface)."""
    import time

    from mri.phantom import make_phantom
    from mri.segment import SegmentationConfig, auto_thresholds
    from mri.tetmesh import tetmesh_from_volume

    volume, _truth = make_phantom(seed, n_markers=len(model.markers_mm))
    th = auto_thresholds(volume, SegmentationConfig())
    t0 = time.perf_counter()
    mesh = tetmesh_from_volume(volume, th["body"], cell_mm=SegmentationConfig().tetmesh_cell_mm)
    mesh_s = time.perf_counter() - t0
    basis = fem_basis(mesh)
    # The bench model is this phantom's truth (app.sim.patient), so its markers, lesion and surface sit on the
    # breast the MRI shows.
    markers = model.markers_mm
    lesion = model.lesions[0].centroid_mm
    vertices = model.surface.vertices_mm
    cam_p = cam
    fem = build_fem_model(basis, markers, lesions_mm=lesion[None], surface_mm=vertices)
    reg_fem = fit_breast(markers, cam_p, mode="fem", fem=fem)
    reg_ebs = fit_breast(model.markers_mm, cam, mode="ebs")
    reg_hybrid = fit_breast(markers, cam_p, mode="hybrid", fem=fem)
    # the tracked needle at the lesion, come in from straight above it: "fem" with its push (the default)
    T_camera_mri = reg_fem.T_camera_mri  # noqa: N806
    needle = (apply_transform(T_camera_mri, lesion), T_camera_mri[:3, :3] @ -mesh.anterior)
    reg_needle = fit_breast(markers, cam_p, mode="fem", fem=fem, needle_camera=needle)
    if reg_needle.fem is None or reg_needle.fem.needle is None:
        raise RuntimeError("bench: the needle at the lesion does not cross the FE model's skin")

    def new_entry() -> None:  # a needle entry not seen before, nothing solved near it: the whole disc's solve
        fem.needle_cache.clear()
        basis.columns_cache.clear()
        fit_breast(markers, cam_p, mode="fem", fem=fem, needle_camera=needle)

    # the tracking case: the entry moves by a quantum at a time (the hand's drift, re-aiming), so each new entry's
    # disc shares most nodes with the last one (`FemBasis.node_columns`); over 12 mm, back and forth
    side = np.cross(needle[1], [1.0, 0.0, 0.0])
    side /= np.linalg.norm(side)
    walk = iter(np.tile(np.concatenate([np.arange(24), np.arange(24, 0, -1)]) * NEEDLE_QUANTUM_MM, 1000))

    def moved_entry() -> None:
        fit_breast(
            markers, cam_p, mode="fem", fem=fem, needle_camera=(needle[0] + next(walk) * side, needle[1])
        )

    reference = push_reference_step(
        fem, None, reg_fem.T_camera_mri, cam_p, needle[0] - 200.0 * needle[1], needle[1]
    )

    def push_fit(mode: str):  # the fit with the tracked needle and its measured push
        return fit_breast(markers, cam_p, mode=mode, fem=fem, needle_camera=needle, push_reference=reference)

    reg_select = push_fit("select")
    stages = {
        "registration_ebs_fit": time_ms(
            lambda: fit_breast(model.markers_mm, cam, mode="ebs"), repeats=repeats
        ),
        "registration_ebs_mesh": time_ms(
            lambda: reg_ebs.apply(model.surface.vertices_mm, distances_mm=distances), repeats=repeats
        ),
        "registration_fem_fit": time_ms(
            lambda: fit_breast(markers, cam_p, mode="fem", fem=fem), repeats=repeats
        ),
        "registration_fem_lesion": time_ms(lambda: reg_fem.apply(lesion, location=None), repeats=repeats),
        "registration_fem_mesh": time_ms(
            lambda: reg_fem.apply(vertices, location=fem.surface_location), repeats=repeats
        ),
        "registration_fem_model_error": time_ms(
            lambda: reg_fem.model_error(markers, lesion), repeats=repeats
        ),
        "registration_fem_needle_fit": time_ms(
            lambda: fit_breast(markers, cam_p, mode="fem", fem=fem, needle_camera=needle), repeats=repeats
        ),
        "registration_fem_needle_new_entry": time_ms(new_entry, repeats=max(1, repeats // 10)),
        "registration_fem_needle_moved_entry": time_ms(moved_entry, repeats=max(1, repeats // 2)),
        "registration_fem_push_fit": time_ms(lambda: push_fit("fem"), repeats=repeats),
        "registration_fem_needle_mesh": time_ms(
            lambda: reg_needle.apply(vertices, location=fem.surface_location), repeats=repeats
        ),
        # "select": the FE fit, a TPS on the same residuals and both leave-one-out residuals, with the measured push
        "registration_select_push_fit": time_ms(lambda: push_fit("select"), repeats=repeats),
        "registration_select_mesh": time_ms(
            lambda: reg_select.apply(vertices, location=fem.surface_location), repeats=repeats
        ),
        "registration_hybrid_fit": time_ms(
            lambda: fit_breast(markers, cam_p, mode="hybrid", fem=fem), repeats=repeats
        ),
        "registration_hybrid_mesh": time_ms(
            lambda: reg_hybrid.apply(vertices, location=fem.surface_location), repeats=repeats
        ),
    }
    info = {
        "tetmesh_s": mesh_s,
        "tetmesh_nodes": int(len(mesh.nodes_mm)),
        "tetmesh_tets": int(len(mesh.tets)),
        "tetmesh_cell_mm": float(mesh.cell_mm),
        "basis_s": basis.build_s,
        "families": list(basis.families),
        "attach_s": fem.build_s,
        "surface_vertices": int(len(vertices)),
        "select_static": reg_select.fem.static if reg_select.fem is not None else None,
    }
    return stages, info
