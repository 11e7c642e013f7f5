"""The viewer in headless Chromium (Playwright driving Debian's chromium): the page loads and draws the mesh,
the targeting view shows the session's numbers, engineering changes need the toggle and Apply, the observer
page has no controls, cues and sound: a click before the audio set-up does not lock sound, and beeps keep
their spacing while the page's main thread is blocked for a second; a foreign page cannot open the control
websocket. One browser and one control + one observer server for the module; every wait is on a condition.
"""

from __future__ import annotations

import http.server
import math
import threading
import time
from pathlib import Path

import numpy as np
import pytest

from app.ui import audio
from tests.support import wait_until

pytestmark = [pytest.mark.browser, pytest.mark.timeout(180)]

SCREENSHOT = Path("/tmp/breastnav_viewer.png")
# What the page exposes as controls outside our overlay: the viser chrome's own ones are compared against a
# bare server.
CONTROLS_JS = """() => {
  const outside = e => !e.closest('#bn-root');
  return {
    inputs: Array.from(document.querySelectorAll('input,textarea,select')).filter(e => e.type !== 'hidden')
              .filter(outside).map(e => e.type + ':' + (e.getAttribute('aria-label') || '')),
    buttons: Array.from(document.querySelectorAll('button,[role=button]')).filter(outside)
              .map(e => e.tagName + ':' + e.innerText.trim() + '|' + (e.getAttribute('aria-label') || '')),
    sliders: document.querySelectorAll('[role=slider], input[type=range]').length,
    overlay: Array.from(document.querySelectorAll('#bn-root button, #bn-root input, #bn-root select'))
              .map(e => e.id),
  };
}"""
WAIT_MS = 60_000  # generous: software WebGL on a busy 2-core machine


def _new_page(browser, **kwargs):
    """A page whose every Playwright call (navigation, clicks, screenshots) waits up to WAIT_MS."""
    page = browser.new_page(**kwargs)
    page.set_default_timeout(WAIT_MS)
    page.set_default_navigation_timeout(WAIT_MS)
    return page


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
    from app.ui.security import Guard, new_token, open_server, url_with_token
    from app.ui.viewer import Viewer

    state = SharedState(
        model=app_parts.model, calib=app_parts.calib, tool=app_parts.tool, params=default_params()
    )
    state.update(
        result=app_parts.result, images=app_parts.images, tracking_rate_hz=30.0, latency_ms=14.0, frames=8
    )
    token = new_token()
    guard = Guard(host="127.0.0.1", token=token)
    control = open_server(host="127.0.0.1", port=0, label="breastnav", guard=guard)
    observer = open_server(
        host="127.0.0.1", port=0, label="breastnav observer", guard=Guard(host="127.0.0.1", token=None)
    )
    bare = viser.ViserServer(host="127.0.0.1", port=0, verbose=False)
    # The bare page gets the observer's theme and one passive element, so its chrome matches exactly.
    bare.gui.set_panel_label("breastnav (observer)")
    bare.gui.configure_theme(control_width="medium", show_share_button=False)
    bare.gui.add_markdown("bare viser page")
    cv = Viewer(control, state, controls=True, volume=app_volume).start()
    ov = Viewer(observer, state, controls=False).start()
    url = url_with_token(f"http://127.0.0.1:{control.get_port()}", token)
    yield {
        "state": state,
        "control": control,
        "observer": observer,
        "bare": bare,
        "cv": cv,
        "ov": ov,
        "url": url,
        "token": token,
        "guard": guard,
    }
    for v in (cv, ov):
        v.stop()
    for s in (control, observer, bare):
        s.stop()


