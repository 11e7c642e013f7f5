"""tracking/pivot.py: pose loading, least squares and RANSAC pivot calibration (synthetic truth + real NDI data)."""

from __future__ import annotations

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from tracking.pivot import load_poses, pivot_calibration

TIP = np.array([-14.0, 395.0, -7.5])
PIVOT = np.array([-805.0, -85.0, -2112.0])


def synthetic_poses(n: int, *, noise_mm: float = 0.0, outliers: int = 0, seed: int = 0) -> np.ndarray:
    """Poses T_tracker_tool swung within ~40 deg about a fixed tip; `outliers` poses with the tip slipped."""
    rng = np.random.default_rng(seed)
    rot = Rotation.from_rotvec(rng.normal(0, 0.35, (n, 3))) * Rotation.from_euler("x", 180, degrees=True)
    R = rot.as_matrix()
    poses = np.tile(np.eye(4), (n, 1, 1))
    poses[:, :3, :3] = R
    poses[:, :3, 3] = PIVOT - R @ TIP + rng.normal(0, noise_mm, (n, 3))
    bad = rng.choice(n, outliers, replace=False)
    poses[bad, :3, 3] += rng.uniform(15, 40, (outliers, 3)) * rng.choice([-1, 1], (outliers, 3))
    return poses


def test_exact_poses_recover_truth():
    r = pivot_calibration(synthetic_poses(30))
    assert np.allclose(r.tip_offset_mm, TIP, atol=1e-6)
    assert np.allclose(r.pivot_mm, PIVOT, atol=1e-6)
    assert r.rms_mm < 1e-6 and r.n_poses == 30 and r.n_inliers == 30 and r.method == "lstsq"


def test_noisy_poses_rms_matches_the_noise():
    r = pivot_calibration(synthetic_poses(400, noise_mm=0.5, seed=1))
    assert np.linalg.norm(r.tip_offset_mm - TIP) < 0.5
    assert r.rms_mm == pytest.approx(0.5 * np.sqrt(3), rel=0.1)
    assert r.rms_axis_mm == pytest.approx(0.5, rel=0.1)


def test_ransac_beats_least_squares_with_outliers():
    poses = synthetic_poses(200, noise_mm=0.3, outliers=30, seed=2)
    ls = pivot_calibration(poses, method="lstsq")
    rs = pivot_calibration(poses, method="ransac", threshold_mm=2.0, seed=0)
    err_ls = np.linalg.norm(ls.tip_offset_mm - TIP)
    err_rs = np.linalg.norm(rs.tip_offset_mm - TIP)
    assert err_rs < 0.3 < err_ls
    assert np.linalg.norm(rs.pivot_mm - PIVOT) < 0.3
    assert rs.n_inliers == 170 and rs.rms_mm < ls.rms_mm
    # deterministic for a given seed
    again = pivot_calibration(poses, method="ransac", threshold_mm=2.0, seed=0)
    assert np.array_equal(again.tip_offset_mm, rs.tip_offset_mm)


def test_ndi_recording(shared_data):
    poses = load_poses(shared_data / "ndi-pivot")
    assert poses.shape == (1151, 4, 4)
    r = pivot_calibration(poses)
    # SciKit-Surgery's algebraic one-step result on this recording
    assert np.allclose(r.tip_offset_mm, [-14.476, 395.143, -7.558], atol=0.01)
    assert np.allclose(r.pivot_mm, [-805.285, -85.448, -2112.066], atol=0.01)
    assert r.rms_axis_mm == pytest.approx(1.838, abs=0.001)  # SciKit-Surgery's residual definition
    assert r.rms_mm == pytest.approx(3.184, abs=0.001)
    rs = pivot_calibration(poses, method="ransac", threshold_mm=4.0)
    assert rs.rms_mm < r.rms_mm and 900 < rs.n_inliers < 1151
    assert np.linalg.norm(rs.tip_offset_mm - r.tip_offset_mm) < 3.0


def test_stacked_file_and_folder_agree(test_data, tmp_path):
    stacked = load_poses(test_data / "registration" / "ndi-pivot-50.txt")
    assert stacked.shape == (50, 4, 4)
    for i, T in enumerate(stacked[:5]):
        np.savetxt(tmp_path / f"pose{i:03d}.txt", T)
    (tmp_path / "LICENSE").write_text("BSD\n")
    assert np.array_equal(load_poses(tmp_path), stacked[:5])


def test_load_errors(tmp_path):
    bad = tmp_path / "bad.txt"
    bad.write_text("1 2 3\n4 5 6\n")
    with pytest.raises(ValueError, match=r"bad\.txt: expected 4x4 matrices .*got shape \(2, 3\)"):
        load_poses(bad)
    bad.write_text("\n".join(["1 0 0 0", "0 2 0 0", "0 0 1 0", "0 0 0 1"]))
    with pytest.raises(ValueError, match=r"bad\.txt: pose 0 has a non-orthonormal rotation"):
        load_poses(bad)
    empty = tmp_path / "empty"
    empty.mkdir()
    with pytest.raises(ValueError, match=r"empty: no pose files"):
        load_poses(empty)
    with pytest.raises(FileNotFoundError):
        load_poses(tmp_path / "nope")


def test_calibration_errors():
    poses = synthetic_poses(10)
    with pytest.raises(ValueError, match="method: expected 'lstsq' or 'ransac', got 'svd'"):
        pivot_calibration(poses, method="svd")
    with pytest.raises(ValueError, match="expected at least 3 poses, got 2"):
        pivot_calibration(poses[:2])
    with pytest.raises(ValueError, match="threshold_mm: expected a positive number"):
        pivot_calibration(poses, method="ransac", threshold_mm=0)
    still = np.tile(poses[0], (10, 1, 1))
    with pytest.raises(ValueError, match=r"rotate the tool more about the pivot: largest rotation 0\.0 deg"):
        pivot_calibration(still)
