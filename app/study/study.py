"""The paper's phantom evaluation rerun in simulation (Tables I and II), with "what if" knobs.

One phantom (`mri.phantom`, seeded; or a given phantom truth.json + optional segmented MODEL.json) and one
simulated stereo camera (`tracking.calibration.simulated_calibration`) per study; each trial is one simulated
biopsy in a `StudyRoom` (camera placement, tissue deformation by `tracking.sim.tissue`, the hand-held guide).
The simulator's true lesion and needle-tip positions play the role of the paper's EM sensors. Everything the
navigation computes comes from the rendered camera images through `tracking.pipeline.process_frame` (blob
detection, stereo, labelling with its frame-to-frame state, registration), as in the live app.

Why a room of its own rather than the app's `app.sim.world.SimWorld`: the study needs a deterministic, stepped
(not clocked) procedure and a set-up like the paper's (camera in front of the phantom placed so that the skin
markers are seen apart, the guide coming in from the side so its markers do not hide the breast's). The tissue
model, the device angle convention and the pipeline are the same ones the app uses.

A trial:
1. Positioning: `positioning_steps` frames; each frame the tracked needle pose and the TPS lesion estimate give
   the aim (`device.steering.aim_angles`, clamped to the device's ranges); the motors reach commanded angles
   exactly.
2. Insertion: `insertion_steps` frames; each frame the operator pushes the guide along the needle by an equal
   share of the remaining estimated along-needle distance from the tracked tip to the estimated lesion, and the
   aim is re-adjusted inside the insertion cone (`cone_deg`) around the direction at the start of insertion
   (the paper's "slight adjustments"). The push deforms the tissue further (a Boussinesq/Cerruti load at the
   entry point growing with depth), so the lesion moves during insertion and the loop has to follow it. A frame
   that loses the tool or the lesion is counted (`frames_lost`) and the operator keeps to the last plan.
3. End: the last frame (needle at the estimated lesion depth) is processed with TPS and with rigid
   registration (same images, same labelling state): Table I (lesion estimate - true lesion, camera frame) and
   Table II (true lesion - true tip in the true needle frame: x, y normal to the needle, z along it; and in
   camera coordinates).

The paper reports mean (max) of the absolute components; so do we. Statistics: Wilcoxon signed-rank test of
the TPS vs rigid error norms (paired per trial) and Spearman's rank correlation between the TPS error and the
lesion displacement (scipy.stats).

Knobs ("what if"): camera centroid noise (px, independent per camera: each camera's image is rendered with the
sphere centres jittered perpendicular to that camera's ray by `noise_px` pixels, on top of the renderer's
sensor noise), image size, stereo baseline, marker count (a well-spread subset of the phantom's markers by
farthest-point sampling), deformation scale, camera distance.
"""

from __future__ import annotations

import dataclasses
import json
import math
import time
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

ProgressFn = Callable[[float], None]


@dataclass(frozen=True)
class StudyConfig:
    """What the simulated study varies. Lengths mm, angles degrees, pixels px.

    Attributes:
        trials: number of simulated biopsies (the paper did 15).
        seed: phantom + camera seed; trial k uses world seed `seed * 1000 + k`.
        noise_px: 1-sigma blob-centroid noise per camera image, px (>= 0).
        width, height: image size, px.
        baseline_mm: stereo baseline.
        markers: number of skin markers used (None = all of the phantom's); >= 3.
        deformation_scale: scales the tissue loads (gravity sag and needle push); 0 = rigid phantom.
        positioning_steps: frames of aiming before insertion (>= 1).
        insertion_steps: frames during insertion (>= 1).
        cone_deg: insertion cone half-angle for re-aiming during insertion.
        camera_distance_mm: camera to the scene centre (between markers and guide), mm.
        camera_tilt_deg: largest tilt of the camera's view from the breast's anterior axis considered when
            placing the camera (it picks the view where the markers are best separated).
        needle_tilt_deg: needle approach tilt from the anterior axis, on the side away from the camera.
        initial_misalignment_deg: how far off the needle points before positioning.
        standoff_mm: tip distance outside the skin at the start.
        guide_roll_deg: roll of the guide's marker plate about the needle (0 = plate towards the camera, 180 =
            behind the needle as seen from the camera, where it does not overlap the breast markers).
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
    camera_distance_mm: float = 420.0
    camera_tilt_deg: float = 30.0
    needle_tilt_deg: float = 55.0
    initial_misalignment_deg: float = 8.0
    standoff_mm: float = 8.0
    guide_roll_deg: float = 180.0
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
            ("camera_tilt_deg", 0.0, True),
            ("needle_tilt_deg", 0.0, True),
            ("initial_misalignment_deg", 0.0, True),
            ("standoff_mm", 0.0, True),
            ("guide_roll_deg", -360.0, True),
        ):
            v = getattr(self, name)
            ok = isinstance(v, (int, float)) and math.isfinite(v) and (v >= lo if inclusive else v > lo)
            if not ok:
                raise ValueError(
                    f"{name}: expected a finite number {'>=' if inclusive else '>'} {lo}, got {v!r}"
                )
        if not isinstance(self.seed, (int, np.integer)) or isinstance(self.seed, bool):
            raise ValueError(f"seed: expected an integer, got {self.seed!r}")


# ------------------------------------------------------------------------------------------------ set-up
def _phantom(seed: int, n_markers: int | None = None) -> tuple[Any, dict[str, Any]]:
    """(PatientModel, truth dict with markers_mm, marker_radii_mm, lesions[{centroid_mm}]) of the phantom.

    Ten markers, as on the paper's phantom, unless more are asked for (`mri.phantom` makes up to 12; with ten
    or more, some pairwise distances differ by less than 2 mm: truth["min_distance_gap_mm"]). Fewer markers
    are a well-spread subset of these ten (see `--markers`), so a marker-count sweep keeps the same breast.
    """
    from mri import phantom

    kwargs = {"n_markers": max(10, n_markers or 10)}
    try:
        import mri.segment  # noqa: F401 - the real segmentation, when built
    except ImportError:
        _volume, truth = phantom.make_phantom(seed, **kwargs)
        return model_from_truth(truth), truth
    model, truth = phantom.phantom_model(seed=seed, **kwargs)
    return model, truth


def model_from_truth(truth: dict[str, Any]) -> Any:
    """A PatientModel straight from a phantom's truth (a perfect segmentation), for when no segmentation runs."""
    from mri.model import Lesion, PatientModel

    markers = np.asarray(truth["markers_mm"], float)
    return PatientModel(
        markers_mm=markers,
        lesions=tuple(
            Lesion(
                name=les.get("name", f"L{k + 1}"),
                centroid_mm=np.asarray(les["centroid_mm"], float),
                volume_mm3=4.0 / 3.0 * math.pi * float(les.get("radius_mm", 4.0)) ** 3,
            )
            for k, les in enumerate(truth["lesions"])
        ),
        surface=None,
        marker_radii_mm=np.broadcast_to(
            np.asarray(truth.get("marker_radii_mm", 4.0), float), (len(markers),)
        ).copy(),
        provenance={"source": "phantom ground truth (perfect segmentation)"},
    )