def _open(browser, url, viewer=None, *, size=(1100, 760)):
    page = _new_page(browser, viewport={"width": size[0], "height": size[1]})
    n = 0 if viewer is None else len(viewer.clients())
    page.goto(url)
    page.wait_for_selector("canvas", state="attached", timeout=WAIT_MS)
    if viewer is not None:
        wait_until(lambda: len(viewer.clients()) > n, 60.0, "the page's viser client to connect")
        page.wait_for_function("window.breastnav && window.breastnav.updates > 0", timeout=WAIT_MS)
    return page


def test_observer_page_has_no_controls(browser, servers):
    # Runs first and closes its pages: every open page renders WebGL in software and slows the others.
    page = _open(
        browser, f"http://127.0.0.1:{servers['observer'].get_port()}/", servers["ov"], size=(640, 480)
    )
    try:
        page.wait_for_function("document.body.innerText.includes('VIEW ONLY')", timeout=WAIT_MS)
        seen = page.evaluate(CONTROLS_JS)
    finally:
        page.close()
    bare = _new_page(browser, viewport={"width": 640, "height": 480})
    try:
        bare.goto(f"http://127.0.0.1:{servers['bare'].get_port()}/")
        bare.wait_for_selector("canvas", state="attached", timeout=WAIT_MS)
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
    # The overlay's one button turns this page's own sound on; it reaches nothing on the server.
    assert seen["overlay"] == ["bn-sound"]


@pytest.fixture(scope="module")
def control_page(browser, servers):
    page = _open(browser, servers["url"], servers["cv"])
    yield page
    page.close()


def test_page_loads_and_draws_the_scene(control_page, servers):
    page = control_page
    assert page.title() != ""
    servers["cv"].set_view("overview", servers["cv"].clients()[0])
    page.wait_for_timeout(1500)  # let swiftshader render the moved view before looking at the pixels
    png = page.screenshot(path=str(SCREENSHOT), timeout=WAIT_MS)
    import cv2

    img = cv2.imdecode(np.frombuffer(png, np.uint8), cv2.IMREAD_COLOR)
    scene_part = img[:, 330 : img.shape[1] - 340]  # the overlay is on the left, the panel on the right
    assert scene_part.std() > 10.0, "the 3-D view is blank"
    b, g, r = (scene_part[..., i].astype(int) for i in range(3))
    skin = (r > g + 15) & (g > b) & (r > 120)
    assert skin.sum() > 2000, f"only {int(skin.sum())} skin-coloured pixels"


