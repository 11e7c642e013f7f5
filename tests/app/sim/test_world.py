"""app.sim.world: the one simulated room is self-consistent (tool pose, gear-centre rotation, insertion, tissue),
drives by the clock or stepped, and takes any tissue model."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest

from app.sim.evaluation import final_error
from app.sim.patient import Patient, model_from_truth
from app.sim.world import TISSUE_MODELS, SimWorld, TissueSite, WorldConfig
from device.steering import rotation
from mri.phantom import phantom_truth
from tracking.calibration import simulated_calibration
from tracking.sim.tissue import AnalyticTissue, TissueModel
from tracking.tool import load_tool

CALIB = simulated_calibration()


@pytest.fixture(scope="module")
def patient():
    truth = phantom_truth(4, shape=(160, 160, 112), spacing_mm=1.5)
    model = model_from_truth(truth)
    # The navigation numbers the markers its own way: reverse them.
    model = dataclasses.replace(
        model, markers_mm=model.markers_mm[::-1].copy(), marker_radii_mm=model.marker_radii_mm[::-1].copy()
    )
    return Patient(model, truth)


class Angles:
    def __init__(self) -> None:
        self.az, self.el = 0.0, 0.0

    def __call__(self):
        return self.az, self.el


def _world(patient, *, tissue_model=None, **kw):
    angles = Angles()
    world = SimWorld(
        patient,
        load_tool(),
        CALIB,
        config=WorldConfig(seed=3, **kw),
        angles_fn=angles,
        tissue_model=tissue_model,
    )
    return world, angles


@dataclasses.dataclass(frozen=True)
class ShiftTissue:
    """A second tissue model (THE RULE: one of several): the breast slides by a fixed offset, and the needle's
    push moves everything by a fraction of the push."""

    body: object
    shift_mm: np.ndarray
    push_magnitude_mm: float = 4.0
    name: str = "shift"

    def deform(self, points_mri, *, contact_mm=None, push_mm=None):
        p = np.asarray(points_mri, float) + self.shift_mm
        return p if push_mm is None else p + 0.5 * np.asarray(push_mm)


def test_scene_tool_markers_follow_the_true_tool_pose(patient):
    world, _ = _world(patient)
    scene = world.scene(3.0, 0)
    truth = scene.truth["world"]
    n = len(patient.model.markers_mm)
    tool = world.tool
    expected = tool.markers_mm @ truth.T_camera_tool[:3, :3].T + truth.T_camera_tool[:3, 3]
    np.testing.assert_allclose(scene.centres_mm[n : n + 4], expected, atol=1e-9)
    np.testing.assert_allclose(
        truth.tip_mm, truth.T_camera_tool[:3, :3] @ tool.tip_mm + truth.T_camera_tool[:3, 3]
    )
    # Skin markers come back in MODEL order (the model was numbered in reverse).
    np.testing.assert_allclose(scene.centres_mm[:n], truth.markers_mm)
    assert scene.radii_mm[n] == tool.marker_radius_mm


def test_needle_turns_about_the_gear_centre(patient):
    world, angles = _world(patient, tremor_mm=0.0, drift_mm=0.0)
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


def test_insertion_moves_the_tip_along_the_needle_and_pushes_the_lesion(patient):
    world, _ = _world(patient, tremor_mm=0.0, drift_mm=0.0, breathing_mm=0.0)
    before = world.truth(3.0)
    world.set_insertion_speed(5.0)
    world.truth(3.0)  # the speed applies from here
    during = world.truth(9.0)  # 6 s at 5 mm/s
    # depth counts along the needle from where it enters the skin
    assert during.depth_mm - before.depth_mm == pytest.approx(30.0, abs=1e-6)
    np.testing.assert_allclose(during.tip_mm - before.tip_mm, 30.0 * before.axis, atol=1e-6)
    # The lesion moved (gravity sag + the needle's push), within the paper's phantom range.
    assert 1.0 < during.lesion_displacement_mm < 10.0
    assert np.linalg.norm(during.lesion_mm - before.lesion_mm) > 0.05


def test_stepped_world_takes_angles_and_pushes_directly(patient):
    """The study's way: no device simulator; the motors reach the commanded angles and the hand advances."""
    world = SimWorld(patient, load_tool(), CALIB, config=WorldConfig(seed=3, tremor_mm=0.0, drift_mm=0.0))
    a = world.truth(3.0)
    world.set_angles(10.0, 5.0)
    b = world.truth(3.0)
    assert (b.az_deg, b.el_deg) == (10.0, 5.0)
    world.advance(12.0)
    c = world.truth(3.0)
    np.testing.assert_allclose(c.tip_mm - b.tip_mm, 12.0 * b.axis, atol=1e-9)
    assert not np.allclose(a.axis, b.axis)
    clocked, _ = _world(patient)
    with pytest.raises(ValueError, match="come from the device simulator"):
        clocked.set_angles(1.0, 2.0)
    with pytest.raises(ValueError, match="finite"):
        world.advance(float("nan"))