def farthest_point_subset(points: np.ndarray, n: int) -> np.ndarray:
    """Indices of `n` well-spread points (greedy farthest-point sampling from the point nearest the centroid).

    Args:
        points: (N, 3) mm.
        n: 1 <= n <= N.
    Returns:
        (n,) int indices, sorted.
    """
    pts = np.asarray(points, float)
    if not 1 <= n <= len(pts):
        raise ValueError(f"markers: expected 1..{len(pts)}, got {n}")
    chosen = [int(np.argmin(np.linalg.norm(pts - pts.mean(axis=0), axis=1)))]
    d = np.linalg.norm(pts - pts[chosen[0]], axis=1)
    while len(chosen) < n:
        k = int(np.argmax(d))
        chosen.append(k)
        d = np.minimum(d, np.linalg.norm(pts - pts[k], axis=1))
    return np.array(sorted(chosen))


def _subset_markers(model: Any, truth: dict[str, Any], n: int | None) -> tuple[Any, dict[str, Any]]:
    """The model and truth restricted to `n` well-spread markers (the same phantom, fewer markers)."""
    total = len(model.markers_mm)
    if n is None or n == total:
        return model, truth
    if n > total:
        raise ValueError(f"--markers: the phantom has {total} markers, got {n}")
    idx = farthest_point_subset(model.markers_mm, n)
    kwargs: dict[str, Any] = {"markers_mm": np.asarray(model.markers_mm)[idx]}
    if model.marker_radii_mm is not None:
        kwargs["marker_radii_mm"] = np.asarray(model.marker_radii_mm)[idx]
    model = dataclasses.replace(model, **kwargs)
    # The world matches truth markers to model markers by nearest neighbour: keep only the chosen ones.
    t_markers = np.asarray(truth["markers_mm"], float)
    keep = np.argmin(np.linalg.norm(model.markers_mm[:, None, :] - t_markers[None], axis=2), axis=1)
    truth = {**truth, "markers_mm": t_markers[keep].tolist()}
    if truth.get("marker_radii_mm") is not None:
        radii = np.broadcast_to(np.asarray(truth["marker_radii_mm"], float), (len(t_markers),))
        truth["marker_radii_mm"] = radii[keep].tolist()
    return model, truth


def _perpendicular_jitter(
    centres: np.ndarray, origin: np.ndarray, sigma_mm_per_mm: float, rng: np.random.Generator
) -> np.ndarray:
    """Offsets perpendicular to each ray origin->centre with 1-sigma `sigma_mm_per_mm * range` per axis."""
    ray = centres - origin
    rng_mm = np.linalg.norm(ray, axis=1, keepdims=True)
    u = ray / np.maximum(rng_mm, 1e-9)
    noise = rng.normal(0.0, 1.0, size=centres.shape)
    noise -= np.sum(noise * u, axis=1, keepdims=True) * u
    return noise * sigma_mm_per_mm * rng_mm


def render_pair(
    calib: Any,
    scene: Any,
    *,
    rng: np.random.Generator,
    noise_px: float,
    render: Any = None,
) -> tuple[np.ndarray, np.ndarray]:
    """Render a SimScene; with `noise_px` > 0 each camera sees the centres jittered independently.

    The jitter is perpendicular to that camera's line of sight with sigma = noise_px * range / f, i.e. a
    `noise_px` 1-sigma shift of the blob centroid in that image (per image axis) and none in the other image.
    """
    from tracking.sim.camera import RenderConfig, render_stereo

    cfg = render if render is not None else RenderConfig()
    centres = np.asarray(scene.centres_mm, float)
    radii = np.asarray(scene.radii_mm, float)
    visible = scene.visible
    if noise_px <= 0:
        return render_stereo(calib, centres, radii, rng=rng, config=cfg, visible=visible)
    f_left = 0.5 * (calib.K_left[0, 0] + calib.K_left[1, 1])
    f_right = 0.5 * (calib.K_right[0, 0] + calib.K_right[1, 1])
    right_origin = -np.asarray(calib.R).T @ np.asarray(calib.T).reshape(3)
    c_left = centres + _perpendicular_jitter(centres, np.zeros(3), noise_px / f_left, rng)
    c_right = centres + _perpendicular_jitter(centres, right_origin, noise_px / f_right, rng)
    left, _ = render_stereo(calib, c_left, radii, rng=rng, config=cfg, visible=visible)
    _, right = render_stereo(calib, c_right, radii, rng=rng, config=cfg, visible=visible)
    return left, right


# ------------------------------------------------------------------------------------------------ one trial
@dataclass
class _Env:
    config: StudyConfig
    calib: Any
    model: Any
    truth: dict[str, Any]
    tool: Any
    context: Any
    pipeline_tps: Any
    pipeline_rigid: Any


def _setup(config: StudyConfig) -> _Env:
    from tracking import pipeline
    from tracking.calibration import simulated_calibration
    from tracking.stereo import StereoRig
    from tracking.tool import load_tool

    if config.phantom_truth:
        truth = json.loads(Path(config.phantom_truth).read_text())
        if not isinstance(truth, dict) or "markers_mm" not in truth or not truth.get("lesions"):
            raise ValueError(
                f"{config.phantom_truth}: expected a phantom truth.json with markers_mm and lesions"
            )
        if config.model:
            from mri.model import load_model

            model = load_model(config.model)
        else:
            model = model_from_truth(truth)
    else:
        model, truth = _phantom(config.seed, config.markers)
    model, truth = _subset_markers(model, truth, config.markers)
    calib = simulated_calibration(
        width=config.width, height=config.height, baseline_mm=config.baseline_mm, seed=config.seed
    )
    tool = load_tool()
    context = pipeline.PipelineContext(rig=StereoRig.from_calibration(calib), model=model, tool=tool)
    base = pipeline.PipelineConfig()
    return _Env(
        config=config,
        calib=calib,
        model=model,
        truth=truth,
        tool=tool,
        context=context,
        pipeline_tps=dataclasses.replace(base, registration="tps"),
        pipeline_rigid=dataclasses.replace(base, registration="rigid"),
    )


class TrialFailed(Exception):
    """The navigation lost the tool or the lesion during a trial (counted, not fatal)."""


def _lesion_estimate(result: Any, name: str) -> np.ndarray | None:
    """The named lesion's estimate (camera mm) in a FrameResult, None when the breast was not registered."""
    for les in result.lesions:
        if les.name == name or not name:
            est = np.asarray(les.estimate_mm, float)
            if np.all(np.isfinite(est)):
                return est
    return None


