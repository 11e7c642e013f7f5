"""tracking/blobs.py: centroid accuracy on rendered discs with known centres, nuisance rejection, config rules."""

from __future__ import annotations

from dataclasses import replace

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from app.bench.optics import evaluate_appearance
from tracking.blobs import (
    REASONS,
    BlobConfig,
    Blobs,
    cut_levels,
    detect_blobs,
    detect_blobs_in_windows,
    frame_stats,
    tune_from_frame,
)
from tracking.calibration import simulated_calibration
from tracking.sim.camera import (
    MARKER_APPEARANCES,
    STANDARD_NUISANCES,
    RenderConfig,
    _draw_disc,
    _draw_glare,
    _draw_streak,
    marker_scene,
    project_points,
    render_stereo,
    render_stereo_info,
    with_nuisances,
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
    np.testing.assert_allclose(b.centroids_px[0] - a.centroids_px[0], [dx, dy], atol=5e-5)  # float32 sums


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
    # the brightest (x > 500, background > 100) clip at 255 more on their bright side: ~0.05 px in the image
    assert _match(b.centroids_px, centres).max() < 0.07
    assert _match(b.centroids_px, centres[centres[:, 0] < 500]).max() < 0.03


# ----------------------------------------------------------------------------------------------------------------
# the appearance family: defaults only (THE RULE: the defaults hold on every model, not the one they were tuned on)

AIMED = [n for n in MARKER_APPEARANCES if n != "soft-noisy"]  # soft-noisy: beyond the information limit


@pytest.mark.parametrize("name", AIMED)
def test_defaults_find_every_unhidden_marker_accurately_and_nothing_else(name):
    calib = simulated_calibration()
    errors, found, total = [], 0, 0
    for seed in range(3):
        rng = np.random.default_rng(seed)
        centres, radii = marker_scene(20, rng=rng, radius_mm=(3.0, 4.0, 5.0)[seed])
        pair = render_stereo_info(
            calib, centres, radii, rng=rng, config=with_nuisances(MARKER_APPEARANCES[name])
        )
        for img, truth in ((pair.left, pair.truth_left), (pair.right, pair.truth_right)):
            b = detect_blobs(img)
            ok = truth.drawn & ~truth.cut
            d = _match(b.centroids_px, truth.uv_px[ok])
            total += int(ok.sum())
            found += int(np.sum(d < 0.5))
            errors.extend(d[d < 0.5])
            # every blob is a marker (hot pixels, streaks and glare are all rejected, with a reason)
            near = _match(truth.uv_px[truth.drawn], b.centroids_px)
            assert near.max() < 3.0, (name, seed)
            assert not np.any(b.touching[near < 0.5]) or name == "occluded"
            assert len(b.rejected) > 0 and set(b.rejected.reason) <= set(REASONS)
    assert found / total >= 0.995, (name, found, total)
    assert np.sqrt(np.mean(np.square(errors))) <= 0.05, name


def test_soft_noisy_is_at_the_information_limit():
    # dim soft spots (peaks 100-250) under noise sigma 8: centroid RMS ~0.05 px (Cramer-Rao ~0.04-0.06 for the
    # dimmest); every marker is still found and nothing else
    row = evaluate_appearance("soft-noisy", seeds=3)
    assert row.found == row.markers and row.spurious == 0
    assert 0.03 < row.centroid_rms_px < 0.07


def test_auto_cut_at_the_same_fraction_of_a_dim_and_a_saturated_marker():
    img = np.full((200, 400), 12, np.uint8)
    dim, bright = RenderConfig(appearance="soft", rim_falloff=0.0), MARKER_APPEARANCES["saturated"]
    _draw_disc_like(img, dim, 100.3, 100.6, 10.0, 95.0)
    _draw_disc_like(img, bright, 300.7, 100.2, 10.0, 255.0)
    b = detect_blobs(img)
    assert len(b) == 2
    order = np.argsort(b.centroids_px[:, 0])
    # both regions are ~ the disc (half height is at the radius for both profiles), whatever the peak
    np.testing.assert_allclose(b.area_px[order], np.pi * 10.0**2, rtol=0.08)
    assert b.peak[order][0] < 110 and b.peak[order][1] > 250
    # a fixed cut tuned to the bright one misses the dim one; one tuned to the dim one is off on the bright one
    assert len(detect_blobs(img, BlobConfig(threshold_mode="fixed", threshold=200))) == 1
    f = detect_blobs(img, BlobConfig(threshold_mode="fixed", threshold=40))
    assert len(f) == 2 and f.area_px.max() > 1.15 * np.pi * 10.0**2


def _draw_disc_like(img, cfg, u, v, r, peak):
    from tracking.sim.camera import _draw_marker

    _draw_marker(img, u, v, r, peak, replace(cfg, background=12.0, noise_sigma=0.0))


def test_rejected_regions_say_why():
    img = np.full((300, 600), 12, np.uint8)
    cfg = RenderConfig(noise_sigma=0)
    _draw_streak(img, np.random.default_rng(1), cfg, np.array([[450.0, 150.0, 40.0]]))
    img[20, 20] = 255  # hot pixel
    _draw_disc(img, 450.0, 150.0, 8.0, 235.0, cfg)  # a marker
    _draw_disc(img, 520.0, 250.0, 45.0, 240.0, cfg)  # glare too big to be a marker
    b = detect_blobs(img, BlobConfig(reject_border=False))
    assert len(b) == 1 and np.allclose(b.centroids_px[0], [450.0, 150.0], atol=0.05)
    reasons = b.rejected.counts()
    assert reasons.get("small", 0) >= 1  # the hot pixel
    assert reasons.get("large", 0) >= 1  # the glare
    assert {"inertia", "circularity", "fill"} & set(reasons)  # the streak
    assert len(b.rejected.centroids_px) == len(b.rejected.reason) == len(b.rejected.area_px)


def test_touching_markers_are_flagged_and_isolated_ones_are_not():
    # a pair whose soft edges meet (gap 1 px), a pair 6 px apart, and a lone marker
    img = _disc_image([(80.0, 60.0), (99.0, 60.0), (180.0, 60.0), (205.0, 60.0), (300.0, 60.0)], [9.0] * 5)
    b = detect_blobs(img)
    order = np.argsort(b.centroids_px[:, 0])
    flags = b.touching[order].tolist()
    assert len(b) == 5
    assert flags == [True, True, False, False, False], flags
    # the close pair's centroids stay near their truth (their light is kept apart) ...
    assert _match(b.centroids_px, np.array([[180.0, 60.0], [205.0, 60.0]])).max() < 0.05


def test_discs_merged_into_one_region_are_rejected_not_centred_between():
    img = _disc_image([(100.0, 60.0), (112.0, 60.0)], [8.0, 8.0], noise=1.0)
    b = detect_blobs(img)
    assert len(b) == 0 and b.rejected.reason[0] in ("inertia", "circularity", "fill")


@pytest.mark.parametrize("name", ["default", "saturated", "soft", "defocus", "blur", "harsh"])
def test_markers_cut_by_the_needle_are_flagged_rejected_or_still_accurate(name):
    calib = simulated_calibration()
    cfg = replace(with_nuisances(MARKER_APPEARANCES[name]), occlusions=4)
    cut, flagged, worst = 0, 0, 0.0
    for seed in range(3):
        rng = np.random.default_rng(seed)
        centres, radii = marker_scene(20, rng=rng, radius_mm=(3.0, 4.0, 5.0)[seed])
        pair = render_stereo_info(calib, centres, radii, rng=rng, config=cfg)
        for img, truth in ((pair.left, pair.truth_left), (pair.right, pair.truth_right)):
            b = detect_blobs(img)
            for i in np.flatnonzero(truth.cut):
                cut += 1
                d = np.linalg.norm(b.centroids_px - truth.uv_px[i], axis=1) if len(b) else np.array([np.inf])
                j = int(np.argmin(d))
                if d[j] > 3.0 or b.touching[j]:
                    flagged += 1  # rejected (nothing reported there) or flagged
                else:
                    worst = max(worst, float(d[j]))
    assert cut == 24
    assert flagged >= 0.75 * cut, (flagged, cut)
    assert worst < 0.5, worst  # reported unflagged only when (still nearly) right


def test_a_hot_pixel_on_a_dim_marker_does_not_pull_its_centroid():
    img = np.full((100, 100), 12, np.uint8)
    cfg = RenderConfig(appearance="soft", rim_falloff=0.35, noise_sigma=0)
    _draw_disc_like(img, cfg, 50.3, 49.6, 7.0, 110.0)
    clean = detect_blobs(img).centroids_px[0]
    img[49, 55] = 255  # 5 px off centre, on the spot
    hot = detect_blobs(img)
    assert len(hot) == 1
    assert np.linalg.norm(hot.centroids_px[0] - clean) < 0.01  # 0.11 px without the despeckle


@pytest.mark.parametrize("name", ["default", "soft", "defocus", "vignette"])
def test_window_refinement_agrees_with_the_full_frame(name):
    calib = simulated_calibration()
    rng = np.random.default_rng(7)
    centres, radii = marker_scene(15, rng=rng)
    img, _ = render_stereo(calib, centres, radii, rng=rng, config=with_nuisances(MARKER_APPEARANCES[name]))
    full = detect_blobs(img)
    reach = 2 * full.weight_radius_px - np.sqrt(full.area_px / np.pi)
    shifted = full.centroids_px + [1.3, -0.8]  # a prediction off by a move
    win, index = detect_blobs_in_windows(img, shifted, reach, noise_sigma=full.noise_sigma)
    np.testing.assert_array_equal(index, np.arange(len(full)))
    # the same regions; the windows' backgrounds come from other pixels: within the aim (0.05 px)
    np.testing.assert_allclose(win.centroids_px, full.centroids_px, atol=0.05)
    # a window with nothing in it reports "no region", not a blob
    empty, idx = detect_blobs_in_windows(img, np.array([[30.0, 30.0]]), np.array([12.0]))
    assert (
        len(empty) == 0
        and len(idx) == 0
        and empty.rejected.reason in (("no region",), ("faint",), ("small",))
    )


def test_noise_and_background_measured_from_the_frame():
    for sigma, grad in ((1.0, 0.0), (5.0, 60.0), (8.0, 0.0)):
        img, _ = render_stereo(
            simulated_calibration(),
            np.zeros((0, 3)),
            [],
            rng=np.random.default_rng(0),
            config=RenderConfig(noise_sigma=sigma, background_gradient=grad),
        )
        stats, bg_map = frame_stats(img)
        assert stats.noise_sigma == pytest.approx(sigma, rel=0.15)  # the gradient is not taken for noise
        assert (bg_map is None) == (grad == 0.0)
        if bg_map is not None:
            assert np.abs(bg_map.astype(float) - img.astype(float)).mean() < sigma


@pytest.mark.parametrize(
    "kwargs, match",
    [
        ({"threshold_mode": "otsu"}, "threshold_mode: expected one of"),
        ({"cut_fraction": 0.99}, r"cut_fraction: expected 0.05..0.95"),
        ({"min_inertia_ratio": 1.5}, r"min_inertia_ratio: expected 0..1"),
        ({"max_asymmetry": -1.0}, "max_asymmetry: expected a finite number >= 0"),
    ],
)
def test_new_config_rules(kwargs, match):
    with pytest.raises(ValueError, match=match):
        BlobConfig(**kwargs)


# ----------------------------------------------------------------------------------------------------------------
# the camera check's auto-tune (tune_from_frame) and the cut levels it shows


def _pair_with_truth(name, seed):
    rng = np.random.default_rng(seed)
    centres, radii = marker_scene(20, rng=rng, radius_mm=(3.0, 4.0, 5.0)[seed % 3])
    return render_stereo_info(
        simulated_calibration(), centres, radii, rng=rng, config=with_nuisances(MARKER_APPEARANCES[name])
    )


def _found_and_spurious(pair, config):
    found = total = spurious = 0
    for img, truth in ((pair.left, pair.truth_left), (pair.right, pair.truth_right)):
        b = detect_blobs(img, config)
        ok = truth.drawn & ~truth.cut
        total += int(ok.sum())
        found += int(np.sum(_match(b.centroids_px, truth.uv_px[ok]) < 0.5))
        if len(b):
            spurious += int(np.sum(_match(truth.uv_px[truth.drawn], b.centroids_px) > 3.0))
    return found, total, spurious


TUNE_CASES = [(n, "auto") for n in AIMED] + [
    (n, "fixed") for n in ("saturated", "soft", "defocus", "gradient")
]


@pytest.mark.parametrize(("name", "mode"), TUNE_CASES)
def test_auto_tune_keeps_every_marker_and_admits_nothing_else(name, mode):
    pair = _pair_with_truth(name, 1)
    start = BlobConfig(threshold_mode=mode)
    tuned, report = tune_from_frame((pair.left, pair.right), start)
    found, total, spurious = _found_and_spurious(pair, tuned)
    assert (found, spurious) == (total, 0), (name, mode, report.text())
    assert tuned.threshold_mode == mode
    # area limits now follow this frame's markers (with margin), and the report names every change
    assert tuned.min_area_px > start.min_area_px and tuned.max_area_px < start.max_area_px
    changed = {f for f, _, _ in report.changes}
    assert {"min_area_px", "max_area_px"} <= changed
    assert all(getattr(start, f) == old and getattr(tuned, f) == new for f, old, new in report.changes)
    assert ("threshold" in changed) == (mode == "fixed")  # a fixed threshold only in fixed mode
    # shape limits are never tightened
    assert tuned.min_circularity <= start.min_circularity and tuned.min_fill <= start.min_fill
    assert tuned.min_inertia_ratio <= start.min_inertia_ratio
    # tuned from one frame, its area limits hold on another frame of the same appearance (markers 1 mm larger);
    # in mode auto everything holds (a fixed cut set at this frame's dimmest marker may miss a dimmer one)
    other = _pair_with_truth(name, 2)
    found, total, spurious = _found_and_spurious(other, tuned)
    if mode == "auto":
        assert (found, spurious) == (total, 0), (name, found, total, spurious)
    else:
        assert spurious == 0


def test_auto_tune_repairs_a_fixed_threshold_tuned_to_another_camera():
    # the new user: soft markers peaking 100-250 with the fixed cut at 200 finds a few; auto-tune finds all
    pair = _pair_with_truth("soft", 0)
    start = BlobConfig(threshold_mode="fixed", threshold=200)
    before, total, _ = _found_and_spurious(pair, start)
    assert before < total / 2, "precondition: the fixed cut misses most soft markers"
    tuned, report = tune_from_frame((pair.left, pair.right), start)
    assert tuned.threshold < 100 and any(f == "threshold" for f, _, _ in report.changes)
    found, total, spurious = _found_and_spurious(pair, tuned)
    assert (found, spurious) == (total, 0), report.text()
    assert "threshold 200 -> " in report.text()


def test_auto_tune_of_an_empty_frame_changes_nothing():
    img = np.full((240, 320), 12, np.uint8)
    tuned, report = tune_from_frame((img, img))
    assert tuned == BlobConfig() and report.changes == () and "no blob" in report.text()


def test_cut_levels_and_candidate_level():
    img = np.full((200, 400), 12, np.uint8)
    _draw_disc_like(img, RenderConfig(appearance="soft", rim_falloff=0.0), 100.3, 100.6, 10.0, 95.0)
    _draw_disc_like(img, MARKER_APPEARANCES["saturated"], 300.7, 100.2, 10.0, 255.0)
    b = detect_blobs(img)
    cuts = cut_levels(b, BlobConfig())
    np.testing.assert_allclose(cuts, b.background + 0.5 * (b.peak - b.background))
    assert sorted(np.round(cuts, -1)) == [50.0, 130.0]  # half of 12..95 and of 12..255: one cut per blob
    assert (cut_levels(b, BlobConfig(threshold_mode="fixed", threshold=77)) == 77.0).all()
    stats, _ = frame_stats(img)
    assert stats.candidate_level == pytest.approx(stats.background + stats.seed_level, abs=1.0)