@pytest.mark.parametrize("model_name", ["analytic", "shift"])
def test_the_world_takes_any_tissue_model(patient, model_name):
    """The lesion and markers move by the tissue model given, not by a built-in one."""
    body = patient.body
    if model_name == "analytic":
        site = TissueSite(np.zeros(3), np.zeros(3), np.array([0.0, -1.0, 0.0]), np.zeros((1, 3)))
        tissue = TISSUE_MODELS["analytic"](
            body, np.random.default_rng(1), scale=1.0, site=site, config=WorldConfig()
        )
        assert isinstance(tissue, AnalyticTissue)
    else:
        tissue = ShiftTissue(body, np.array([3.0, -2.0, 1.0]))
    assert isinstance(tissue, TissueModel)
    rigid = (
        dataclasses.replace(
            tissue.loads,
            push_mm=np.zeros(3),
            sag_mm=0.0,
            rotation_deg=np.zeros(3),
            translation_mm=np.zeros(3),
        )
        if model_name == "analytic"
        else None
    )
    still = (
        AnalyticTissue(rigid) if rigid is not None else ShiftTissue(body, np.zeros(3), push_magnitude_mm=0.0)
    )
    kw = {"tremor_mm": 0.0, "drift_mm": 0.0, "breathing_mm": 0.0}
    moved, _ = _world(patient, tissue_model=tissue, **kw)
    fixed, _ = _world(patient, tissue_model=still, **kw)
    assert moved.tissue is tissue
    a, b = moved.truth(3.0), fixed.truth(3.0)
    assert b.lesion_displacement_mm == pytest.approx(0.0, abs=1e-9)
    assert a.lesion_displacement_mm > 0.5
    if model_name == "shift":  # exactly the model's offset, seen through the room's rigid placement
        np.testing.assert_allclose(
            a.lesion_mm - b.lesion_mm, a.T_camera_mri[:3, :3] @ tissue.shift_mm, atol=1e-9
        )


@pytest.mark.parametrize("model_name", ["analytic", "shift"])
def test_the_tissue_is_pushed_where_the_needle_enters_the_skin_not_at_the_planned_entry(patient, model_name):
    """The guide rests off the planned line (its misalignment) and the room loads move the skin: the needle steered
    from the guide's pivot at the lesion (as the loads moved it) enters the skin elsewhere than the planned MRI
    entry. The world pushes that skin point, and the tip's depth counts from where it is in the room."""
    shift = ShiftTissue(patient.body, np.array([6.0, -4.0, 3.0])) if model_name == "shift" else None
    world, _ = _world(patient, tissue_model=shift, tremor_mm=0.0, drift_mm=0.0, breathing_mm=0.0)
    T_mri_camera0 = np.linalg.inv(world.T_camera_mri0)  # noqa: N806
    pivot = T_mri_camera0[:3, :3] @ world._T_camera_device_rest[:3, 3] + T_mri_camera0[:3, 3]
    d = world.tissue.deform(world.lesions_mri[world.lesion_index]) - pivot
    d /= np.linalg.norm(d)
    rel = world.tissue.deform(world.push_entry_mri) - pivot
    assert np.linalg.norm(rel - (rel @ d) * d) < 0.01  # the deformed entry lies on the needle's line
    q = (world.push_entry_mri - patient.body.centre_mm) / patient.body.semi_axes_mm
    assert q @ q == pytest.approx(1.0, abs=1e-6)  # a skin point
    assert np.linalg.norm(world.push_entry_mri - world.entry_mri) > 2.0
    before = world.truth(3.0)
    tip_mri = T_mri_camera0[:3, :3] @ before.tip_mm + T_mri_camera0[:3, 3]
    skin_room = world.tissue.deform(world.push_entry_mri)
    axis_mri = T_mri_camera0[:3, :3] @ before.axis
    assert before.depth_mm == pytest.approx(float((tip_mri - skin_room) @ axis_mri), abs=1e-6)


def test_markers_on_the_far_side_of_the_breast_are_hidden(patient):
    world, _ = _world(patient, occlusions_per_s=0.0, hand_occlusion_mm=0.0)
    truth = world.truth(3.0)
    cam = np.linalg.inv(truth.T_camera_mri)[:3, 3]
    normals = np.array([patient.body.outward_normal(m) for m in world.markers_mri])
    to_cam = cam - world.markers_mri
    facing = np.einsum("ij,ij->i", normals, to_cam) / np.linalg.norm(to_cam, axis=1)
    np.testing.assert_array_equal(truth.visible, facing > np.cos(np.radians(95.0)))
    blind, _ = _world(patient, occlusions_per_s=0.0, hand_occlusion_mm=0.0, self_occlusion_deg=0.0)
    assert not blind.truth(3.0).visible.any()  # no marker faces the camera head-on exactly