def _abs_mean_max(rows: np.ndarray) -> dict[str, dict[str, float]]:
    """Per column of (n, 3) vectors + the norm: mean and max of the absolute value."""
    rows = np.asarray(rows, float).reshape(-1, 3)
    out: dict[str, dict[str, float]] = {}
    if len(rows) == 0:
        nan = {"mean": math.nan, "max": math.nan}
        return {"x": dict(nan), "y": dict(nan), "z": dict(nan), "norm": dict(nan)}
    for k, axis in enumerate("xyz"):
        a = np.abs(rows[:, k])
        out[axis] = {"mean": float(a.mean()), "max": float(a.max())}
    n = np.linalg.norm(rows, axis=1)
    out["norm"] = {"mean": float(n.mean()), "max": float(n.max()), "median": float(np.median(n))}
    return out


def _unit(v: np.ndarray) -> np.ndarray:
    v = np.asarray(v, float)
    return v / np.linalg.norm(v)


def _tilt(d: np.ndarray, angle_deg: float, azimuth_rad: float) -> np.ndarray:
    """Unit vector `d` tilted by `angle_deg` towards the direction `azimuth_rad` around it."""
    helper = np.array([1.0, 0.0, 0.0]) if abs(d[0]) < 0.9 else np.array([0.0, 1.0, 0.0])
    u = _unit(np.cross(d, helper))
    v = np.cross(d, u)
    a = math.radians(angle_deg)
    return _unit(math.cos(a) * d + math.sin(a) * (math.cos(azimuth_rad) * u + math.sin(azimuth_rad) * v))


def _h(R: np.ndarray, t: np.ndarray) -> np.ndarray:  # noqa: N803
    T = np.eye(4)
    T[:3, :3], T[:3, 3] = R, t
    return T


