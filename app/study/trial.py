"""The paper's phantom evaluation rerun in simulation: one simulated biopsy per trial, in the one simulated world.

Each trial is one procedure in `app.sim.world.SimWorld` (the demo's world: camera placement, tissue, breathing,
tremor, stray reflections, occlusions), stepped rather than clocked: the study's operator acts frame by frame
and the guide's motors reach commanded angles exactly. The world's true lesion and needle-tip positions play
the role of the paper's EM sensors. Everything the navigation computes comes from the rendered camera images
through the app's `Tracker` (blob detection, stereo, labelling with its frame-to-frame state, registration).

A trial:
1. Positioning: `positioning_steps` frames; each frame the tracked needle pose and the TPS lesion estimate give
   the aim (`device.steering.aim_angles`, clamped to the device's ranges).
2. Insertion: `insertion_steps` frames; each frame the operator pushes the guide along the needle by an equal
   share of the remaining estimated along-needle distance from the tracked tip to the estimated lesion, and the
   aim is re-adjusted inside the insertion cone (`cone_deg`) around the direction at the start of insertion
   (the paper's "slight adjustments"). The push deforms the tissue further, so the lesion moves during
   insertion and the loop has to follow it. A frame that loses the tool or the lesion is counted
   (`frames_lost`) and the operator keeps to the last plan.
3. End: the last frame (needle at the estimated lesion depth) is processed with every registration of
   `registrations` (same images, same labelling state): Table I (lesion estimate - true lesion, camera frame)
   and Table II (true lesion - true tip in the true needle frame: x, y normal to the needle, z along it). The
   navigation itself (aiming, insertion depth) uses the first of them.

Layouts: "fixed" (the paper's set-up: one phantom, its one lesion and marker layout in every trial; only the room
loads, the camera's jitter and the operator vary) or "varied": per trial a lesion drawn anywhere in the breast (half
of them deep, 10-20 mm above the chest wall, far from the markers) and a new marker layout (the phantom's own
placement rule, `mri.phantom`), on the same segmented breast, so the study tests the interior that the markers do
not see. Each trial also records the lesion's non-rigid displacement: what is left of its motion after the best
rigid fit of the true (noise-free) markers, i.e. what no rigid registration can follow.

Knobs ("what if"): centroid noise (px, independent per camera), image size (the focal length scales with it),
stereo baseline, marker count (a well-spread subset of the phantom's markers), deformation scale, camera
distance, and any other field of the world's configuration.
"""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

import numpy as np

from app.sim.world import WorldConfig

ProgressFn = Callable[[float], None]

FRAME_S = 1.0 / 30.0  # the stepped camera's frame interval

# The study's room: the demo's world, with the camera placed so that the skin markers are seen apart (as on the
# paper's phantom set-up) rather than on a random side.
STUDY_WORLD = WorldConfig(camera_placement="separated", camera_tilt_deg=30.0)

LAYOUTS = ("fixed", "varied")

FEM_NEEDLE = (
    "fem+needle"  # the FE registration with the needle's push (StudyConfig.fem_needle), scored beside "fem"
)
# ... and with the push's size measured from the markers' motion since the tip entered the skin
FEM_PUSH = "fem+push"
# "select" (FE or TPS for the static deformation, per frame by leave-one-out) with the measured push
SELECT_PUSH = "select+push"