def test_targeting_view_shows_the_session_numbers(
    control_page, servers, app_parts, make_decision, device_status
):
    from app.ui import targeting, workflow
    from device.link import LinkStats

    state, page = servers["state"], control_page
    proc = workflow.ProcedureState(
        step="align", passed=("check", "register"), note="Aligning: test", t_start=0.0
    )
    state.update(
        decision=make_decision(aligned=False, error_deg=4.2, depth_mm=-7.0, phase="positioning"),
        device=device_status(True),
        procedure=proc,
        link_state="down",
        link_stats=LinkStats(),
    )
    page.wait_for_function("window.breastnav.last.note === 'Aligning: test'", timeout=WAIT_MS)
    t = targeting.targeting(state.snapshot(), "", app_parts.model)
    shown = page.evaluate(
        """() => ({
          distance: document.getElementById('bn-distance').textContent,
          state: document.getElementById('bn-distance').dataset.state,
          aligned: document.getElementById('bn-aligned').dataset.aligned,
          alignedText: document.getElementById('bn-aligned').textContent,
          miss: document.getElementById('bn-miss').textContent,
          togo: document.getElementById('bn-togo').textContent,
          current: document.querySelector('.bn-step.current').dataset.step,
          passed: Array.from(document.querySelectorAll('.bn-step.passed')).map(e => e.dataset.step),
          alerts: Array.from(document.querySelectorAll('.bn-alert')).map(e => e.dataset.code),
        })"""
    )
    assert shown["distance"] == f"{t.distance_mm:.1f}" and shown["state"] == t.state
    assert shown["aligned"] == "no" and "4.2" in shown["alignedText"]
    assert f"{t.normal_mm:.1f} mm" in shown["miss"]
    assert shown["togo"] == f"{t.along_mm:.1f} mm to go"
    assert shown["current"] == "align" and shown["passed"] == ["check", "register"]
    assert shown["alerts"][0] == "link-down"
    # The bullseye plots the tip's miss where the numbers say: the crosshair's centre has the state's colour.
    colour = targeting.STATE_COLOURS[t.state]
    expected = tuple(int(colour[i : i + 2], 16) for i in (1, 3, 5))
    pixel = page.evaluate(
        """([mx, my, radius]) => {
          const c = document.getElementById('bn-bullseye'), g = c.getContext('2d');
          const R = c.width / 2 - 14, m = Math.hypot(mx, my);
          const span = Math.max(10, Math.min(40, Math.ceil(Math.max(m * 1.25, radius * 2) / 5) * 5));
          const x = Math.round(c.width / 2 + mx * R / span), y = Math.round(c.height / 2 - my * R / span);
          return Array.from(g.getImageData(x, y, 1, 1).data).slice(0, 3);
        }""",
        [t.miss_mm[0], t.miss_mm[1], t.target_radius_mm],
    )
    assert np.max(np.abs(np.array(pixel) - expected)) <= 30, (pixel, expected)
    # The case is over: the completion card stays, with its numbers.
    done = workflow.ProcedureState(
        step="done",
        passed=workflow.STEPS,
        note="Procedure complete",
        completion=workflow.Completion(
            75.0, 1.83, 1.2, 1.38, True, "lesion-1", {"norm": 2.1, "normal": 0.9, "along": 1.9}
        ),
    )
    state.update(procedure=done, link_state="up")
    page.wait_for_selector("#bn-final", timeout=WAIT_MS)
    card = page.inner_text("#bn-complete")
    for part in (
        "Procedure complete",
        "1.8 mm",
        "normal to the needle: 1.2 mm",
        "along the needle: 1.4 mm",
        "time: 1:15",
        "simulator truth: 2.1 mm",
    ):
        assert part in card, part
    assert page.is_hidden("#bn-card")
    state.update(procedure=None, decision=None, device=None, link_stats=None)


def test_engineering_changes_need_the_toggle_and_apply(control_page, servers):
    page, state = control_page, servers["state"]
    thumb = page.locator('[role=slider][aria-valuemax="255"]')
    assert thumb.count() == 0 or not thumb.is_visible()  # clinical mode: no detector controls
    page.get_by_text("Engineering mode", exact=True).click()
    thumb.wait_for(state="visible", timeout=WAIT_MS)
    before = state.params().blobs.threshold
    thumb.focus()
    for _ in range(5):
        page.keyboard.press("ArrowLeft")
    page.wait_for_function(
        f"document.querySelector('[role=slider][aria-valuemax=\"255\"]').getAttribute('aria-valuenow') == '{before - 5}'",
        timeout=WAIT_MS,
    )
    time.sleep(0.5)  # a staged edit must not reach the detector: give it the chance to (wrongly) arrive
    assert state.params().blobs.threshold == before
    page.get_by_role("button", name="Apply changes").click()
    wait_until(lambda: state.params().blobs.threshold == before - 5, 30.0, "Apply to reach the detector")
    ev = [e for e in state.events_since(0) if e.kind == "params" and "blobs" in e.detail]
    assert ev and ev[-1].source.startswith("client")
    page.get_by_text("Engineering mode", exact=True).click()
    thumb.wait_for(state="hidden", timeout=WAIT_MS)


