"""`breastnav calibrate`: JSON summary on stdout, CALIB.json written, --drop-views, one-line errors."""

from __future__ import annotations

import json

import numpy as np
import pytest

from tracking.calibration import load_calibration


def test_calibrates_the_fixture_pairs(cli, test_data, tmp_path):
    out_path = tmp_path / "rig" / "CALIB.json"
    code, stdout, stderr = cli(
        "calibrate",
        test_data / "optics" / "chessboard-pairs",
        "--board",
        "9x6",
        "--square-mm",
        "25",
        "--out",
        out_path,
    )
    assert code == 0, stderr
    summary = json.loads(stdout)
    assert summary["n_views"] == 5 and summary["image_size"] == [640, 480]
    assert [v["view"] for v in summary["per_view"]] == ["01", "03", "04", "06", "12"]
    assert summary["rms_px"] < 0.6
    assert summary["baseline_mm"] == pytest.approx(83.4, abs=3.0)
    assert "RMS" in stderr and "baseline" in stderr
    calib = load_calibration(out_path)
    assert calib.rms_px == pytest.approx(summary["rms_px"], abs=1e-4)
    assert calib.views == ("01", "03", "04", "06", "12")
    assert calib.board == {"cols": 9, "rows": 6, "square_mm": 25.0}


def test_square_size_scales_the_baseline(cli, test_data, tmp_path):
    folder = test_data / "optics" / "chessboard-pairs"
    _, a, _ = cli("calibrate", folder, "--square-mm", "25", "--out", tmp_path / "a.json")
    _, b, _ = cli("calibrate", folder, "--square-mm", "50", "--out", tmp_path / "b.json")
    assert json.loads(b)["baseline_mm"] == pytest.approx(2 * json.loads(a)["baseline_mm"], rel=1e-4)


def test_drop_views_on_the_full_sample_set(cli, shared_data, tmp_path):
    folder = shared_data / "opencv-stereo"
    code, stdout, _ = cli("calibrate", folder, "--out", tmp_path / "all.json")
    assert code == 0
    full = json.loads(stdout)
    worst = max(full["per_view"], key=lambda v: max(v["left_px"], v["right_px"]))
    assert worst["view"] == "02"
    code, stdout, stderr = cli(
        "calibrate", folder, "--out", tmp_path / "less.json", "--drop-views", "02", "right05.jpg"
    )
    assert code == 0
    less = json.loads(stdout)
    assert less["n_views"] == full["n_views"] - 2
    assert {s["view"] for s in less["skipped"]} == {"02", "05"}
    assert less["rms_px"] < full["rms_px"]
    assert "view 02 not used: dropped" in stderr


def test_opencv_yaml_output(cli, test_data, tmp_path):
    code, _, _ = cli("calibrate", test_data / "optics" / "chessboard-pairs", "--out", tmp_path / "stereo.yml")
    assert code == 0
    calib = load_calibration(tmp_path / "stereo.yml")
    assert calib.image_size == (640, 480) and np.linalg.norm(calib.T) > 50


@pytest.mark.parametrize(
    "args, message",
    [
        (
            ["--board", "9by6"],
            "argument --board: board: expected inner corners COLSxROWS like 9x6, got '9by6'",
        ),
        (["--square-mm", "0"], "argument --square-mm: expected a positive number, got '0'"),
        (["--drop-views", "42"], "--drop-views: unknown view '42'"),
        (["--board", "7x5"], "at least 3 pairs with the 7x5 board found, got 0"),
    ],
)
def test_bad_input_is_one_line_exit_2(cli, test_data, tmp_path, args, message):
    folder = test_data / "optics" / "chessboard-pairs"
    code, stdout, stderr = cli("calibrate", folder, "--out", tmp_path / "c.json", *args)
    assert code == 2 and stdout == ""
    lines = [ln for ln in stderr.strip().splitlines() if ln.startswith("breastnav: error:")]
    assert len(lines) == 1 and message in lines[0], stderr
    assert not (tmp_path / "c.json").exists()


def test_missing_folder(cli, tmp_path):
    code, _, stderr = cli("calibrate", tmp_path / "nope")
    assert code == 2 and "no such directory" in stderr