@dataclass(frozen=True)
class StudyConfig:
    """What the simulated study varies. Lengths mm, angles degrees, pixels px.

    Attributes:
        trials: number of simulated biopsies (the paper did 15).
        seed: phantom + camera seed; trial k uses world seed `seed * 1000 + k`.
        noise_px: 1-sigma blob-centroid noise per camera image, px (>= 0), on top of the sensor noise.
        width, height: image size, px.
        baseline_mm: stereo baseline.
        markers: number of skin markers used (None = all of the phantom's); >= 3.
        deformation_scale: scales the tissue loads; 0 = a rigid phantom.
        positioning_steps: frames of aiming before insertion (>= 1).
        insertion_steps: frames during insertion (>= 1).
        cone_deg: insertion cone half-angle for re-aiming during insertion.
        registrations: the breast registrations scored in Table I (`tracking.pipeline.REGISTRATION_MODES`); the
            first one navigates.
        tissue: the world's tissue model (`app.sim.world.TISSUE_MODELS`): the deformation regime.
        camera_distance_mm: the camera's distance from the scene, mm.
        world: the rest of the world's scenario (tremor, breathing, tissue model, placement...); its seed,
            deformation scale, camera distance and centroid jitter are set from the fields above.
        phantom_truth: a `breastnav phantom` truth.json to use instead of generating the phantom.
        model: a segmented MODEL.json of that phantom (default: the truth itself, a perfect segmentation).
        layout: "fixed" (the phantom's lesion and markers in every trial) or "varied" (a lesion and a marker
            layout drawn per trial, see the module docstring).
        fem_needle: also score "fem+needle" in Table I (with "fem" among the registrations): the FE registration
            with the needle's push modelled where the tracked needle enters the skin
            (`tracking.pipeline.PipelineConfig.fem_needle`), on the same final images as the others ("fem" itself
            runs without it: `PipelineConfig.fem_needle` is off by default): its size the prior
            `tracking.fem.NEEDLE_PUSH_MM`; and "fem+push", its size measured (`PipelineConfig.fem_push`); with
            "select" among them, also "select+push" (the same measured push).
    """

    trials: int = 15
    seed: int = 0
    noise_px: float = 0.1
    width: int = 1280
    height: int = 720
    baseline_mm: float = 65.0
    markers: int | None = None
    deformation_scale: float = 1.0
    positioning_steps: int = 3
    insertion_steps: int = 4
    cone_deg: float = 5.0
    registrations: tuple[str, ...] = ("tps", "rigid")
    tissue: str = "analytic"
    camera_distance_mm: float = WorldConfig.camera_distance_mm
    world: WorldConfig = STUDY_WORLD
    phantom_truth: str | None = None
    model: str | None = None
    layout: str = "fixed"
    fem_needle: bool = False

    def __post_init__(self) -> None:
        def _int(name: str, lo: int) -> None:
            v = getattr(self, name)
            if isinstance(v, bool) or not isinstance(v, (int, np.integer)) or v < lo:
                raise ValueError(f"{name}: expected an integer >= {lo}, got {v!r}")

        _int("trials", 1)
        _int("positioning_steps", 1)
        _int("insertion_steps", 1)
        _int("width", 160)
        _int("height", 120)
        if self.markers is not None:
            _int("markers", 3)
            if self.markers > 12:
                raise ValueError(f"markers: the phantom holds at most 12 markers, got {self.markers!r}")
        for name, lo, inclusive in (
            ("noise_px", 0.0, True),
            ("baseline_mm", 0.0, False),
            ("deformation_scale", 0.0, True),
            ("cone_deg", 0.0, True),
            ("camera_distance_mm", 150.0, True),
        ):
            v = getattr(self, name)
            ok = isinstance(v, (int, float)) and math.isfinite(v) and (v >= lo if inclusive else v > lo)
            if not ok:
                raise ValueError(
                    f"{name}: expected a finite number {'>=' if inclusive else '>'} {lo}, got {v!r}"
                )
        if not isinstance(self.seed, (int, np.integer)) or isinstance(self.seed, bool):
            raise ValueError(f"seed: expected an integer, got {self.seed!r}")
        from app.sim.world import TISSUE_MODELS
        from tracking.pipeline import REGISTRATION_MODES

        regs = tuple(self.registrations)
        bad = [r for r in regs if r not in REGISTRATION_MODES]
        if not regs or bad or len(set(regs)) != len(regs):
            raise ValueError(
                f"registrations: expected distinct names from {list(REGISTRATION_MODES)}, got {list(regs)}"
            )
        object.__setattr__(self, "registrations", regs)
        if self.tissue not in TISSUE_MODELS:
            raise ValueError(f"tissue: expected one of {sorted(TISSUE_MODELS)}, got {self.tissue!r}")
        if self.layout not in LAYOUTS:
            raise ValueError(f"layout: expected one of {list(LAYOUTS)}, got {self.layout!r}")

    def world_config(self, k: int) -> WorldConfig:
        """The world of trial `k`."""
        return dataclasses.replace(
            self.world,
            seed=int(self.seed) * 1000 + k,
            deformation_scale=float(self.deformation_scale),
            camera_distance_mm=float(self.camera_distance_mm),
            centroid_jitter_px=float(self.noise_px),
            tissue=self.tissue,
        )


