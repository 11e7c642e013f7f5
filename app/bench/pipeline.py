"""Bench section `pipeline`: the whole per-frame pipeline on a simulated 1280x720 IR stereo pair.

Also home of `simulated_frame`, a small self-contained simulated scene (breast model with markers, lesion and
surface; tissue deformation; needle tool in front of it; rendered stereo pair) used by the pipeline tests, the
locate/track command tests and the registration accuracy figures.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any

import numpy as np

from app.bench import summary
from mri.model import Lesion, Mesh, PatientModel
from tracking.calibration import StereoCalibration, simulated_calibration
from tracking.pipeline import PipelineConfig, PipelineContext, PipelineState, process_frame
from tracking.sim.camera import RenderConfig, render_stereo
from tracking.sim.tissue import DEFAULT_BODY, BreastBody, TissueLoads, deform, random_loads
from tracking.stereo import StereoRig
from tracking.tool import ToolDefinition, load_tool


def _unit(v: np.ndarray) -> np.ndarray:
    return v / np.linalg.norm(v)


def skin_markers(rng: np.random.Generator, n: int, body: BreastBody = DEFAULT_BODY) -> np.ndarray:
    """n marker centres 7 mm off the breast skin, polar angle <= 70 deg, >= 18 mm apart, MRI mm."""
    for _restart in range(50):
        pts: list[np.ndarray] = []
        for _ in range(5000):
            u = math.acos(rng.uniform(math.cos(math.radians(70)), 1.0))
            v = rng.uniform(0, 2 * math.pi)
            d = (
                np.array([math.sin(u) * math.cos(v), math.cos(u), math.sin(u) * math.sin(v)])
                * body.semi_axes_mm
            )
            p, nrm = body.skin_point(d)
            p = p + 7.0 * nrm
            if all(np.linalg.norm(p - q) >= 18.0 for q in pts):
                pts.append(p)
                if len(pts) == n:
                    break
        if len(pts) < n:
            continue
        return np.array(pts)
    raise ValueError(f"n: cannot place {n} markers on the simulated breast")


def inner_lesion(rng: np.random.Generator, body: BreastBody = DEFAULT_BODY) -> np.ndarray:
    """A lesion centroid inside the inner 60 % of the breast, >= 11 mm anterior of the chest wall, MRI mm."""
    d = rng.normal(size=3)
    d /= np.linalg.norm(d)
    p = body.centre_mm + body.semi_axes_mm * 0.6 * d * rng.uniform() ** (1 / 3)
    h = (p - body.centre_mm) @ body.anterior
    return p + (abs(h) - h + 11.0) * body.anterior


def breast_surface(body: BreastBody = DEFAULT_BODY, *, n_vertices: int = 2000) -> Mesh:
    """Triangulated anterior hemi-ellipsoid (polar angle 0..90 deg) with about n_vertices vertices."""
    rings = max(4, int(math.sqrt(n_vertices / 2)))
    per = max(8, 2 * rings)
    verts = [body.skin_point(body.anterior)[0]]
    # local frame: e2 = anterior; e1, e3 span the chest wall
    e2 = body.anterior
    e1 = _unit(np.cross(e2, [0.0, 0.0, 1.0])) if abs(e2[2]) < 0.9 else _unit(np.cross(e2, [1.0, 0, 0]))
    e3 = np.cross(e1, e2)
    for i in range(1, rings + 1):
        u = 0.5 * math.pi * i / rings
        for j in range(per):
            v = 2 * math.pi * j / per
            d = math.sin(u) * math.cos(v) * e1 + math.cos(u) * e2 + math.sin(u) * math.sin(v) * e3
            verts.append(body.skin_point(d * body.semi_axes_mm)[0])
    faces = []
    for j in range(per):
        faces.append([0, 1 + j, 1 + (j + 1) % per])
    for i in range(rings - 1):
        a, b = 1 + i * per, 1 + (i + 1) * per
        for j in range(per):
            j1 = (j + 1) % per
            faces.append([a + j, b + j, b + j1])
            faces.append([a + j, b + j1, a + j1])
    return Mesh(np.array(verts), np.array(faces))


def simulated_model(
    seed: int = 0, *, n_markers: int = 10, n_vertices: int = 2000, body: BreastBody = DEFAULT_BODY
) -> PatientModel:
    """A hand-built patient model on the simulated breast: markers, one lesion, surface (MRI mm)."""
    rng = np.random.default_rng(seed)
    markers = skin_markers(rng, n_markers, body)
    lesion = inner_lesion(rng, body)
    return PatientModel(
        markers_mm=markers,
        lesions=(Lesion("lesion-1", lesion, 4.0 / 3.0 * math.pi * 5.0**3),),
        surface=breast_surface(body, n_vertices=n_vertices),
        marker_radii_mm=np.full(n_markers, 5.0),
        provenance={"source": "app.bench.pipeline.simulated_model", "seed": seed},
    )


def T_camera_mri_facing(  # noqa: N802
    body: BreastBody = DEFAULT_BODY,
    *,
    distance_mm: float = 480.0,
    needle_dir: np.ndarray | None = None,
    target_mm: np.ndarray | None = None,
    tilt_deg: float = 30.0,
) -> np.ndarray:
    """Left camera in front of the breast, looking at its middle from `distance_mm`, centred between the two
    cameras; tilted `tilt_deg` from the anterior axis away from the side the needle comes from (so the needle
    and its tool are seen from the side, not end-on)."""
    view = body.anterior.copy()
    if needle_dir is not None:
        side = -np.asarray(needle_dir, dtype=np.float64)
        side = side - (side @ body.anterior) * body.anterior
        if np.linalg.norm(side) < 1e-6:
            side = np.cross(body.anterior, [0.0, 0.0, 1.0])
        t = math.radians(tilt_deg)
        view = _unit(math.cos(t) * body.anterior - math.sin(t) * _unit(side))
    z = -view
    x = _unit(np.cross([0.0, 0.0, 1.0], z)) if abs(z[2]) < 0.9 else _unit(np.cross([1.0, 0, 0], z))
    y = np.cross(z, x)
    target = body.centre_mm + 0.5 * body.depth_mm * body.anterior if target_mm is None else target_mm
    origin = target - distance_mm * z - 32.0 * x
    T_mri_camera = np.eye(4)  # noqa: N806
    T_mri_camera[:3, :3] = np.stack([x, y, z], axis=1)
    T_mri_camera[:3, 3] = origin
    return np.linalg.inv(T_mri_camera)


def tool_pose_aiming(
    tool: ToolDefinition, entry_cam: np.ndarray, lesion_cam: np.ndarray, *, standoff_mm: float
) -> np.ndarray:
    """T_camera_tool with the needle on the line entry -> lesion, tip `standoff_mm` before the entry, markers
    (on the tool's -y side) facing the camera."""
    d = _unit(lesion_cam - entry_cam)
    tip = entry_cam - standoff_mm * d
    away = tip - (tip @ d) * d  # from the camera's line of sight, perpendicular to the needle
    y = _unit(away)
    x = np.cross(y, d)
    # tool frame axes in the camera frame: the tool's axis must map to d
    R_needle = np.stack([x, y, d], axis=1)  # noqa: N806  needle frame (z = axis) in the camera frame
    a = tool.axis
    ref = np.array([1.0, 0, 0]) if abs(a[0]) < 0.9 else np.array([0, 1.0, 0])
    xt = _unit(ref - (ref @ a) * a)
    R_tool_needle = np.stack([xt, np.cross(a, xt), a], axis=1)  # noqa: N806
    R = R_needle @ R_tool_needle.T  # noqa: N806
    T = np.eye(4)
    T[:3, :3] = R
    T[:3, 3] = tip - R @ tool.tip_mm
    return T


@dataclass(frozen=True)
class SimulatedFrame:
    """A rendered stereo pair and its truth (camera frame, mm)."""

    calib: StereoCalibration
    model: PatientModel
    tool: ToolDefinition
    left: np.ndarray
    right: np.ndarray
    markers_cam: np.ndarray  # (N, 3) true deformed marker centres
    visible: np.ndarray  # (N,) bool
    lesion_cam: np.ndarray  # (3,) true deformed lesion
    lesion_rigid_cam: np.ndarray  # (3,) undeformed lesion mapped by T_camera_mri
    T_camera_tool: np.ndarray
    tip_cam: np.ndarray
    T_camera_mri: np.ndarray
    loads: TissueLoads


def simulated_frame(
    seed: int = 0,
    *,
    model: PatientModel | None = None,
    calib: StereoCalibration | None = None,
    tool: ToolDefinition | None = None,
    loads: TissueLoads | None = None,
    hidden: tuple[int, ...] = (),
    n_distractors: int = 0,
    with_tool: bool = True,
    render: RenderConfig | None = None,
    frame_seed: int | None = None,
) -> SimulatedFrame:
    """Render one simulated stereo frame of the breast (deformed by `loads`, default random) and the tool."""
    rng = np.random.default_rng(seed)
    calib = calib or simulated_calibration()
    model = model or simulated_model(seed)
    tool = tool or load_tool()
    lesion = model.lesions[0].centroid_mm
    if loads is None:
        loads = random_loads(rng, target_mm=lesion, avoid_mm=model.markers_mm)
    needle_dir = _unit(lesion - loads.contact_mm)
    # aim the camera between the breast's middle and the tool (which sits ~100 mm out along the needle line)
    middle = DEFAULT_BODY.centre_mm + 0.5 * DEFAULT_BODY.depth_mm * DEFAULT_BODY.anterior
    T_cm = T_camera_mri_facing(
        needle_dir=needle_dir, target_mm=0.5 * (middle + loads.contact_mm - 90.0 * needle_dir)
    )  # noqa: N806
    markers = deform(model.markers_mm, loads)
    lesion_def = deform(lesion, loads)
    R, t = T_cm[:3, :3], T_cm[:3, 3]  # noqa: N806
    markers_cam = markers @ R.T + t
    lesion_cam = R @ lesion_def + t
    entry_cam = R @ loads.contact_mm + t
    centres = [markers_cam]
    radii = [
        np.asarray(model.marker_radii_mm if model.marker_radii_mm is not None else np.full(len(markers), 5.0))
    ]
    # a marker on the far side of the breast is hidden by it
    cam_mri = np.linalg.inv(T_cm)[:3, 3]
    normals = np.array([DEFAULT_BODY.outward_normal(m) for m in model.markers_mm])
    visible = np.einsum("ij,ij->i", normals, cam_mri - model.markers_mm) > 0
    visible[list(hidden)] = False
    vis = [visible]
    T_ct = tool_pose_aiming(tool, entry_cam, lesion_cam, standoff_mm=30.0)
    if with_tool:
        centres.append(tool.markers_mm @ T_ct[:3, :3].T + T_ct[:3, 3])
        radii.append(np.full(4, tool.marker_radius_mm))
        vis.append(np.ones(4, dtype=bool))
    if n_distractors:
        drng = np.random.default_rng(seed + 7)
        c0 = R @ (DEFAULT_BODY.centre_mm + 0.5 * DEFAULT_BODY.depth_mm * DEFAULT_BODY.anterior) + t
        centres.append(c0 + drng.uniform(-110, 110, (n_distractors, 3)) * [1, 0.7, 0.3])
        radii.append(np.full(n_distractors, 4.0))
        vis.append(np.ones(n_distractors, dtype=bool))
    left, right = render_stereo(
        calib,
        np.vstack(centres),
        np.concatenate(radii),
        rng=np.random.default_rng(seed if frame_seed is None else frame_seed),
        config=render or RenderConfig(),
        visible=np.concatenate(vis),
    )
    return SimulatedFrame(
        calib=calib,
        model=model,
        tool=tool,
        left=left,
        right=right,
        markers_cam=markers_cam,
        visible=visible,
        lesion_cam=lesion_cam,
        lesion_rigid_cam=R @ lesion + t,
        T_camera_tool=T_ct,
        tip_cam=T_ct[:3, :3] @ tool.tip_mm + T_ct[:3, 3],
        T_camera_mri=T_cm,
        loads=loads,
    )


def image_accuracy_trials(n_trials: int = 30, *, seed: int = 0, max_attempts: int = 60) -> dict[str, Any]:
    """Lesion error of TPS vs rigid through the whole image pipeline (rendered pairs, blobs, stereo, labelling).

    A trial whose labelling is wrong (a labelled marker > 1 mm from its true position) or finds < 5 markers is
    counted in "skipped" and not scored (that is the labelling's failure, reported by its own bench section).

    Returns:
        {"tps", "rigid": {"mean_mm", "median_mm", "max_mm"}, "lesion_displacement_mm": {"mean", "min", "max"},
        "marker_error_rms_mm", "expected_error_mm_mean", "n_trials", "skipped"}.
    """
    err: dict[str, list[float]] = {"tps": [], "rigid": []}
    disp, marker_err, expected = [], [], []
    skipped = 0
    for k in range(max_attempts):
        if len(disp) == n_trials:
            break
        frame = simulated_frame(seed * 1000 + k)
        ctx = PipelineContext(rig=StereoRig.from_calibration(frame.calib), model=frame.model, tool=frame.tool)
        res = {
            mode: process_frame(
                frame.left, frame.right, context=ctx, config=PipelineConfig(registration=mode), state=None
            )[0]
            for mode in err
        }
        r = res["tps"]
        ok = r.labels >= 0
        e = np.linalg.norm(r.markers_camera_mm[ok] - frame.markers_cam[ok], axis=1)
        if ok.sum() < 5 or e.max() > 1.0 or not r.lesions:
            skipped += 1
            continue
        marker_err.extend(e.tolist())
        for mode in err:
            err[mode].append(float(np.linalg.norm(res[mode].lesions[0].estimate_mm - frame.lesion_cam)))
        expected.append(r.lesions[0].expected_error_mm)
        disp.append(float(np.linalg.norm(frame.lesion_cam - frame.lesion_rigid_cam)))

    def stats(v: list[float]) -> dict[str, float]:
        a = np.asarray(v) if v else np.array([np.nan])
        return {"mean_mm": float(a.mean()), "median_mm": float(np.median(a)), "max_mm": float(a.max())}

    return {
        "n_trials": len(disp),
        "skipped": skipped,
        "tps": stats(err["tps"]),
        "rigid": stats(err["rigid"]),
        "lesion_displacement_mm": {
            "mean": float(np.mean(disp)) if disp else float("nan"),
            "min": float(np.min(disp)) if disp else float("nan"),
            "max": float(np.max(disp)) if disp else float("nan"),
        },
        "marker_error_rms_mm": float(np.sqrt(np.mean(np.square(marker_err)))) if marker_err else float("nan"),
        "expected_error_mm_mean": float(np.mean(expected)) if expected else float("nan"),
    }


def run(*, repeats: int, seed: int) -> dict[str, Any]:
    """Time process_frame on a simulated 1280x720 pair (10 markers, tool, 20k-vertex surface)."""
    model = simulated_model(seed, n_vertices=20000)
    frame = simulated_frame(seed, model=model, n_distractors=4)
    context = PipelineContext(rig=StereoRig.from_calibration(frame.calib), model=model, tool=frame.tool)
    config = PipelineConfig()
    state: list[PipelineState | None] = [None]
    stages: dict[str, list[float]] = {}

    def once() -> None:
        result, state[0] = process_frame(
            frame.left, frame.right, context=context, config=config, state=state[0]
        )
        for k, v in result.stage_ms.items():
            stages.setdefault(k, []).append(v)

    for _ in range(3):
        once()
    stages.clear()
    for _ in range(repeats):
        once()
    result, _ = process_frame(frame.left, frame.right, context=context, config=config, state=state[0])
    err = float(np.linalg.norm(result.lesions[0].estimate_mm - frame.lesion_cam)) if result.lesions else None
    return {
        "stages_ms": {f"pipeline_{k}": summary(np.array(v)) for k, v in stages.items()},
        "pipeline": {
            "image_size": list(frame.calib.image_size),
            "surface_vertices": int(len(model.surface.vertices_mm)) if model.surface is not None else 0,
            "points": int(len(result.points.points_mm)),
            "markers_found": int(np.sum(result.labels >= 0)),
            "tool_found": result.tool is not None,
            "lesion_error_mm": err,
            "total_ms_median": float(np.median(stages["total"])),
            "accuracy": image_accuracy_trials(30, seed=seed),
        },
    }
