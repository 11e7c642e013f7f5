"""app.ui.security: the attacks the issue found, sent with a raw websocket client (viser's subprotocol, large
frames), against a real control server and a real observer server publishing a real SharedState. Each attack
must have no effect; a client with the right Origin and token shows that the same message would have had one.
"""

from __future__ import annotations

import json
import subprocess
import sys
import time
import urllib.error
import urllib.request

import msgspec
import pytest
import viser
from websockets.exceptions import InvalidStatus
from websockets.sync.client import connect

from app.ui.security import COOKIE_PREFIX, Guard, new_token, open_server, url_with_token
from app.ui.viewer import Viewer

SUBPROTOCOL = f"viser-v{viser.__version__}"


@pytest.fixture()
def servers(app_state):
    token = new_token()
    guard = Guard(host="127.0.0.1", token=token)
    oguard = Guard(host="127.0.0.1", token=None)
    control = open_server(host="127.0.0.1", port=0, label="breastnav", guard=guard)
    observer = open_server(host="127.0.0.1", port=0, label="breastnav observer", guard=oguard)
    cv = Viewer(control, app_state, controls=True)
    ov = Viewer(observer, app_state, controls=False)
    yield {
        "token": token,
        "guard": guard,
        "oguard": oguard,
        "control": control,
        "observer": observer,
        "cv": cv,
        "ov": ov,
        "state": app_state,
    }
    control.stop()
    observer.stop()


def _ws(server, *, path: str = "/", origin: str | None):
    headers = {} if origin is None else {"Origin": origin}
    return connect(
        f"ws://127.0.0.1:{server.get_port()}{path}",
        subprotocols=[SUBPROTOCOL],
        max_size=None,
        open_timeout=20,
        additional_headers=headers,
    )


CAMERA = msgspec.msgpack.encode(
    {
        "type": "ViewerCameraMessage",
        "wxyz": [1.0, 0.0, 0.0, 0.0],
        "position": [0.0, 0.0, -1.0],
        "fov": 1.0,
        "near": 0.01,
        "far": 100.0,
        "image_height": 480,
        "image_width": 640,
        "look_at": [0.0, 0.0, 0.0],
        "up_direction": [0.0, -1.0, 0.0],
    }
)  # what a page sends first: viser runs GUI callbacks only for a client that has reported its camera


def _gui_update(uuid: str, value) -> bytes:
    return msgspec.msgpack.encode({"type": "GuiUpdateMessage", "uuid": uuid, "updates": {"value": value}})


def _drain(ws, seconds: float) -> None:
    """Receive (and discard) for `seconds`: the server has then handled what we sent before."""
    end = time.monotonic() + seconds
    while time.monotonic() < end:
        try:
            ws.recv(timeout=0.1)
        except TimeoutError:
            pass


def _own(server) -> str:
    return f"http://127.0.0.1:{server.get_port()}"


@pytest.mark.parametrize(
    "attack, path, origin",
    [
        ("foreign Origin", "/?token={token}", "http://evil.example"),
        ("foreign Origin on our host", "/?token={token}", "http://127.0.0.1:1"),
        ("no token", "/", "{own}"),
        ("wrong token", "/?token=AAAAAAAAAAAAAAAAAAAAAAAAAAAAAAAA", "{own}"),
        ("no Origin", "/?token={token}", None),
    ],
)
def test_hijack_attempts_on_the_control_port_are_refused(servers, attack, path, origin):
    control, state = servers["control"], servers["state"]
    uuid = servers["cv"].gui.volume._impl.uuid
    before = state.params()
    path = path.format(token=servers["token"])
    origin = None if origin is None else origin.format(own=_own(control))
    with pytest.raises(InvalidStatus) as refused:
        with _ws(control, path=path, origin=origin) as ws:
            ws.send(CAMERA)
            ws.send(_gui_update(uuid, 5.0))
            _drain(ws, 0.5)
    assert refused.value.response.status_code == 403, attack
    assert state.params() == before
    assert servers["guard"].refusals and not control.get_clients()


