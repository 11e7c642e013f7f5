"""The viewer in headless Chromium (Playwright driving Debian's chromium): the page loads and draws the mesh,
the threshold slider reaches the detector's parameters, the observer page has no controls, cues reach the
page's log after a click. One browser and one control + one observer server for the module."""

from __future__ import annotations

import time
from pathlib import Path

import numpy as np
import pytest

pytestmark = [pytest.mark.browser, pytest.mark.timeout(120)]

SCREENSHOT = Path("/tmp/breastnav_viewer.png")
# What the page exposes as controls: the viser chrome's own ones are compared against a bare server.
CONTROLS_JS = """() => ({
  inputs: Array.from(document.querySelectorAll('input,textarea,select')).filter(e => e.type !== 'hidden')
            .map(e => e.type + ':' + (e.getAttribute('aria-label') || '')),
  buttons: Array.from(document.querySelectorAll('button,[role=button]'))
            .map(e => e.tagName + ':' + e.innerText.trim() + '|' + (e.getAttribute('aria-label') || '')),
  sliders: document.querySelectorAll('[role=slider], input[type=range]').length,
})"""


def _wait(predicate, timeout: float, what: str) -> None:
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        if predicate():
            return
        time.sleep(0.05)
    raise AssertionError(f"timed out after {timeout} s waiting for {what}")


@pytest.fixture(scope="module")
def browser(chromium_launch):
    from playwright.sync_api import sync_playwright

    with sync_playwright() as p:
        b = p.chromium.launch(**chromium_launch)
        yield b
        b.close()


@pytest.fixture(scope="module")
def servers(app_parts, app_volume):
    import viser

    from app.runtime.state import SharedState, default_params
    from app.ui.viewer import Viewer

    state = SharedState(
        model=app_parts.model, calib=app_parts.calib, tool=app_parts.tool, params=default_params()
    )
    state.update(
        result=app_parts.result, images=app_parts.images, tracking_rate_hz=30.0, latency_ms=14.0, frames=8
    )
    control = viser.ViserServer(host="127.0.0.1", port=0, verbose=False)
    observer = viser.ViserServer(host="127.0.0.1", port=0, verbose=False)
    bare = viser.ViserServer(host="127.0.0.1", port=0, verbose=False)
    # The bare page gets the observer's theme and one passive element, so its chrome matches exactly.
    bare.gui.set_panel_label("breastnav (observer)")
    bare.gui.configure_theme(control_width="medium", show_share_button=False)
    bare.gui.add_markdown("bare viser page")
    cv = Viewer(control, state, controls=True, volume=app_volume).start()
    ov = Viewer(observer, state, controls=False).start()
    yield {"state": state, "control": control, "observer": observer, "bare": bare, "cv": cv, "ov": ov}
    for v in (cv, ov):
        v.stop()
    for s in (control, observer, bare):
        s.stop()


def _open(browser, server, viewer=None, *, size=(960, 640)):
    page = browser.new_page(viewport={"width": size[0], "height": size[1]})
    page.goto(f"http://127.0.0.1:{server.get_port()}/")
    page.wait_for_selector("canvas", timeout=20_000)
    if viewer is not None:
        _wait(lambda: len(viewer.clients()) >= 1, 20.0, "the page's viser client to connect")
        page.wait_for_function("window.breastnav !== undefined", timeout=20_000)
    return page


def test_observer_page_has_no_controls(browser, servers):
    # Runs first and closes its pages: every open page renders WebGL in software and slows the others.
    page = _open(browser, servers["observer"], servers["ov"], size=(640, 480))
    try:
        page.wait_for_function("document.body.innerText.includes('Tracking')", timeout=20_000)
        seen = page.evaluate(CONTROLS_JS)
        body = page.inner_text("body")
    finally:
        page.close()
    bare = _open(browser, servers["bare"], size=(640, 480))
    try:
        chrome = bare.evaluate(CONTROLS_JS)
    finally:
        bare.close()
    assert seen["sliders"] == 0
    assert sorted(seen["inputs"]) == sorted(chrome["inputs"]), "observer shows inputs beyond viser's chrome"

    # Buttons with a text are actions: only viser's own (as on a bare page) may appear. Text-less ones are
    # panel chrome (a page with a panel gets a "Minimize panel" handle a bare page lacks).
    def texts(items: list[str]) -> list[str]:
        return sorted(b.split(":", 1)[1].split("|")[0] for b in items if b.split(":", 1)[1].split("|")[0])

    assert texts(seen["buttons"]) == texts(chrome["buttons"]), "observer shows buttons beyond viser's chrome"
    chrome_labels = {b.split("|", 1)[1] for b in chrome["buttons"]} | {"Minimize panel", "Expand panel"}
    extra = [b for b in seen["buttons"] if b.split("|", 1)[1] not in chrome_labels]
    assert extra == [], f"observer shows buttons beyond viser's chrome: {extra}"
    assert "Tool" in body  # the observer still sees the live status


