"""`breastnav replay`: a recorded session's raw frames reprocessed through the real pipeline with new parameters."""

from __future__ import annotations

import dataclasses
import json
from pathlib import Path

import numpy as np
import pytest

from app.cli import main
from app.recording import (
    Recorder,
    RecordingSource,
    frame_result_payload,
    read_session,
    read_session_info,
    session_metadata,
)
from app.sim.snapshot import STILL
from app.sim.world import SimWorld
from app.study import StudyConfig
from app.study.trial import setup

TRUTH = Path(__file__).resolve().parents[2] / "data" / "study" / "phantom_seed3.truth.json"
N_FRAMES = 6


@pytest.fixture(scope="module")
def recording(tmp_path_factory) -> tuple[Path, list[np.ndarray]]:
    """A session recorded like the app does: raw frames, the live results and the simulator's truth."""
    from app.runtime.tracker import Tracker

    env = setup(StudyConfig(trials=1, seed=3, phantom_truth=str(TRUTH)))
    # A room where the labeller is sure from the first frame (no stray reflections, a placement that shows most
    # markers): the JPEG test is about the image format. In the seed-3 room only 6 of 10 markers triangulate
    # and the start-up stays unsure, so a 0.05 px centroid change from JPEG picks 5 or 6 markers (1.9 mm).
    world = SimWorld(
        env.patient, env.tool, env.calib, config=dataclasses.replace(STILL, n_distractors=0, seed=4)
    )
    tracker = Tracker(env.context, env.pipelines["tps"])
    path = tmp_path_factory.mktemp("rec") / "session.mcap"
    rng = np.random.default_rng(0)
    lesions = []
    meta = session_metadata(calib=env.calib, model=env.patient.model, tool=env.tool, kind="test")
    with Recorder(path, metadata=meta, image_format="png") as rec:  # lossless, so a replay is bit-exact
        for i in range(N_FRAMES):
            t = 100.0 + i / 30.0
            (left, right), truth = world.render(t, rng)
            result = tracker.process(left, right, index=i, t_capture=t)
            rec.write_image("/frames/left", t, left)
            rec.write_image("/frames/right", t, right)
            rec.write("/tracking/result", t, frame_result_payload(result))
            rec.write("/truth", t, truth.to_json())
            lesions.append(truth.lesion_mm)
            world.advance(2.0)
    return path, lesions


def test_recording_source_pairs_frames_with_truth(recording):
    path, lesions = recording
    src = RecordingSource(path)
    frames = []
    while (f := src.read()) is not None:
        frames.append(f)
    assert src.ended and len(frames) == N_FRAMES
    assert [f.index for f in frames] == list(range(N_FRAMES))
    assert frames[2].t_capture == pytest.approx(100.0 + 2 / 30.0, abs=1e-6)
    np.testing.assert_allclose(frames[3].truth["world"].lesion_mm, lesions[3])
    first_left = next(p["image"] for topic, _, p in read_session(path) if topic == "/frames/left")
    np.testing.assert_array_equal(frames[0].left, first_left)


def test_headless_replay_with_new_parameters(recording, tmp_path, capsys):
    path, _ = recording
    summary_path = tmp_path / "summary.json"
    out = tmp_path / "replayed.mcap"
    code = main(
        [
            "replay",
            str(path),
            "--headless",
            "--as-fast-as-possible",
            "--registration",
            "rigid",
            "--summary",
            str(summary_path),
            "--record",
            str(out),
        ]
    )
    assert code == 0
    printed = json.loads(capsys.readouterr().out)
    summary = json.loads(summary_path.read_text())
    assert printed["frames"] == summary["frames"] == N_FRAMES
    assert summary["params"]["registration"] == "rigid"
    assert summary["registration_modes"] == {"rigid": N_FRAMES}
    assert summary["tool_visible_fraction"] == 1.0
    err = summary["lesion_error_vs_truth_mm"]
    assert err["n"] == N_FRAMES and err["mean"] < 5.0  # rigid, deformed breast: a few mm
    # The recorded live results were TPS: rigid moves the estimate (by something, not by a lot).
    change = summary["lesion_change_vs_recorded_mm"]
    assert change["n"] == N_FRAMES and 0.0 < change["mean"] < 5.0
    replayed = read_session_info(out)
    assert replayed.complete and replayed.message_counts["/tracking/result"] == N_FRAMES
    assert replayed.metadata["kind"] == "replay"


def test_replay_same_parameters_reproduces_the_recording(recording, capsys):
    path, _ = recording
    assert main(["replay", str(path), "--headless", "--as-fast-as-possible"]) == 0
    summary = json.loads(capsys.readouterr().out)
    assert summary["lesion_change_vs_recorded_mm"]["max"] < 1e-6  # deterministic pipeline, same frames


def test_jpeg_recording_replays_within_a_hair(tmp_path, recording, capsys):
    """The default JPEG frames: the replayed estimates stay within 0.1 mm of the live (uncompressed) ones."""
    path, _ = recording
    jpeg = tmp_path / "jpeg.mcap"
    with Recorder(jpeg, metadata=read_session_info(path).metadata) as rec:
        for topic, t, payload in read_session(path):
            if topic.startswith("/frames/"):
                rec.write_image(topic, t, payload["image"])
            else:
                rec.write(topic, t, payload)
    assert main(["replay", str(jpeg), "--headless", "--as-fast-as-possible"]) == 0
    summary = json.loads(capsys.readouterr().out)
    assert summary["frames"] == N_FRAMES and summary["lesion_change_vs_recorded_mm"]["max"] < 0.1


def test_replay_without_frames_or_context_is_a_one_line_error(tmp_path, capsys):
    bare = tmp_path / "bare.mcap"
    with Recorder(bare, metadata={"kind": "test"}) as rec:
        rec.write("/device/status", 1.0, {"az_deg": 0.0})
    assert main(["replay", str(bare), "--headless"]) == 2
    assert "no raw frames" in capsys.readouterr().err
    nometa = tmp_path / "nometa.mcap"
    with Recorder(nometa, metadata={"kind": "test"}) as rec:
        img = np.zeros((120, 160), np.uint8)
        rec.write_image("/frames/left", 1.0, img)
        rec.write_image("/frames/right", 1.0, img)
    assert main(["replay", str(nometa), "--headless"]) == 2
    err = capsys.readouterr().err
    assert err.startswith("breastnav: error:") and "--calib" in err
    with pytest.raises(SystemExit) as exc:  # argparse's existing_file
        main(["replay", str(tmp_path / "missing.mcap"), "--headless"])
    assert exc.value.code == 2 and "no such file" in capsys.readouterr().err


def test_replay_through_the_app_with_viewer(recording, tmp_path, capsys):
    """Without --headless the recorded frames drive the live app (viewer on a free port, no device)."""
    path, _ = recording
    summary = tmp_path / "app_summary.json"
    assert main(["replay", str(path), "--port", "0", "--summary", str(summary)]) == 0
    out = capsys.readouterr().out
    url_line = next(
        line for line in out.splitlines() if line.startswith('{"url"')
    )  # viser prints a banner too
    assert json.loads(url_line)["url"].startswith("http://127.0.0.1:")
    assert json.loads(summary.read_text())["frames"] == N_FRAMES