def test_spoken_cue_reaches_the_page_log_after_a_click(control_page, servers):
    page = control_page
    page.mouse.click(600, 600)  # the user gesture browsers require before audio
    cue = servers["state"].add_cue("aligned", "Needle aligned")
    page.wait_for_function(f"window.breastnav.log.some(c => c.seq === {cue.seq})", timeout=WAIT_MS)
    entry = page.evaluate(f"window.breastnav.log.find(c => c.seq === {cue.seq})")
    assert entry["kind"] == "aligned" and entry["text"] == "Needle aligned" and entry["unlocked"] is True
    assert page.locator("#breastnav-cue").inner_text() == "Needle aligned"
    page.wait_for_function("document.getElementById('bn-sound').dataset.state === 'on'", timeout=WAIT_MS)
    servers["state"].set_params("test", muted=True)
    page.wait_for_function("document.getElementById('bn-sound').dataset.state === 'muted'", timeout=WAIT_MS)
    warn = servers["state"].add_cue("warning", "Tool lost")
    page.wait_for_function(f"window.breastnav.log.some(c => c.seq === {warn.seq})", timeout=WAIT_MS)
    entry = page.evaluate(f"window.breastnav.log.find(c => c.seq === {warn.seq})")
    assert entry["muted"] is True and entry["played"] is False
    servers["state"].set_params("test", muted=False)


def test_camera_view_button_moves_the_clicking_client(control_page, servers):
    page = control_page
    client = servers["cv"].clients()[0]
    servers["cv"].set_view("side", client)
    wait_until(
        lambda: np.linalg.norm(client.camera.position) > 0.1, 30.0, "the side view to reach the client"
    )
    page.get_by_role("button", name="Camera view").click()
    # The browser reports its camera back: it now sits at the left camera's optical centre.
    wait_until(
        lambda: np.linalg.norm(client.camera.position) < 1e-3, 30.0, "the camera view to reach the client"
    )


class _Plain:
    """Evaluates JavaScript in a page through CDP without a user gesture. (Playwright's own `evaluate` runs with
    one, which would itself count as the click that lets audio start.)"""

    def __init__(self, page) -> None:
        self.page = page
        self.cdp = page.context.new_cdp_session(page)

    def __call__(self, expression: str):
        r = self.cdp.send("Runtime.evaluate", {"expression": expression, "returnByValue": True})
        return r["result"].get("value")

    def wait(self, expression: str, timeout: float, what: str) -> None:
        wait_until(lambda: bool(self(expression)), timeout, what)


def test_a_click_before_the_audio_setup_does_not_lock_sound(browser, servers):
    """The user clicks while the page is still loading (before the sound code has arrived): sound is on as soon
    as it arrives, without a second tap. A page nobody touched says "Tap to enable sound" until tapped."""
    for _attempt in range(5):
        page = _new_page(browser, viewport={"width": 900, "height": 640})
        plain = _Plain(page)
        page.goto(servers["url"], wait_until="domcontentloaded")
        page.mouse.click(450, 320)
        if plain("window.breastnav === undefined"):
            break  # the click came before the set-up: the case this test is about
        page.close()
    else:
        pytest.fail("the sound set-up arrived before every early click; cannot test the early click")
    try:
        plain.wait("!!(window.breastnav && window.breastnav.audio)", 60.0, "the sound code")
        plain.wait("window.breastnav.audio.state === 'on'", 60.0, "sound to start after the early click")
        plain.wait("document.getElementById('bn-sound').dataset.state === 'on'", 60.0, "'Sound on' shown")
    finally:
        page.close()
    untouched = _new_page(browser, viewport={"width": 900, "height": 640})
    plain = _Plain(untouched)
    try:
        untouched.goto(servers["url"], wait_until="domcontentloaded")
        plain.wait("!!document.getElementById('bn-sound')", 60.0, "the overlay")
        assert plain("navigator.userActivation.hasBeenActive") is False
        assert plain("window.breastnav.audio.state") == "locked"
        plain.wait(
            "document.getElementById('bn-sound').textContent.includes('Tap to enable sound')",
            30.0,
            "the hint",
        )
        box = plain(
            "(() => { const r = document.getElementById('bn-sound').getBoundingClientRect();"
            " return [r.x + r.width / 2, r.y + r.height / 2]; })()"
        )
        untouched.mouse.click(*box)
        plain.wait("window.breastnav.audio.state === 'on'", 60.0, "sound to start on the tap")
    finally:
        untouched.close()