@pytest.fixture(scope="module")
def control_page(browser, servers):
    page = _open(browser, servers["control"], servers["cv"])
    yield page
    page.close()


def test_page_loads_and_draws_the_scene(control_page, servers):
    page = control_page
    assert page.title() != ""
    # Overview of the live breast and the MRI model; let swiftshader render, then look at the pixels.
    servers["cv"].set_view("overview", servers["cv"].clients()[0])
    page.wait_for_timeout(1500)
    png = page.screenshot(path=str(SCREENSHOT))
    import cv2

    img = cv2.imdecode(np.frombuffer(png, np.uint8), cv2.IMREAD_COLOR)
    scene_part = img[:, : img.shape[1] - 340]  # the panel (~320 px) sits on the right
    assert scene_part.std() > 10.0, "the 3-D view is blank"
    # The live skin colour (TPS-warped surface) is on screen: count pixels near its shaded hue.
    b, g, r = (scene_part[..., i].astype(int) for i in range(3))
    skin = (r > g + 15) & (g > b) & (r > 120)
    assert skin.sum() > 2000, f"only {int(skin.sum())} skin-coloured pixels"
    assert page.get_by_text("Tool", exact=False).count() > 0


def test_threshold_slider_moves_the_detector(control_page, servers):
    page = control_page
    state = servers["state"]
    before = state.params().blobs.threshold
    thumb = page.locator('[role=slider][aria-valuemax="255"]')
    assert thumb.count() == 1
    thumb.focus()
    for _ in range(5):
        page.keyboard.press("ArrowLeft")
    _wait(lambda: state.params().blobs.threshold == before - 5, 10.0, "the threshold to reach the state")
    ev = [e for e in state.events_since(0) if e.kind == "params" and "blobs" in e.detail]
    assert ev and ev[-1].source.startswith("client")


def test_cue_reaches_the_page_log_after_a_click(control_page, servers):
    page = control_page
    page.mouse.click(400, 400)  # the user gesture browsers require before audio
    cue = servers["state"].add_cue("aligned", "Needle aligned")
    page.wait_for_function(f"window.breastnav.log.some(c => c.seq === {cue.seq})", timeout=10_000)
    entry = page.evaluate(f"window.breastnav.log.find(c => c.seq === {cue.seq})")
    assert entry["kind"] == "aligned" and entry["text"] == "Needle aligned" and entry["unlocked"] is True
    assert page.locator("#breastnav-cue").inner_text() == "Needle aligned"
    # Muted: still logged and shown, no sound.
    servers["state"].set_params("test", muted=True)
    beep = servers["state"].add_cue("beep", "12.0 mm", pitch_hz=900.0)
    page.wait_for_function(f"window.breastnav.log.some(c => c.seq === {beep.seq})", timeout=10_000)
    entry = page.evaluate(f"window.breastnav.log.find(c => c.seq === {beep.seq})")
    assert entry["muted"] is True and entry["played"] is False and entry["pitch_hz"] == 900.0
    servers["state"].set_params("test", muted=False)


def test_camera_view_button_moves_the_clicking_client(control_page, servers):
    page = control_page
    client = servers["cv"].clients()[0]
    servers["cv"].set_view("side", client)
    _wait(lambda: np.linalg.norm(client.camera.position) > 0.1, 10.0, "the side view to reach the client")
    page.get_by_role("button", name="Camera view").click()
    # The browser reports its camera back: it now sits at the left camera's optical centre.
    _wait(lambda: np.linalg.norm(client.camera.position) < 1e-3, 10.0, "the camera view to reach the client")
