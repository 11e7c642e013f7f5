"""tracking/stereo.py: rectification, exact triangulation, depth noise vs prediction, matching with distractors."""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import assume, given, settings
from hypothesis import strategies as st

from app.bench.optics import evaluate_appearance
from tracking.blobs import BlobConfig, Blobs, detect_blobs
from tracking.calibration import simulated_calibration
from tracking.sim.camera import (
    MARKER_APPEARANCES,
    STANDARD_NUISANCES,
    RenderConfig,
    marker_scene,
    project_points,
    render_stereo,
    with_nuisances,
)
from tracking.stereo import (
    StereoConfig,
    StereoPoints,
    StereoRig,
    WindowConfig,
    match_and_triangulate,
    track_stereo,
    triangulate_pairs,
)

CALIB = simulated_calibration()
RIG = StereoRig.from_calibration(CALIB)


def _blobs_of(points_mm: np.ndarray, camera: str) -> Blobs:
    return Blobs.from_points(project_points(CALIB, points_mm, camera=camera))


def _nearest(points: np.ndarray, truth: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    d = np.linalg.norm(points[:, None, :] - truth[None, :, :], axis=2)
    return d.min(axis=1), d.argmin(axis=1)


def test_rig_geometry():
    assert RIG.baseline_mm == pytest.approx(65.0, rel=1e-6)
    assert 880 < RIG.focal_px < 940
    # a point at 400 mm: disparity f B / Z
    assert RIG.disparity_for_depth(400.0) == pytest.approx(RIG.focal_px * 65.0 / 400.0, rel=1e-6)


def test_rectified_rows_agree_for_true_projections():
    rng = np.random.default_rng(0)
    pts = np.column_stack([rng.uniform(-150, 150, 50), rng.uniform(-100, 100, 50), rng.uniform(250, 800, 50)])
    yl = RIG.rectify(project_points(CALIB, pts, camera="left"), camera="left")[:, 1]
    yr = RIG.rectify(project_points(CALIB, pts, camera="right"), camera="right")[:, 1]
    assert np.abs(yl - yr).max() < 1e-3


@settings(max_examples=30, deadline=None)
@given(
    x=st.floats(-120, 120),
    y=st.floats(-90, 90),
    z=st.floats(250, 900),
    n=st.integers(1, 6),
    seed=st.integers(0, 99),
)
def test_exact_projections_triangulate_exactly(x, y, z, n, seed):
    rng = np.random.default_rng(seed)
    pts = np.array([x, y, z]) + rng.uniform(-40, 40, (n, 3)) * [1, 1, 0.5]
    # Two points on (nearly) one ray of a camera would be one blob in its image: either match is then as good
    # (hypothesis found x=-21, y=56, z=250, n=5, seed=86: two points 0.06 px apart in the right image).
    for cam in ("left", "right"):
        uv = project_points(CALIB, pts, camera=cam)
        gaps = np.linalg.norm(uv[:, None] - uv[None], axis=2) + np.eye(n) * 1e9
        assume(gaps.min() > 2.0)
    res = match_and_triangulate(RIG, _blobs_of(pts, "left"), _blobs_of(pts, "right"), StereoConfig())
    if len(res) == n:
        np.testing.assert_allclose(res.points_mm, pts[res.left_index], atol=1e-4)
        assert res.reprojection_px.max() < 1e-4
        np.testing.assert_array_equal(res.left_index, res.right_index)  # same order in both blob lists
    else:
        # only points sharing an epipolar band (ambiguous) or outside the image may be lost; never wrong ones
        np.testing.assert_allclose(res.points_mm, pts[res.left_index], atol=1e-4)


def test_triangulate_pairs_dlt_agrees():
    pts = np.array([[10.0, -20.0, 380.0], [-40.0, 30.0, 520.0]])
    out = triangulate_pairs(
        RIG, project_points(CALIB, pts, camera="left"), project_points(CALIB, pts, camera="right")
    )
    np.testing.assert_allclose(out, pts, atol=1e-6)


def test_same_row_ambiguity_resolved_by_ordering():
    # two markers on the same epipolar line, same depth: the epipolar cost alone is a tie
    pts = np.array([[-15.0, 0.0, 400.0], [25.0, 0.0, 400.0], [0.0, 40.0, 420.0]])
    left = _blobs_of(pts, "left")
    right = _blobs_of(pts[::-1], "right")  # reversed order in the right list
    res = match_and_triangulate(RIG, left, right, StereoConfig())
    assert len(res) == 3
    np.testing.assert_array_equal(res.right_index, 2 - res.left_index)
    np.testing.assert_allclose(res.points_mm, pts[res.left_index], atol=1e-3)


def test_depth_error_at_400mm_within_2x_of_disparity_noise_prediction():
    """dZ = Z^2 / (f B) * sigma_d, with sigma_d the measured disparity noise of the detector on noisy frames."""
    render = RenderConfig(noise_sigma=6.0)
    rng = np.random.default_rng(11)
    centres, radii = marker_scene(12, rng=rng, depth_mm=400.0, spread_mm=50.0, radius_mm=3.0)
    rl_true = RIG.rectify(project_points(CALIB, centres, camera="left"), camera="left")
    rr_true = RIG.rectify(project_points(CALIB, centres, camera="right"), camera="right")
    d_true = rl_true[:, 0] - rr_true[:, 0]
    d_err, z_err, err3 = [], [], []
    for k in range(30):
        left, right = render_stereo(CALIB, centres, radii, rng=np.random.default_rng(k), config=render)
        res = match_and_triangulate(RIG, detect_blobs(left), detect_blobs(right), StereoConfig())
        dist, idx = _nearest(res.points_mm, centres)
        assert len(res) == len(centres) and dist.max() < 2.0
        d_err.append(res.disparity_px - d_true[idx])
        # depth along the rectified axis (the direction the disparity measures)
        z_meas = (res.points_mm @ RIG.R1.T)[:, 2]
        z_true = (centres[idx] @ RIG.R1.T)[:, 2]
        z_err.append(z_meas - z_true)
        err3.append(dist)
    d_err, z_err, err3 = np.concatenate(d_err), np.concatenate(z_err), np.concatenate(err3)
    sigma_d = d_err.std()
    z = (centres @ RIG.R1.T)[:, 2]
    predicted = np.mean(z**2) / (RIG.focal_px * RIG.baseline_mm) * sigma_d
    measured = np.sqrt(np.mean(z_err**2))
    assert sigma_d > 0.005  # the noise is real, so the comparison means something
    assert predicted / 2 < measured < 2 * predicted, (measured, predicted, sigma_d)
    # depth dominates the 3-D error (lateral error is ~ Z/f * centroid noise, far smaller)
    assert np.sqrt(np.mean(err3**2)) < 1.5 * measured + 0.02


def test_twenty_markers_and_five_distractors_matched_correctly():
    render = RenderConfig(distractor_blobs=5, hot_pixels=10)
    for seed in range(8):
        rng = np.random.default_rng(100 + seed)
        centres, radii = marker_scene(20, rng=rng)
        left, right = render_stereo(CALIB, centres, radii, rng=rng, config=render)
        bl, br = detect_blobs(left), detect_blobs(right)
        assert len(bl) == len(br) == 25, (
            seed
        )  # the distractors pass the blob filters: stereo must reject them
        truth_l = project_points(CALIB, centres, camera="left")
        truth_r = project_points(CALIB, centres, camera="right")
        # which blob is which marker (or -1 = distractor), per image
        lab_l = np.where(
            _nearest(bl.centroids_px, truth_l)[0] < 0.5, _nearest(bl.centroids_px, truth_l)[1], -1
        )
        lab_r = np.where(
            _nearest(br.centroids_px, truth_r)[0] < 0.5, _nearest(br.centroids_px, truth_r)[1], -1
        )
        res = match_and_triangulate(RIG, bl, br, StereoConfig.for_depth_range(RIG, 250.0, 800.0))
        ml, mr = lab_l[res.left_index], lab_r[res.right_index]
        marker_pairs = (ml >= 0) & (mr >= 0)
        assert np.all(ml[marker_pairs] == mr[marker_pairs]), seed  # no marker matched to another marker
        assert sorted(ml[marker_pairs]) == list(range(20)), seed  # every marker found once
        assert not np.any((ml >= 0) != (mr >= 0)), seed  # no marker paired with a distractor
        dist, _ = _nearest(res.points_mm[marker_pairs], centres)
        assert dist.max() < 1.0


def test_no_spurious_point_in_the_standard_scene():
    for seed in range(6):
        rng = np.random.default_rng(200 + seed)
        centres, radii = marker_scene(20, rng=rng)
        left, right = render_stereo(CALIB, centres, radii, rng=rng, config=STANDARD_NUISANCES)
        res = match_and_triangulate(RIG, detect_blobs(left, BlobConfig()), detect_blobs(right, BlobConfig()))
        dist, idx = _nearest(res.points_mm, centres)
        assert len(res) == 20, seed
        assert dist.max() < 0.5, seed
        assert len(set(idx)) == 20


def test_reprojection_gate_rejects_an_inconsistent_pair():
    pts = np.array([[0.0, 0.0, 400.0]])
    uv_r = project_points(CALIB, pts, camera="right") + [0.0, 1.6]  # off the epipolar line by ~1.6 px
    left, right = _blobs_of(pts, "left"), Blobs.from_points(uv_r)
    assert len(match_and_triangulate(RIG, left, right, StereoConfig(max_epipolar_px=2.0))) == 1
    res = match_and_triangulate(RIG, left, right, StereoConfig(max_epipolar_px=2.0, max_reprojection_px=0.5))
    assert len(res) == 0
    assert len(match_and_triangulate(RIG, left, right, StereoConfig(max_epipolar_px=1.0))) == 0


def test_disparity_range_gates_depth():
    pts = np.array([[0.0, 0.0, 300.0], [0.0, 30.0, 1500.0]])
    cfg = StereoConfig.for_depth_range(RIG, 200.0, 1000.0)
    res = match_and_triangulate(RIG, _blobs_of(pts, "left"), _blobs_of(pts, "right"), cfg)
    assert len(res) == 1 and res.points_mm[0, 2] == pytest.approx(300.0, abs=1e-3)


def test_empty_inputs():
    pts = np.array([[0.0, 0.0, 400.0]])
    assert len(match_and_triangulate(RIG, Blobs.empty(), _blobs_of(pts, "right"))) == 0
    assert len(match_and_triangulate(RIG, _blobs_of(pts, "left"), Blobs.empty())) == 0
    e = StereoPoints.empty()
    assert e.points_mm.shape == (0, 3) and e.left_index.dtype == np.int64


@pytest.mark.parametrize(
    "kwargs, match",
    [
        ({"min_disparity_px": -1.0}, "min_disparity_px: expected >= 0"),
        (
            {"min_disparity_px": 100.0, "max_disparity_px": 50.0},
            "max_disparity_px: expected > min_disparity_px",
        ),
        ({"max_epipolar_px": 0.0}, "max_epipolar_px: expected > 0"),
        ({"max_reprojection_px": -2.0}, "max_reprojection_px: expected > 0"),
        ({"max_epipolar_px": float("inf")}, "max_epipolar_px: expected a finite number"),
        ({"ordering_tie_px": -0.1}, "ordering_tie_px: expected >= 0"),
    ],
)
def test_config_rules(kwargs, match):
    with pytest.raises(ValueError, match=match):
        StereoConfig(**kwargs)


def test_vertical_rig_rejected():
    calib = simulated_calibration()
    from dataclasses import replace

    vertical = replace(calib, R=np.eye(3), T=np.array([0.0, -65.0, 0.0]))
    with pytest.raises(ValueError, match="horizontal stereo pair"):
        StereoRig.from_calibration(vertical)


# ----------------------------------------------------------------------------------------------------------------
# the appearance family: 3-D error against the depth-noise prediction, defaults only


@pytest.mark.parametrize("name", ["default", "soft", "defocus", "blur", "vignette", "noisy", "harsh"])
def test_3d_error_at_400mm_within_1p5x_the_prediction_from_centroid_noise(name):
    row = evaluate_appearance(name, seeds=3)
    assert row.spurious == 0 and row.found == row.markers
    # dZ = Z^2 / (f B) * sigma_d, sigma_d from the measured centroid noise (sqrt(2) x per axis)
    assert row.error_3d_rms_mm <= 1.5 * row.depth_predicted_mm, row
    assert row.depth_predicted_mm > 0.01  # the noise is real, so the comparison means something


def test_pairs_of_very_different_size_are_not_matched():
    pts = np.array([[0.0, 0.0, 400.0]])
    uv_l, uv_r = project_points(CALIB, pts, camera="left"), project_points(CALIB, pts, camera="right")
    left = Blobs(uv_l, [200.0], [1.0], [0.9])
    for area, n in ((230.0, 1), (500.0, 0)):
        right = Blobs(uv_r, [area], [1.0], [0.9])
        assert len(match_and_triangulate(RIG, left, right)) == n
    assert len(match_and_triangulate(RIG, left, right, StereoConfig(max_area_ratio=3.0))) == 1
    with pytest.raises(ValueError, match="max_area_ratio: expected >= 1"):
        StereoConfig(max_area_ratio=0.5)


# ----------------------------------------------------------------------------------------------------------------
# window tracking


def _moving_frames(name: str, n_frames: int, *, seed: int = 0, hide=None, n_markers: int = 14):
    """Rendered pairs of markers swaying a few mm; hide(k) -> (N,) visibility for frame k."""
    rng = np.random.default_rng(seed)
    centres, radii = marker_scene(n_markers, rng=rng, radius_mm=4.5)
    cfg = with_nuisances(MARKER_APPEARANCES[name])
    frames = []
    for k in range(n_frames):
        c = centres + [1.5 * np.sin(k / 6.0), 1.0 * np.cos(k / 9.0), 0.6 * np.sin(k / 4.0)]
        vis = None if hide is None else hide(k)
        left, right = render_stereo(
            CALIB, c, radii, rng=np.random.default_rng([seed, k]), config=cfg, visible=vis
        )
        frames.append((left, right, c, vis))
    return frames


@pytest.mark.parametrize("name", ["default", "soft", "defocus", "soft-blur"])
def test_window_frames_give_the_full_frame_points(name):
    state = None
    kinds = []
    for left, right, c, _ in _moving_frames(name, 24):
        tf = track_stereo(RIG, left, right, state)
        state = tf.state
        kinds.append(tf.reason or "window")
        full = match_and_triangulate(RIG, detect_blobs(left), detect_blobs(right))
        assert len(tf.points) == len(full) == 14
        dist, _ = _nearest(tf.points.points_mm, c)
        assert dist.max() < 0.3
        d_full, _ = _nearest(tf.points.points_mm, full.points_mm)
        assert d_full.max() < 0.25  # the same 3-D points as a full-frame search (within the noise)
    # a full-frame search at the start and every 10th frame, windows in between
    assert kinds[0] == "start" and kinds[10] == kinds[20] == "schedule"
    assert kinds.count("window") == 21


def test_a_lost_marker_forces_a_full_frame_search_and_a_new_one_is_found_on_schedule():
    def hide(k):
        v = np.ones(14, bool)
        if 5 <= k < 8:
            v[3] = False  # hidden for three frames
        if k < 12:
            v[9] = False  # appears at frame 12
        return v

    state, reasons, counts = None, [], []
    for left, right, _, _ in _moving_frames("default", 22, hide=hide):
        tf = track_stereo(RIG, left, right, state)
        state = tf.state
        reasons.append(tf.reason)
        counts.append(len(tf.points))
    assert reasons[5] == "lost" and counts[5] == 12  # lost at once: searched in the whole frame
    # marker 3 is back at frame 8 and marker 9 appears at 12: not searched for by windows, both found by the
    # next scheduled search, 10 frames after the last one
    assert counts[8:15] == [12] * 7 and reasons[6:15] == [""] * 9
    assert reasons[15] == "schedule" and counts[15:] == [14] * 7
    # with the number of expected points given, searches come every 3rd frame while one is missing
    state, reasons = None, []
    for left, right, _, _ in _moving_frames("default", 8, hide=lambda k: np.arange(14) != 9):
        tf = track_stereo(RIG, left, right, state, expected_points=14)
        state = tf.state
        reasons.append(tf.reason)
    assert reasons == ["start", "", "", "missing", "", "", "missing", ""]


def test_hinted_markers_are_found_in_windows_when_they_return():
    def hide(k):
        v = np.ones(14, bool)
        v[3] = not (2 <= k < 5)
        return v

    frames = _moving_frames("soft", 8, hide=hide)
    state = None
    for k, (left, right, c, _) in enumerate(frames):
        hints = c[[3]] if k >= 2 else None  # e.g. where the registration puts the missing marker
        tf = track_stereo(RIG, left, right, state, hints_mm=hints, expected_points=14)
        state = tf.state
        if k == 5:  # marker 3 is back: found in its hint window, no full-frame search
            assert not tf.full_frame and len(tf.points) == 14
            assert _nearest(c[[3]], tf.points.points_mm)[0][0] < 0.3
        if k in (3, 4):
            assert (
                not tf.full_frame and len(tf.points) == 13
            )  # a hint not found is no reason for a full search


def test_window_tracking_can_be_switched_off_and_restarts_on_a_new_config():
    frames = _moving_frames("default", 3)
    state = None
    for left, right, _, _ in frames:
        tf = track_stereo(RIG, left, right, state, windows=WindowConfig(enabled=False))
        state = tf.state
        assert tf.full_frame
    tf = track_stereo(RIG, frames[0][0], frames[0][1], state, blobs=BlobConfig(min_fill=0.55))
    assert tf.reason == "config"
    with pytest.raises(ValueError, match="full_every: expected an integer >= 1"):
        WindowConfig(full_every=0)
    with pytest.raises(ValueError, match="search_px: expected a number > 0"):
        WindowConfig(search_px=0.0)


def test_window_frame_median_is_numpys_float():
    # a cost shortcut of the window frame: np.median's float, odd and even counts, ties, and NaN's rules
    from tracking.stereo import _median

    rng = np.random.default_rng(8)
    for k in range(400):
        x = rng.normal(size=int(rng.integers(1, 50))) * 10.0 ** rng.uniform(-3, 3)
        if k % 4 == 0:
            x = np.round(x)
        assert _median(x) == float(np.median(x))
    assert np.isnan(_median(np.array([1.0, np.nan, 3.0])))