def test_beeps_keep_their_spacing_while_the_page_is_blocked(
    control_page, servers, make_decision, device_status
):
    """Beeps are scheduled on the page's audio clock from the beep plan: blocking the page's main thread for a
    second delays none of them. Onsets are detected on the audio thread in what was actually rendered."""
    from app.ui.guidance import GuidanceConfig, beep_interval_s

    page, state = control_page, servers["state"]
    cfg = GuidanceConfig()
    distance = 12.0
    interval = beep_interval_s(distance, cfg)
    assert 0.15 < interval < 0.4  # several beeps inside the blocked second
    page.mouse.click(600, 600)
    page.wait_for_function(
        "window.breastnav.audio.state === 'on' && window.breastnav.audio.worklet", timeout=WAIT_MS
    )
    state.update(decision=make_decision(distance_mm=distance), device=device_status(True))
    page.wait_for_function("window.breastnav.audio.onsets.length >= 4", timeout=WAIT_MS)
    blocked = page.evaluate(
        """() => {
          const ctx = window.breastnav.audio.ctx, t0 = ctx.currentTime, w0 = performance.now();
          while (performance.now() - w0 < 1000) { /* the main thread is busy: no timers, no messages */ }
          return [t0, ctx.currentTime];
        }"""
    )
    t0, t1 = blocked
    page.wait_for_function(
        f"window.breastnav.audio.onsets.some(t => t > {t1 + 2 * interval})", timeout=WAIT_MS
    )
    onsets = np.array(page.evaluate("window.breastnav.audio.onsets"))
    state.update(decision=None, device=None)
    assert t1 - t0 >= 0.9, "the audio clock did not run while the page was blocked"
    window = onsets[(onsets > t0 - 2 * interval) & (onsets < t1 + 2 * interval)]
    inside = onsets[(onsets > t0) & (onsets < t1)]
    assert len(inside) >= math.floor((t1 - t0) / interval) - 1, (inside, interval)
    gaps = np.diff(window)
    # Within 20 ms of the schedule, during and after the block: no delayed beep, no burst of held-back beeps.
    assert np.all(np.abs(gaps - interval) < 0.020), (gaps, interval)


def test_the_page_maps_distance_to_beeps_as_the_guidance_does(control_page):
    from app.ui.guidance import GuidanceConfig, beep_interval_s, beep_pitch_hz

    cfg = GuidanceConfig()
    mapping = audio.mapping(cfg)
    distances = [0.5, 2.0, 5.0, 12.0, 30.0, 60.0, 100.0]
    page = control_page.evaluate(
        "([ds, m]) => ds.map(d => [window.breastnav.audio.intervalAt(d, m), window.breastnav.audio.pitchAt(d, m)])",
        [distances, mapping],
    )
    for d, (interval, pitch) in zip(distances, page, strict=True):
        assert interval == pytest.approx(beep_interval_s(d, cfg), rel=1e-9)
        assert pitch == pytest.approx(beep_pitch_hz(d, cfg), rel=1e-9)


