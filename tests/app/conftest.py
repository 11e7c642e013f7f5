"""Shared app fixtures: a real SharedState (hand-built dome phantom model, simulated calibration, the shipped
needle tool) holding a real FrameResult from tracking.pipeline on images rendered by tracking.sim.camera."""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
import pytest

from mri.model import Lesion, Mesh, PatientModel

# Display-style pose of the phantom: RAS superior -> camera up (-y), anterior -> towards the camera (-z).
R_CAMERA_MRI = np.array([[-1.0, 0.0, 0.0], [0.0, 0.0, -1.0], [0.0, -1.0, 0.0]])
T_CAMERA_MRI = np.eye(4)
T_CAMERA_MRI[:3, :3] = R_CAMERA_MRI
T_CAMERA_MRI[:3, 3] = (30.0, 0.0, 470.0)  # dome apex ~ 410 mm from the left camera, centred between cameras


def dome_model(*, radius_mm: float = 60.0, rings: int = 10, sectors: int = 24) -> PatientModel:
    """A hemispherical 'breast' (anterior = +y RAS) with 9 skin markers on it and two lesions inside."""
    verts = [[0.0, radius_mm, 0.0]]
    for i in range(1, rings + 1):
        th = 0.5 * math.pi * i / rings
        for j in range(sectors):
            ph = 2 * math.pi * j / sectors
            verts.append(
                [
                    radius_mm * math.sin(th) * math.cos(ph),
                    radius_mm * math.cos(th),
                    radius_mm * math.sin(th) * math.sin(ph),
                ]
            )
    faces = [[0, 1 + (j + 1) % sectors, 1 + j] for j in range(sectors)]
    for i in range(rings - 1):
        for j in range(sectors):
            a, b = 1 + i * sectors + j, 1 + i * sectors + (j + 1) % sectors
            faces += [[a, b, a + sectors], [b, b + sectors, a + sectors]]
    mesh = Mesh(np.array(verts), np.array(faces))
    # Markers: an irregular layout (a symmetric one is ambiguous to label); (polar, azimuth) degrees.
    angles = ((4, 0), (28, 15), (36, 118), (31, 205), (40, 290), (58, 60), (66, 160), (62, 245), (70, 330))
    markers = []
    for t_deg, p_deg in angles:
        t, p = math.radians(t_deg), math.radians(p_deg)
        markers.append(
            [
                radius_mm * math.sin(t) * math.cos(p),
                radius_mm * math.cos(t),
                radius_mm * math.sin(t) * math.sin(p),
            ]
        )
    lesions = (
        Lesion("L1", np.array([10.0, 25.0, 5.0]), 400.0),
        Lesion("L2", np.array([-15.0, 15.0, -10.0]), 200.0),
    )
    return PatientModel(np.array(markers), lesions, mesh, marker_radii_mm=np.full(len(markers), 3.0))


def tool_pose(tool, target_camera_mm: np.ndarray, *, standoff_mm: float = 15.0) -> np.ndarray:
    """T_camera_tool with the needle pointing at `target_camera_mm`, tip `standoff_mm` short of it, the tool's
    markers above the needle (camera -y)."""
    d = np.array([0.2, 0.35, 0.9])
    d /= np.linalg.norm(d)
    y = np.array([0.0, 1.0, 0.0]) - d * d[1]
    y /= np.linalg.norm(y)
    r = np.column_stack([np.cross(y, d), y, d])  # x, y, z of the tool in camera
    axis_tool = np.asarray(tool.axis, float)
    tip_tool = np.asarray(tool.tip_mm, float)
    assert np.allclose(axis_tool, [0, 0, 1])  # the shipped tool: needle along tool z (test precondition)
    t = np.eye(4)
    t[:3, :3] = r
    t[:3, 3] = target_camera_mm - d * standoff_mm - r @ tip_tool
    return t


def dome_volume(model: PatientModel, *, voxel_mm: float = 2.0):
    """A synthetic MRI of the dome phantom: tissue 100 inside the hemisphere, lesions 300, air 0."""
    from mri.volume import Volume

    lo, hi = np.array([-70.0, -6.0, -70.0]), np.array([70.0, 70.0, 70.0])
    shape = tuple(int(n) for n in np.ceil((hi - lo) / voxel_mm))
    affine = np.diag([voxel_mm, voxel_mm, voxel_mm, 1.0])
    affine[:3, 3] = lo
    ijk = np.stack(np.meshgrid(*(np.arange(n) for n in shape), indexing="ij"), axis=-1).reshape(-1, 3)
    xyz = ijk * voxel_mm + lo
    data = np.where((np.linalg.norm(xyz, axis=1) < 60.0) & (xyz[:, 1] >= 0), 100.0, 0.0)
    for les in model.lesions:
        r = (3 * les.volume_mm3 / (4 * math.pi)) ** (1 / 3)
        data[np.linalg.norm(xyz - les.centroid_mm, axis=1) < r] = 300.0
    return Volume.from_array(data.reshape(shape).astype(np.float32), affine)


