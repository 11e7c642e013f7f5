"""app.recording: MCAP session files, read back by our reader and by the mcap library; crash safety."""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import threading
import time
from pathlib import Path

import numpy as np
import pytest
from mcap.reader import make_reader

from app.recording import Recorder, frame_result_payload, iter_records, read_session, read_session_info
from app.recording.payloads import dataclass_payload
from app.recording.writer import IMAGE_SCHEMA_NAME

REPO = Path(__file__).resolve().parents[3]


def _image(seed: int = 0) -> np.ndarray:
    rng = np.random.default_rng(seed)
    img = np.zeros((90, 160), np.uint8)
    img[rng.integers(0, 90, 40), rng.integers(0, 160, 40)] = 255
    return img


def test_roundtrip_json_and_images(tmp_path):
    path = tmp_path / "s" / "session.mcap"
    t0 = time.monotonic()
    left, right = _image(1), _image(2)
    with Recorder(
        path, metadata={"calib": "CALIB.json", "fps": 30.0}, image_format="png", async_images=False
    ) as rec:  # synchronous: the file order is the call order
        rec.write("/tracking/result", t0, {"index": 0, "points_mm": np.array([[1.0, 2.0, np.nan]])})
        rec.write_image("/frames/left", t0, left)
        rec.write_image("/frames/right", t0, right)
        rec.write("/device/status", t0 + 0.05, {"az_deg": 12.5, "button": True})
    msgs = list(read_session(path))
    assert [m[0] for m in msgs] == ["/tracking/result", "/frames/left", "/frames/right", "/device/status"]
    assert msgs[0][1] == pytest.approx(t0, abs=1e-6)
    assert msgs[3][1] == pytest.approx(t0 + 0.05, abs=1e-6)
    assert msgs[0][2]["points_mm"] == [[1.0, 2.0, None]]  # NaN -> null
    np.testing.assert_array_equal(msgs[1][2]["image"], left)  # PNG is lossless
    np.testing.assert_array_equal(msgs[2][2]["image"], right)
    assert msgs[1][2]["format"] == "png" and msgs[1][2]["frame_id"] == "left"
    info = read_session_info(path)
    assert info.complete and info.truncated is None
    assert info.metadata["calib"] == "CALIB.json" and info.metadata["fps"] == 30.0
    assert info.message_counts == {
        "/tracking/result": 1,
        "/frames/left": 1,
        "/frames/right": 1,
        "/device/status": 1,
    }


def test_closed_file_is_standard_mcap_with_json_schemas(tmp_path):
    """The mcap library's own seeking reader (what Foxglove-style tools use) reads the closed file."""
    path = tmp_path / "session.mcap"
    t0 = time.monotonic()
    with Recorder(path, metadata={}) as rec:
        for i in range(5):
            rec.write("/steering/decision", t0 + i, {"send": True, "az_deg": float(i)})
        rec.write_image("/frames/left", t0, _image())
    with open(path, "rb") as fh:
        reader = make_reader(fh)
        summary = reader.get_summary()
        assert summary is not None and summary.statistics.message_count == 6
        topics = {c.topic: c for c in summary.channels.values()}
        assert topics["/steering/decision"].message_encoding == "json"
        schema = summary.schemas[topics["/steering/decision"].schema_id]
        assert schema.encoding == "jsonschema" and json.loads(schema.data)["title"] == "/steering/decision"
        assert summary.schemas[topics["/frames/left"].schema_id].name == IMAGE_SCHEMA_NAME
        decoded = [json.loads(m.data) for _, c, m in reader.iter_messages(topics=["/steering/decision"])]
    assert [d["az_deg"] for d in decoded] == [0.0, 1.0, 2.0, 3.0, 4.0]