def test_a_foreign_page_cannot_open_the_control_websocket(browser, servers):
    """A page from another origin in the same browser (the bedside browser's other tab) tries the control
    websocket, even with the token in the URL: refused in the handshake."""
    html = b"<html><body>another site</body></html>"

    class Handler(http.server.BaseHTTPRequestHandler):
        def do_GET(self):  # noqa: N802 - the stdlib's name
            self.send_response(200)
            self.send_header("Content-Type", "text/html")
            self.send_header("Content-Length", str(len(html)))
            self.end_headers()
            self.wfile.write(html)

        def log_message(self, *args):
            pass

    evil = http.server.ThreadingHTTPServer(("127.0.0.1", 0), Handler)
    threading.Thread(target=evil.serve_forever, daemon=True).start()
    page = _new_page(browser)
    try:
        page.goto(f"http://127.0.0.1:{evil.server_address[1]}/")
        ws_url = servers["url"].replace("http://", "ws://")
        import viser

        result = page.evaluate(
            """([url, protocol]) => new Promise(resolve => {
              const ws = new WebSocket(url, protocol);
              let opened = false;
              ws.onopen = () => { opened = true; };
              ws.onclose = (e) => resolve({opened, code: e.code});
            })""",
            [ws_url, f"viser-v{viser.__version__}"],
        )
    finally:
        page.close()
        evil.shutdown()
    assert result["opened"] is False
    origin = f"http://127.0.0.1:{evil.server_address[1]}"
    assert any(r.reason == f"foreign Origin {origin}" for r in servers["guard"].refusals)


def test_the_rhythm_keeps_quickening_while_the_page_is_blocked(control_page):
    """Right before a 1.5 s block the page gets a plan: 16 mm away, closing at 10 mm/s. The beeps it schedules
    follow the distance extrapolated to each beep (no nearer than the mapping's nearest distance), so the gaps
    shrink during the block as they would have with fresh news."""
    from app.bench.observers import measure_rhythm

    page = control_page
    page.wait_for_function("!window.breastnav.last.beep.on", timeout=WAIT_MS)  # the session's own plan is off
    r = measure_rhythm(page, block_s=1.5, distance_mm=16.0, closing_mm_s=10.0, timeout_ms=WAIT_MS)
    inside, gaps, expected = r["onsets_s"], r["gaps_s"], r["expected_s"]
    assert len(inside) >= 6, inside
    assert gaps[0] > 2 * gaps[-1] and np.all(np.diff(gaps) < 0.005), gaps  # quickening
    # Each gap is the interval at the distance extrapolated to the beep that starts it (the detector sees
    # each onset the same few ms after its scheduled time, so the offset cancels in the gaps).
    assert np.all(np.abs(gaps - np.array(expected)) < 0.020), (gaps, expected)


# Records the gaps between the page's animation frames and counts its WebGL clears (one per three.js render).
FRAME_RECORDER_JS = """(seconds) => new Promise((resolve) => {
  const gl = window.__bnGl = window.__bnGl || {clears: 0};
  if (!gl.patched) {
    gl.patched = true;
    for (const P of [WebGL2RenderingContext.prototype, WebGLRenderingContext.prototype]) {
      const clear = P.clear;
      P.clear = function (...args) { gl.clears += 1; return clear.apply(this, args); };
    }
  }
  const times = [], clears0 = gl.clears, t0 = performance.now();
  function tick(t) {
    times.push(t);
    if (performance.now() - t0 < seconds * 1000) { requestAnimationFrame(tick); }
    else { resolve({times, clears: gl.clears - clears0, capped: window.breastnav.renderCap.frames}); }
  }
  requestAnimationFrame(tick);
})"""


