"""`breastnav capture-calib`: chessboard pairs from a recorded stereo stream (a folder of pairs, a video pair) into
the folder `breastnav calibrate` reads, with coverage and the running RMS."""

from __future__ import annotations

import json

import cv2
import numpy as np
import pytest


def test_pairs_from_a_recorded_folder_calibrate_like_the_recording(cli, test_data, tmp_path):
    src = test_data / "optics" / "chessboard-pairs"
    out = tmp_path / "captured"
    code, stdout, stderr = cli("capture-calib", out, "--frames", src, "--min-move-px", "5")
    assert code == 0, stderr
    summary = json.loads(stdout)
    assert summary["pairs"] == 5 and summary["frames_without_board"] == 0
    assert 0.2 < summary["coverage"]["left"] <= 1.0 and summary["rms_px"] < 0.6
    assert "running RMS" in stderr and "coverage" in stderr
    assert sorted(p.name for p in out.glob("left*.png")) == [f"left{k:02d}.png" for k in range(1, 6)]
    assert (out / "coverage.png").is_file()
    # the folder is what `calibrate` reads: the same calibration as calibrating the recording itself
    code, cal_out, err = cli("calibrate", out, "--out", tmp_path / "a.json")
    assert code == 0, err
    code, ref_out, err = cli("calibrate", src, "--out", tmp_path / "b.json")
    a, b = json.loads(cal_out), json.loads(ref_out)
    assert a["n_views"] == 5 and a["rms_px"] == pytest.approx(b["rms_px"], abs=1e-3)
    assert a["rms_px"] == pytest.approx(summary["rms_px"], abs=1e-3)  # the running RMS after the last pair
    assert a["baseline_mm"] == pytest.approx(b["baseline_mm"], abs=0.05)


def test_pairs_from_a_video_pair_skip_repeats_and_frames_without_the_board(cli, test_data, tmp_path):
    src = test_data / "optics" / "chessboard-pairs"
    rec = tmp_path / "rec"
    rec.mkdir()
    lefts = sorted(src.glob("left*"))
    rights = sorted(src.glob("right*"))
    h, w = cv2.imread(str(lefts[0]), cv2.IMREAD_GRAYSCALE).shape
    blank = np.full((h, w), 128, np.uint8)
    for side, files in (("left", lefts), ("right", rights)):
        vw = cv2.VideoWriter(str(rec / f"{side}.avi"), cv2.VideoWriter_fourcc(*"FFV1"), 10.0, (w, h), False)
        for path in files:
            img = cv2.imread(str(path), cv2.IMREAD_GRAYSCALE)
            vw.write(img)
            vw.write(img)  # held still for two frames: the second is a repeat
            vw.write(blank)  # the board out of view
        vw.release()
    out = tmp_path / "captured"
    code, stdout, stderr = cli("capture-calib", out, "--frames", rec, "--min-move-px", "5", "--pairs", "4")
    assert code == 0, stderr
    summary = json.loads(stdout)
    assert summary["pairs"] == 4  # stopped at --pairs
    assert summary["frames_too_similar"] == 3 and summary["frames_without_board"] == 3
    assert len(list(out.glob("right*.png"))) == 4


def test_too_few_pairs_and_a_used_folder(cli, test_data, tmp_path):
    src = test_data / "optics" / "chessboard-pairs"
    code, stdout, stderr = cli("capture-calib", tmp_path / "a", "--frames", src, "--board", "7x5")
    assert code == 1 and json.loads(stdout)["pairs"] == 0 and "needs at least 3" in stderr
    code, _, stderr = cli("capture-calib", tmp_path / "b", "--frames", src, "--pairs", "3")
    assert code == 0
    code, _, stderr = cli("capture-calib", tmp_path / "b", "--frames", src)
    assert code == 2 and "already holds image pairs" in stderr and stderr.count("\n") == 1
    code, _, stderr = cli("capture-calib", tmp_path / "c", "--frames", tmp_path / "nowhere")
    assert code == 2 and "no such directory" in stderr
