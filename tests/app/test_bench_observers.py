"""The observers bench's websocket clients are served like pages: each one counts as a viewer client (it sends a
camera message first, as a page does on its first frame) and receives the scene and status, so the row "4 websocket
observers" measures the cost of serving them, not an idle publisher."""

from app.bench.observers import _with_websockets


def test_websocket_observers_receive_what_a_page_would():
    out = _with_websockets(2, 3.0, 0)
    assert out["control_client"]["messages_per_s"] > 1.0, out
    assert out["control_client"]["kbytes_per_s"] > 1.0, out
    assert len(out["observer_clients"]) == 2
    for obs in out["observer_clients"]:
        assert obs["messages_per_s"] > 1.0 and obs["kbytes_per_s"] > 1.0, out
