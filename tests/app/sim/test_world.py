"""app.sim.world: the simulated room is self-consistent (tool pose, gear-centre rotation, insertion, tissue)."""

from __future__ import annotations

import numpy as np
import pytest

from app.sim.world import SimWorld, WorldConfig, final_error
from device.steering import rotation
from mri.model import Lesion, PatientModel
from mri.phantom import make_phantom
from tracking.tool import load_tool


@pytest.fixture(scope="module")
def phantom():
    _volume, truth = make_phantom(4, shape=(160, 160, 112), spacing_mm=1.5)
    model = PatientModel(
        markers_mm=np.asarray(truth["markers_mm"])[::-1],  # a different order than the truth's
        lesions=tuple(Lesion(les["name"], np.asarray(les["centroid_mm"]), 500.0) for les in truth["lesions"]),
        surface=None,
        marker_radii_mm=np.asarray(truth["marker_radii_mm"])[::-1],
        provenance={},
    )
    return model, truth


class Angles:
    def __init__(self) -> None:
        self.az, self.el = 0.0, 0.0

    def __call__(self):
        return self.az, self.el


def _world(phantom, **kw):
    model, truth = phantom
    angles = Angles()
    return SimWorld(model, truth, load_tool(), config=WorldConfig(seed=3, **kw), angles_fn=angles), angles


def test_scene_tool_markers_follow_the_true_tool_pose(phantom):
    world, _ = _world(phantom)
    scene = world.scene(3.0, 0)
    truth = scene.truth["world"]
    n = len(phantom[0].markers_mm)
    tool = world.tool
    expected = tool.markers_mm @ truth.T_camera_tool[:3, :3].T + truth.T_camera_tool[:3, 3]
    np.testing.assert_allclose(scene.centres_mm[n : n + 4], expected, atol=1e-9)
    np.testing.assert_allclose(
        truth.tip_mm, truth.T_camera_tool[:3, :3] @ tool.tip_mm + truth.T_camera_tool[:3, 3]
    )
    # Skin markers come back in MODEL order (the model was numbered in reverse).
    np.testing.assert_allclose(scene.centres_mm[:n], truth.markers_mm)
    assert scene.radii_mm[n] == tool.marker_radius_mm


def test_needle_turns_about_the_gear_centre(phantom):
    world, angles = _world(phantom, tremor_mm=0.0, drift_mm=0.0)
    tool = world.tool
    a = world.truth(3.0)
    angles.az, angles.el = 20.0, -10.0
    b = world.truth(3.0)
    pivot_a = a.T_camera_tool[:3, :3] @ tool.pivot_mm + a.T_camera_tool[:3, 3]
    pivot_b = b.T_camera_tool[:3, :3] @ tool.pivot_mm + b.T_camera_tool[:3, 3]
    np.testing.assert_allclose(pivot_a, pivot_b, atol=1e-9)
    # The axis turned by R(az, el) in the device frame: 20 deg and 10 deg compose to this angle.
    expected = np.degrees(np.arccos(rotation(20.0, -10.0)[2, 2]))
    assert np.degrees(np.arccos(np.clip(a.axis @ b.axis, -1, 1))) == pytest.approx(expected, abs=1e-6)
    assert np.linalg.norm(a.tip_mm - b.tip_mm) > 10.0  # the tip swings (it is ~100 mm from the pivot)


def test_insertion_moves_the_tip_along_the_needle_and_pushes_the_lesion(phantom):
    world, _ = _world(phantom, tremor_mm=0.0, drift_mm=0.0, breathing_mm=0.0)
    before = world.truth(3.0)
    world.set_insertion_speed(5.0)
    world.truth(3.0)  # the speed applies from here
    during = world.truth(9.0)  # 6 s at 5 mm/s
    approach = world.T_camera_mri0[:3, :3] @ world.approach_mri  # depth counts along the planned line
    assert during.depth_mm - before.depth_mm == pytest.approx(30.0 * float(before.axis @ approach), abs=1e-6)
    np.testing.assert_allclose(during.tip_mm - before.tip_mm, 30.0 * before.axis, atol=1e-6)
    # The lesion moved (gravity sag + the needle's push), within the paper's phantom range.
    assert 1.0 < during.lesion_displacement_mm < 10.0
    assert np.linalg.norm(during.lesion_mm - before.lesion_mm) > 0.05


def test_same_seed_same_world_other_seed_other_world(phantom):
    a, _ = _world(phantom)
    b, _ = _world(phantom)
    np.testing.assert_array_equal(a.scene(1.0, 0).centres_mm, b.scene(1.0, 0).centres_mm)
    model, truth = phantom
    c = SimWorld(model, truth, load_tool(), config=WorldConfig(seed=4))
    assert not np.allclose(a.scene(1.0, 0).centres_mm, c.scene(1.0, 0).centres_mm)


def test_final_error_splits_into_normal_and_along(phantom):
    world, _ = _world(phantom)
    fe = final_error(world.truth(3.0))
    assert fe["norm"] ** 2 == pytest.approx(fe["normal"] ** 2 + fe["along"] ** 2)
    assert fe["along"] > 0  # before insertion the lesion lies ahead of the tip


def test_config_is_validated():
    with pytest.raises(ValueError, match="world.tremor_mm"):
        WorldConfig(tremor_mm=-1.0)
    with pytest.raises(ValueError, match="camera_distance_mm"):
        WorldConfig(camera_distance_mm=50.0)