def test_the_right_origin_and_token_can_change_a_value(servers):
    """The positive control: the message the attacks send does change the volume when the client is ours."""
    control, state = servers["control"], servers["state"]
    uuid = servers["cv"].gui.volume._impl.uuid
    with _ws(control, path=f"/?token={servers['token']}", origin=_own(control)) as ws:
        ws.send(CAMERA)
        ws.send(_gui_update(uuid, 5.0))
        deadline = time.monotonic() + 10
        while state.params().volume != pytest.approx(0.05) and time.monotonic() < deadline:
            _drain(ws, 0.1)
    assert state.params().volume == pytest.approx(0.05)
    assert not servers["guard"].refusals


@pytest.mark.parametrize("which", ["control", "observer"])
def test_share_url_requests_are_refused_on_both_servers(servers, which):
    server = servers[which]
    guard = servers["guard" if which == "control" else "oguard"]
    path = f"/?token={servers['token']}" if which == "control" else "/"
    with _ws(server, path=path, origin=_own(server)) as ws:
        ws.send(CAMERA)
        ws.send(msgspec.msgpack.encode({"type": "ShareUrlRequest"}))
        deadline = time.monotonic() + 10
        while (
            not any(r.reason == "share-URL request" for r in guard.refusals) and time.monotonic() < deadline
        ):
            _drain(ws, 0.1)
    assert any(r.reason == "share-URL request" for r in guard.refusals)
    assert server._share_tunnel is None  # no tunnel to share.viser.studio was opened


def test_an_observer_stays_view_only(servers):
    """A value change sent to the observer port, for a control that exists on the control port: no effect."""
    observer, state = servers["observer"], servers["state"]
    before = state.params()
    uuids = [h._impl.uuid for h in servers["cv"].gui.inputs()]
    with _ws(observer, origin=None) as ws:  # observers take no token
        ws.send(CAMERA)
        for uuid in uuids:
            ws.send(_gui_update(uuid, 1))
        ws.send(
            msgspec.msgpack.encode(
                {"type": "GuiFormSubmitMessage", "uuid": servers["cv"].gui.engineering_form._impl.uuid}
            )
        )
        _drain(ws, 1.0)
    assert state.params() == before and state.pop_requests() == []
    # A foreign page may not even watch.
    with pytest.raises(InvalidStatus):
        with _ws(observer, origin="http://evil.example"):
            pass


def _get(url: str) -> tuple[int, dict, bytes]:
    try:
        with urllib.request.urlopen(url, timeout=20) as r:
            return r.status, dict(r.headers), r.read()
    except urllib.error.HTTPError as e:
        return e.code, dict(e.headers), e.read()


def test_the_page_needs_the_token_and_sets_a_strict_cookie(servers):
    control = servers["control"]
    code, _, body = _get(_own(control) + "/")
    assert code == 403 and b"token" in body
    code, headers, body = _get(url_with_token(_own(control), servers["token"]))
    assert code == 200 and b"<html" in body.lower()
    cookie = headers.get("Set-Cookie", "")
    assert cookie.startswith(f"{COOKIE_PREFIX}{control.get_port()}={servers['token']}")
    assert "HttpOnly" in cookie and "SameSite=Strict" in cookie
    code, _, _ = _get(_own(servers["observer"]) + "/")
    assert code == 200  # observers need no token


def test_guard_validates_its_token():
    with pytest.raises(ValueError, match="token: expected a string of at least 16 characters"):
        Guard(host="127.0.0.1", token="short")


def test_the_printed_url_carries_the_token(tmp_path):
    """`breastnav demo` prints {"url": ...} with the token; the page opens with it and is refused without."""
    proc = subprocess.Popen(
        [sys.executable, "-m", "app", "demo", "--duration", "60", "--port", "0", "--no-operator"],
        stdout=subprocess.PIPE,
        stderr=subprocess.DEVNULL,
        text=True,
    )
    try:
        line = proc.stdout.readline()
        doc = json.loads(line)
        url = doc["url"]
        assert "?token=" in url and doc["observer_url"] is None
        base = url.split("/?", 1)[0]
        assert _get(url)[0] == 200 and _get(base + "/")[0] == 403
    finally:
        proc.terminate()
        proc.wait(timeout=20)
    assert proc.returncode == 0
