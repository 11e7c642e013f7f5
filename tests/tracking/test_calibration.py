"""tracking/calibration.py: real chessboard pairs vs plain OpenCV, CALIB.json and OpenCV files, simulated rig."""

from __future__ import annotations

import json
import shutil
from pathlib import Path

import cv2
import numpy as np
import pytest

from tracking.calibration import (
    StereoCalibration,
    board_points,
    calibrate_folder,
    find_corners,
    find_image_pairs,
    load_calibration,
    load_intrinsics,
    parse_board,
    read_image_list,
    save_calibration,
    simulated_calibration,
)


@pytest.fixture(scope="module")
def stereo_dir(shared_data) -> Path:
    path = shared_data / "opencv-stereo"
    if not path.is_dir():
        pytest.skip(f"{path} is absent")
    return path


@pytest.fixture(scope="module")
def result(stereo_dir):
    return calibrate_folder(stereo_dir, board=(9, 6), square_mm=25.0)


def _rot_angle_deg(Ra: np.ndarray, Rb: np.ndarray) -> float:
    return float(np.degrees(np.linalg.norm(cv2.Rodrigues(Ra @ Rb.T)[0])))


def test_real_pairs_calibrate_with_subpixel_rms(result):
    c = result.calibration
    assert c.image_size == (640, 480)
    assert len(c.views) == 13 and result.skipped == {}
    assert c.rms_px < 0.6
    assert c.rms_left_px < 0.6 and c.rms_right_px < 0.6
    # the sample rig: ~3.3 squares of baseline along -x of the left camera (right camera at +x)
    assert c.T[0] == pytest.approx(-83.4, abs=1.5)
    assert abs(c.T[1]) < 3 and abs(c.T[2]) < 3
    np.testing.assert_allclose(c.right_centre_mm[0], 83.4, atol=1.5)


def test_real_pairs_agree_with_plain_opencv_stereo_calibration(result, stereo_dir):
    """Reference: each camera with cv2.calibrateCamera, then cv2.stereoCalibrate with the intrinsics fixed."""
    obj, pl, pr = [], [], []
    size = None
    for _, lp, rp in find_image_pairs(stereo_dir):
        gl, gr = cv2.imread(str(lp), cv2.IMREAD_GRAYSCALE), cv2.imread(str(rp), cv2.IMREAD_GRAYSCALE)
        size = gl.shape[::-1]
        ok_l, cl = cv2.findChessboardCorners(gl, (9, 6))
        ok_r, cr = cv2.findChessboardCorners(gr, (9, 6))
        if not (ok_l and ok_r):
            continue
        crit = (cv2.TERM_CRITERIA_EPS + cv2.TERM_CRITERIA_MAX_ITER, 30, 0.01)
        pl.append(cv2.cornerSubPix(gl, cl, (11, 11), (-1, -1), crit))
        pr.append(cv2.cornerSubPix(gr, cr, (11, 11), (-1, -1), crit))
        obj.append(board_points((9, 6), 25.0))
    _, K1, d1, _, _ = cv2.calibrateCamera(obj, pl, size, None, None)
    _, K2, d2, _, _ = cv2.calibrateCamera(obj, pr, size, None, None)
    rms, *_, R, T, _, _ = cv2.stereoCalibrate(
        obj, pl, pr, K1, d1, K2, d2, size, flags=cv2.CALIB_FIX_INTRINSIC
    )
    c = result.calibration
    assert len(obj) == len(c.views)
    assert c.rms_px == pytest.approx(rms, abs=0.1)
    assert c.rms_px <= rms + 1e-6  # the joint refinement cannot be worse than fixed intrinsics
    # mm; Tz (along the optical axes) is the least determined component, ~1 mm apart between the two
    np.testing.assert_allclose(c.T, T.ravel(), atol=2.0)
    assert c.baseline_mm == pytest.approx(float(np.linalg.norm(T)), rel=0.005)
    assert _rot_angle_deg(c.R, R) < 0.5
    np.testing.assert_allclose(c.K_left[[0, 1], [0, 1]], K1[[0, 1], [0, 1]], rtol=0.01)
    np.testing.assert_allclose(c.K_right[:2, 2], K2[:2, 2], atol=3.0)