def test_async_images_all_arrive_in_time_order_per_camera(tmp_path):
    path = tmp_path / "async.mcap"
    t0 = time.monotonic()
    images = [_image(k) for k in range(10)]
    with Recorder(path, metadata={}, image_format="png") as rec:
        for k, img in enumerate(images):
            rec.write_image("/frames/left", t0 + k / 30, img)
            rec.write("/tracking/result", t0 + k / 30, {"k": k})
            img[:] = 0  # the caller may reuse its buffer: the recorder copied it
    assert rec.images_dropped == 0
    left = [(t, p["image"]) for topic, t, p in read_session(path) if topic == "/frames/left"]
    assert [round(t - t0, 6) for t, _ in left] == [round(k / 30, 6) for k in range(10)]
    for (_, got), k in zip(left, range(10), strict=True):
        np.testing.assert_array_equal(got, _image(k))


def test_async_images_beyond_the_queue_are_dropped_not_blocking(tmp_path):
    """A recorder must never stall the tracking loop: images the worker cannot keep up with are counted."""
    rng = np.random.default_rng(0)
    noise = rng.integers(0, 255, (480, 640), dtype=np.uint8)  # incompressible: slow PNG
    with Recorder(tmp_path / "drop.mcap", metadata={}, image_format="png", max_pending_images=2) as rec:
        for k in range(40):
            rec.write_image("/frames/left", float(k), noise)
    written = sum(1 for _ in read_session(tmp_path / "drop.mcap"))
    assert rec.images_dropped > 0 and written + rec.images_dropped == 40


def test_jpeg_images_are_close(tmp_path):
    path = tmp_path / "j.mcap"
    img = np.full((64, 64), 40, np.uint8)
    img[20:40, 20:40] = 220
    with Recorder(path, metadata={}, image_format="jpeg", jpeg_quality=95) as rec:
        rec.write_image("/frames/left", time.monotonic(), img)
    ((_, _, payload),) = read_session(path)
    assert payload["format"] == "jpeg"
    assert np.abs(payload["image"].astype(int) - img).mean() < 3.0


def test_threads_write_concurrently(tmp_path):
    path = tmp_path / "threads.mcap"
    rec = Recorder(path, metadata={})
    t0 = time.monotonic()

    def worker(k: int) -> None:
        for i in range(200):
            rec.write(f"/w{k}", t0 + i * 1e-3, {"k": k, "i": i})

    threads = [threading.Thread(target=worker, args=(k,)) for k in range(4)]
    for th in threads:
        th.start()
    for th in threads:
        th.join()
    rec.close()
    by_topic: dict[str, list[int]] = {}
    for msg in iter_records(path):
        by_topic.setdefault(msg.topic, []).append(msg.payload["i"])
        assert msg.sequence == msg.payload["i"] + 1  # per-channel sequence counter
    assert {k: v for k, v in by_topic.items()} == {f"/w{k}": list(range(200)) for k in range(4)}


def test_truncated_file_recovers_every_complete_message(tmp_path):
    path = tmp_path / "full.mcap"
    with Recorder(path, metadata={}) as rec:
        for i in range(50):
            rec.write("/cues", time.monotonic(), {"seq": i, "text": "x" * 50})
    data = path.read_bytes()
    cut = tmp_path / "cut.mcap"
    counts = []
    for fraction in (0.25, 0.5, 0.9):
        cut.write_bytes(data[: int(len(data) * fraction)])
        seqs = [p["seq"] for _, _, p in read_session(cut)]
        assert seqs == list(range(len(seqs)))  # a prefix, nothing garbled
        counts.append(len(seqs))
        assert not read_session_info(cut).complete
    assert 0 < counts[0] < counts[1] < counts[2] < 50


