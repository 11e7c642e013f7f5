"""`breastnav locate` and `breastnav track` on simulated IR stereo pairs written to real files."""

from __future__ import annotations

import json

import cv2
import numpy as np
import pytest

from app.cli import main
from app.sim.snapshot import STILL, snapshot
from mri.model import save_model
from tracking.calibration import save_calibration

# A frame of the simulated world in which every marker and the tool are seen (checked by test_locate_full).
SEED = 5
N_POINTS = 10 + 4 + STILL.n_distractors  # skin markers, tool markers, stray reflections


@pytest.fixture(scope="module")
def session(tmp_path_factory):
    root = tmp_path_factory.mktemp("session")
    frame = snapshot(SEED)
    save_calibration(frame.calib, root / "CALIB.json")
    save_model(frame.model, root / "MODEL.json")
    cv2.imwrite(str(root / "left.png"), frame.left)
    cv2.imwrite(str(root / "right.png"), frame.right)
    frames = root / "frames"
    frames.mkdir()
    # 4 frames; markers 3 and 7 occluded in frame 02, image noise differs per frame
    for i in range(4):
        f = snapshot(SEED, hidden=(3, 7) if i == 2 else (), frame_seed=100 + i)
        cv2.imwrite(str(frames / f"left{i:02d}.png"), f.left)
        cv2.imwrite(str(frames / f"right{i:02d}.png"), f.right)
    return root, frame


def test_locate_full(session, capsys):
    root, frame = session
    args = ["locate", "--calib", str(root / "CALIB.json"), str(root / "left.png"), str(root / "right.png")]
    assert main([*args, "--model", str(root / "MODEL.json")]) == 0
    out = json.loads(capsys.readouterr().out)
    assert len(out["points_mm"]) == N_POINTS and out["missing"] == []
    markers = np.array(out["markers"], dtype=float)
    assert np.linalg.norm(markers - frame.truth.markers_mm, axis=1).max() < 0.5
    assert np.linalg.norm(np.array(out["tool"]["tip_mm"]) - frame.truth.tip_mm) < 0.5
    assert np.array(out["tool"]["T_camera_tool"]).shape == (4, 4)
    lesion = out["lesions"][0]
    assert (
        lesion["name"] == "lesion-1"
        and np.linalg.norm(np.array(lesion["estimate_mm"]) - frame.truth.lesion_mm) < 2.0
    )
    assert out["registration"]["mode"] == "tps"


def test_locate_rigid_and_paper_labelling(session, capsys):
    root, frame = session
    args = ["locate", "--calib", str(root / "CALIB.json"), str(root / "left.png"), str(root / "right.png")]
    assert (
        main(
            [
                *args,
                "--model",
                str(root / "MODEL.json"),
                "--registration",
                "rigid",
                "--labelling",
                "paper-distance",
            ]
        )
        == 0
    )
    out = json.loads(capsys.readouterr().out)
    assert out["registration"]["mode"] == "rigid"
    markers = np.array([m if m is not None else [np.nan] * 3 for m in out["markers"]], dtype=float)
    ok = np.all(np.isfinite(markers), axis=1)
    assert ok.sum() >= 8 and np.linalg.norm(markers[ok] - frame.truth.markers_mm[ok], axis=1).max() < 0.5


def test_locate_points_only(session, capsys):
    root, _ = session
    assert (
        main(["locate", "--calib", str(root / "CALIB.json"), str(root / "left.png"), str(root / "right.png")])
        == 0
    )
    out = json.loads(capsys.readouterr().out)
    assert len(out["points_mm"]) == N_POINTS and "markers" not in out and out["tool"] is not None


def test_locate_wrong_image_size_is_one_line_error(session, tmp_path, capsys):
    root, _ = session
    small = tmp_path / "small.png"
    cv2.imwrite(str(small), np.zeros((100, 200), np.uint8))
    assert main(["locate", "--calib", str(root / "CALIB.json"), str(small), str(root / "right.png")]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "small.png: image is 200x100 px, the calibration is 1280x720" in err[0]


def test_track_writes_one_line_per_frame(session, tmp_path, capsys):
    root, frame = session
    out_path = tmp_path / "TRACK.jsonl"
    code = main(
        [
            "track",
            "--calib",
            str(root / "CALIB.json"),
            "--model",
            str(root / "MODEL.json"),
            str(root / "frames"),
            "--out",
            str(out_path),
        ]
    )
    assert code == 0
    lines = [json.loads(x) for x in out_path.read_text().splitlines()]
    assert [d["frame"] for d in lines] == ["00", "01", "02", "03"]
    assert [d["reacquired"] for d in lines] == [True, False, False, False]
    assert lines[2]["missing"] == [3, 7] and lines[2]["markers"][3] is None
    assert lines[3]["missing"] == []  # re-found after the occlusion
    for d in lines:
        assert 0.0 <= d["confidence"] <= 1.0 and d["tool"] is not None
        assert np.linalg.norm(np.array(d["lesions"][0]["estimate_mm"]) - frame.truth.lesion_mm) < 2.5
    assert "4 frames" in capsys.readouterr().err


def test_track_needs_model(session, capsys):
    root, _ = session
    assert main(["track", "--calib", str(root / "CALIB.json"), str(root / "frames")]) == 2
    assert "--model: track needs the patient model" in capsys.readouterr().err