class StudyRoom:
    """One trial's simulated room: phantom deformed in front of the camera, needle guide beside it.

    Frames as in DESIGN.md. The camera looks at the marker centroid from `camera_distance_mm`, tilted
    `camera_tilt_deg` from the breast's anterior axis; the needle comes in from the side (tilted
    `needle_tilt_deg` from anterior, on the far side from the camera's tilt +- 30 deg) so the guide's markers
    are seen beside the breast, not in front of it, as in the paper's set-up. Breast markers whose skin normal
    faces away from the camera (> 95 deg, i.e. behind the breast) are hidden. Deformation (tracking.sim.tissue, not a TPS): random
    room loads (gravity sag, an indentation, small rigid motion) applied to the MRI positions, then the
    needle's push at the entry point along the needle, growing with the tip's depth up to `max_push_mm`.
    The motors reach commanded angles exactly; the hand moves only along the needle (no tremor).
    """

    def __init__(self, env: _Env, seed: int) -> None:
        from tracking.sim import tissue
        from tracking.tool import T_tool_needle0

        cfg = env.config
        rng = np.random.default_rng(seed)
        self.tissue = tissue
        self.tool = env.tool
        self.body = (
            tissue.BreastBody.from_phantom(env.truth["body"]) if "body" in env.truth else tissue.DEFAULT_BODY
        )
        anterior = self.body.anterior
        markers = np.asarray(env.truth["markers_mm"], float)
        # Model marker i <-> nearest true marker (the segmentation numbers them its own way).
        order = np.argmin(np.linalg.norm(env.model.markers_mm[:, None] - markers[None], axis=2), axis=1)
        self.markers_mri = markers[order]
        radii = np.broadcast_to(np.asarray(env.truth.get("marker_radii_mm", 4.0), float), (len(markers),))
        self.radii = radii[order]
        self.lesion_mri = np.asarray(env.truth["lesions"][0]["centroid_mm"], float)
        # Needle: entry on the skin where the line from the lesion along `outward` leaves the ellipsoid.
        view0 = self._best_view(self.markers_mri.mean(axis=0), rng, cfg)
        side = view0 - (view0 @ anterior) * anterior  # the camera's tilt direction
        if np.linalg.norm(side) < 1e-6:
            side = np.cross(anterior, [1.0, 0.0, 0.0] if abs(anterior[0]) < 0.9 else [0.0, 0.0, 1.0])
        side = _unit(side)
        jitter = rng.uniform(-0.5, 0.5)
        away = math.cos(jitter) * -side + math.sin(jitter) * np.cross(anterior, side)
        a = math.radians(cfg.needle_tilt_deg)
        outward = _unit(math.cos(a) * anterior + math.sin(a) * away)
        rel = (self.lesion_mri - self.body.centre_mm) / self.body.semi_axes_mm
        dd = outward / self.body.semi_axes_mm
        a2, b2, c2 = dd @ dd, 2 * rel @ dd, rel @ rel - 1.0
        s_exit = (-b2 + math.sqrt(max(b2 * b2 - 4 * a2 * c2, 0.0))) / (2 * a2)
        self.entry_mri = self.lesion_mri + s_exit * outward
        self.lesion_depth_mm = float(s_exit)
        # Camera: looks at a point between the markers and the guide, the needle horizontal in the image.
        pivot_to_tip = float(np.linalg.norm(self.tool.tip_mm - self.tool.pivot_mm))
        guide_mri = self.entry_mri + (cfg.standoff_mm + pivot_to_tip + 40.0) * outward
        target = 0.65 * self.markers_mri.mean(axis=0) + 0.35 * guide_mri
        view = view0
        centre = target + cfg.camera_distance_mm * view
        z = _unit(target - centre)
        x = _unit(outward - (outward @ z) * z)
        y = np.cross(z, x)
        R_mri_camera = np.stack([x, y, z], axis=1)  # noqa: N806
        # The rig's midpoint faces the target: the left camera sits half the baseline to the left of it.
        right_in_left = -np.asarray(env.calib.R).T @ np.asarray(env.calib.T, float).reshape(3)
        left_centre = centre - 0.5 * (R_mri_camera @ right_in_left)
        self.T_camera_mri = np.linalg.inv(_h(R_mri_camera, left_centre))
        self.camera_mri = left_centre
        # Static room deformation (positioning, gravity), then the needle's push during insertion.
        self.base_loads = tissue.random_loads(
            rng, scale=cfg.deformation_scale, body=self.body, target_mm=self.lesion_mri
        )
        self.max_push_mm = 6.0 * cfg.deformation_scale
        # The guide at rest: needle pointing at the entry with a misalignment, tool markers facing the camera.
        entry_cam = self._cam(self.entry_mri)
        d_cam = self.T_camera_mri[:3, :3] @ (-outward)
        d0 = _tilt(d_cam, cfg.initial_misalignment_deg, rng.uniform(0.0, 2.0 * math.pi))
        to_cam = _unit(-entry_cam)
        yc = _unit(np.cross(d0, np.cross(-to_cam, d0)))  # tool -y (the marker plate side) towards the camera
        roll = math.radians(cfg.guide_roll_deg)  # turn the plate about the needle
        yc = math.cos(roll) * yc + math.sin(roll) * np.cross(d0, yc)
        xc = np.cross(yc, d0)
        pivot = entry_cam - (cfg.standoff_mm + pivot_to_tip) * d0
        self.T_camera_device = _h(np.stack([xc, yc, d0], axis=1), pivot)
        self.T_needle0_tool = np.linalg.inv(T_tool_needle0(self.tool))
        self.az = 0.0
        self.el = 0.0
        self.entry_cam0 = entry_cam
        self.needle_dir0 = d_cam

    def _best_view(self, target: np.ndarray, rng: np.random.Generator, cfg: StudyConfig) -> np.ndarray:
        """The view direction (target -> camera) from which the skin markers are best separated in the image.

        Like an operator placing the camera so that every marker is seen apart: candidate directions tilted up
        to `camera_tilt_deg` from anterior; score = how many of the markers facing the camera have their disc at
        least ~4 px clear of every other marker's, then the smallest gap; ties broken at random.
        """
        anterior = self.body.anterior
        cands = [anterior]
        for tilt in np.linspace(cfg.camera_tilt_deg / 6, cfg.camera_tilt_deg, 6):
            for az in np.arange(0.0, 2 * math.pi, math.pi / 12):
                cands.append(_tilt(anterior, float(tilt), float(az)))
        normals = np.array([self.body.outward_normal(p) for p in self.markers_mri])
        margin = 4.0 / 900.0  # ~4 px between disc edges at the simulated camera's focal length
        scores = []
        for v in cands:
            cam = target + cfg.camera_distance_mm * v
            rays = self.markers_mri - cam
            dist = np.linalg.norm(rays, axis=1)
            u = rays / dist[:, None]
            seen = np.einsum("ij,ij->i", normals, -u) > math.cos(math.radians(95.0))
            ang = np.arccos(np.clip(u @ u.T, -1.0, 1.0))
            half = np.arcsin(np.clip(self.radii / dist, 0.0, 1.0))
            gap = ang - half[:, None] - half[None, :]
            gap[~seen, :] = np.inf
            gap[:, ~seen] = np.inf
            np.fill_diagonal(gap, np.inf)
            nearest = gap.min(axis=1)
            clear = seen & (nearest > margin)
            # Most markers clear of each other first; then the widest remaining gap (radians, << 1).
            scores.append(int(clear.sum()) + float(np.clip(nearest[seen].min(), -0.5, 0.5)))
        scores_a = np.array(scores)
        best = np.flatnonzero(scores_a >= scores_a.max() - 1e-3)
        return cands[int(rng.choice(best))]

    def _cam(self, p_mri: np.ndarray) -> np.ndarray:
        p = np.asarray(p_mri, float)
        return p @ self.T_camera_mri[:3, :3].T + self.T_camera_mri[:3, 3]

    def T_camera_tool(self) -> np.ndarray:  # noqa: N802
        from device.steering import rotation

        return self.T_camera_device @ _h(rotation(self.az, self.el), np.zeros(3)) @ self.T_needle0_tool

    def advance(self, mm: float) -> None:
        """The operator pushes the guide `mm` along the needle's current direction."""
        T = self.T_camera_tool()
        axis = T[:3, :3] @ self.tool.axis
        self.T_camera_device = self.T_camera_device.copy()
        self.T_camera_device[:3, 3] += mm * _unit(axis)

    def state(self) -> dict[str, Any]:
        """True positions now (camera frame): markers, lesion, tip, axis, tool markers, visibility, depth."""
        T = self.T_camera_tool()
        tip = T[:3, :3] @ self.tool.tip_mm + T[:3, 3]
        axis = _unit(T[:3, :3] @ self.tool.axis)
        pts = np.vstack([self.markers_mri, self.lesion_mri[None], self.entry_mri[None]])
        room = self.tissue.deform(pts, self.base_loads)
        entry_cam = self._cam(room[-1])
        depth = float((tip - entry_cam) @ axis)
        frac = min(max(depth / max(self.lesion_depth_mm, 1.0), 0.0), 1.0)
        if frac > 0 and self.max_push_mm > 0:
            axis_mri = self.T_camera_mri[:3, :3].T @ axis
            push = self.tissue.TissueLoads(
                contact_mm=room[-1], push_mm=axis_mri * self.max_push_mm * frac, body=self.body
            )
            room = self.tissue.deform(room, push)
        cam = self._cam(room)
        n = len(self.markers_mri)
        markers, lesion = cam[:n], cam[n]
        # Markers on the far side of the breast are not seen.
        normals = np.array([self.body.outward_normal(p) for p in self.markers_mri])
        to_cam = self.camera_mri - self.markers_mri
        cosang = np.einsum("ij,ij->i", normals, to_cam) / np.linalg.norm(to_cam, axis=1)
        visible = cosang > math.cos(math.radians(95.0))
        return {
            "markers_mm": markers,
            "visible": visible,
            "lesion_mm": lesion,
            "lesion_undeformed_mm": self._cam(self.lesion_mri),
            "tip_mm": tip,
            "axis": axis,
            "T_camera_tool": T,
            "tool_markers_mm": T[:3, :3] @ self.tool.markers_mm.T + T[:3, 3:4],
            "depth_mm": depth,
        }

    def scene(self) -> tuple[Any, dict[str, Any]]:
        from tracking.sim.camera import SimScene

        st = self.state()
        centres = np.vstack([st["markers_mm"], st["tool_markers_mm"].T])
        radii = np.concatenate([self.radii, np.full(4, self.tool.marker_radius_mm)])
        visible = np.concatenate([st["visible"], np.ones(4, bool)])
        return SimScene(centres_mm=centres, radii_mm=radii, visible=visible), st