def test_separated_placement_sees_the_markers_apart(patient):
    """Placing the camera for separation never sees fewer markers apart than a random side (same seeds)."""
    for seed in range(4):
        cfg = WorldConfig(seed=seed, camera_tilt_deg=30.0)
        rnd = SimWorld(patient, load_tool(), CALIB, config=cfg)
        sep = SimWorld(
            patient, load_tool(), CALIB, config=dataclasses.replace(cfg, camera_placement="separated")
        )
        assert sep._separation_score(sep.T_camera_mri0) >= rnd._separation_score(rnd.T_camera_mri0)


def test_centroid_jitter_moves_blobs_by_about_the_asked_pixels(patient):
    from tracking.blobs import detect_blobs

    kw = {"occlusions_per_s": 0.0, "n_distractors": 0}
    plain = SimWorld(patient, load_tool(), CALIB, config=WorldConfig(seed=3, **kw))
    jittery = SimWorld(patient, load_tool(), CALIB, config=WorldConfig(seed=3, centroid_jitter_px=0.5, **kw))
    shifts = []
    for k in range(4):
        a = detect_blobs(plain.render(3.0, np.random.default_rng(k))[0][0]).centroids_px
        b = detect_blobs(jittery.render(3.0, np.random.default_rng(k))[0][0]).centroids_px
        d = np.linalg.norm(a[:, None] - b[None], axis=2)
        shifts.extend(d.min(axis=1)[d.min(axis=1) < 3].tolist())
    rms_per_axis = float(np.sqrt(np.mean(np.square(shifts)) / 2))
    assert 0.3 < rms_per_axis < 0.8, rms_per_axis


def test_same_seed_same_world_other_seed_other_world(patient):
    a, _ = _world(patient)
    b, _ = _world(patient)
    np.testing.assert_array_equal(a.scene(1.0, 0).centres_mm, b.scene(1.0, 0).centres_mm)
    c = SimWorld(patient, load_tool(), CALIB, config=WorldConfig(seed=4))
    assert not np.allclose(a.scene(1.0, 0).centres_mm, c.scene(1.0, 0).centres_mm)


def test_truth_round_trips_through_json(patient):
    import json

    from app.sim.truth import WorldTruth

    truth = _world(patient)[0].truth(3.0)
    back = WorldTruth.from_json(json.loads(json.dumps(truth.to_json())))
    for name, value in truth.__dict__.items():
        np.testing.assert_array_equal(getattr(back, name), value)
    with pytest.raises(ValueError, match="x.json: not a WorldTruth record"):
        WorldTruth.from_json({"t": 1.0}, source="x.json")


def test_final_error_splits_into_normal_and_along(patient):
    world, _ = _world(patient)
    fe = final_error(world.truth(3.0))
    assert fe["norm"] ** 2 == pytest.approx(fe["normal"] ** 2 + fe["along"] ** 2)
    assert fe["along"] > 0  # before insertion the lesion lies ahead of the tip


def test_config_is_validated():
    with pytest.raises(ValueError, match="world.tremor_mm"):
        WorldConfig(tremor_mm=-1.0)
    with pytest.raises(ValueError, match="camera_distance_mm"):
        WorldConfig(camera_distance_mm=50.0)
    with pytest.raises(ValueError, match="world.tissue: expected one of"):
        WorldConfig(tissue="jelly")
    with pytest.raises(ValueError, match="world.camera_placement"):
        WorldConfig(camera_placement="anywhere")


def test_hyperelastic_tissue_plugs_in_and_is_cached(patient, tmp_path, monkeypatch):
    """The large-deformation model by name: solved once per set-up (cached on disk), the same world after."""
    import time

    monkeypatch.setenv("BREASTNAV_CACHE", str(tmp_path))
    cfg = {
        "tissue": "hyperelastic",
        "tissue_cell_mm": 12.0,
        "tremor_mm": 0.0,
        "drift_mm": 0.0,
        "breathing_mm": 0.0,
    }
    a, _ = _world(patient, **cfg)
    assert a.tissue.name == "hyperelastic" and isinstance(a.tissue, TissueModel)
    assert len(list(tmp_path.glob("tissue-*.npz"))) == 1
    t0 = time.perf_counter()
    b, _ = _world(patient, **cfg)
    cached_s = time.perf_counter() - t0
    np.testing.assert_allclose(a.truth(3.0).lesion_mm, b.truth(3.0).lesion_mm, atol=1e-9)
    assert (
        cached_s < a.tissue.solve_s + 5.0
    )  # loaded, not solved again (a bound that holds on a busy machine)
    before = a.truth(3.0)
    a.advance(a.lesion_depth_mm + a.config.standoff_mm)  # the tip at the lesion: the push at its largest
    after = a.truth(3.0)
    assert after.lesion_displacement_mm > before.lesion_displacement_mm > 0.5
