"""One stepped moment of the simulated world, rendered: the stereo pair, its ground truth and everything needed
to process it. What the bench, the tests and the examples use when they need "a frame of the world".
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass
from typing import Any

import numpy as np

from app.sim.patient import Patient, phantom_patient
from app.sim.truth import WorldTruth
from app.sim.world import SimWorld, WorldConfig
from tracking.calibration import StereoCalibration, simulated_calibration
from tracking.sim.camera import RenderConfig
from tracking.tool import ToolDefinition, load_tool

# The world of a still frame: the camera placed to see the markers apart, no random occlusion episodes (a test
# says which markers it hides).
STILL = WorldConfig(occlusions_per_s=0.0, camera_placement="separated", camera_tilt_deg=30.0)


@dataclass(frozen=True)
class Snapshot:
    """A rendered stereo pair of the world and its truth (camera frame, mm)."""

    left: np.ndarray
    right: np.ndarray
    truth: WorldTruth
    patient: Patient
    calib: StereoCalibration
    tool: ToolDefinition
    world: SimWorld

    @property
    def model(self) -> Any:
        return self.patient.model

    def context(self) -> Any:
        """The pipeline context (rig, model, tool) for processing this frame."""
        from app.runtime.tracker import pipeline_context

        return pipeline_context(self.calib, self.model, self.tool)

    def process(self, config: Any = None, *, index: int = 0, t_capture: float = 0.0) -> Any:
        """This frame through the real per-frame pipeline from a cold start (no tracking state carried in):
        the FrameResult. `config`: a `tracking.pipeline.PipelineConfig` (default: the defaults)."""
        from tracking.pipeline import PipelineConfig, process_frame

        result, _ = process_frame(
            self.left,
            self.right,
            context=self.context(),
            config=PipelineConfig() if config is None else config,
            state=None,
            index=index,
            t_capture=t_capture,
        )
        return result


def snapshot(
    seed: int = 0,
    *,
    patient: Patient | None = None,
    calib: StereoCalibration | None = None,
    tool: ToolDefinition | None = None,
    config: WorldConfig = STILL,
    render: RenderConfig | None = None,
    n_markers: int = 10,
    n_lesions: int = 1,
    surface_vertices: int = 2000,
    t: float | None = None,
    inserted_mm: float = 0.0,
    aim: bool = True,
    hidden: tuple[int, ...] = (),
    with_tool: bool = True,
    frame_seed: int | None = None,
) -> Snapshot:
    """Render the world of `seed` at one instant.

    Args:
        seed: world seed (placement, loads, tremor); also the phantom's seed when `patient` is None.
        patient: default: the phantom of `seed` with its truth as the model (`phantom_patient(segment=False)`).
        calib, tool: default: the simulated 1280x720 rig and the shipped tool.
        config: the world's scenario (its seed is replaced by `seed`).
        render: the marker appearance.
        n_markers, n_lesions, surface_vertices: of the default patient.
        t: world time, s (default: half a second after the hand has arrived).
        inserted_mm: how far the guide has been pushed along the needle (the needle's push deforms the tissue).
        aim: point the needle at the true lesion first (as the steered guide would), else leave it misaligned.
        hidden: model-marker indices hidden from both cameras.
        with_tool: draw the tool's markers.
        frame_seed: seed of the image noise (default `seed`).
    """
    from device.steering import aim_angles

    patient = patient or phantom_patient(
        seed, n_markers=n_markers, n_lesions=n_lesions, segment=False, surface_vertices=surface_vertices
    )
    calib = calib or simulated_calibration()
    tool = tool or load_tool()
    world = SimWorld(patient, tool, calib, config=dataclasses.replace(config, seed=seed), render=render)
    t = world.config.approach_s + 0.5 if t is None else float(t)
    if aim:
        truth = world.truth(t)
        az, el, _ = aim_angles(truth.T_camera_tool, tool, truth.lesion_mm, truth.az_deg, truth.el_deg)
        world.set_angles(az, el)
    if inserted_mm:
        world.advance(inserted_mm)
    scene = world.scene(t)
    truth = scene.truth["world"]
    n = len(truth.markers_mm)
    visible = np.asarray(scene.visible, bool).copy()
    visible[list(hidden)] = False
    if not with_tool:
        visible[n : n + 4] = False
    scene = dataclasses.replace(scene, visible=visible)
    truth = dataclasses.replace(truth, visible=visible[:n])
    left, right = world.render_scene(scene, np.random.default_rng(seed if frame_seed is None else frame_seed))
    return Snapshot(left=left, right=right, truth=truth, patient=patient, calib=calib, tool=tool, world=world)