def run_trial(env: _Env, k: int) -> dict[str, Any]:
    """One simulated biopsy (see the module docstring); returns every per-trial figure (JSON-able)."""
    from device.steering import aim_angles, project_into_cone
    from tracking.pipeline import process_frame
    from tracking.tool import T_tool_needle0

    config = env.config
    seed = config.seed * 1000 + k
    rng = np.random.default_rng(seed + 7)
    room = StudyRoom(env, seed)
    lesion_name = env.model.lesions[0].name if env.model.lesions else ""
    az_lo, az_hi, el_lo, el_hi = -90.0, 90.0, -40.0, 45.0
    index = 0
    frames: list[dict[str, Any]] = []

    state: Any = None  # the pipeline's frame-to-frame state (labelling tracks markers), as in the live app

    def frame(cfg: Any, images: Any = None, *, keep: bool = True) -> tuple[Any, Any]:
        nonlocal index, state
        if images is None:
            scene, _ = room.scene()
            images = render_pair(env.calib, scene, rng=rng, noise_px=config.noise_px)
        result, new_state = process_frame(
            images[0],
            images[1],
            context=env.context,
            config=cfg,
            state=state,
            index=index,
            t_capture=0.1 * index,
        )
        if keep:
            state = new_state
        index += 1
        return result, images

    lost = {"positioning": 0, "insertion": 0, "final": 0}

    # 1. positioning: aim whenever the frame has both the tool and the lesion.
    aimed = False
    for _ in range(config.positioning_steps):
        result, _ = frame(env.pipeline_tps)
        est = _lesion_estimate(result, lesion_name)
        if result.tool is None or est is None:
            lost["positioning"] += 1
            continue
        az, el, dist = aim_angles(result.tool.T_camera_tool, env.tool, est, room.az, room.el)
        room.az, room.el = min(max(az, az_lo), az_hi), min(max(el, el_lo), el_hi)
        aimed = True
        frames.append({"phase": "positioning", "az_deg": room.az, "el_deg": room.el, "dist_mm": dist})
    if not aimed:
        raise TrialFailed(
            f"no frame of {config.positioning_steps} positioning frames tracked tool and lesion"
        )
    centre = (room.az, room.el)

    # 2. insertion: push by equal shares of the remaining estimated along-needle distance, re-aim in the cone.
    # A frame without tool or lesion: the operator keeps to the last plan (no re-aim).
    remaining: float | None = None
    for step in range(config.insertion_steps):
        result, _ = frame(env.pipeline_tps)
        est = _lesion_estimate(result, lesion_name)
        if result.tool is not None and est is not None:
            tip = np.asarray(result.tool.tip_mm, float)
            axis = np.asarray(result.tool.axis, float)
            remaining = float((est - tip) @ axis)
            az, el, _ = aim_angles(result.tool.T_camera_tool, env.tool, est, room.az, room.el)
            az, el, _ = project_into_cone(az, el, centre, config.cone_deg)
            room.az, room.el = min(max(az, az_lo), az_hi), min(max(el, el_lo), el_hi)
        else:
            lost["insertion"] += 1
        if remaining is None:
            continue
        push = remaining / (config.insertion_steps - step)
        room.advance(push)
        remaining -= push
        frames.append({"phase": "insertion", "az_deg": room.az, "el_deg": room.el, "push_mm": push})
    if remaining is None:
        raise TrialFailed("no insertion frame tracked tool and lesion")

    # 3. the final frame (up to 3 tries): Table I with TPS and rigid on the same images, Table II from the truth.
    for _ in range(3):
        res_rigid, images = frame(env.pipeline_rigid, keep=False)  # same images and labelling state for both
        res_tps, _ = frame(env.pipeline_tps, images)
        est_tps = _lesion_estimate(res_tps, lesion_name)
        est_rigid = _lesion_estimate(res_rigid, lesion_name)
        if est_tps is not None and est_rigid is not None:
            break
        lost["final"] += 1
    else:
        raise TrialFailed("no lesion estimate in the final frames")
    truth = room.state()
    lesion = truth["lesion_mm"]
    undeformed = truth["lesion_undeformed_mm"]
    T_needle = truth["T_camera_tool"] @ T_tool_needle0(env.tool)  # true needle frame (z along the needle)
    d_camera = lesion - truth["tip_mm"]
    d_needle = T_needle[:3, :3].T @ d_camera
    return {
        "trial": k,
        "seed": seed,
        "ok": True,
        "lesion_true_mm": lesion,
        "lesion_mri_undeformed_camera_mm": undeformed,
        "displacement_mm": lesion - undeformed,
        "displacement_norm_mm": float(np.linalg.norm(lesion - undeformed)),
        "lesion_depth_mm": room.lesion_depth_mm,
        "markers_visible": int(np.sum(truth["visible"])),
        "tps": {
            "estimate_mm": est_tps,
            "error_mm": est_tps - lesion,
            "error_norm_mm": float(np.linalg.norm(est_tps - lesion)),
            "mode": res_tps.registration.mode if res_tps.registration else None,
            "fre_mm": res_tps.registration.fre_mm if res_tps.registration else None,
            "n_markers": res_tps.registration.n_markers if res_tps.registration else None,
        },
        "rigid": {
            "estimate_mm": est_rigid,
            "error_mm": est_rigid - lesion,
            "error_norm_mm": float(np.linalg.norm(est_rigid - lesion)),
            "fre_mm": res_rigid.registration.fre_mm if res_rigid.registration else None,
        },
        "tip_true_mm": truth["tip_mm"],
        "tip_estimate_mm": None if res_tps.tool is None else np.asarray(res_tps.tool.tip_mm, float),
        "frames_lost": lost,
        "tip_depth_mm": truth["depth_mm"],
        "d_needle_mm": d_needle,
        "d_camera_mm": d_camera,
        "d_norm_mm": float(np.linalg.norm(d_camera)),
        "final_az_deg": room.az,
        "final_el_deg": room.el,
        "frames": frames,
    }


# ------------------------------------------------------------------------------------------------ the study
def statistics(trials: list[dict[str, Any]]) -> dict[str, Any]:
    """Tables I and II and the tests from the successful trials."""
    from scipy import stats

    ok = [tr for tr in trials if tr.get("ok")]
    tps = np.array([tr["tps"]["error_mm"] for tr in ok], float).reshape(-1, 3)
    rigid = np.array([tr["rigid"]["error_mm"] for tr in ok], float).reshape(-1, 3)
    disp = np.array([tr["displacement_mm"] for tr in ok], float).reshape(-1, 3)
    d_needle = np.array([tr["d_needle_mm"] for tr in ok], float).reshape(-1, 3)
    d_camera = np.array([tr["d_camera_mm"] for tr in ok], float).reshape(-1, 3)
    tps_n, rigid_n = np.linalg.norm(tps, axis=1), np.linalg.norm(rigid, axis=1)
    disp_n = np.linalg.norm(disp, axis=1)
    out: dict[str, Any] = {
        "n_trials": len(trials),
        "n_ok": len(ok),
        "failures": [
            {"trial": tr["trial"], "reason": tr.get("reason", "")} for tr in trials if not tr.get("ok")
        ],
        "table1": {
            "tps": _abs_mean_max(tps),
            "rigid": _abs_mean_max(rigid),
            "displacement": _abs_mean_max(disp),
        },
        "table2": {"needle": _abs_mean_max(d_needle), "camera": _abs_mean_max(d_camera)},
    }
    wil: dict[str, Any] = {"n": len(ok), "statistic": None, "p": None, "note": ""}
    if len(ok) >= 2 and np.any(tps_n != rigid_n):
        res = stats.wilcoxon(tps_n, rigid_n)
        wil.update(statistic=float(res.statistic), p=float(res.pvalue))
        wil["median_tps_mm"] = float(np.median(tps_n))
        wil["median_rigid_mm"] = float(np.median(rigid_n))
        wil["tps_better_in"] = int(np.sum(tps_n < rigid_n))
    else:
        wil["note"] = "needs >= 2 trials with differing errors"
    out["wilcoxon_tps_vs_rigid"] = wil
    sp: dict[str, Any] = {"n": len(ok), "rho": None, "p": None}
    if len(ok) >= 3 and np.ptp(tps_n) > 0 and np.ptp(disp_n) > 0:
        res = stats.spearmanr(tps_n, disp_n)
        sp.update(rho=float(res.statistic), p=float(res.pvalue))
    out["spearman_tps_error_vs_displacement"] = sp
    return out


