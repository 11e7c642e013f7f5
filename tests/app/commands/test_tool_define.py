"""`breastnav tool-define`: a tool file from rendered recordings of the shipped tool held still in several poses
(two marker appearances), its geometry recovered; the tip from a rendered pivot recording or given; without a tip,
the markers only and a message."""

from __future__ import annotations

import json
import math

import cv2
import numpy as np
import pytest

from tracking.calibration import save_calibration, simulated_calibration
from tracking.geometry import kabsch
from tracking.sim.camera import MARKER_APPEARANCES, render_stereo, with_nuisances
from tracking.tool import load_tool

CALIB = simulated_calibration()
TOOL = load_tool()
# markers (on the tool's -y side) towards the camera, needle pointing up in the image
R_FACING = np.array([[1.0, 0.0, 0.0], [0.0, 0.0, -1.0], [0.0, 1.0, 0.0]])


def _rot(rx: float, ry: float, rz: float) -> np.ndarray:
    out = np.eye(3)
    for axis, deg in enumerate((rx, ry, rz)):
        a = math.radians(deg)
        c, s = math.cos(a), math.sin(a)
        r = np.eye(3)
        i, j = [(1, 2), (0, 2), (0, 1)][axis]
        r[i, i], r[i, j], r[j, i], r[j, j] = c, -s, s, c
        out = r @ out
    return out


def _write(folder, poses, appearance: str, *, repeats: int = 2, seed: int = 0):
    folder.mkdir(parents=True, exist_ok=True)
    cfg = with_nuisances(MARKER_APPEARANCES[appearance])
    k = 0
    for T in poses:
        markers = TOOL.markers_mm @ T[:3, :3].T + T[:3, 3]
        for _ in range(repeats):  # held still: a few frames, each with its own noise
            left, right = render_stereo(
                CALIB, markers, TOOL.marker_radius_mm, rng=np.random.default_rng([seed, k]), config=cfg
            )
            cv2.imwrite(str(folder / f"left{k:03d}.png"), left)
            cv2.imwrite(str(folder / f"right{k:03d}.png"), right)
            k += 1


def _still_poses(n: int = 5, seed: int = 1) -> list[np.ndarray]:
    rng = np.random.default_rng(seed)
    out = []
    for _ in range(n):
        T = np.eye(4)
        T[:3, :3] = _rot(*rng.uniform(-18, 18, 3)) @ R_FACING
        T[:3, 3] = [30.0, 0.0, 430.0] + rng.uniform(-30, 30, 3)
        out.append(T)
    return out


def _pivot_poses(n: int = 12, seed: int = 2) -> list[np.ndarray]:
    rng = np.random.default_rng(seed)
    q = np.array([30.0, -90.0, 450.0])  # the tip rests here (the markers ~100 mm below it, mid-image)
    out = []
    for _ in range(n):
        R = _rot(*rng.uniform(-20, 20, 3)) @ R_FACING
        T = np.eye(4)
        T[:3, :3] = R
        T[:3, 3] = q - R @ TOOL.tip_mm
        out.append(T)
    return out


def _define(cli, frames, calib, out, *more):
    """`breastnav tool-define FRAMES --calib CALIB --out OUT MORE...`: (exit code, stdout, stderr)."""
    return cli("tool-define", frames, "--calib", calib, "--out", out, *more)


def _best_fit(a: np.ndarray, b: np.ndarray):
    """Kabsch of b onto a over the 24 labellings: (rms, R, t, perm)."""
    import itertools

    best = None
    for perm in itertools.permutations(range(4)):
        R, t, rms = kabsch(a, b[list(perm)])
        if best is None or rms < best[0]:
            best = (rms, R, t, perm)
    return best


@pytest.fixture(scope="module")
def rig_file(tmp_path_factory):
    path = tmp_path_factory.mktemp("rig") / "CALIB.json"
    save_calibration(CALIB, path)
    return path


@pytest.mark.parametrize("appearance", ["default", "soft"])
def test_geometry_and_pivot_tip_of_the_shipped_tool(cli, tmp_path, rig_file, appearance):
    _write(tmp_path / "still", _still_poses(), appearance)
    _write(tmp_path / "pivot", _pivot_poses(), appearance, repeats=1, seed=9)
    out = tmp_path / "TOOL.json"
    code, stdout, stderr = _define(cli, tmp_path / "still", rig_file, out, "--pivot", tmp_path / "pivot")
    assert code == 0, stderr
    summary = json.loads(stdout)
    assert summary["frames"] == 10 and summary["frames_used"] == 10
    tool = load_tool(out)  # a valid tool file
    # the geometry: the shipped tool's markers up to a rigid motion and labelling, to a few hundredths of a mm
    rms, R, t, perm = _best_fit(tool.markers_mm, TOOL.markers_mm)
    assert rms < 0.05, rms
    np.testing.assert_allclose(np.sort(tool.segment_lengths_mm), np.sort(TOOL.segment_lengths_mm), atol=0.15)
    # the tip from the pivot recording, where the shipped tip lies in the new tool frame
    assert np.linalg.norm(tool.tip_mm - (R @ TOOL.tip_mm + t)) < 0.3
    assert summary["pivot"]["poses"] >= 10 and summary["pivot"]["rms_mm"] < 0.5
    np.testing.assert_allclose(
        tool.markers_mm.mean(axis=0), 0.0, atol=1e-9
    )  # origin at the markers' centroid


def test_tip_given_or_left_unknown(cli, tmp_path, rig_file):
    _write(tmp_path / "still", _still_poses(3), "default", repeats=1)
    out = tmp_path / "TOOL.json"
    code, stdout, stderr = _define(cli, tmp_path / "still", rig_file, out, "--tip-mm", "0", "0", "90")
    assert code == 0, stderr
    tool = load_tool(out)
    np.testing.assert_allclose(tool.tip_mm, [0, 0, 90])
    assert "axis taken from the markers' centroid to the tip" in stderr
    np.testing.assert_allclose(tool.axis, [0, 0, 1], atol=1e-9)
    code, stdout, stderr = _define(cli, tmp_path / "still", rig_file, out)
    assert code == 0 and "tip unknown" in stderr
    doc = json.loads(out.read_text())
    assert "tip_mm" not in doc and len(doc["markers_mm"]) == 4
    with pytest.raises(ValueError, match=r"missing field\(s\)"):
        load_tool(out)


def test_frames_without_the_tool_are_a_one_line_error(cli, tmp_path, rig_file):
    empty = tmp_path / "empty"
    empty.mkdir()
    blank = np.full((720, 1280), 12, np.uint8)
    for k in range(3):
        cv2.imwrite(str(empty / f"left{k}.png"), blank)
        cv2.imwrite(str(empty / f"right{k}.png"), blank)
    code, _, stderr = _define(cli, empty, rig_file, tmp_path / "t.json")
    assert code == 2 and "expected at least 2 frames with exactly 4 markers seen, got 0 of 3" in stderr
    assert stderr.count("\n") == 1
