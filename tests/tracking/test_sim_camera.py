"""tracking/sim/camera.py: rendered marker discs where the calibration projects them, sized by distance,
deterministic per rng, with occlusion and nuisances."""

from __future__ import annotations

import math
from dataclasses import replace

import numpy as np
import pytest

from tracking.blobs import BlobConfig, detect_blobs
from tracking.calibration import simulated_calibration
from tracking.sim.camera import (
    MARKER_APPEARANCES,
    STANDARD_NUISANCES,
    RenderConfig,
    SimScene,
    appearance_config,
    marker_peak,
    marker_scene,
    project_points,
    render_stereo,
    render_stereo_info,
    with_nuisances,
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


# ----------------------------------------------------------------------------------------------------------------
# marker appearances


def _spot(
    config: RenderConfig, *, radius: float = 9.0, peak: float = 200.0, u: float = 40.3, v: float = 39.6
):
    """One marker drawn on an empty background of `config` (no noise), and its truth."""
    from tracking.sim.camera import _draw_marker

    img = np.full((80, 80), int(config.background), np.uint8)
    a = math.radians(config.motion_blur_deg or 0.0)
    blur = (math.cos(a), math.sin(a)) if config.motion_blur_px else None
    _draw_marker(img, u, v, radius, peak, replace(config, noise_sigma=0.0), blur_dir=blur)
    return img


def _moments(img: np.ndarray, background: float):
    w = np.maximum(img.astype(float) - background, 0.0)
    ys, xs = np.mgrid[: img.shape[0], : img.shape[1]]
    m = w.sum()
    cx, cy = (w * xs).sum() / m, (w * ys).sum() / m
    cov = (
        np.array(
            [
                [(w * (xs - cx) ** 2).sum(), (w * (xs - cx) * (ys - cy)).sum()],
                [(w * (xs - cx) * (ys - cy)).sum(), (w * (ys - cy) ** 2).sum()],
            ]
        )
        / m
    )
    return cx, cy, cov


def test_default_appearance_is_todays_render():
    assert MARKER_APPEARANCES["default"] == RenderConfig()
    assert appearance_config("default") is MARKER_APPEARANCES["default"]
    assert appearance_config("soft", noise_sigma=5.0).noise_sigma == 5.0
    with pytest.raises(ValueError, match="marker appearance: expected one of"):
        appearance_config("glossy")


@pytest.mark.parametrize("appearance", ["flat", "saturated", "soft", "defocus"])
@pytest.mark.parametrize("blur", [0.0, 2.0, 6.0])
def test_every_spot_is_centred_on_its_truth(appearance, blur):
    # the intensity centroid of a noise-free spot is the projected centre (the blur streak's midpoint)
    base = {"flat": RenderConfig(), "saturated": MARKER_APPEARANCES["saturated"]}.get(
        appearance, RenderConfig(appearance=appearance, rim_falloff=0.35)
    )
    for deg in (0.0, 35.0, 120.0):
        cfg = replace(base, motion_blur_px=blur, motion_blur_deg=deg)
        cx, cy, cov = _moments(_spot(cfg), cfg.background)
        assert abs(cx - 40.3) < 0.02 and abs(cy - 39.6) < 0.02, (appearance, blur, deg, cx, cy)


def test_motion_blur_stretches_the_spot_along_its_direction():
    still = _moments(_spot(RenderConfig(appearance="defocus")), 12.0)[2]
    for deg in (0.0, 60.0):
        cov = _moments(
            _spot(RenderConfig(appearance="defocus", motion_blur_px=6.0, motion_blur_deg=deg)), 12.0
        )[2]
        d = np.array([math.cos(math.radians(deg)), math.sin(math.radians(deg))])
        along, across = d @ cov @ d, np.array([-d[1], d[0]]) @ cov @ np.array([-d[1], d[0]])
        # a uniform streak of length L adds L^2 / 12 along it (sampled: (n+1)/(n-1) of that), nothing across
        assert along - d @ still @ d == pytest.approx(36.0 / 12.0, rel=0.15)
        assert across == pytest.approx(np.trace(still) / 2, rel=0.05)


def test_defocused_spot_is_gaussian_of_the_configured_width():
    cfg = RenderConfig(appearance="defocus", defocus_frac=0.5)
    cov = _moments(_spot(cfg, radius=8.0, peak=240.0), cfg.background)[2]
    assert np.sqrt(np.diag(cov)) == pytest.approx([4.0, 4.0], rel=0.05)  # sigma = 0.5 * radius


def test_soft_spot_peaks_below_saturation_and_dims_with_distance():
    cfg = MARKER_APPEARANCES["soft"]
    pts = np.array([[0.0, -40.0, 300.0], [0.0, 0.0, 400.0], [0.0, 40.0, 600.0]])
    pair = render_stereo_info(
        CALIB, pts, 5.0, rng=np.random.default_rng(0), config=replace(cfg, noise_sigma=0)
    )
    for truth, img in ((pair.truth_left, pair.left), (pair.truth_right, pair.right)):
        assert np.all((truth.peak >= cfg.min_intensity) & (truth.peak <= cfg.marker_intensity))
        # the same marker (same film) seen nearer is brighter: peaks fall as 1/Z^2 until clipped
        same_film = [marker_peak(cfg, z, 0) for z in (300.0, 400.0, 600.0)]
        assert same_film[0] >= same_film[1] > same_film[2]
        assert img.max() < 255
        u, v = truth.uv_px[1]
        assert img[int(round(v)), int(round(u))] == pytest.approx(truth.peak[1], abs=3)
    # peaks spread over 100-250 across markers (film differs per marker)
    peaks = [marker_peak(cfg, 400.0, i) for i in range(20)]
    assert min(peaks) < 130 and max(peaks) > 220


def test_background_gradient_and_vignetting_levels():
    flat = RenderConfig(noise_sigma=0.0)
    grad = render_stereo(
        CALIB,
        np.zeros((0, 3)),
        [],
        rng=np.random.default_rng(0),
        config=replace(flat, background_gradient=60.0),
    )[0].astype(float)
    assert grad[:, -10:].mean() - grad[:, :10].mean() == pytest.approx(60.0 * 0.985, abs=2.0)  # along +u
    vig = render_stereo(
        CALIB, np.zeros((0, 3)), [], rng=np.random.default_rng(0), config=replace(flat, vignetting=60.0)
    )[0].astype(float)
    assert vig[355:365, 635:645].mean() - vig[:5, :5].mean() == pytest.approx(60.0, abs=2.0)


def test_occluder_bars_cut_the_markers_the_truth_names():
    c, r = marker_scene(12, rng=np.random.default_rng(4))
    cfg = RenderConfig(noise_sigma=0.0, occlusions=3)
    pair = render_stereo_info(CALIB, c, r, rng=np.random.default_rng(1), config=cfg)
    clean = render_stereo_info(CALIB, c, r, rng=np.random.default_rng(1), config=replace(cfg, occlusions=0))
    for truth, img, ref in (
        (pair.truth_left, pair.left, clean.left),
        (pair.truth_right, pair.right, clean.right),
    ):
        assert truth.cut.sum() == 3
        for i in range(len(c)):
            u, v = truth.uv_px[i]
            box = (slice(int(v) - 12, int(v) + 13), slice(int(u) - 12, int(u) + 13))
            darker = np.count_nonzero(img[box].astype(int) < ref[box].astype(int) - 50)
            assert (darker > 3) == bool(truth.cut[i]), (i, darker)


def test_every_named_appearance_renders_and_detects():
    c, r = marker_scene(10, rng=np.random.default_rng(3))
    for name, cfg in MARKER_APPEARANCES.items():
        pair = render_stereo_info(CALIB, c, r, rng=np.random.default_rng(0), config=with_nuisances(cfg))
        for img, truth in ((pair.left, pair.truth_left), (pair.right, pair.truth_right)):
            assert img.dtype == np.uint8 and truth.drawn.all()
            b = detect_blobs(img)
            ok = ~truth.cut
            assert _nearest(truth.uv_px[ok], b.centroids_px).max() < 0.3, name


@pytest.mark.parametrize(
    "kwargs, match",
    [
        ({"appearance": "glossy"}, "appearance: expected one of"),
        ({"min_intensity": 250.0}, "min_intensity: expected None or a number 0..marker_intensity"),
        ({"shoulder_frac": 0.0}, r"shoulder_frac: expected a number 0.05..2"),
        ({"motion_blur_px": -1.0}, r"motion_blur_px: expected 0..50 px"),
        ({"motion_blur_deg": float("nan")}, "motion_blur_deg: expected a finite number"),
        ({"vignetting": 300.0}, r"vignetting: expected a number 0..255"),
        ({"occlusions": -1}, "occlusions: expected an integer >= 0"),
    ],
)
def test_appearance_config_rules(kwargs, match):
    with pytest.raises(ValueError, match=match):
        RenderConfig(**kwargs)


def test_with_nuisances_adds_the_standard_scene():
    cfg = with_nuisances(replace(MARKER_APPEARANCES["soft"], hot_pixels=5))
    assert cfg.hot_pixels == 5 + STANDARD_NUISANCES.hot_pixels and cfg.appearance == "soft"
    assert (
        cfg.specular_blobs == STANDARD_NUISANCES.specular_blobs
        and cfg.glare_discs == STANDARD_NUISANCES.glare_discs
    )