def test_left_camera_agrees_with_opencv_sample_intrinsics_file(result, stereo_dir):
    ref = load_intrinsics(stereo_dir / "left_intrinsics.yml")
    assert ref.image_size == (640, 480)
    assert ref.K[0, 0] == pytest.approx(535.9157, abs=1e-3)
    assert ref.dist.shape == (5,) and ref.rms_px == pytest.approx(0.3926, abs=1e-3)
    assert len(ref.per_view_px) == 13
    c = result.calibration
    np.testing.assert_allclose(c.K_left[0, 0], ref.K[0, 0], rtol=0.01)
    np.testing.assert_allclose(c.K_left[:2, 2], ref.K[:2, 2], atol=3.0)
    # the same bad view stands out in both: view 02 (OpenCV's per-view error 1.18 px, the rest < 0.4)
    assert c.views[int(np.argmax(c.per_view_px[:, 0]))] == "02"
    assert int(np.argmax(ref.per_view_px)) == 1


def test_dropping_the_worst_view_lowers_rms(result, stereo_dir):
    dropped = calibrate_folder(stereo_dir, board=(9, 6), square_mm=25.0, drop_views=["left02.jpg"])
    assert "02" not in dropped.calibration.views and dropped.skipped == {"02": "dropped"}
    assert dropped.calibration.rms_px < result.calibration.rms_px - 0.05


def test_unknown_drop_view_named(stereo_dir):
    with pytest.raises(ValueError, match=r"--drop-views: unknown view '77'"):
        calibrate_folder(stereo_dir, drop_views=["77"])


def test_wrong_board_finds_no_views(stereo_dir, tmp_path):
    for name in ("left01.jpg", "right01.jpg", "left03.jpg", "right03.jpg"):
        shutil.copy(stereo_dir / name, tmp_path / name)
    with pytest.raises(ValueError, match=r"at least 3 pairs with the 7x5 board found, got 0"):
        calibrate_folder(tmp_path, board=(7, 5))


def test_corners_found_in_a_real_image(stereo_dir):
    g = cv2.imread(str(stereo_dir / "left01.jpg"), cv2.IMREAD_GRAYSCALE)
    corners = find_corners(g, (9, 6))
    assert corners is not None and corners.shape == (54, 1, 2)
    assert find_corners(np.zeros((100, 100), np.uint8), (9, 6)) is None


def test_json_round_trip(result, tmp_path):
    c = result.calibration
    path = tmp_path / "CALIB.json"
    save_calibration(c, path)
    doc = json.loads(path.read_text())
    for key in ("image_size", "left", "right", "R", "T", "rms_px", "per_view"):
        assert key in doc
    assert set(doc["left"]) >= {"K", "dist"} and len(doc["per_view"]) == 13
    back = load_calibration(path)
    np.testing.assert_allclose(back.K_left, c.K_left)
    np.testing.assert_allclose(back.dist_right, c.dist_right)
    np.testing.assert_allclose(back.R, c.R)
    np.testing.assert_allclose(back.T, c.T)
    np.testing.assert_allclose(back.per_view_px, c.per_view_px)
    assert back.views == c.views and back.rms_px == pytest.approx(c.rms_px)
    assert back.image_size == (640, 480)


@pytest.mark.parametrize("suffix", [".yml", ".xml"])
def test_opencv_file_round_trip(suffix, tmp_path):
    c = simulated_calibration(seed=4)
    path = tmp_path / f"stereo{suffix}"
    save_calibration(c, path)
    back = load_calibration(path)
    np.testing.assert_allclose(back.K_right, c.K_right)
    np.testing.assert_allclose(back.T, c.T)
    assert back.image_size == c.image_size


