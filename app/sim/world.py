"""The simulated operating room: the one world outside the computer, for the demo, the study, the bench and
the tests.

It stands in for what a real session has in the room: the phantom breast (with its skin markers and lesion)
lying in front of the stereo camera, deforming under gravity, breathing and the needle's push; the hand-held
needle guide whose needle angles come from the device simulator's motors; a few stray reflections; markers
hidden now and then by the operator's hand. Its ground truth (true lesion and tip positions) plays the role of
the EM sensors in the paper's phantom study.

Everything the navigation system computes comes from the rendered camera images, never from this truth.

Pluggable models (each one of several; no default of ours may be tuned to one of them): the tissue
(`tracking.sim.tissue.TissueModel`, by name in `TISSUE_MODELS`), the marker appearance and image nuisances
(`tracking.sim.camera.RenderConfig`, by name in `MARKER_APPEARANCES`: `WorldConfig.appearance`), the camera
(any `StereoCalibration`), the operator (the demo's scripted operator in `app.sim.operator`, the study's stepped
protocol in `app.study.trial`), the device (the firmware
simulator behind a pty, or angles set directly when stepped).

Two ways to drive it: by the clock (the demo: a `SimulatedSource` renders `scene(t)` in real time, the
device simulator's motors give the needle angles, the scripted operator sets the insertion speed) or stepped
(the study, the bench, the tests: `set_angles`, `advance`, then `render(t)` / `frame(t)`).

Frames: `mri` (scanner RAS mm), `camera` (left camera, OpenCV), `device` (the guide's hand-held base; the
needle rotates in it by the reported azimuth/elevation about the gear centre), `tool` (the tool's markers).
"""

from __future__ import annotations

import dataclasses
import math
import os
import threading
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from app.sim.patient import Patient
from app.sim.truth import WorldTruth
from device.steering import rotation
from tracking.calibration import StereoCalibration
from tracking.geometry import apply_transform, homogeneous, tilt, unit
from tracking.sim import tissue
from tracking.sim.camera import MARKER_APPEARANCES, RenderConfig, SimScene, appearance_config, render_stereo
from tracking.tool import T_tool_needle0, ToolDefinition


@dataclass(frozen=True)
class TissueSite:
    """What a tissue model needs to know of the procedure it is built for (MRI frame, mm)."""

    target_mm: np.ndarray  # the lesion the needle aims at
    entry_mm: np.ndarray  # the planned skin entry point
    approach: np.ndarray  # unit needle direction, skin -> lesion
    lesions_mm: np.ndarray  # (K, 3) every lesion (stiff inclusions for a heterogeneous model)
    # the guide's pivot at rest (the room's MRI-frame coordinates): the needle comes from there towards the target
    # as the room loads moved it, so it enters the skin where that line crosses it (None: at entry_mm)
    needle_from_mm: np.ndarray | None = None


def analytic_tissue(
    body: tissue.BreastBody, rng: np.random.Generator, *, scale: float, site: TissueSite, config: WorldConfig
) -> tissue.TissueModel:
    """The analytic model (elastic half-space push, gravity sag, rigid motion) with random room loads: lesion
    displacements of a few mm, the paper's regime."""
    return tissue.AnalyticTissue(tissue.random_loads(rng, scale=scale, body=body, target_mm=site.target_mm))


HYPERELASTIC_PUSH_MM = 12.0  # the needle's largest push on the skin at full depth, scale 1


