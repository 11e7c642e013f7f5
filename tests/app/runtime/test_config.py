"""app.runtime.config: CONFIG.toml is validated section by section; errors name the file, the key and the value."""

from __future__ import annotations

import shutil
from pathlib import Path

import pytest

from app.cli import main
from app.runtime.config import load_config

EXAMPLE = Path(__file__).resolve().parents[3] / "examples" / "config.toml"


@pytest.fixture()
def cfg_dir(tmp_path: Path) -> Path:
    shutil.copy(EXAMPLE, tmp_path / "config.toml")
    (tmp_path / "CALIB.json").write_text("{}")
    (tmp_path / "MODEL.json").write_text("{}")
    return tmp_path


def _edit(path: Path, old: str, new: str) -> None:
    text = path.read_text()
    assert old in text, old
    path.write_text(text.replace(old, new))


def test_example_config_loads_with_paths_relative_to_it(cfg_dir: Path):
    cfg = load_config(cfg_dir / "config.toml")
    assert cfg.files.calib == cfg_dir / "CALIB.json"
    assert cfg.camera.layout == "side-by-side" and cfg.camera.width == 1280
    assert cfg.serial.port == "/dev/rfcomm0" and cfg.serial.baud == 115200
    assert cfg.server.host == "127.0.0.1"
    assert cfg.server.page_fps == 20.0 and cfg.server.observer_page_fps == 10.0
    assert cfg.server.software_page_fps == 5.0 and cfg.server.software_observer_page_fps == 2.0
    assert cfg.server.software_pixel_ratio == 0.5
    assert cfg.server.display_nice == 5  # the pages' feeders yield the CPU to tracking by default
    assert cfg.server.realtime_priority == 10  # tracking and the device link ask for SCHED_FIFO by default
    assert cfg.blobs.threshold == 200
    assert cfg.steering.max_age_ms == 200.0 and cfg.steering.cone_deg == 5.0
    assert cfg.tracking.registration == "tps"


@pytest.mark.parametrize(
    ("old", "new", "message"),
    [
        ('layout = "side-by-side"', 'layout = "stacked"', r"camera\.layout: expected one of"),
        ("baud = 115200", "baud = 1234", r"serial\.baud: expected a standard rate"),
        ("port = 8080", "port = 70000", r"server\.port: expected 0\.\.65535"),
        ('host = "127.0.0.1"          # control', 'host = "0.0.0.0" # control', r"allow_remote_control"),
        ("threshold = 200", "threshold = 999", r"blobs"),
        ("threshold = 200", 'threshold = "high"', r"blobs\.threshold: expected an integer"),
        ("width = 1280", "widht = 1280", r"camera: unknown key\(s\) \['widht'\]"),
        ('registration = "tps"', 'registration = "affine"', r"tracking\.registration: expected one of"),
        ('calib = "CALIB.json"', 'calib = "missing.json"', r"files\.calib: .*missing\.json does not exist"),
        ("[igtl]", "[igtlx]", r"unknown section\(s\) \['igtlx'\]"),
        ("cone_deg = 5.0", "cone_deg = -1.0", r"steering"),
        (
            "# software_pixel_ratio = 0.5",
            "software_pixel_ratio = 9",
            r"server\.software_pixel_ratio: expected 0 .the browser's own. or a pixel ratio up to 4, got 9",
        ),
        (
            "# software_pixel_ratio = 0.5",
            "display_nice = 25",
            r"server\.display_nice: expected an integer 0\.\.19, got 25",
        ),
        (
            "# software_pixel_ratio = 0.5",
            "realtime_priority = 120",
            r"server\.realtime_priority: expected an integer 0\.\.99 \(0: off\), got 120",
        ),
    ],
)
def test_bad_values_are_named(cfg_dir: Path, old: str, new: str, message: str):
    path = cfg_dir / "config.toml"
    _edit(path, old, new)
    with pytest.raises(ValueError, match=message) as info:
        load_config(path)
    assert str(path) in str(info.value)
    assert "\n" not in str(info.value)


def test_not_toml_is_one_line(tmp_path: Path):
    path = tmp_path / "c.toml"
    path.write_text("[camera\n")
    with pytest.raises(ValueError, match="not valid TOML"):
        load_config(path)


def test_run_cli_reports_bad_config_with_exit_2(cfg_dir: Path, capsys):
    path = cfg_dir / "config.toml"
    _edit(path, "baud = 115200", "baud = 7")
    assert main(["run", str(path)]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and err[0].startswith("breastnav: error:") and "serial.baud" in err[0]


def test_page_frame_caps_are_checked():
    from app.runtime.config import ServerConfig

    with pytest.raises(
        ValueError, match=r"server\.software_page_fps: expected 0 \(no cap\) or a rate up to 240"
    ):
        ServerConfig(software_page_fps=-3.0)