def test_reads_opencv_stereo_sample_files(tmp_path):
    """The stereo_calib sample writes intrinsics.yml (M1 D1 M2 D2) and extrinsics.yml (R T R1 R2 P1 P2 Q)."""
    c = simulated_calibration(width=640, height=480, seed=2)
    fs = cv2.FileStorage(str(tmp_path / "intrinsics.yml"), cv2.FILE_STORAGE_WRITE)
    for name, m in (
        ("M1", c.K_left),
        ("D1", c.dist_left[None]),
        ("M2", c.K_right),
        ("D2", c.dist_right[None]),
    ):
        fs.write(name, m)
    fs.release()
    fs = cv2.FileStorage(str(tmp_path / "extrinsics.yml"), cv2.FILE_STORAGE_WRITE)
    fs.write("R", c.R)
    fs.write("T", c.T.reshape(3, 1))
    fs.write("R1", np.eye(3))
    fs.release()
    with pytest.raises(ValueError, match="no image_width/image_height"):
        load_calibration(tmp_path / "intrinsics.yml")
    back = load_calibration(tmp_path / "intrinsics.yml", image_size=(640, 480))
    np.testing.assert_allclose(back.K_left, c.K_left)
    np.testing.assert_allclose(back.dist_left, c.dist_left)
    np.testing.assert_allclose(back.R, c.R)
    np.testing.assert_allclose(back.T, c.T)


def test_single_camera_file_is_not_a_stereo_calibration(stereo_dir):
    with pytest.raises(ValueError, match="single-camera calibration"):
        load_calibration(stereo_dir / "left_intrinsics.yml")


def test_image_list_of_the_sample(stereo_dir):
    paths = read_image_list(stereo_dir / "stereo_calib.xml")
    assert len(paths) == 26 and paths[0].name == "left01.jpg" and paths[1].name == "right01.jpg"
    assert all(p.is_file() for p in paths)


def test_find_image_pairs_matches_suffixes(tmp_path):
    for name in ("left_a.png", "right_a.png", "left_b.png", "right_c.png", "notes.txt", "leftover.png"):
        (tmp_path / name).write_bytes(b"x")
    pairs = find_image_pairs(tmp_path)
    assert [(s, lp.name, rp.name) for s, lp, rp in pairs] == [("_a", "left_a.png", "right_a.png")]
    with pytest.raises(ValueError, match="nothing: expected a folder of left\\*/right\\* images"):
        find_image_pairs(tmp_path / "nothing")
    empty = tmp_path / "empty"
    empty.mkdir()
    with pytest.raises(ValueError, match="expected image pairs named left\\*/right\\*"):
        find_image_pairs(empty)


def test_simulated_rig():
    c = simulated_calibration()
    assert c.image_size == (1280, 720)
    assert 890 < c.K_left[0, 0] < 910 and 890 < c.K_right[0, 0] < 910
    assert c.dist_left[0] < 0  # barrel
    np.testing.assert_allclose(c.right_centre_mm, [65.0, 0.0, 0.0], atol=1e-9)
    # toe-in: the right camera's optical axis (in the left frame) turns towards the left camera
    axis_right = c.R.T @ np.array([0.0, 0.0, 1.0])
    assert -0.05 < axis_right[0] < -0.01
    small = simulated_calibration(width=640, height=360, baseline_mm=50.0)
    assert 445 < small.K_left[0, 0] < 455 and small.baseline_mm == pytest.approx(50.0)
    assert simulated_calibration(focal_px=1200.0).K_left[0, 0] == pytest.approx(1200, rel=0.02)
    np.testing.assert_array_equal(simulated_calibration(seed=3).K_left, simulated_calibration(seed=3).K_left)
    assert not np.array_equal(simulated_calibration(seed=3).K_left, simulated_calibration(seed=4).K_left)


@pytest.mark.parametrize(
    "change, match",
    [
        ({"image_size": [640]}, "image_size: expected"),
        ({"R": [[1, 0], [0, 1]]}, r"R: expected shape \(3, 3\)"),
        ({"R": [[2, 0, 0], [0, 1, 0], [0, 0, 1]]}, "R: expected a rotation matrix"),
        ({"T": [0, 0, 0]}, "T: expected a non-zero baseline"),
        (
            {"left": {"K": [[1, 0, 0], [0, 1, 0], [0, 0, 1]], "dist": [1, 2, 3]}},
            "left.dist: expected 4, 5, 8",
        ),
        ({"right": {"K": [[1, 0, 0]], "dist": [0, 0, 0, 0, 0]}}, r"right.K: expected shape \(3, 3\)"),
        ({"left": {"dist": [0, 0, 0, 0]}}, "field 'left' must hold 'K' and 'dist'"),
    ],
)
def test_json_rules(change, match, tmp_path):
    doc = json.loads(json.dumps({"image_size": [640, 480], "R": np.eye(3).tolist(), "T": [-60, 0, 0]}))
    doc["left"] = doc["right"] = {"K": np.eye(3).tolist(), "dist": [0, 0, 0, 0, 0]}
    doc.update(change)
    path = tmp_path / "CALIB.json"
    path.write_text(json.dumps(doc))
    with pytest.raises(ValueError, match=match):
        load_calibration(path)