@dataclass(frozen=True)
class StudySetup:
    """What every trial of a study shares: the patient, the camera, the tool, the pipeline settings."""

    config: StudyConfig
    patient: Any
    calib: Any
    tool: Any
    context: Any
    pipelines: dict[str, Any]  # registration name -> its PipelineConfig, the navigating one first
    fem_basis: Any = (
        None  # the FE registration's factorised mesh ("varied": shared by every trial's FE model)
    )


def setup(config: StudyConfig) -> StudySetup:
    """The study's patient (ten markers, as on the paper's phantom, unless `markers` asks for fewer), camera
    and tool."""
    from app.runtime.tracker import pipeline_context
    from app.sim.patient import patient_from_files, phantom_patient, with_markers
    from tracking import pipeline
    from tracking.calibration import simulated_calibration
    from tracking.tool import load_tool

    if config.phantom_truth:
        patient = patient_from_files(config.phantom_truth, config.model)
    else:
        patient = phantom_patient(config.seed, n_markers=max(10, config.markers or 10))
    patient = with_markers(patient, config.markers)
    calib = simulated_calibration(
        width=config.width, height=config.height, baseline_mm=config.baseline_mm, seed=config.seed
    )
    tool = load_tool()
    base = pipeline.PipelineConfig()
    pipelines = {r: dataclasses.replace(base, registration=r) for r in config.registrations}
    if config.fem_needle and "fem" in pipelines:
        pipelines[FEM_NEEDLE] = dataclasses.replace(pipelines["fem"], fem_needle=True, fem_push="prior")
        pipelines[FEM_PUSH] = dataclasses.replace(pipelines["fem"], fem_needle=True, fem_push="measured")
    if config.fem_needle and "select" in pipelines:
        pipelines[SELECT_PUSH] = dataclasses.replace(
            pipelines["select"], fem_needle=True, fem_push="measured"
        )
    if (
        config.layout == "varied"
    ):  # every trial has its own markers and lesion: one FE basis, per-trial models
        from tracking.fem import fem_basis
        from tracking.registration import FE_MODES

        basis = None
        if any(r in FE_MODES for r in config.registrations) and patient.model.tetmesh is not None:
            basis = fem_basis(patient.model.tetmesh)
        return StudySetup(config, patient, calib, tool, None, pipelines, basis)
    context = pipeline_context(calib, patient.model, tool, registrations=config.registrations)
    return StudySetup(config, patient, calib, tool, context, pipelines)