def run_study(config: StudyConfig, *, progress: ProgressFn | None = None) -> dict[str, Any]:
    """All trials and their statistics (JSON-able after `recording.jsonable`)."""
    t0 = time.perf_counter()
    env = _setup(config)
    trials: list[dict[str, Any]] = []
    for k in range(config.trials):
        try:
            trials.append(run_trial(env, k))
        except TrialFailed as exc:
            trials.append({"trial": k, "seed": config.seed * 1000 + k, "ok": False, "reason": str(exc)})
        if progress is not None:
            progress((k + 1) / config.trials)
    return {
        "config": dataclasses.asdict(config),
        "setup": {
            "n_markers": int(len(env.model.markers_mm)),
            "lesion": env.model.lesions[0].name if env.model.lesions else None,
            "focal_px": float(env.calib.K_left[0, 0]),
            "image_size": list(env.calib.image_size),
            "baseline_mm": float(np.linalg.norm(env.calib.T)),
            "tool": env.tool.name,
            "model_source": str(env.model.provenance.get("source", "mri.segment of the phantom scan")),
            "ground_truth": "simulator (app.study.study.StudyRoom) true lesion and tip: stand-in for the EM sensors",
        },
        "statistics": statistics(trials),
        "trials": trials,
        "runtime_s": time.perf_counter() - t0,
    }


# ------------------------------------------------------------------------------------------------ recorded sessions
def session_trial(path: str | Path, k: int, *, warmup_frames: int = 30) -> dict[str, Any]:
    """One recorded session as one trial, its `/truth` stream (simulator or external tracker) as ground truth.

    The last `warmup_frames` recorded stereo pairs are reprocessed with TPS (building the labelling state);
    the last pair is processed with TPS and with rigid registration (Table I against the last `/truth`
    lesion_mm). Table II: last `/truth` lesion_mm - tip_mm, in the needle frame whose z is the truth's `axis`
    (else the tracked one) and whose x is the tracked needle frame's x made orthogonal to it. Displacement:
    the true lesion's motion over the session (first to last `/truth`). The session's metadata must carry the
    calibration, model and tool (`app.recording.session_metadata`).
    """
    from collections import deque

    from app.recording import RecordingSource, read_session, read_session_info, session_context
    from tracking import pipeline
    from tracking.stereo import StereoRig
    from tracking.tool import T_tool_needle0

    path = Path(path)
    info = read_session_info(path)
    calib, model, tool = session_context(info.metadata, source=str(path))
    context = pipeline.PipelineContext(rig=StereoRig.from_calibration(calib), model=model, tool=tool)
    truths = [(t, p) for _, t, p in read_session(path, topics={"/truth"}) if p.get("lesion_mm") is not None]
    if not truths:
        raise ValueError(f"{path}: no /truth messages with lesion_mm: nothing to compare against")
    src = RecordingSource(path)
    last: deque[Any] = deque(maxlen=warmup_frames + 1)
    while (frame := src.read()) is not None:
        last.append(frame)
    if not last:
        raise ValueError(f"{path}: no raw frames (/frames/left + /frames/right) to process")
    base = pipeline.PipelineConfig()
    tps_cfg = dataclasses.replace(base, registration="tps")
    rigid_cfg = dataclasses.replace(base, registration="rigid")
    state = None
    frames = list(last)
    for f in frames[:-1]:
        _, state = pipeline.process_frame(
            f.left,
            f.right,
            context=context,
            config=tps_cfg,
            state=state,
            index=f.index,
            t_capture=f.t_capture,
        )
    final = frames[-1]
    res_tps, _ = pipeline.process_frame(
        final.left,
        final.right,
        context=context,
        config=tps_cfg,
        state=state,
        index=final.index,
        t_capture=final.t_capture,
    )
    res_rigid, _ = pipeline.process_frame(
        final.left,
        final.right,
        context=context,
        config=rigid_cfg,
        state=state,
        index=final.index,
        t_capture=final.t_capture,
    )
    name = model.lesions[0].name if model.lesions else ""
    est_tps, est_rigid = _lesion_estimate(res_tps, name), _lesion_estimate(res_rigid, name)
    if est_tps is None or est_rigid is None:
        return {
            "trial": k,
            "session": str(path),
            "ok": False,
            "reason": "no lesion estimate in the last frame",
        }
    # The truth nearest the final frame (same time when recorded together).
    t_truth, truth = min(truths, key=lambda tp: abs(tp[0] - final.t_capture))
    lesion = np.asarray(truth["lesion_mm"], float)
    first = np.asarray(truths[0][1]["lesion_mm"], float)
    out: dict[str, Any] = {
        "trial": k,
        "session": str(path),
        "ok": True,
        "t_final": final.t_capture,
        "truth_dt_s": float(t_truth - final.t_capture),
        "lesion_true_mm": lesion,
        "displacement_mm": lesion - first,
        "displacement_norm_mm": float(np.linalg.norm(lesion - first)),
        "tps": {
            "estimate_mm": est_tps,
            "error_mm": est_tps - lesion,
            "error_norm_mm": float(np.linalg.norm(est_tps - lesion)),
            "mode": res_tps.registration.mode if res_tps.registration else None,
        },
        "rigid": {
            "estimate_mm": est_rigid,
            "error_mm": est_rigid - lesion,
            "error_norm_mm": float(np.linalg.norm(est_rigid - lesion)),
        },
    }
    tip = truth.get("tip_mm")
    if tip is None or None in tip or res_tps.tool is None:
        return {**out, "ok": False, "reason": "no true tip in /truth or no tracked tool in the last frame"}
    T_needle = np.asarray(res_tps.tool.T_camera_tool, float) @ T_tool_needle0(tool)
    z = _unit(truth["axis"]) if truth.get("axis") is not None else _unit(T_needle[:3, 2])
    x = _unit(T_needle[:3, 0] - (T_needle[:3, 0] @ z) * z)
    R = np.stack([x, np.cross(z, x), z], axis=1)  # noqa: N806
    d_camera = lesion - np.asarray(tip, float)
    out.update(d_camera_mm=d_camera, d_needle_mm=R.T @ d_camera, d_norm_mm=float(np.linalg.norm(d_camera)))
    return out