def test_the_3d_view_is_drawn_at_most_at_its_cap_and_still_follows_the_scene(control_page, servers):
    """The viewer caps the page's animation frames (its 3-D canvas) at `max_fps`, lower (`software_fps`) in
    a browser drawing WebGL in software, as this one (SwiftShader) does; at a 4 fps cap no two frames come
    closer than 1/4 s, and a scene node moved by the server still reaches the page's scene and is drawn."""
    page, cv = control_page, servers["cv"]
    page.wait_for_function("window.breastnav.renderCap.fps() > 0", timeout=WAIT_MS)
    cap = page.evaluate(
        "({max: window.breastnav.maxFps, software: window.breastnav.renderCap.software,"
        "  renderer: window.breastnav.renderCap.renderer, fps: window.breastnav.renderCap.fps()})"
    )
    assert cap["max"] == cv.max_fps == 20.0 and cap["software"] is True, cap
    assert "swiftshader" in cap["renderer"].lower() and cap["fps"] == cv.software_fps == 5.0, cap
    page.evaluate("window.breastnav.maxFps = 4")
    assert page.evaluate("window.breastnav.renderCap.fps()") == 4.0
    node = servers["control"].scene.add_icosphere("/test/render_cap", radius=0.01, position=(0.0, 0.0, 0.4))
    stop = threading.Event()

    def move() -> None:  # the scene changes 10 times a second, as poses do while the needle moves
        k = 0
        while not stop.wait(0.1):
            k += 1
            node.position = (0.001 * k, 0.0, 0.4)

    mover = threading.Thread(target=move, daemon=True)
    mover.start()
    try:
        rec = page.evaluate(FRAME_RECORDER_JS, 3.0)
        stop.set()
        mover.join(2.0)
        last_x = node.position[0]
        # the three.js object itself (its pose is applied in an animation frame, so through the cap)
        page.wait_for_function(
            "(x) => { const o = window.__viserMutable.nodeRefFromName['/test/render_cap'];"
            " return !!o && Math.abs(o.position.x - x) < 1e-6; }",
            arg=last_x,
            timeout=WAIT_MS,
        )
    finally:
        stop.set()
        page.evaluate("(fps) => { window.breastnav.maxFps = fps; }", cv.max_fps)
        node.remove()
    gaps = np.diff(rec["times"])
    assert len(gaps) >= 2, rec
    # frame times are vsync-aligned: the cap lets a frame through 3 ms early at most
    assert gaps.min() >= 250.0 - 3.5, gaps
    assert len(rec["times"]) <= 3.0 * 4 + 2, len(rec["times"])
    assert rec["clears"] >= 1, "the page drew no frame while the scene changed"


def test_a_software_drawn_3d_view_has_fewer_pixels(control_page, servers):
    """Where WebGL is drawn in software (SwiftShader here) a frame costs the CPU per pixel: the page draws its
    3-D canvas at the viewer's `software_pixel_ratio` canvas pixels per CSS pixel (viser's own adaptive
    resolution keeps a page drawing 5 frames a second at 0.75 and one drawing 2 at 1), and still draws."""
    page, cv = control_page, servers["cv"]
    assert cv.software_pixel_ratio == 0.5
    page.wait_for_function("window.breastnav.renderCap.software === true", timeout=WAIT_MS)
    size_js = (
        "() => { const c = window.__viserMutable.canvas;"
        " return {w: c.width, h: c.height, cw: c.clientWidth, ch: c.clientHeight, dpr: window.devicePixelRatio,"
        " ratio: window.breastnav.renderCap.pixelRatio}; }"
    )
    page.wait_for_function(
        "() => { const c = window.__viserMutable.canvas; return c.width > 0 && c.width < 0.6 * c.clientWidth; }",
        timeout=WAIT_MS,
    )
    size = page.evaluate(size_js)
    assert size["ratio"] == 0.5, size
    assert abs(size["w"] - 0.5 * size["cw"]) <= 1 and abs(size["h"] - 0.5 * size["ch"]) <= 1, size
    frames = "window.__viserTestpoints.rendererInfo.render.frame"
    before = page.evaluate(frames)
    node = servers["control"].scene.add_icosphere("/test/pixel_ratio", radius=0.01, position=(0.0, 0.0, 0.4))
    try:
        page.wait_for_function(
            "() => !!window.__viserMutable.nodeRefFromName['/test/pixel_ratio']", timeout=WAIT_MS
        )
        page.wait_for_function(f"{frames} > {before}", timeout=WAIT_MS)  # and drawn
    finally:
        node.remove()
    assert page.evaluate(size_js)["w"] == size["w"]  # a new frame keeps the lower resolution