def hyperelastic_tissue(
    body: tissue.BreastBody, rng: np.random.Generator, *, scale: float, site: TissueSite, config: WorldConfig
) -> tissue.TissueModel:
    """The large-deformation model (`tracking.sim.hyperelastic`: neo-Hookean tissue, glands, skin, stiff
    lesions; gravity change, plate compression, the needle's push): lesion displacements up to ~15 mm.

    Its load cases take seconds to a minute to solve, so they are cached on disk (`cache_dir()`), keyed by
    everything they depend on: the next world of the same seed and patient starts at once.
    """
    import hashlib

    from tracking.sim.hyperelastic import HyperelasticTissue, random_room

    room = random_room(rng, body, scale=scale)
    push = site.approach * HYPERELASTIC_PUSH_MM * scale
    needle_from = None if site.needle_from_mm is None else np.round(site.needle_from_mm, 6).tolist()
    key = hashlib.sha256(
        repr(
            (
                # v2: the push where the needle from the guide enters the skin (v1: at the planned entry)
                "hyperelastic-v2",
                body.centre_mm.round(6).tolist(),
                body.semi_axes_mm.round(6).tolist(),
                body.anterior.round(6).tolist(),
                repr(room),
                np.round(site.entry_mm, 6).tolist(),
                np.round(push, 6).tolist(),
                np.round(site.lesions_mm, 6).tolist(),
                config.tissue_cell_mm,
                needle_from,
                np.round(site.target_mm, 6).tolist(),
            )
        ).encode()
    ).hexdigest()[:20]
    path = cache_dir() / f"tissue-{key}.npz"
    if path.is_file():
        try:
            return HyperelasticTissue.load(path)
        except (OSError, ValueError, KeyError):  # a damaged cache file: solve again
            path.unlink(missing_ok=True)
    model = HyperelasticTissue.simulate(
        body,
        room,
        entry_mm=site.entry_mm,
        push_mm=push,
        lesions_mm=site.lesions_mm,
        cell_mm=config.tissue_cell_mm,
        needle_from_mm=site.needle_from_mm,
        target_mm=site.target_mm,
    )
    path.parent.mkdir(parents=True, exist_ok=True)
    model.save(path)
    return model


def cache_dir() -> Path:
    """Where precomputed simulator data lives: $BREASTNAV_CACHE, else ~/.cache/breastnav."""
    env = os.environ.get("BREASTNAV_CACHE")
    return Path(env) if env else Path.home() / ".cache" / "breastnav"


TISSUE_MODELS: dict[str, Callable[..., tissue.TissueModel]] = {
    "analytic": analytic_tissue,
    "hyperelastic": hyperelastic_tissue,
}
"""Tissue models by name: factory(body, rng, *, scale, site, config) -> TissueModel."""


@dataclass(frozen=True)
class WorldConfig:
    """How the simulated procedure looks. Lengths mm, angles degrees, times s, rates Hz.

    Attributes:
        seed: scenario seed (placement, loads, occlusions, tremor phases).
        camera_distance_mm, camera_tilt_deg: the camera's distance from the scene and its tilt from the
            breast's outward axis (on the side away from the needle).
        approach_tilt_deg: the needle's tilt from the outward axis through the lesion.
        initial_misalignment_deg: how far off the needle points before the guide steers it.
        standoff_mm: tip distance outside the skin when the hand has arrived.
        approach_s, approach_from_mm: the hand comes in over approach_s from approach_from_mm back.
        tremor_mm, tremor_hz, drift_mm: the hand's tremor (three sines per axis) and slow drift.
        breathing_mm, breathing_hz: a small rigid motion of the whole breast.
        deformation_scale: scales the tissue loads (0 = a rigid breast).
        tissue: the tissue model's name in `TISSUE_MODELS` (a TissueModel passed to SimWorld overrides it):
            "analytic" (small deformations, the paper's regime) or "hyperelastic" (large ones).
        tissue_cell_mm: the hyperelastic simulator's grid (finer: slower to precompute, once per set-up).
        n_distractors: stray reflections (drape clips, a bed rail) beside the breast.
        occlusions_per_s, occlusion_s: random episodes of a marker hidden (the operator's other hand).
        hand_occlusion_mm: the guide and hand hide markers within this distance of the line of sight.
        self_occlusion_deg: markers whose skin normal turns more than this from the camera are hidden by the
            breast itself.
        camera_placement: "random" (the camera on a random side of the breast) or "separated" (of 24 sides,
            and tilts up to camera_tilt_deg, the view where most skin markers are seen apart, as a technician
            would place it).
        centroid_jitter_px: extra blob-centroid noise, 1 sigma per image axis, independent per camera (each
            camera sees the sphere centres jittered perpendicular to its line of sight), on top of the
            renderer's sensor noise.
        appearance: the marker appearance and image nuisances of the camera's images, a name in
            `tracking.sim.camera.MARKER_APPEARANCES` ("default", "saturated", "soft", "defocus", "blur", ...; a
            RenderConfig passed to SimWorld overrides it).
    """

    seed: int = 0
    camera_distance_mm: float = 480.0
    camera_tilt_deg: float = 10.0
    approach_tilt_deg: float = 45.0
    initial_misalignment_deg: float = 9.0
    standoff_mm: float = 8.0
    approach_s: float = 2.0
    approach_from_mm: float = 60.0
    tremor_mm: float = 0.25
    tremor_hz: float = 8.0
    drift_mm: float = 0.6
    breathing_mm: float = 0.6
    breathing_hz: float = 0.25
    deformation_scale: float = 1.0
    tissue: str = "analytic"
    n_distractors: int = 2
    occlusions_per_s: float = 0.15
    occlusion_s: float = 1.2
    hand_occlusion_mm: float = 22.0
    tissue_cell_mm: float = 7.0
    self_occlusion_deg: float = 95.0
    camera_placement: str = "random"
    centroid_jitter_px: float = 0.0
    appearance: str = "default"

    def __post_init__(self) -> None:
        for f in dataclasses.fields(self):
            v = getattr(self, f.name)
            if isinstance(v, float) and not (math.isfinite(v) and v >= 0):
                raise ValueError(f"world.{f.name}: expected a finite value >= 0, got {v!r}")
        if self.camera_distance_mm < 150:
            raise ValueError(f"world.camera_distance_mm: expected >= 150 mm, got {self.camera_distance_mm}")
        if self.camera_placement not in ("random", "separated"):
            raise ValueError(
                f"world.camera_placement: expected 'random' or 'separated', got {self.camera_placement!r}"
            )
        if self.tissue not in TISSUE_MODELS:
            raise ValueError(f"world.tissue: expected one of {sorted(TISSUE_MODELS)}, got {self.tissue!r}")
        if self.appearance not in MARKER_APPEARANCES:
            raise ValueError(
                f"world.appearance: expected one of {sorted(MARKER_APPEARANCES)}, got {self.appearance!r}"
            )
        if (
            isinstance(self.n_distractors, bool)
            or not isinstance(self.n_distractors, int)
            or self.n_distractors < 0
        ):
            raise ValueError(f"world.n_distractors: expected an integer >= 0, got {self.n_distractors!r}")


