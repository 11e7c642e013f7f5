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
    context = pipeline_context(calib, patient.model, tool, registrations=config.registrations)
    base = pipeline.PipelineConfig()
    return StudySetup(
        config=config,
        patient=patient,
        calib=calib,
        tool=tool,
        context=context,
        pipelines={r: dataclasses.replace(base, registration=r) for r in config.registrations},
    )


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
        results = {r: frame(env.pipelines[r], keep=False, images=images)[0] for r in config.registrations[1:]}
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
    per_registration = {}
    for r in config.registrations:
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
        }
    return {
        "trial": k,
        "seed": world_config.seed,
        "ok": True,
        "lesion_true_mm": lesion,
        "lesion_mri_undeformed_camera_mm": truth.lesion_undeformed_mm,
        "displacement_mm": lesion - truth.lesion_undeformed_mm,
        "displacement_norm_mm": truth.lesion_displacement_mm,
        "lesion_depth_mm": world.lesion_depth_mm,
        "markers_visible": int(np.sum(truth.visible)),
        "registrations": list(config.registrations),
        **per_registration,
        "tip_true_mm": truth.tip_mm,
        "tip_estimate_mm": None if res_nav.tool is None else np.asarray(res_nav.tool.tip_mm, float),
        "frames_lost": lost,
        "tip_depth_mm": truth.depth_mm,
        "d_needle_mm": d_needle,
        "d_camera_mm": d_camera,
        "d_norm_mm": float(np.linalg.norm(d_camera)),
        "final_az_deg": az,
        "final_el_deg": el,
        "frames": frames,
    }