def test_sigkill_loses_at_most_about_a_second(tmp_path):
    """A recording process killed with SIGKILL: the file holds everything up to ~the last flush."""
    path = tmp_path / "crash.mcap"
    child = (
        "import sys, time\n"
        "from app.recording import Recorder\n"
        f"rec = Recorder({str(path)!r}, metadata={{'kind': 'crash-test'}})\n"
        "i = 0\n"
        "while True:\n"
        "    t = time.monotonic()\n"
        "    rec.write('/tracking/result', t, {'i': i, 't': t})\n"
        "    print(i, t, flush=True)\n"
        "    i += 1\n"
        "    time.sleep(0.01)\n"
    )
    proc = subprocess.Popen(
        [sys.executable, "-c", child], cwd=REPO, stdout=subprocess.PIPE, text=True, env={**os.environ}
    )
    try:
        last_i, last_t = -1, 0.0
        assert proc.stdout is not None
        for line in proc.stdout:
            last_i, last_t = int(line.split()[0]), float(line.split()[1])
            if last_i >= 150:  # ~1.5 s of recording, several flushes
                break
        os.kill(proc.pid, signal.SIGKILL)
        proc.wait(timeout=10)
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait(timeout=10)
    records = list(read_session(path))
    info = read_session_info(path)
    assert not info.complete and info.message_counts["/tracking/result"] == len(records)
    ids = [p["i"] for _, _, p in records]
    assert ids == list(range(len(ids))) and len(ids) > 0
    lost_s = last_t - records[-1][1]
    assert lost_s <= 1.0, f"lost {lost_s:.3f} s ({last_i + 1 - len(ids)} messages)"


def test_bad_inputs(tmp_path):
    with pytest.raises(ValueError, match="image_format"):
        Recorder(tmp_path / "a.mcap", metadata={}, image_format="bmp")
    rec = Recorder(tmp_path / "b.mcap", metadata={})
    with pytest.raises(ValueError, match="topic"):
        rec.write("no-slash", 0.0, {})
    with pytest.raises(ValueError, match="payload must be a dict"):
        rec.write("/x", 0.0, [1, 2])  # type: ignore[arg-type]
    with pytest.raises(ValueError, match="finite"):
        rec.write("/x", float("nan"), {})
    with pytest.raises(ValueError, match="uint8"):
        rec.write_image("/frames/left", 0.0, np.zeros((4, 4), np.float32))
    rec.close()
    rec.close()  # idempotent
    with pytest.raises(ValueError, match="closed"):
        rec.write("/x", 0.0, {})
    (tmp_path / "junk.mcap").write_bytes(b"not an mcap file at all")
    with pytest.raises(ValueError, match="not an MCAP"):
        list(read_session(tmp_path / "junk.mcap"))
    with pytest.raises(FileNotFoundError):
        list(read_session(tmp_path / "missing.mcap"))


def test_converters():
    from dataclasses import dataclass

    @dataclass(frozen=True)
    class Status:
        az_deg: float
        flags: int
        arr: np.ndarray

    assert dataclass_payload(Status(1.5, 4, np.array([np.nan, 2.0]))) == {
        "az_deg": 1.5,
        "flags": 4,
        "arr": [None, 2.0],
    }
    with pytest.raises(ValueError, match="dataclass"):
        dataclass_payload({"a": 1})


def test_frame_result_payload_of_a_real_result():
    """The /tracking/result payload of a real pipeline result (also what locate/track print): JSON-safe, full
    precision unless rounded."""
    from app.sim.snapshot import snapshot

    frame = snapshot(3)
    result = frame.process(index=7)
    payload = frame_result_payload(result)
    text = json.dumps(payload, allow_nan=False)  # NaN-free
    back = json.loads(text)
    assert back["index"] == 7 and len(back["labels"]) == len(frame.model.markers_mm)
    assert back["n_blobs"] == [len(result.blobs_left), len(result.blobs_right)]
    for i, row in enumerate(back["markers"]):
        assert (row is None) == (i in result.missing)
    assert np.allclose(back["tool"]["T_camera_tool"], result.tool.T_camera_tool, atol=1e-12)
    assert back["registration"]["mode"] == result.registration.mode and "rigid_fre_mm" in back["registration"]
    assert np.allclose(back["lesions"][0]["estimate_mm"], result.lesions[0].estimate_mm, atol=1e-12)
    assert len(back["blobs_left"]["centroids_px"]) == len(result.blobs_left.centroids_px)
    assert "surface_camera_mm" not in back
    rounded = frame_result_payload(result, decimals=2)
    assert rounded["tool"]["tip_mm"] == [round(float(v), 2) for v in result.tool.tip_mm]