class SimWorld:
    """The phantom, the camera placement, the hand-held guide and the tissue, evolving in time.

    Thread-safe: the camera source calls `scene(t, index)` from its thread while the scripted operator changes
    the insertion speed from another.

    Args:
        patient: the simulated patient (`app.sim.patient`): the model the navigation uses (marker order of
            MODEL.json) and the phantom's ground truth.
        tool: the needle tool definition.
        calib: the stereo camera (its right camera's centre, for planning a guide pose both cameras see).
        config: the scenario.
        angles_fn: returns the needle's true (azimuth, elevation) in degrees (the device simulator's motors);
            None: the angles are set by `set_angles` (stepped use: the motors reach commanded angles exactly).
        lesion: name of the target lesion (the model's first when empty).
        tissue_model: a TissueModel to use instead of `config.tissue`'s (its loads are then its own).
        render: the marker appearance and image nuisances of the camera's images (None: the named appearance
            `config.appearance`).
    """

    def __init__(
        self,
        patient: Patient,
        tool: ToolDefinition,
        calib: StereoCalibration,
        *,
        config: WorldConfig = WorldConfig(),
        angles_fn: Callable[[], tuple[float, float]] | None = None,
        lesion: str = "",
        tissue_model: tissue.TissueModel | None = None,
        render: RenderConfig | None = None,
    ) -> None:
        model, truth = patient.model, patient.truth
        self.calib = calib
        self.render_config = render if render is not None else appearance_config(config.appearance)
        self._angles = (0.0, 0.0)
        self._angles_from_device = angles_fn is not None
        self.angles_fn = angles_fn if angles_fn is not None else (lambda: self._angles)
        self.config = config
        self.tool = tool
        self._lock = threading.Lock()
        rng = np.random.default_rng(config.seed)
        self._rng_seed = int(rng.integers(2**31))

        true_markers = np.asarray(truth["markers_mm"], float)
        radii = np.asarray(truth.get("marker_radii_mm", [model.marker_radii_mm] * len(true_markers)), float)
        # Model marker i <-> truth marker order[i] (segmentation may number them differently).
        d = np.linalg.norm(model.markers_mm[:, None, :] - true_markers[None, :, :], axis=2)
        order = np.argmin(d, axis=1)
        if len(set(order.tolist())) != len(order):
            raise ValueError("world: model markers do not match the phantom's markers one to one")
        self.markers_mri = true_markers[order]
        self.marker_radii = radii[order]
        self.lesions_mri = np.array([les["centroid_mm"] for les in truth["lesions"]], float)
        # The target: the true lesion nearest to the model's selected lesion (its first when none is named).
        self.lesion_index = 0
        if model.lesions:
            target = model.lesion(lesion) if lesion else model.lesions[0]
            self.lesion_index = int(np.argmin(np.linalg.norm(target.centroid_mm - self.lesions_mri, axis=1)))
        self.surface = model.surface

        # Where the breast faces: from the lesion out through the markers (the markers sit on the skin).
        lesion = self.lesions_mri[self.lesion_index]
        self.body = patient.body
        self._marker_normals_mri = np.array([self.body.outward_normal(m) for m in self.markers_mri])
        outward = self.body.anterior if "body" in truth else unit(self.markers_mri.mean(axis=0) - lesion)
        self.outward_mri = outward

        # The camera looks from one side of the breast's axis and the needle comes in from the other, as in the
        # room, so the hand-held guide hides few skin markers.
        side = rng.uniform(0, 2 * math.pi)
        pivot_to_tip = float(np.linalg.norm(tool.tip_mm - tool.pivot_mm))
        camera_tilt = config.camera_tilt_deg
        if config.camera_placement == "separated":
            # Like a technician placing the camera so that every marker is seen apart: of 24 sides around the
            # breast (the random one first) and tilts up to camera_tilt_deg, the view where most markers' discs
            # are clear of each other.
            views = [
                (float(a), float(tl))
                for tl in np.linspace(camera_tilt, 0.0, 4)
                for a in side + np.linspace(0.0, 2 * math.pi, 24, endpoint=False)
            ]
            scores = [
                self._separation_score(self._placement(lesion, outward, a, pivot_to_tip, tl))
                for a, tl in views
            ]
            side, camera_tilt = views[int(np.argmax(scores))]
        self.T_camera_mri0 = self._placement(lesion, outward, side, pivot_to_tip, camera_tilt)
        # How far the camera is from the target: what sets the tracking noise the steering smooths.
        self.working_distance_mm = float(np.linalg.norm(apply_transform(self.T_camera_mri0, lesion)))

        # Stray reflections (a drape clip, a bed rail) beside the breast, clear of the skin markers in the image.
        drng = np.random.default_rng(self._rng_seed + 2)
        centre_cam = apply_transform(self.T_camera_mri0, self.markers_mri.mean(axis=0))
        angles = drng.uniform(0, 2 * math.pi, size=config.n_distractors)
        radius = drng.uniform(110.0, 140.0, size=config.n_distractors)
        self._distractors = centre_cam + np.stack(
            [
                radius * np.cos(angles),
                radius * np.sin(angles) * 0.6,
                drng.uniform(-20, 20, config.n_distractors),
            ],
            axis=1,
        )

        # The operator's plan: of a few entry points on the camera's far side, one at least 15 mm from every skin
        # marker (the needle's push would move a marker next to it most), and a roll of the guide about the
        # needle that keeps its markers' discs apart from each other, the skin markers and the stray reflections
        # as both cameras see them all along the aligned insertion.
        T_tool_needle = T_tool_needle0(tool)  # noqa: N806
        self._T_needle_tool = np.linalg.inv(T_tool_needle)
        tool_needle = (self._T_needle_tool[:3, :3] @ tool.markers_mm.T + self._T_needle_tool[:3, 3:4]).T
        others = np.vstack([apply_transform(self.T_camera_mri0, self.markers_mri), self._distractors])
        others_r = np.concatenate([self.marker_radii, np.full(len(self._distractors), 3.0)])
        cameras = [np.zeros(3), calib.right_centre_mm]
        iu = np.triu_indices(4, 1)
        tool_r = np.full(4, tool.marker_radius_mm)

        def gaps_deg(centres: np.ndarray, cam: np.ndarray) -> float:
            """Smallest angular gap between the tool's marker discs and any other disc (or each other)."""
            rel_t, rel_o = centres - cam, others - cam
            dt, do = np.linalg.norm(rel_t, axis=1), np.linalg.norm(rel_o, axis=1)
            ut, uo = rel_t / dt[:, None], rel_o / do[:, None]
            rt, ro = np.arcsin(np.minimum(tool_r / dt, 1.0)), np.arcsin(np.minimum(others_r / do, 1.0))
            g_o = np.arccos(np.clip(ut @ uo.T, -1, 1)) - rt[:, None] - ro[None, :]
            g_t = (np.arccos(np.clip(ut @ ut.T, -1, 1)) - rt[:, None] - rt[None, :])[iu]
            return float(np.degrees(min(g_o.min(), g_t.min())))

        def best_roll(entry_cam: np.ndarray, d_cam: np.ndarray, depth: float) -> tuple[float, np.ndarray]:
            helper = np.array([1.0, 0, 0]) if abs(d_cam[0]) < 0.9 else np.array([0, 1.0, 0])
            e1 = unit(np.cross(d_cam, helper))
            e2 = np.cross(d_cam, e1)
            best: tuple[float, np.ndarray] | None = None
            for roll in np.linspace(0, 2 * math.pi, 36, endpoint=False):
                y_try = math.cos(roll) * e1 + math.sin(roll) * e2
                R_try = np.stack([np.cross(y_try, d_cam), y_try, d_cam], axis=1)  # noqa: N806
                sep = math.inf
                for frac in (0.0, 0.25, 0.5, 0.75, 1.0):
                    pivot = entry_cam - (config.standoff_mm + pivot_to_tip - frac * depth) * d_cam
                    centres = tool_needle @ R_try.T + pivot
                    if centres[:, 2].min() < 100.0:
                        sep = -math.inf
                        break
                    for cam in cameras:
                        sep = min(sep, gaps_deg(centres, cam))
                    # Stay in the picture: within ~25 degrees of the camera axis.
                    cosines = centres[:, 2] / np.linalg.norm(centres, axis=1)
                    sep = min(sep, 28.0 - float(np.degrees(np.arccos(np.clip(cosines, -1, 1))).max()))
                if best is None or sep > best[0]:
                    best = (sep, y_try)
            return best

        plans = []
        for offset in np.concatenate([[0.0], rng.uniform(-1.0, 1.0, size=11)]):
            entry = self._skin_point(lesion, tilt(outward, config.approach_tilt_deg, side + offset))
            entry_clearance = float(np.min(np.linalg.norm(self.markers_mri - entry, axis=1)))
            approach = unit(lesion - entry)
            depth = float(np.linalg.norm(lesion - entry))
            d_cam = self.T_camera_mri0[:3, :3] @ approach
            sep, y_aligned = best_roll(apply_transform(self.T_camera_mri0, entry), d_cam, depth)
            plans.append((entry_clearance >= 15.0, sep, entry_clearance, entry, y_aligned))
        ok, self.tool_clearance_deg, self.entry_clearance_mm, self.entry_mri, y_aligned = max(
            plans, key=lambda p: (p[0], p[1])
        )
        self.approach_mri = unit(lesion - self.entry_mri)  # needle direction (skin -> lesion)
        self.lesion_depth_mm = float(np.linalg.norm(lesion - self.entry_mri))

        # The hand at rest: the needle points at the entry with a small misalignment, the guide rolled as planned.
        d_cam = self.T_camera_mri0[:3, :3] @ self.approach_mri
        entry_cam = apply_transform(self.T_camera_mri0, self.entry_mri)
        d0 = tilt(d_cam, config.initial_misalignment_deg, rng.uniform(0, 2 * math.pi))
        zc = d0
        yc = unit(y_aligned - (y_aligned @ zc) * zc)
        xc = np.cross(yc, zc)
        pivot_cam = entry_cam - (config.standoff_mm + pivot_to_tip) * d0
        self._T_camera_device_rest = homogeneous(np.stack([xc, yc, zc], axis=1), pivot_cam)
        self._rest_dir = d0
        pivot_mri = apply_transform(np.linalg.inv(self.T_camera_mri0), pivot_cam)
        # Static deformation between the MRI and the room (gravity sag, positioning), then the needle's push.
        if tissue_model is None:
            site = TissueSite(
                target_mm=lesion,
                entry_mm=self.entry_mri,
                approach=self.approach_mri,
                lesions_mm=self.lesions_mri,
                needle_from_mm=pivot_mri,
            )
            tissue_model = TISSUE_MODELS[config.tissue](
                self.body,
                np.random.default_rng(self._rng_seed + 1),
                scale=config.deformation_scale,
                site=site,
                config=config,
            )
        self.tissue = tissue_model

        # Where the needle really enters: the line from the guide's pivot to the lesion as the room loads moved it
        # crosses the skin there, not at the planned (MRI) entry; the tissue is pushed at that skin point, and
        # the tip's depth counts from it (its position in the room).
        self.push_entry_mri, _miss = tissue.skin_entry(
            self.tissue.deform, self.body, pivot_mri, unit(self.tissue.deform(lesion) - pivot_mri)
        )
        self._push_entry_room = self.tissue.deform(self.push_entry_mri)
        # Occlusion episodes per marker: (start, end) times.
        orng = np.random.default_rng(self._rng_seed + 3)
        self._occlusions: list[tuple[int, float, float]] = []
        t = 0.0
        while t < 3600 and config.occlusions_per_s > 0:
            t += orng.exponential(1.0 / config.occlusions_per_s)
            self._occlusions.append((int(orng.integers(len(self.markers_mri))), t, t + config.occlusion_s))
            if len(self._occlusions) > 5000:
                break
        # Tremor phases.
        trng = np.random.default_rng(self._rng_seed + 4)
        self._tremor_phase = trng.uniform(0, 2 * math.pi, size=(3, 3))
        self._tremor_freq = config.tremor_hz * trng.uniform(0.8, 1.25, size=(3, 3))

        # Operator-driven state.
        self._advance_mm = 0.0  # how far the hand has moved along the needle
        self._speed_mm_s = 0.0
        self._last_t: float | None = None

    def _placement(
        self,
        lesion: np.ndarray,
        outward: np.ndarray,
        side: float,
        pivot_to_tip: float,
        camera_tilt_deg: float,
    ) -> np.ndarray:
        """T_camera_mri of the camera looking from `side` (the needle comes from the opposite side), aimed
        between the skin markers and the guide so both are in view."""
        c = self.config
        nominal_entry = self._skin_point(lesion, tilt(outward, c.approach_tilt_deg, side))
        nominal_device = nominal_entry - (c.standoff_mm + pivot_to_tip) * unit(lesion - nominal_entry)
        target = 0.7 * self.markers_mri.mean(axis=0) + 0.3 * nominal_device
        view_dir = tilt(outward, camera_tilt_deg, side + math.pi)
        centre = target + c.camera_distance_mm * view_dir
        z = unit(target - centre)
        up = np.array([0.0, 0.0, 1.0]) if abs(z[2]) < 0.9 else np.array([0.0, 1.0, 0.0])
        y = unit(np.cross(z, np.cross(up, z)) * -1.0)  # image "down" is away from `up`
        x = np.cross(y, z)
        return np.linalg.inv(homogeneous(np.stack([x, y, z], axis=1), centre))

    def _separation_score(self, T_camera_mri: np.ndarray) -> float:  # noqa: N803
        """How well the camera sees the skin markers apart: the count of markers facing it whose disc is at
        least 4 px clear of every other marker's in the left image, plus the smallest gap (< 1) as a tie-break."""
        cam = apply_transform(T_camera_mri, self.markers_mri)
        f = float(self.calib.K_left[0, 0])
        dist = np.linalg.norm(cam, axis=1)
        u = cam / dist[:, None]
        to_camera = np.linalg.inv(T_camera_mri)[:3, 3] - self.markers_mri
        facing = np.einsum("ij,ij->i", self._marker_normals_mri, to_camera) / np.linalg.norm(
            to_camera, axis=1
        )
        seen = facing > math.cos(math.radians(self.config.self_occlusion_deg))
        gap = np.arccos(np.clip(u @ u.T, -1.0, 1.0)) * f
        half = f * np.arcsin(np.clip(self.marker_radii / dist, 0.0, 1.0))
        gap = gap - half[:, None] - half[None, :]
        gap[~seen, :] = np.inf
        gap[:, ~seen] = np.inf
        np.fill_diagonal(gap, np.inf)
        nearest = gap.min(axis=1)
        clear = seen & (nearest > 4.0)
        smallest = float(np.min(nearest[seen])) if seen.any() else -1.0
        return int(clear.sum()) + float(np.clip(smallest, -100.0, 100.0)) / 1000.0

    # -- geometry helpers -----------------------------------------------------------------------------------
    def _skin_point(self, lesion: np.ndarray, direction: np.ndarray) -> np.ndarray:
        """Where the line from the lesion along `direction` leaves the skin (the model mesh, else markers)."""
        if self.surface is not None and len(self.surface.vertices_mm):
            v = self.surface.vertices_mm
            rel = v - lesion
            s = rel @ direction
            perp = np.linalg.norm(rel - s[:, None] * direction, axis=1)
            near = (perp < 4.0) & (s > 0)
            if near.any():
                return lesion + direction * float(np.max(s[near]))
        # Fallback: the markers' mean distance from the lesion.
        r = float(np.mean(np.linalg.norm(self.markers_mri - lesion, axis=1)))
        return lesion + direction * r

    def _hand_offset(self, t: float) -> np.ndarray:
        c = self.config
        tremor = np.zeros(3)
        for k in range(3):
            tremor += (c.tremor_mm / 3) * np.sin(
                2 * math.pi * self._tremor_freq[:, k] * t + self._tremor_phase[:, k]
            )
        drift = c.drift_mm * np.array(
            [math.sin(0.31 * t + 1.0), math.sin(0.23 * t + 2.0), math.sin(0.17 * t + 3.0)]
        )
        return tremor + drift

    # -- operator and device controls -----------------------------------------------------------------------
    def set_insertion_speed(self, mm_per_s: float) -> None:
        """The operator pushes the guide along the needle at this speed (0 holds still; < 0 withdraws)."""
        if not math.isfinite(mm_per_s):
            raise ValueError(f"insertion speed: expected a finite value, got {mm_per_s!r}")
        with self._lock:
            self._speed_mm_s = float(mm_per_s)

    def advance(self, mm: float) -> None:
        """Stepped use: the operator pushes the guide `mm` further along the needle (< 0 withdraws)."""
        if not math.isfinite(mm):
            raise ValueError(f"advance: expected a finite distance, got {mm!r}")
        with self._lock:
            self._advance_mm += float(mm)

    def set_angles(self, az_deg: float, el_deg: float) -> None:
        """Stepped use (no device simulator): the guide's motors are at these angles, degrees."""
        if self._angles_from_device:
            raise ValueError("set_angles: the needle angles come from the device simulator in this world")
        if not (math.isfinite(az_deg) and math.isfinite(el_deg)):
            raise ValueError(f"set_angles: expected finite angles, got {(az_deg, el_deg)!r}")
        with self._lock:
            self._angles = (float(az_deg), float(el_deg))

    def push_size_mm(self, depth_mm: float) -> float:
        """How far the needle's push moves the skin at the entry with the tip `depth_mm` past it (this world's
        law: growing with depth up to the lesion's, `TissueModel.push_magnitude_mm` there)."""
        return self.tissue.push_magnitude_mm * min(max(depth_mm, 0.0) / max(self.lesion_depth_mm, 1.0), 1.0)

    # -- the state at time t ------------------------------------------------------------------------------
    def _state(self, t: float) -> tuple[WorldTruth, np.ndarray, np.ndarray]:
        """Truth at t, plus the true tool marker centres (4, 3) and distractors, camera frame."""
        c = self.config
        az, el = self.angles_fn()
        with self._lock:
            if self._last_t is not None and t > self._last_t:
                self._advance_mm += self._speed_mm_s * (t - self._last_t)
            self._last_t = t if self._last_t is None else max(t, self._last_t)
            advance = self._advance_mm
        # Approach: the hand comes in over approach_s from approach_from_mm back.
        a = min(max(t / c.approach_s, 0.0), 1.0) if c.approach_s > 0 else 1.0
        ease = 0.5 - 0.5 * math.cos(math.pi * a)
        back = (1.0 - ease) * c.approach_from_mm
        T_camera_device = self._T_camera_device_rest.copy()  # noqa: N806
        T_device_needle = homogeneous(rotation(az, el))  # noqa: N806
        needle_dir = T_camera_device[:3, :3] @ T_device_needle[:3, 2]
        # The hand moves along the needle's current direction when inserting (integrated), back when approaching.
        T_camera_device[:3, 3] += -back * self._rest_dir + advance * needle_dir + self._hand_offset(t)
        T_camera_tool = T_camera_device @ T_device_needle @ self._T_needle_tool  # noqa: N806
        tip = apply_transform(T_camera_tool, self.tool.tip_mm)
        axis = T_camera_tool[:3, :3] @ self.tool.axis

        # Breathing: a small rigid motion of the whole breast.
        breath = c.breathing_mm * math.sin(2 * math.pi * c.breathing_hz * t)
        T_camera_mri = self.T_camera_mri0.copy()  # noqa: N806
        T_camera_mri[:3, 3] += breath * np.array([0.0, -0.6, 0.8])
        T_mri_camera = np.linalg.inv(T_camera_mri)  # noqa: N806
        entry_cam = apply_transform(T_camera_mri, self._push_entry_room)
        depth = float((tip - entry_cam) @ axis)
        # The needle's push grows as it enters, along the needle (in the MRI frame for the tissue model).
        push_mri = (T_mri_camera[:3, :3] @ axis) * self.push_size_mm(depth)
        pts = np.vstack([self.markers_mri, self.lesions_mri])
        deformed = self.tissue.deform(pts, contact_mm=self.push_entry_mri, push_mm=push_mri)
        undeformed_lesion = apply_transform(T_camera_mri, self.lesions_mri[self.lesion_index])
        cam = apply_transform(T_camera_mri, deformed)
        n = len(self.markers_mri)
        markers, lesions = cam[:n], cam[n:]

        tool_markers = apply_transform(T_camera_tool, self.tool.markers_mm)
        visible = np.ones(n, bool)
        for i, t0, t1 in self._occlusions:
            if t0 > t:
                break
            if t <= t1:
                visible[i] = False
        # The hand and device body hide markers behind them (line of sight from the left camera).
        body = T_camera_device[:3, 3]
        for i, m in enumerate(markers):
            s = float(np.dot(body, m) / max(np.dot(m, m), 1e-9))  # where the body sits along the sight line
            if 0 < s < 1 and np.linalg.norm(body - s * m) < c.hand_occlusion_mm:
                visible[i] = False
        # The breast hides markers on its far side (their skin normal turned away from the camera).
        to_camera = T_mri_camera[:3, 3] - self.markers_mri
        cosang = np.einsum("ij,ij->i", self._marker_normals_mri, to_camera) / np.linalg.norm(
            to_camera, axis=1
        )
        visible &= cosang > math.cos(math.radians(c.self_occlusion_deg))
        truth = WorldTruth(
            t=t,
            lesion_mm=lesions[self.lesion_index],
            lesions_mm=lesions,
            lesion_undeformed_mm=undeformed_lesion,
            tip_mm=tip,
            axis=axis,
            T_camera_tool=T_camera_tool,
            T_camera_mri=T_camera_mri,
            markers_mm=markers,
            visible=visible,
            depth_mm=depth,
            az_deg=float(az),
            el_deg=float(el),
        )
        return truth, tool_markers, self._distractors

    def truth(self, t: float) -> WorldTruth:
        """The ground truth at world time `t` (s)."""
        return self._state(t)[0]

    def scene(self, t: float, index: int = 0) -> SimScene:
        """The SimScene the simulated stereo camera renders at time t (camera frame); truth under "world"."""
        truth, tool_markers, distractors = self._state(t)
        centres = np.vstack([truth.markers_mm, tool_markers, distractors])
        radii = np.concatenate(
            [
                self.marker_radii,
                np.full(len(tool_markers), self.tool.marker_radius_mm),
                np.full(len(distractors), 3.0),
            ]
        )
        visible = np.concatenate([truth.visible, np.ones(len(tool_markers) + len(distractors), bool)])
        return SimScene(centres_mm=centres, radii_mm=radii, visible=visible, truth={"world": truth})

    def render_scene(self, scene: SimScene, rng: np.random.Generator) -> tuple[np.ndarray, np.ndarray]:
        """The stereo pair the camera takes of `scene`: the world's appearance model, plus the per-camera
        centroid jitter of `config.centroid_jitter_px` (each camera's image rendered with the sphere centres
        jittered perpendicular to that camera's line of sight: a 1-sigma shift of each blob centroid in that
        image only)."""
        jitter = self.config.centroid_jitter_px
        centres = np.asarray(scene.centres_mm, float)
        if jitter <= 0:
            return render_stereo(
                self.calib, centres, scene.radii_mm, rng=rng, config=self.render_config, visible=scene.visible
            )
        calib = self.calib
        f_left = 0.5 * (calib.K_left[0, 0] + calib.K_left[1, 1])
        f_right = 0.5 * (calib.K_right[0, 0] + calib.K_right[1, 1])
        c_left = centres + _perpendicular_jitter(centres, np.zeros(3), jitter / f_left, rng)
        c_right = centres + _perpendicular_jitter(centres, calib.right_centre_mm, jitter / f_right, rng)
        cfg, vis = self.render_config, scene.visible
        left, _ = render_stereo(calib, c_left, scene.radii_mm, rng=rng, config=cfg, visible=vis)
        _, right = render_stereo(calib, c_right, scene.radii_mm, rng=rng, config=cfg, visible=vis)
        return left, right

    def render(self, t: float, rng: np.random.Generator) -> tuple[tuple[np.ndarray, np.ndarray], WorldTruth]:
        """Stepped use: the stereo pair at world time `t` and the truth it shows."""
        scene = self.scene(t)
        return self.render_scene(scene, rng), scene.truth["world"]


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
