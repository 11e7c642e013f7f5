"""tracking/sim/camera.py: rendered marker discs where the calibration projects them, sized by distance,
deterministic per rng, with occlusion and nuisances."""

from __future__ import annotations

import numpy as np
import pytest

from tracking.blobs import BlobConfig, detect_blobs
from tracking.calibration import simulated_calibration
from tracking.sim.camera import (
    STANDARD_NUISANCES,
    RenderConfig,
    SimScene,
    marker_scene,
    project_points,
    render_stereo,
)

CALIB = simulated_calibration()


def _nearest(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    return np.linalg.norm(a[:, None] - b[None], axis=2).min(axis=1)


def test_images_are_uint8_of_the_calibrated_size():
    rng = np.random.default_rng(0)
    c, r = marker_scene(5, rng=rng)
    left, right = render_stereo(CALIB, c, r, rng=rng)
    assert left.shape == right.shape == (720, 1280) and left.dtype == right.dtype == np.uint8


def test_discs_centred_on_projections_in_both_cameras():
    rng = np.random.default_rng(1)
    c, r = marker_scene(15, rng=rng)
    left, right = render_stereo(CALIB, c, r, rng=rng)
    for img, cam in ((left, "left"), (right, "right")):
        b = detect_blobs(img, BlobConfig())
        truth = project_points(CALIB, c, camera=cam)
        assert len(b) == 15
        assert _nearest(truth, b.centroids_px).max() < 0.1


def test_disc_size_follows_distance():
    near = np.array([[0.0, 0.0, 300.0]])
    far = np.array([[0.0, 0.0, 600.0]])
    cfg = RenderConfig(noise_sigma=0.0)
    a_near = detect_blobs(
        render_stereo(CALIB, near, 5.0, rng=np.random.default_rng(0), config=cfg)[0]
    ).area_px[0]
    a_far = detect_blobs(render_stereo(CALIB, far, 5.0, rng=np.random.default_rng(0), config=cfg)[0]).area_px[
        0
    ]
    f = CALIB.K_left[0, 0]
    assert a_near == pytest.approx(np.pi * (f * 5.0 / 300.0 - 0.3) ** 2, rel=0.05)
    assert a_near / a_far == pytest.approx(4.0, rel=0.12)


def test_retro_reflective_disc_is_near_uniform_with_a_soft_edge():
    cfg = RenderConfig(noise_sigma=0.0)
    left, _ = render_stereo(
        CALIB, np.array([[0.0, 0.0, 300.0]]), 6.0, rng=np.random.default_rng(0), config=cfg
    )
    u, v = project_points(CALIB, np.array([[0.0, 0.0, 300.0]]))[0]
    profile = left[int(round(v)), int(round(u)) - 25 : int(round(u)) + 26].astype(float)
    inner = profile[25 - 12 : 25 + 13]
    assert inner.max() - inner.min() < 0.1 * cfg.marker_intensity  # near-uniform interior
    edge = profile[(profile > cfg.background + 10) & (profile < cfg.marker_intensity - 25)]
    assert 1 <= len(edge) <= 6  # anti-aliased: a few intermediate pixels per side, not a hard step


def test_deterministic_per_rng_and_different_across_seeds():
    c, r = marker_scene(10, rng=np.random.default_rng(5))
    a = render_stereo(CALIB, c, r, rng=np.random.default_rng(7), config=STANDARD_NUISANCES)
    b = render_stereo(CALIB, c, r, rng=np.random.default_rng(7), config=STANDARD_NUISANCES)
    d = render_stereo(CALIB, c, r, rng=np.random.default_rng(8), config=STANDARD_NUISANCES)
    np.testing.assert_array_equal(a[0], b[0])
    np.testing.assert_array_equal(a[1], b[1])
    assert not np.array_equal(a[0], d[0])


def test_background_noise_statistics():
    cfg = RenderConfig(background=20.0, noise_sigma=3.0)
    left, right = render_stereo(
        CALIB, np.zeros((0, 3)), np.zeros(0), rng=np.random.default_rng(0), config=cfg
    )
    assert left.mean() == pytest.approx(20.0, abs=0.2)
    assert left.std() == pytest.approx(3.0, rel=0.05)
    assert not np.array_equal(left, right)  # independent noise per camera
    flat = render_stereo(
        CALIB, np.zeros((0, 3)), [], rng=np.random.default_rng(0), config=RenderConfig(noise_sigma=0)
    )
    assert np.all(flat[0] == 12)


def test_visibility_masks_both_or_one_camera():
    c, r = marker_scene(6, rng=np.random.default_rng(2))
    rng = np.random.default_rng
    both = render_stereo(CALIB, c, r, rng=rng(0), visible=np.array([True] * 5 + [False]))
    assert len(detect_blobs(both[0])) == 5 and len(detect_blobs(both[1])) == 5
    per_cam = np.ones((6, 2), bool)
    per_cam[0, 1] = False  # occluded for the right camera only
    one = render_stereo(CALIB, c, r, rng=rng(0), visible=per_cam)
    assert len(detect_blobs(one[0])) == 6 and len(detect_blobs(one[1])) == 5
    with pytest.raises(ValueError, match=r"visible: expected \(6,\) or \(6, 2\) bool"):
        render_stereo(CALIB, c, r, rng=rng(0), visible=np.ones(4, bool))


def test_markers_behind_or_outside_are_skipped():
    pts = np.array([[0.0, 0.0, -300.0], [0.0, 0.0, 2.0], [5000.0, 0.0, 300.0], [0.0, 0.0, 400.0]])
    left, right = render_stereo(CALIB, pts, 5.0, rng=np.random.default_rng(0))
    assert len(detect_blobs(left)) == 1 and len(detect_blobs(right)) == 1


def test_hot_pixels_streaks_glare_and_distractors_are_drawn():
    rng = np.random.default_rng
    clean = RenderConfig(noise_sigma=0.0)
    hot = render_stereo(
        CALIB, np.zeros((0, 3)), [], rng=rng(1), config=RenderConfig(noise_sigma=0.0, hot_pixels=40)
    )
    assert 35 <= np.count_nonzero(hot[0] == 255) <= 40
    streak = render_stereo(
        CALIB, np.zeros((0, 3)), [], rng=rng(2), config=RenderConfig(noise_sigma=0, specular_blobs=1)
    )
    s = detect_blobs(
        streak[0], BlobConfig(min_circularity=0, min_fill=0, min_inertia_ratio=0, reject_border=False)
    )
    assert len(s) == 1 and s.circularity[0] < 0.5 and s.inertia_ratio[0] < 0.1
    glare = render_stereo(
        CALIB, np.zeros((0, 3)), [], rng=rng(3), config=RenderConfig(noise_sigma=0, glare_discs=4)
    )
    assert np.count_nonzero(glare[0] > 200) > 4 * 600
    assert len(detect_blobs(glare[0], BlobConfig())) == 0
    distract = render_stereo(
        CALIB, np.zeros((0, 3)), [], rng=rng(4), config=RenderConfig(noise_sigma=0, distractor_blobs=3)
    )
    assert len(detect_blobs(distract[0])) == 3 and len(detect_blobs(distract[1])) == 3
    assert (
        np.count_nonzero(render_stereo(CALIB, np.zeros((0, 3)), [], rng=rng(0), config=clean)[0] > 200) == 0
    )


def test_nuisances_avoid_markers_unless_told_otherwise():
    c, r = marker_scene(20, rng=np.random.default_rng(9))
    heavy = RenderConfig(glare_discs=6, specular_blobs=6)
    found = []
    for seed in range(4):
        left, _ = render_stereo(CALIB, c, r, rng=np.random.default_rng(seed), config=heavy)
        found.append(len(detect_blobs(left)))
    assert found == [20] * 4
    covered = RenderConfig(glare_discs=6, specular_blobs=6, avoid_markers=False)
    lost = [
        len(detect_blobs(render_stereo(CALIB, c, r, rng=np.random.default_rng(s), config=covered)[0]))
        for s in range(12)
    ]
    assert min(lost) < 20  # some glare lands on markers when placement is free


def test_marker_scene_layout():
    c, r = marker_scene(20, rng=np.random.default_rng(0), depth_mm=400.0)
    assert c.shape == (20, 3) and np.all(r == 4.0)
    d = np.linalg.norm(c[:, None] - c[None], axis=2) + np.eye(20) * 1e9
    assert d.min() >= 14.0
    assert 395 <= c[:, 2].min() and c[:, 2].max() < 440
    with pytest.raises(ValueError, match="cannot place 50 markers"):
        marker_scene(50, rng=np.random.default_rng(0), spread_mm=10.0)


def test_sim_scene_normalises_and_checks():
    s = SimScene(centres_mm=[[0, 0, 400], [1, 2, 410]], radii_mm=4.0)
    assert s.radii_mm.shape == (2,) and s.visible.tolist() == [True, True]
    with pytest.raises(ValueError, match=r"SimScene.visible: expected \(2,\) or \(2, 2\)"):
        SimScene(centres_mm=np.zeros((2, 3)), radii_mm=[1, 1], visible=[True])


@pytest.mark.parametrize(
    "kwargs, match",
    [
        ({"noise_sigma": -1.0}, r"noise_sigma: expected a number 0\.\.255"),
        ({"background": 300.0}, r"background: expected a number 0\.\.255"),
        ({"rim_falloff": 1.0}, "rim_falloff: expected 0 <= value < 1"),
        ({"edge_px": 0.1}, "edge_px: expected >= 0.5"),
        ({"hot_pixels": -2}, "hot_pixels: expected an integer >= 0"),
        ({"glare_discs": 1.5}, "glare_discs: expected an integer >= 0"),
    ],
)
def test_render_config_rules(kwargs, match):
    with pytest.raises(ValueError, match=match):
        RenderConfig(**kwargs)
    with pytest.raises(ValueError, match=r"unknown key\(s\) \['noise'\]"):
        RenderConfig.from_dict({"noise": 1})


def test_project_points_camera_name_checked():
    with pytest.raises(ValueError, match="camera: expected 'left' or 'right'"):
        project_points(CALIB, np.zeros((1, 3)) + [0, 0, 400], camera="middle")