def run_sessions(paths: list[str | Path], *, progress: ProgressFn | None = None) -> dict[str, Any]:
    """The study's tables from recorded sessions (one trial each) instead of the simulator."""
    t0 = time.perf_counter()
    trials = []
    for k, p in enumerate(paths):
        trials.append(session_trial(p, k))
        if progress is not None:
            progress((k + 1) / len(paths))
    return {
        "config": {"sessions": [str(p) for p in paths]},
        "setup": {
            "n_markers": None,
            "ground_truth": "the sessions' /truth streams (external tracker or simulator)",
        },
        "statistics": statistics(trials),
        "trials": trials,
        "runtime_s": time.perf_counter() - t0,
    }


# ------------------------------------------------------------------------------------------------ outputs
def _mm(cell: dict[str, float]) -> str:
    if cell is None or not math.isfinite(cell.get("mean", math.nan)):
        return "n/a"
    return f"{cell['mean']:.2f} ({cell['max']:.2f})"


def report_markdown(results: dict[str, Any]) -> str:
    """The Markdown report: Tables I and II in the paper's layout, the tests, the set-up."""
    s = results["statistics"]
    c = results["config"]
    t1, t2 = s["table1"], s["table2"]
    if "sessions" in c:
        head = [
            "# breastnav study from recorded sessions",
            "",
            f"{s['n_ok']} of {s['n_trials']} sessions usable (one trial each: the last frame of each session). "
            f"Ground truth: {results['setup']['ground_truth']}. Displacement: the true lesion's motion over the "
            "session.",
        ]
    else:
        head = [
            "# breastnav simulated phantom study",
            "",
            f"{s['n_ok']} of {s['n_trials']} trials completed; seed {c['seed']}; "
            f"{results['setup']['n_markers']} markers; image {c['width']}x{c['height']} px "
            f"(f = {results['setup']['focal_px']:.0f} px); baseline {c['baseline_mm']:g} mm; "
            f"centroid noise {c['noise_px']:g} px; deformation scale {c['deformation_scale']:g}. "
            f"Ground truth: {results['setup']['ground_truth']}.",
        ]
    lines = [
        *head,
        "",
        "## Table I: lesion estimate error (camera frame) and target displacement",
        "",
        "Mean (max) of the absolute value, mm.",
        "",
        "| | | e_x [mm] | e_y [mm] | e_z [mm] | Norm [mm] |",
        "|---|---|---|---|---|---|",
    ]
    for label, key in (("Estimate", "tps"), ("", "rigid")):
        r = t1[key]
        lines.append(
            f"| {label} | {'TPS' if key == 'tps' else 'Rigid'} | {_mm(r['x'])} | {_mm(r['y'])} | {_mm(r['z'])} "
            f"| {_mm(r['norm'])} |"
        )
    d = t1["displacement"]
    lines.append(
        f"| Target displacement | | {_mm(d['x'])} | {_mm(d['y'])} | {_mm(d['z'])} | {_mm(d['norm'])} |"
    )
    w = s["wilcoxon_tps_vs_rigid"]
    sp = s["spearman_tps_error_vs_displacement"]
    lines += [""]
    if w.get("p") is not None:
        lines.append(
            f"Wilcoxon signed-rank test, TPS vs rigid error norm: n = {w['n']}, statistic = {w['statistic']:.1f}, "
            f"p = {w['p']:.3g} (median TPS {w['median_tps_mm']:.2f} mm, rigid {w['median_rigid_mm']:.2f} mm; "
            f"TPS better in {w['tps_better_in']} of {w['n']})."
        )
    else:
        lines.append(f"Wilcoxon signed-rank test: not computed ({w.get('note', '')}).")
    if sp.get("rho") is not None:
        lines.append(
            f"Spearman rank correlation, TPS error vs lesion displacement: r_s = {sp['rho']:.3f} "
            f"(p = {sp['p']:.3g}, n = {sp['n']})."
        )
    else:
        lines.append("Spearman rank correlation: not computed (too few trials or no spread).")
    n2, c2 = t2["needle"], t2["camera"]
    lines += [
        "",
        "## Table II: needle tip to lesion after insertion",
        "",
        "Mean (max) of the absolute value, mm. Needle frame: x, y normal to the needle, z along it.",
        "",
        "| | | d_x [mm] | d_y [mm] | d_z [mm] | Norm [mm] |",
        "|---|---|---|---|---|---|",
        f"| Error | needle frame | {_mm(n2['x'])} | {_mm(n2['y'])} | {_mm(n2['z'])} | {_mm(n2['norm'])} |",
        f"| | camera frame | {_mm(c2['x'])} | {_mm(c2['y'])} | {_mm(c2['z'])} | {_mm(c2['norm'])} |",
        "",
        "Paper (real phantom, 15 trials): Table I TPS 1.16 (2.15) mm, rigid 1.34 (2.11) mm, displacement "
        "4.30 (5.64) mm; Table II norm 2.21 (6.17) mm.",
        "",
        "## Figures",
        "",
        "![final target positions](targets_needle_frame.png)",
        "",
        "![error vs displacement](error_vs_displacement.png)",
        "",
    ]
    if s["failures"]:
        lines += ["## Failed trials", ""]
        lines += [f"- trial {f['trial']}: {f['reason']}" for f in s["failures"]]
        lines.append("")
    lines.append(f"Runtime {results['runtime_s']:.1f} s.")
    return "\n".join(lines) + "\n"