@dataclass(frozen=True)
class AppParts:
    model: PatientModel
    calib: object
    tool: object
    result: object
    images: tuple[np.ndarray, np.ndarray]
    T_camera_tool: np.ndarray


def _apply(t: np.ndarray, p: np.ndarray) -> np.ndarray:
    return np.asarray(p) @ t[:3, :3].T + t[:3, 3]


def make_parts(*, hide_marker: int | None = None, seed: int = 0) -> AppParts:
    from tracking.calibration import simulated_calibration
    from tracking.pipeline import PipelineConfig, PipelineContext, process_frame
    from tracking.sim.camera import render_stereo
    from tracking.stereo import StereoRig
    from tracking.tool import load_tool

    model = dome_model()
    calib = simulated_calibration()  # 1280 x 720, as in the demo
    tool = load_tool()
    breast = _apply(T_CAMERA_MRI, model.markers_mm)
    t_ct = tool_pose(tool, _apply(T_CAMERA_MRI, model.lesions[0].centroid_mm))
    tool_markers = _apply(t_ct, tool.markers_mm)
    stray = np.array([[-45.0, 55.0, 395.0]])  # a reflection that is neither breast marker nor tool
    centres = np.vstack([breast, tool_markers, stray])
    radii = np.r_[model.marker_radii_mm, np.full(4, tool.marker_radius_mm), 3.0]
    visible = np.ones(len(centres), bool)
    if hide_marker is not None:
        visible[hide_marker] = False
    left, right = render_stereo(calib, centres, radii, rng=np.random.default_rng(seed), visible=visible)
    context = PipelineContext(rig=StereoRig.from_calibration(calib), model=model, tool=tool)
    result, _ = process_frame(
        left, right, context=context, config=PipelineConfig(), state=None, index=7, t_capture=1.0
    )
    return AppParts(model, calib, tool, result, (left, right), t_ct)


@pytest.fixture(scope="session")
def make_app_parts():
    """make_parts(*, hide_marker=None, seed=0) -> AppParts (a fresh rendered frame through the pipeline)."""
    return make_parts


@pytest.fixture(scope="session")
def app_parts() -> AppParts:
    return make_parts()


@pytest.fixture(scope="session")
def app_volume(app_parts: AppParts):
    """The synthetic MRI volume of the dome phantom (mri.volume.Volume)."""
    return dome_volume(app_parts.model)


@pytest.fixture()
def app_state(app_parts: AppParts):
    """A fresh SharedState holding the real frame result and its camera images."""
    from app.runtime.state import SharedState, default_params

    state = SharedState(
        model=app_parts.model, calib=app_parts.calib, tool=app_parts.tool, params=default_params()
    )
    state.update(
        result=app_parts.result, images=app_parts.images, tracking_rate_hz=30.0, latency_ms=14.0, frames=8
    )
    return state


@pytest.fixture()
def viser_server():
    import viser

    server = viser.ViserServer(host="127.0.0.1", port=0, verbose=False)
    yield server
    server.stop()


# Headless Chromium for browser tests: Debian's chromium driven by Playwright (never `playwright install`).
CHROMIUM_ARGS = [
    "--no-sandbox",
    "--disable-gpu",
    "--disable-quic",
    "--no-first-run",
    "--disable-background-networking",
    "--disable-component-update",
    "--disable-sync",
    "--use-angle=swiftshader",
    "--enable-unsafe-swiftshader",
]


@pytest.fixture(scope="session")
def chromium_launch() -> dict:
    """Keyword arguments for `playwright.chromium.launch`; skips (with the reason) where chromium is absent."""
    import shutil

    path = shutil.which("chromium") or shutil.which("chromium-browser")
    if path is None:
        pytest.skip("chromium is not installed (apt-get install chromium; .ci/run installs it)")
    return {"executable_path": path, "args": list(CHROMIUM_ARGS)}
