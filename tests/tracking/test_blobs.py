"""tracking/blobs.py: centroid accuracy on rendered discs with known centres, nuisance rejection, config rules."""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from tracking.blobs import BlobConfig, Blobs, detect_blobs
from tracking.calibration import simulated_calibration
from tracking.sim.camera import (
    STANDARD_NUISANCES,
    RenderConfig,
    _draw_disc,
    _draw_glare,
    _draw_streak,
    marker_scene,
    project_points,
    render_stereo,
)


def _disc_image(centres, radii, *, noise=2.0, seed=0, size=(720, 1280)):
    rng = np.random.default_rng(seed)
    cfg = RenderConfig(noise_sigma=noise)
    img = np.clip(cfg.background + noise * rng.standard_normal(size), 0, 255).astype(np.uint8)
    for (u, v), r in zip(centres, radii, strict=True):
        _draw_disc(img, u, v, r, cfg.marker_intensity, cfg)
    return img


def _match(found: np.ndarray, truth: np.ndarray) -> np.ndarray:
    d = np.linalg.norm(found[:, None, :] - truth[None, :, :], axis=2)
    return d.min(axis=0)


def test_subpixel_centroids_of_rendered_discs_within_0p1_px():
    rng = np.random.default_rng(3)
    n = 20
    grid = np.array([(150 + 230 * (i % 5), 120 + 160 * (i // 5)) for i in range(n)], dtype=float)
    centres = grid + rng.uniform(-0.5, 0.5, (n, 2))
    radii = rng.uniform(3.0, 15.0, n)
    img = _disc_image(centres, radii, noise=2.0, seed=1)
    blobs = detect_blobs(img, BlobConfig())
    assert len(blobs) == n
    err = _match(blobs.centroids_px, centres)
    assert err.max() < 0.1, err
    assert np.sqrt(np.mean(err**2)) < 0.05


def test_area_circularity_fill_of_a_disc():
    img = _disc_image([(200.3, 150.7)], [10.0], noise=0.0)
    b = detect_blobs(img, BlobConfig())
    assert len(b) == 1
    # auto: cut at half the disc's height above the background, the middle of its 1-px edge ramp: radius ~10
    assert b.area_px[0] == pytest.approx(np.pi * 10.0**2, rel=0.03)
    assert 0.97 < b.circularity[0] <= 1.0 and b.inertia_ratio[0] > 0.97
    assert 0.85 < b.fill[0] <= 1.0
    assert b.radius_px[0] == pytest.approx(10.0, abs=0.7)
    assert b.peak[0] == pytest.approx(235.0, abs=3.0) and b.background[0] == pytest.approx(12.0, abs=0.5)
    # fixed: pixels >= 200 of a 235 disc on 12 with a 1-px ramp: radius ~ 10 - 0.31
    f = detect_blobs(img, BlobConfig(threshold_mode="fixed", threshold=200))
    assert f.area_px[0] == pytest.approx(np.pi * 9.69**2, rel=0.05)
    np.testing.assert_allclose(f.centroids_px, b.centroids_px, atol=0.02)  # the same weighted centroid


def test_hot_pixels_alone_give_no_blob():
    rng = np.random.default_rng(0)
    img = np.full((480, 640), 12, np.uint8)
    img[rng.integers(0, 480, 200), rng.integers(0, 640, 200)] = 255
    assert len(detect_blobs(img, BlobConfig())) == 0


def test_hot_pixels_are_blobs_when_the_area_filter_is_off():
    # the rejection above is the area filter's doing, not an accident of thresholding
    img = np.full((100, 100), 12, np.uint8)
    img[[20, 20, 21, 21], [30, 31, 30, 31]] = 255
    loose = BlobConfig(min_area_px=1, min_circularity=0, min_fill=0)
    assert len(detect_blobs(img, loose)) == 1
    assert len(detect_blobs(img, BlobConfig())) == 0


def test_specular_streak_rejected_by_circularity_and_fill():
    cfg = RenderConfig(noise_sigma=0)
    for seed in range(10):
        img = np.full((720, 1280), 12, np.uint8)
        _draw_streak(img, np.random.default_rng(seed), cfg, None)
        assert len(detect_blobs(img, BlobConfig())) == 0, seed
        rejected = detect_blobs(img, BlobConfig(reject_border=False)).rejected
        assert set(rejected.reason) <= {"inertia", "circularity", "fill", "small"}, rejected.reason
        assert {"inertia", "circularity", "fill"} & set(rejected.reason), rejected.reason
        loose = detect_blobs(
            img, BlobConfig(min_circularity=0, min_fill=0, min_inertia_ratio=0, reject_border=False)
        )
        assert len(loose) >= 1 and loose.circularity.max() < 0.7 and loose.fill.max() < 0.6
        assert loose.inertia_ratio.max() < 0.1


def test_glare_discs_rejected():
    cfg = RenderConfig(noise_sigma=0)
    for seed in range(16):
        img = np.full((720, 1280), 12, np.uint8)
        _draw_glare(img, np.random.default_rng(seed), cfg, np.array([[640.0, 360.0, 1.0]]))
        found = detect_blobs(img, BlobConfig())
        assert len(found) == 0, (seed, found)


def test_blob_touching_the_border_is_rejected_unless_allowed():
    img = _disc_image([(3.0, 200.0)], [8.0], noise=0.0)
    assert len(detect_blobs(img, BlobConfig())) == 0
    assert len(detect_blobs(img, BlobConfig(reject_border=False, min_fill=0.3, min_circularity=0.3))) == 1


def test_standard_scene_finds_every_marker_and_nothing_else():
    calib = simulated_calibration()
    for seed in range(5):
        rng = np.random.default_rng(seed)
        centres, radii = marker_scene(20, rng=rng)
        left, right = render_stereo(calib, centres, radii, rng=rng, config=STANDARD_NUISANCES)
        for img, cam in ((left, "left"), (right, "right")):
            truth = project_points(calib, centres, camera=cam)
            b = detect_blobs(img, BlobConfig())
            assert len(b) == 20, (seed, cam, len(b))
            assert _match(b.centroids_px, truth).max() < 0.1
            assert _match(truth, b.centroids_px).max() < 0.1  # every blob is a marker


@settings(max_examples=25, deadline=None)
@given(dx=st.integers(-40, 40), dy=st.integers(-40, 40), u=st.floats(0, 1), v=st.floats(0, 1))
def test_centroids_shift_exactly_with_the_image(dx, dy, u, v):
    base = _disc_image([(100 + u, 100 + v)], [6.0], noise=0.0, size=(200, 200))
    shifted = np.full_like(base, 12)
    shifted[max(dy, 0) : 200 + min(dy, 0), max(dx, 0) : 200 + min(dx, 0)] = base[
        max(-dy, 0) : 200 - max(dy, 0), max(-dx, 0) : 200 - max(dx, 0)
    ]
    a, b = detect_blobs(base), detect_blobs(shifted)
    assert len(a) == len(b) == 1
    np.testing.assert_allclose(b.centroids_px[0] - a.centroids_px[0], [dx, dy], atol=1e-5)  # float32 sums


def test_empty_image_gives_empty_blobs():
    b = detect_blobs(np.zeros((50, 60), np.uint8))
    assert len(b) == 0 and b.centroids_px.shape == (0, 2)


@pytest.mark.parametrize(
    "image, match",
    [
        (np.zeros((10, 10), np.float32), "uint8"),
        (np.zeros((10, 10, 3), np.uint8), r"\(H, W\) uint8"),
        ([[0, 1]], "uint8"),
    ],
)
def test_image_must_be_2d_uint8(image, match):
    with pytest.raises(ValueError, match=match):
        detect_blobs(image)


@pytest.mark.parametrize(
    "kwargs, match",
    [
        ({"threshold": 256}, r"threshold: expected 0\.\.255"),
        ({"threshold": -1}, r"threshold: expected 0\.\.255"),
        ({"threshold": 12.5}, "threshold: expected an integer"),
        ({"threshold": "200"}, "threshold: expected an integer"),
        ({"reject_border": "yes"}, "reject_border: expected true or false"),
        ({"min_area_px": -1.0}, "min_area_px: expected a finite number >= 0"),
        ({"max_area_px": float("nan")}, "max_area_px: expected a finite number"),
        ({"min_area_px": 50.0, "max_area_px": 10.0}, "max_area_px: expected >= min_area_px"),
        ({"min_circularity": 0.9, "max_circularity": 0.8}, "max_circularity: expected >= min_circularity"),
        ({"min_fill": 1.5}, r"min_fill: expected 0\.\.1"),
        ({"margin_px": -1}, r"margin_px: expected an integer 0\.\.50"),
        ({"max_blobs": 0}, "max_blobs: expected an integer >= 1"),
    ],
)
def test_config_rules(kwargs, match):
    with pytest.raises(ValueError, match=match):
        BlobConfig(**kwargs)


def test_integral_floats_from_a_gui_slider_become_ints():
    cfg = BlobConfig(threshold=180.0, margin_px=3.0)
    assert cfg.threshold == 180 and isinstance(cfg.threshold, int) and cfg.margin_px == 3


def test_config_from_dict_rejects_unknown_keys():
    assert BlobConfig.from_dict({"threshold": 180}).threshold == 180
    with pytest.raises(ValueError, match=r"unknown key\(s\) \['thresh'\]"):
        BlobConfig.from_dict({"thresh": 180})


def test_blobs_length_checked():
    with pytest.raises(ValueError, match="Blobs.area_px: expected 2 values"):
        Blobs(np.zeros((2, 2)), np.zeros(3), np.zeros(2), np.zeros(2))
    assert len(Blobs.from_points(np.zeros((3, 2)))) == 3


def test_diagonal_neighbour_inside_the_window_does_not_bias_the_centroid():
    # the discs' bounding boxes (plus margin) overlap at the corners: without masking each pulls ~0.4 px
    c1 = np.array([40.3, 40.6])
    c2 = c1 + [13.0, 13.0]
    img = _disc_image([c1, c2], [8.0, 8.0], noise=2.0, size=(100, 140))
    b = detect_blobs(img)
    assert len(b) == 2
    assert _match(b.centroids_px, np.array([c1, c2])).max() < 0.05


def test_centroids_on_a_sloping_background():
    # skin glowing under IR: background rising from 20 to 150 across the frame
    rng = np.random.default_rng(0)
    h, w = 400, 800
    background = np.linspace(20, 150, w)[None, :] * np.ones((h, 1))
    img = np.clip(background + 2 * rng.standard_normal((h, w)), 0, 255).astype(np.uint8)
    centres = np.array([[60 + 90 * i + rng.uniform(), 100 + 200 * (i % 2) + rng.uniform()] for i in range(8)])
    flat = RenderConfig(background=0.0)
    for c in centres:
        _draw_disc(img, c[0], c[1], 6.0, 240.0, flat)
    b = detect_blobs(img)
    assert len(b) == 8
    assert _match(b.centroids_px, centres).max() < 0.06