def write_figures(results: dict[str, Any], out: Path) -> list[Path]:
    """targets_needle_frame.png (targets in the plane normal to the needle, coloured by the along-needle
    error) and error_vs_displacement.png (TPS and rigid error norm vs lesion displacement)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    ok = [tr for tr in results["trials"] if tr.get("ok")]
    paths = []
    d = np.array([tr["d_needle_mm"] for tr in ok], float).reshape(-1, 3)
    fig, ax = plt.subplots(figsize=(5.5, 5))
    ax.axhline(0, color="0.8", lw=0.8)
    ax.axvline(0, color="0.8", lw=0.8)
    if len(d):
        sc = ax.scatter(d[:, 0], d[:, 1], c=d[:, 2], cmap="coolwarm", s=60, edgecolors="k", zorder=3)
        fig.colorbar(sc, ax=ax, label="along-needle error d_z [mm]")
        r = float(np.mean(np.hypot(d[:, 0], d[:, 1])))
        ax.add_patch(
            plt.Circle((0, 0), r, fill=False, ls="--", color="0.4", label=f"mean normal error {r:.2f} mm")
        )
        lim = max(2.0, float(np.max(np.abs(d[:, :2]))) * 1.2)
        ax.set_xlim(-lim, lim)
        ax.set_ylim(-lim, lim)
        ax.legend(loc="upper right", fontsize=8)
    ax.plot([0], [0], marker="+", color="k", ms=14, mew=2, zorder=4)
    ax.set_aspect("equal")
    ax.set_xlabel("d_x [mm] (needle frame)")
    ax.set_ylabel("d_y [mm] (needle frame)")
    ax.set_title("Targets relative to the needle tip (+)")
    fig.tight_layout()
    p = out / "targets_needle_frame.png"
    fig.savefig(p, dpi=110)
    plt.close(fig)
    paths.append(p)

    fig, ax = plt.subplots(figsize=(6, 4))
    disp = [tr["displacement_norm_mm"] for tr in ok]
    ax.scatter(disp, [tr["tps"]["error_norm_mm"] for tr in ok], label="TPS", marker="o")
    ax.scatter(
        disp,
        [tr["rigid"]["error_norm_mm"] for tr in ok],
        label="rigid",
        marker="s",
        facecolors="none",
        edgecolors="C1",
    )
    ax.set_xlabel("lesion displacement [mm]")
    ax.set_ylabel("lesion estimate error [mm]")
    ax.set_title("Lesion estimate error vs displacement")
    ax.legend()
    ax.grid(alpha=0.3)
    fig.tight_layout()
    p = out / "error_vs_displacement.png"
    fig.savefig(p, dpi=110)
    plt.close(fig)
    paths.append(p)
    return paths


def write_outputs(results: dict[str, Any], out: str | Path) -> dict[str, Path]:
    """DIR/results.json, DIR/report.md and the PNG figures."""
    from app.report import jsonable

    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    paths = {"results": out / "results.json", "report": out / "report.md"}
    paths["results"].write_text(json.dumps(jsonable(results), indent=1, allow_nan=False) + "\n")
    figs = write_figures(results, out)
    paths["report"].write_text(report_markdown(results))
    paths.update({p.stem: p for p in figs})
    return paths


# ------------------------------------------------------------------------------------------------ sweeps
SWEEPABLE: dict[str, type] = {
    "noise_px": float,
    "width": int,  # the height follows at 16:9
    "baseline_mm": float,
    "markers": int,
    "deformation_scale": float,
    "camera_distance_mm": float,
}


def parse_sweep(text: str) -> tuple[str, list[Any]]:
    """ "markers=5,6,8,10" -> ("markers", [5, 6, 8, 10]); names as in SWEEPABLE (dashes allowed)."""
    name, sep, values = text.partition("=")
    name = name.strip().replace("-", "_")
    if not sep or name not in SWEEPABLE:
        raise ValueError(
            f"--sweep: expected NAME=V1,V2,... with NAME one of {sorted(SWEEPABLE)}, got {text!r}"
        )
    kind = SWEEPABLE[name]
    try:
        vals = [kind(v) for v in values.split(",") if v.strip()]
    except ValueError:
        raise ValueError(f"--sweep: {name} values must be {kind.__name__}s, got {values!r}") from None
    if not vals:
        raise ValueError(f"--sweep: no values for {name} in {text!r}")
    return name, vals


def sweep_config(base: StudyConfig, name: str, value: Any) -> StudyConfig:
    """`base` with one knob changed (width also sets the height, 16:9); validated."""
    if name == "width":
        return dataclasses.replace(base, width=int(value), height=max(120, round(int(value) * 9 / 16)))
    return dataclasses.replace(base, **{name: value})


def run_sweep(
    base: StudyConfig, name: str, values: list[Any], out: str | Path, *, progress: ProgressFn | None = None
) -> dict[str, Any]:
    """One study per value of one knob: DIR/<name>=<value>/ (full outputs each) + DIR/sweep.json, DIR/sweep.md."""
    from app.report import jsonable

    out = Path(out)
    configs = [sweep_config(base, name, v) for v in values]  # validate every value before running any
    rows = []
    for i, (value, cfg) in enumerate(zip(values, configs, strict=True)):

        def sub(fraction: float, i: int = i) -> None:
            if progress is not None:
                progress((i + fraction) / len(values))

        results = run_study(cfg, progress=sub)
        write_outputs(results, out / f"{name}={value}")
        s = results["statistics"]
        rows.append(
            {
                name: value,
                "n_ok": s["n_ok"],
                "n_trials": s["n_trials"],
                "tps_mm": s["table1"]["tps"]["norm"],
                "rigid_mm": s["table1"]["rigid"]["norm"],
                "displacement_mm": s["table1"]["displacement"]["norm"],
                "wilcoxon_p": s["wilcoxon_tps_vs_rigid"]["p"],
                "tip_to_lesion_mm": s["table2"]["needle"]["norm"],
                "tip_normal_x_mm": s["table2"]["needle"]["x"],
                "tip_normal_y_mm": s["table2"]["needle"]["y"],
            }
        )
    sweep = {"name": name, "values": values, "base": dataclasses.asdict(base), "rows": rows}
    (out / "sweep.json").write_text(json.dumps(jsonable(sweep), indent=1, allow_nan=False) + "\n")
    (out / "sweep.md").write_text(sweep_markdown(sweep))
    return sweep


def sweep_markdown(sweep: dict[str, Any]) -> str:
    """One row per value: lesion error TPS / rigid, Wilcoxon p, displacement, tip-to-lesion (mean (max), mm)."""
    name = sweep["name"]
    b = sweep["base"]
    lines = [
        f"# breastnav simulated study: sweep of {name}",
        "",
        f"{b['trials']} trials per value, seed {b['seed']}; other settings: noise {b['noise_px']:g} px, image "
        f"{b['width']}x{b['height']} px, baseline {b['baseline_mm']:g} mm, deformation scale "
        f"{b['deformation_scale']:g}. Mean (max), mm; full tables in each `{name}=<value>/report.md`.",
        "",
        f"| {name} | trials ok | lesion error TPS | lesion error rigid | Wilcoxon p | displacement "
        "| tip-to-lesion | tip d_x | tip d_y |",
        "|---|---|---|---|---|---|---|---|---|",
    ]
    for r in sweep["rows"]:
        p = r["wilcoxon_p"]
        lines.append(
            f"| {r[name]} | {r['n_ok']}/{r['n_trials']} | {_mm(r['tps_mm'])} | {_mm(r['rigid_mm'])} "
            f"| {'n/a' if p is None else f'{p:.3g}'} | {_mm(r['displacement_mm'])} | {_mm(r['tip_to_lesion_mm'])} "
            f"| {_mm(r['tip_normal_x_mm'])} | {_mm(r['tip_normal_y_mm'])} |"
        )
    return "\n".join(lines) + "\n"