def varied_patient(patient: Any, seed: int) -> tuple[Any, dict[str, Any]]:
    """The same breast (its segmented surface and FE mesh) with a new lesion and a new marker layout, in the truth
    and, as a perfect segmentation of them, in the model. Half the lesions are deep (10-20 mm above the chest
    wall); the rest anywhere at least 12 mm inside the skin. The markers follow the phantom's own placement rule
    (`mri.phantom`: spread over the skin, distinct pairwise distances) with the phantom's marker sizes.

    Returns:
        (patient, facts: lesion height above the chest wall, distance to the nearest marker, deep or not).
    """
    from mri.phantom import _pick_markers
    from mri.tetmesh import chest_frame

    rng = np.random.default_rng(seed)
    truth = patient.truth
    body = patient.body
    R = chest_frame(body.anterior)  # noqa: N806  local (x, anterior, z) -> MRI
    axes = np.abs(R.T @ body.semi_axes_mm)
    deep = bool(rng.uniform() < 0.5)
    for _ in range(10_000):
        h = rng.uniform(10.0, 20.0) if deep else rng.uniform(20.0, axes[1] - 12.0)
        xz = rng.uniform(-1.0, 1.0, 2) * axes[[0, 2]]
        local = np.array([xz[0], h, xz[1]])
        # at least 12 mm inside the skin (the ellipsoid shrunk by 12 mm along each semi-axis)
        if np.sum((local / (axes - 12.0)) ** 2) < 1.0:
            break
    else:  # pragma: no cover - the breast is far larger than the margins
        raise ValueError("could not place a lesion inside this breast")
    lesion = body.centre_mm + R @ local
    radii = np.resize(np.asarray(truth.get("marker_radii_mm", 5.0), float), len(truth["markers_mm"]))
    gap = float(truth.get("marker_gap_mm", 2.0))
    markers, _gap = _pick_markers(rng, len(radii), tuple(body.semi_axes_mm), body.centre_mm, radii, gap)
    old = truth["lesions"][0]
    new_truth = {
        **truth,
        "markers_mm": markers.tolist(),
        "marker_radii_mm": radii.tolist(),
        "lesions": [{**old, "centroid_mm": lesion.tolist()}],
    }
    les0 = patient.model.lesions[0]
    model = dataclasses.replace(
        patient.model,
        markers_mm=markers,
        marker_radii_mm=radii,
        lesions=(dataclasses.replace(les0, centroid_mm=lesion),),
    )
    facts = {
        "lesion_deep": deep,
        "lesion_height_mm": float(h),
        "lesion_marker_distance_mm": float(np.min(np.linalg.norm(markers - lesion, axis=1))),
    }
    return dataclasses.replace(patient, model=model, truth=new_truth), facts


def trial_setup(env: StudySetup, k: int) -> tuple[StudySetup, dict[str, Any]]:
    """The set-up of trial k: the study's own ("fixed"), or one with this trial's lesion and markers ("varied",
    its FE model built on the shared basis: the per-patient precompute of a live session)."""
    if env.config.layout != "varied":
        return env, {}
    from tracking.fem import fem_model_for
    from tracking.pipeline import PipelineContext
    from tracking.stereo import StereoRig

    patient, facts = varied_patient(env.patient, env.config.world_config(k).seed + 101)
    fem = None
    if env.fem_basis is not None:
        fem = fem_model_for(patient.model, basis=env.fem_basis)
    context = PipelineContext(
        rig=StereoRig.from_calibration(env.calib), model=patient.model, tool=env.tool, fem=fem
    )
    return dataclasses.replace(env, patient=patient, context=context), facts


def nonrigid_displacement_mm(
    markers_mri: np.ndarray, markers_camera: np.ndarray, lesion_mri: np.ndarray, lesion_camera: np.ndarray
) -> float:
    """How far the lesion is from where the best rigid fit of the true markers puts it: the part of its motion
    that no rigid registration follows (mm)."""
    from tracking.geometry import kabsch

    R, t, _rms = kabsch(np.asarray(markers_camera, float), np.asarray(markers_mri, float))  # noqa: N806
    return float(np.linalg.norm(R @ np.asarray(lesion_mri, float) + t - lesion_camera))


class TrialFailed(Exception):
    """The navigation lost the tool or the lesion during a trial (counted, not fatal)."""


def _estimate(result: Any, name: str) -> np.ndarray | None:
    les = result.lesion(name)
    if les is None or not np.all(np.isfinite(les.estimate_mm)):
        return None
    return np.asarray(les.estimate_mm, float)


