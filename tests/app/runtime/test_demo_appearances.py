"""The closed loop on several marker appearances, and the simulated camera at 60 fps.

Every model of the outside world is one of several: the headless demo must complete the scripted procedure with
the default detector whatever the markers look like (`WorldConfig.appearance`, `breastnav demo
--marker-appearance`). Speed is the bench's business (`breastnav bench --only latency`): these tests assert that
the procedure completes and the loop runs, not how fast.
"""

from __future__ import annotations

import json
import math
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from app.runtime.build import build_demo
from app.runtime.session import SessionOptions
from app.sim.world import WorldConfig
from tracking.sim.camera import MARKER_APPEARANCES

pytestmark = pytest.mark.slow


@pytest.mark.parametrize("name", ["saturated", "soft", "defocus"])
def test_the_scripted_procedure_completes_on_each_appearance(name):
    session = build_demo(
        seed=1, options=SessionOptions(headless=True), world_config=WorldConfig(seed=1, appearance=name)
    )
    assert session.world.render_config == MARKER_APPEARANCES[name]
    session.start()
    try:
        session.run_for(90.0)  # returns when the procedure is done (~35 s); a busy machine may take longer
    finally:
        session.stop()
    s = session.summary()
    assert s["error"] is None
    assert session.done.is_set(), (name, s["operator_phases"])
    assert s["operator_phases"][:4] == ["approach", "aiming", "inserting", "holding"]
    assert "insertion" in s["phases"]
    assert s["labelling_correct_fraction"] >= 0.9, (name, s["labelling_correct_fraction"])
    fe = s["final_error_mm"]
    assert math.isfinite(fe["norm"]) and fe["norm"] < 5.0, (name, fe)


def test_the_headless_demo_runs_with_a_60_fps_camera():
    session = build_demo(seed=2, options=SessionOptions(headless=True), fps=60.0, operator=False)
    session.start()
    try:
        session.run_for(4.0)
    finally:
        session.stop()
    s = session.summary()
    assert s["error"] is None and s["frames"] > 20
    assert session.source.fps == 60.0
    # the camera's frames are exposed on its 60 Hz clock (indices skip the frames a busy loop was late for)
    assert s["dropped_frames"] >= 0 and s["latency_ms"] is None  # button never pressed: no SET was sent


def test_demo_cli_takes_the_marker_appearance_and_the_rate(tmp_path: Path):
    out = tmp_path / "summary.json"
    args = ["--headless", "--duration", "5", "--summary", str(out), "--seed", "4", "--fps", "60"]
    proc = subprocess.run(
        [sys.executable, "-m", "app", "demo", *args, "--marker-appearance", "soft"],
        capture_output=True,
        text=True,
        timeout=180,
    )
    assert proc.returncode == 0, proc.stderr
    assert json.loads(out.read_text())["frames"] > 0
    bad = subprocess.run(
        [sys.executable, "-m", "app", "demo", "--headless", "--marker-appearance", "glossy"],
        capture_output=True,
        text=True,
        timeout=60,
    )
    assert bad.returncode == 2 and "glossy" in bad.stderr and "Traceback" not in bad.stderr


def test_the_world_draws_its_named_appearance():
    from app.sim.snapshot import STILL, snapshot

    frames = {
        name: snapshot(5, config=WorldConfig(**{**vars(STILL), "appearance": name}))
        for name in ("default", "saturated", "defocus")
    }
    assert frames["default"].world.render_config == MARKER_APPEARANCES["default"]
    # saturated discs clip at 255; the default markers peak at 235 (plus noise); defocused spots are dimmer wide
    assert int(frames["saturated"].left.max()) == 255
    assert np.count_nonzero(frames["saturated"].left == 255) > 10 * max(
        np.count_nonzero(frames["default"].left == 255), 1
    )
    assert not np.array_equal(frames["default"].left, frames["defocus"].left)
    with pytest.raises(ValueError, match="world.appearance: expected one of"):
        WorldConfig(appearance="glossy")
