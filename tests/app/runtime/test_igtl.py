"""app.runtime.igtl: a real pyigtl client receives the needle transforms and the lesion/marker points."""

from __future__ import annotations

import threading
import time
from types import SimpleNamespace

import numpy as np
import pyigtl
import pytest

from app.runtime.igtl import IgtlStreamer, monotonic_to_unix


def _rot(az_deg: float, el_deg: float) -> np.ndarray:
    a, e = np.radians(az_deg), np.radians(el_deg)
    ry = np.array([[np.cos(a), 0, np.sin(a)], [0, 1, 0], [-np.sin(a), 0, np.cos(a)]])
    rx = np.array([[1, 0, 0], [0, np.cos(e), -np.sin(e)], [0, np.sin(e), np.cos(e)]])
    return ry @ rx


def _result(t: float) -> SimpleNamespace:
    """The fields IgtlStreamer reads, in the FrameResult contract's shapes."""
    T = np.eye(4)
    T[:3, :3] = _rot(20.0, -10.0)
    T[:3, 3] = [12.0, -30.0, 310.0]
    markers = np.array([[1.0, 2.0, 300.0], [np.nan, np.nan, np.nan], [5.0, -6.0, 305.5]])
    return SimpleNamespace(
        t_capture=t,
        tool=SimpleNamespace(T_camera_tool=T, tip_mm=np.array([40.0, -20.0, 350.0])),
        lesions=(SimpleNamespace(name="L1", estimate_mm=np.array([3.0, 4.0, 320.0]), expected_error_mm=1.0),),
        markers_camera_mm=markers,
    )


def _receive(streamer: IgtlStreamer, client: pyigtl.OpenIGTLinkClient, result, names, timeout=10.0):
    """Publish until the client has one message of each name (the connection comes up asynchronously)."""
    got: dict[str, pyigtl.MessageBase] = {}
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline and len(got) < len(names):
        streamer.publish(result)
        for name in names:
            if name not in got:
                msg = client.wait_for_message(name, timeout=0.05)
                if msg is not None:
                    got[name] = msg
    return got


@pytest.fixture()
def pair():
    streamer = IgtlStreamer(0)
    client = pyigtl.OpenIGTLinkClient(host="127.0.0.1", port=streamer.port)
    yield streamer, client
    client.stop()
    streamer.stop()


def test_client_receives_transforms_and_points(pair):
    streamer, client = pair
    t = time.monotonic() - 0.5  # captured half a second ago
    result = _result(t)
    names = ["NeedleToCamera", "NeedleTipToCamera", "Lesion", "Markers"]
    got = _receive(streamer, client, result, names)
    assert set(got) == set(names)
    np.testing.assert_allclose(got["NeedleToCamera"].matrix, result.tool.T_camera_tool, atol=1e-4)
    tip = got["NeedleTipToCamera"].matrix
    np.testing.assert_allclose(tip[:3, 3], result.tool.tip_mm, atol=1e-4)
    np.testing.assert_allclose(tip[:3, :3], result.tool.T_camera_tool[:3, :3], atol=1e-5)
    lesion = got["Lesion"]
    assert lesion.names == ["L1"]
    np.testing.assert_allclose(lesion.positions[0], [3.0, 4.0, 320.0], atol=1e-4)
    markers = got["Markers"]
    assert markers.names == ["M0", "M2"]  # the missing marker is not sent
    np.testing.assert_allclose(markers.positions, [[1.0, 2.0, 300.0], [5.0, -6.0, 305.5]], atol=1e-4)
    for msg in got.values():  # capture time, not send time (OpenIGTLink stamps are Unix seconds)
        assert msg.timestamp == pytest.approx(monotonic_to_unix(t), abs=0.05)


def test_missing_tool_sends_no_transform(pair):
    streamer, client = pair
    result = _result(time.monotonic())
    result.tool = None
    msgs = streamer.messages_for(result)
    assert [m.device_name for m in msgs] == ["Lesion", "Markers"]
    got = _receive(streamer, client, result, ["Lesion"])
    assert "Lesion" in got
    assert client.wait_for_message("NeedleToCamera", timeout=0.2) is None


def test_nothing_queued_without_client():
    with IgtlStreamer(0) as streamer:
        assert not streamer.connected
        assert streamer.publish(_result(time.monotonic())) == 0
        assert streamer.sent == 0


def test_works_from_a_worker_thread_and_rejects_bad_port():
    """pyigtl's own server installs signal handlers (main thread only); ours must start anywhere."""
    errors: list[BaseException] = []

    def start_stop() -> None:
        try:
            IgtlStreamer(0).stop()
        except BaseException as exc:  # noqa: BLE001 - reported below
            errors.append(exc)

    th = threading.Thread(target=start_stop)
    th.start()
    th.join(timeout=10)
    assert not errors
    with pytest.raises(ValueError, match="igtl port"):
        IgtlStreamer(70000)


def test_real_pipeline_result_streams_its_pose_and_estimates(pair):
    """A FrameResult from the real pipeline on a rendered phantom frame, received by a real client."""
    from app.sim.snapshot import snapshot

    frame = snapshot(3)
    result = frame.process(t_capture=time.monotonic())
    assert result.tool is not None and result.lesions
    streamer, client = pair
    got = _receive(streamer, client, result, ["NeedleToCamera", "NeedleTipToCamera", "Lesion", "Markers"])
    np.testing.assert_allclose(got["NeedleToCamera"].matrix, result.tool.T_camera_tool, atol=1e-3)
    np.testing.assert_allclose(got["NeedleTipToCamera"].matrix[:3, 3], result.tool.tip_mm, atol=1e-3)
    np.testing.assert_allclose(got["Lesion"].positions[0], result.lesions[0].estimate_mm, atol=1e-3)
    assert got["Lesion"].names == [result.lesions[0].name]
    seen = np.flatnonzero(np.all(np.isfinite(result.markers_camera_mm), axis=1))
    assert got["Markers"].names == [f"M{i}" for i in seen]