def run_trial(env: StudySetup, k: int) -> dict[str, Any]:
    """One simulated biopsy (see the module docstring); returns every per-trial figure (JSON-able)."""
    from app.runtime.tracker import Tracker
    from app.sim.evaluation import needle_frame_error
    from app.sim.world import SimWorld
    from device.steering import SteeringConfig, aim_angles, project_into_cone
    from tracking.tool import T_tool_needle0

    config = env.config
    env, layout_facts = trial_setup(env, k)
    world_config = config.world_config(k)
    world = SimWorld(env.patient, env.tool, env.calib, config=world_config)
    rng = np.random.default_rng(world_config.seed + 7)
    lesion_name = env.patient.model.lesions[0].name if env.patient.model.lesions else ""
    ranges = SteeringConfig()
    (az_lo, az_hi), (el_lo, el_hi) = ranges.az_range_deg, ranges.el_range_deg
    navigate = config.registrations[0]
    tracker = Tracker(env.context, env.pipelines[navigate])
    t0 = world_config.approach_s + 0.5  # the hand has arrived at the skin
    index = 0
    az = el = 0.0
    frames: list[dict[str, Any]] = []

    def aim(result: Any, est: np.ndarray, cone: tuple[float, float] | None = None) -> None:
        nonlocal az, el
        a, e, _ = aim_angles(result.tool.T_camera_tool, env.tool, est, az, el)
        if cone is not None:
            a, e, _ = project_into_cone(a, e, cone, config.cone_deg)
        az, el = min(max(a, az_lo), az_hi), min(max(e, el_lo), el_hi)
        world.set_angles(az, el)

    def frame(cfg: Any = None, *, keep: bool = True, images: Any = None) -> tuple[Any, Any, Any]:
        nonlocal index
        truth = None
        if images is None:
            images, truth = world.render(t0 + index * FRAME_S, rng)
        result = tracker.process(
            images[0], images[1], index=index, t_capture=t0 + index * FRAME_S, config=cfg, keep=keep
        )
        if keep:
            index += 1
        return result, images, truth

    lost = {"positioning": 0, "insertion": 0, "final": 0}

    # 1. positioning: aim whenever the frame has both the tool and the lesion.
    aimed = False
    for _ in range(config.positioning_steps):
        result, _, _ = frame()
        est = _estimate(result, lesion_name)
        if result.tool is None or est is None:
            lost["positioning"] += 1
            continue
        aim(result, est)
        aimed = True
        frames.append({"phase": "positioning", "az_deg": az, "el_deg": el})
    if not aimed:
        raise TrialFailed(
            f"no frame of {config.positioning_steps} positioning frames tracked tool and lesion"
        )
    centre = (az, el)

    # 2. insertion: push by equal shares of the remaining estimated along-needle distance, re-aim in the cone.
    remaining: float | None = None
    for step in range(config.insertion_steps):
        result, _, _ = frame()
        est = _estimate(result, lesion_name)
        if result.tool is not None and est is not None:
            remaining = float(
                (est - np.asarray(result.tool.tip_mm, float)) @ np.asarray(result.tool.axis, float)
            )
            aim(result, est, centre)
        else:
            lost["insertion"] += 1
        if remaining is None:
            continue
        push = remaining / (config.insertion_steps - step)
        world.advance(push)
        remaining -= push
        frames.append({"phase": "insertion", "az_deg": az, "el_deg": el, "push_mm": push})
    if remaining is None:
        raise TrialFailed("no insertion frame tracked tool and lesion")

    # 3. the final frame (up to 3 tries): Table I with every registration on the same images and labelling state
    # (the navigating one last, so that it carries the state on), Table II from the truth.
    for _ in range(3):
        _, images, truth = frame(env.pipelines[navigate], keep=False)
        others = [r for r in env.pipelines if r != navigate]
        results = {r: frame(env.pipelines[r], keep=False, images=images)[0] for r in others}
        results[navigate] = frame(images=images)[0]
        estimates = {r: _estimate(res, lesion_name) for r, res in results.items()}
        if all(e is not None for e in estimates.values()):
            break
        lost["final"] += 1
    else:
        raise TrialFailed("no lesion estimate in the final frames")
    lesion = truth.lesion_mm
    d_camera = lesion - truth.tip_mm
    d_needle = needle_frame_error(lesion, truth.tip_mm, truth.T_camera_tool @ T_tool_needle0(env.tool))
    res_nav = results[navigate]
    scored = list(env.pipelines)  # config.registrations in order, then "fem+needle", "fem+push" if scored
    per_registration = {}
    for r in scored:
        est, reg = estimates[r], results[r].registration
        les = results[r].lesion(lesion_name)
        per_registration[r] = {
            "estimate_mm": est,
            "error_mm": est - lesion,
            "error_norm_mm": float(np.linalg.norm(est - lesion)),
            "expected_error_mm": None if les is None else float(les.expected_error_mm),
            "mode": reg.mode if reg else None,
            "fre_mm": reg.fre_mm if reg else None,
            "n_markers": reg.n_markers if reg else None,
            # the needle's push the FE fit used (assumed or measured), mm at the skin entry
            "push_mm": reg.fem.needle.push_mm if reg and reg.fem and reg.fem.needle else None,
            # which field fitted the static deformation ("fe" or "tps": "select" chooses) and the two fields'
            # RMS leave-one-out residuals at the markers (mm) when both were tried
            "static": reg.fem.static if reg and reg.fem else None,
            "loo_mm": list(reg.fem.loo_mm) if reg and reg.fem and reg.fem.loo_mm else None,
        }
    return {
        "trial": k,
        "seed": world_config.seed,
        "ok": True,
        "lesion_true_mm": lesion,
        "lesion_mri_undeformed_camera_mm": truth.lesion_undeformed_mm,
        "displacement_mm": lesion - truth.lesion_undeformed_mm,
        "displacement_norm_mm": truth.lesion_displacement_mm,
        "nonrigid_displacement_mm": nonrigid_displacement_mm(
            world.markers_mri, truth.markers_mm, world.lesions_mri[world.lesion_index], lesion
        ),
        **layout_facts,
        "lesion_depth_mm": world.lesion_depth_mm,
        **_entry_offsets(world, truth),
        "markers_visible": int(np.sum(truth.visible)),
        "registrations": scored,
        **per_registration,
        "tip_true_mm": truth.tip_mm,
        "tip_estimate_mm": None if res_nav.tool is None else np.asarray(res_nav.tool.tip_mm, float),
        "frames_lost": lost,
        "tip_depth_mm": truth.depth_mm,
        # the world's own push at the entry in this frame (scoring only: no registration sees it)
        "push_true_mm": world.push_size_mm(truth.depth_mm),
        "d_needle_mm": d_needle,
        "d_camera_mm": d_camera,
        "d_norm_mm": float(np.linalg.norm(d_camera)),
        "final_az_deg": az,
        "final_el_deg": el,
        "frames": frames,
    }


def _entry_offsets(world: Any, truth: Any) -> dict[str, float | None]:
    """How far from where the needle really enters the skin (its final true line, as a material skin point) the
    world pushes (`push_entry_offset_mm`), and the planned (MRI) entry (`planned_entry_offset_mm`), mm."""
    from tracking.geometry import apply_transform
    from tracking.sim.tissue import skin_entry

    T_mri_camera = np.linalg.inv(truth.T_camera_mri)  # noqa: N806
    axis = T_mri_camera[:3, :3] @ np.asarray(truth.axis, float)
    tip = apply_transform(T_mri_camera, np.asarray(truth.tip_mm, float))
    try:
        crossing, _miss = skin_entry(world.tissue.deform, world.body, tip - 250.0 * axis, axis)
    except ValueError:  # the needle's line misses the breast
        return {"push_entry_offset_mm": None, "planned_entry_offset_mm": None}
    return {
        "push_entry_offset_mm": float(np.linalg.norm(crossing - world.push_entry_mri)),
        "planned_entry_offset_mm": float(np.linalg.norm(crossing - world.entry_mri)),
    }
