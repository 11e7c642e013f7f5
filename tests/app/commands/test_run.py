"""`breastnav run CONFIG.toml` on the hardware paths: a recorded folder as the camera, the device behind a pty."""

from __future__ import annotations

import json
from pathlib import Path

import cv2
import pytest

from app.cli import main
from app.sim.snapshot import snapshot
from device.sim import DeviceSimulator
from mri.model import save_model
from tracking.calibration import save_calibration

pytestmark = pytest.mark.slow


@pytest.fixture()
def recorded(tmp_path: Path) -> Path:
    for k in range(12):
        f = snapshot(5, frame_seed=k)
        cv2.imwrite(str(tmp_path / f"left{k:03d}.png"), f.left)
        cv2.imwrite(str(tmp_path / f"right{k:03d}.png"), f.right)
    save_calibration(f.calib, tmp_path / "CALIB.json")
    save_model(f.model, tmp_path / "MODEL.json")
    return tmp_path


def test_run_on_a_recorded_folder_with_the_device_on_a_serial_port(recorded: Path, tmp_path: Path, capsys):
    with DeviceSimulator(button="held", link_path=str(tmp_path / "guide")) as sim:
        (tmp_path / "config.toml").write_text(
            f"""
[camera]
source = "folder"
folder = "{recorded}"
fps = 10.0

[files]
calib = "{recorded / "CALIB.json"}"
model = "{recorded / "MODEL.json"}"

[serial]
port = "{sim.port}"
"""
        )
        out = tmp_path / "summary.json"
        code = main(
            ["run", str(tmp_path / "config.toml"), "--headless", "--summary", str(out), "--duration", "30"]
        )
    assert code == 0, capsys.readouterr().err
    s = json.loads(out.read_text())
    assert s["frames"] == 12  # every recorded pair, then the session ends by itself
    assert s["tool_visible_fraction"] == 1.0
    assert s["device"]["received"] > 0 and s["device"]["checksum_errors"] == 0
    assert s["device"]["set_sent"] > 0  # button held, fresh tracking: the guide was steered


def test_run_check_validates_the_files(recorded: Path, tmp_path: Path, capsys):
    (tmp_path / "config.toml").write_text(
        f'[camera]\nsource = "folder"\nfolder = "{recorded}"\n[files]\ncalib = "{recorded / "MODEL.json"}"\n'
        f'model = "{recorded / "MODEL.json"}"\n'
    )
    assert main(["run", str(tmp_path / "config.toml"), "--check"]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "MODEL.json" in err[0]
