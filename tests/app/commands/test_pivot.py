"""`breastnav pivot` on real NDI poses (stacked file in tests/data, full folder in ../shared/data)."""

from __future__ import annotations

import json

import numpy as np
import pytest

from app.cli import main


def test_pivot_stacked_file(test_data, capsys):
    assert main(["pivot", str(test_data / "registration" / "ndi-pivot-50.txt")]) == 0
    out = json.loads(capsys.readouterr().out)
    assert set(out) >= {"tip_offset_mm", "pivot_mm", "rms_mm", "method", "n_poses"}
    assert out["method"] == "lstsq" and out["n_poses"] == 50
    assert np.allclose(out["tip_offset_mm"], [-15.02, 393.98, -7.87], atol=0.05)


def test_pivot_folder_ransac(shared_data, capsys):
    assert main(["pivot", str(shared_data / "ndi-pivot"), "--method", "ransac", "--threshold-mm", "4"]) == 0
    captured = capsys.readouterr()
    out = json.loads(captured.out)
    assert out["method"] == "ransac" and out["n_poses"] == 1151 and out["n_inliers"] < 1151
    assert np.allclose(out["tip_offset_mm"], [-14.5, 395.1, -7.6], atol=3.0)
    assert "poses used" in captured.err


def test_pivot_bad_file_is_one_line_error(tmp_path, capsys):
    bad = tmp_path / "poses.txt"
    bad.write_text("1 2 3\n")
    assert main(["pivot", str(bad)]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and err[0].startswith("breastnav: error:") and "poses.txt" in err[0]


def test_pivot_bad_threshold_rejected(test_data):
    with pytest.raises(SystemExit) as exc:
        main(["pivot", str(test_data / "registration" / "ndi-pivot-50.txt"), "--threshold-mm", "-1"])
    assert exc.value.code == 2