def test_json_missing_field_named(tmp_path):
    path = tmp_path / "CALIB.json"
    path.write_text(json.dumps({"image_size": [640, 480]}))
    with pytest.raises(ValueError, match="missing field 'left'"):
        load_calibration(path)
    path.write_text("{not json")
    with pytest.raises(ValueError, match="not valid JSON"):
        load_calibration(path)
    with pytest.raises(FileNotFoundError):
        load_calibration(tmp_path / "absent.json")


def test_parse_board():
    assert parse_board("9x6") == (9, 6) and parse_board("7X5") == (7, 5)
    for bad in ("9", "9x1", "axb"):
        with pytest.raises(ValueError, match="board: expected inner corners"):
            parse_board(bad)


def test_calibration_is_frozen():
    c = simulated_calibration()
    with pytest.raises(AttributeError):
        c.rms_px = 1.0  # type: ignore[misc]
    assert isinstance(c, StereoCalibration)


def test_recovers_a_known_rig_from_projected_board_corners():
    """Board poses in front of a simulated rig, corners projected through both cameras (+0.1 px noise)."""
    from tracking.calibration import calibrate_stereo

    truth = simulated_calibration(width=1280, height=720, seed=5)
    rng = np.random.default_rng(0)
    board = board_points((9, 6), 25.0).astype(np.float64)
    board -= board.mean(axis=0)
    rvec_r = cv2.Rodrigues(truth.R)[0]
    lefts, rights = [], []
    while len(lefts) < 15:
        R_board = cv2.Rodrigues(rng.uniform(-0.5, 0.5, 3))[0]
        p = board @ R_board.T + [rng.uniform(-60, 100), rng.uniform(-50, 50), rng.uniform(400, 700)]
        uv_l = cv2.projectPoints(p, np.zeros(3), np.zeros(3), truth.K_left, truth.dist_left)[0]
        uv_r = cv2.projectPoints(p, rvec_r, truth.T, truth.K_right, truth.dist_right)[0]
        inside = all(np.all((uv >= 5) & (uv <= [1275, 715])) for uv in (uv_l, uv_r))
        if inside:
            lefts.append((uv_l + rng.normal(0, 0.1, uv_l.shape)).astype(np.float32))
            rights.append((uv_r + rng.normal(0, 0.1, uv_r.shape)).astype(np.float32))
    calib, single = calibrate_stereo(lefts, rights, image_size=(1280, 720), board=(9, 6), square_mm=25.0)
    assert calib.rms_px == pytest.approx(0.1 * np.sqrt(2), rel=0.25)  # residual = the injected corner noise
    assert single["left"] < 0.2 and single["right"] < 0.2
    np.testing.assert_allclose(calib.T, truth.T, atol=0.5)  # mm, p_right = R @ p_left + T
    assert _rot_angle_deg(calib.R, truth.R) < 0.2
    np.testing.assert_allclose(calib.K_left, truth.K_left, atol=2.0)
    np.testing.assert_allclose(calib.K_right, truth.K_right, atol=2.0)
    # k2/k3 trade off against each other; compare the lens model itself where the boards were seen (centre)
    rays = np.stack(np.meshgrid(np.linspace(-0.4, 0.4, 9), np.linspace(-0.25, 0.25, 7), [1.0]), -1).reshape(
        -1, 3
    )
    for K, d, K0, d0 in ((calib.K_left, calib.dist_left, truth.K_left, truth.dist_left),):
        est = cv2.projectPoints(rays, np.zeros(3), np.zeros(3), K, d)[0]
        ref = cv2.projectPoints(rays, np.zeros(3), np.zeros(3), K0, d0)[0]
        assert np.abs(est - ref).max() < 1.0
    assert calib.per_view_px.shape == (15, 2) and np.all(calib.per_view_px < 0.3)
