"""What the publisher sends when: nothing while no page is connected (a page that connects then gets the current
state at once, in real headless Chromium, and no cue from before it came), and the MRI views rendered once for
every viewer of a session."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest

from app.ui.viewer import SliceImages, Viewer
from tests.support import wait_until

MM = 1e-3  # the scene is in metres
WAIT_MS = 60_000  # software WebGL on a busy 2-core machine


@pytest.mark.browser
@pytest.mark.timeout(180)
def test_an_idle_publisher_sends_nothing_and_a_page_gets_the_current_state_when_it_connects(
    viser_server, app_state, app_parts, chromium_launch
):
    from playwright.sync_api import sync_playwright

    v = Viewer(viser_server, app_state, controls=False).start()
    try:
        wait_until(lambda: v.idle_publishes >= 3, 30.0, "idle publisher ticks")
        before_page = app_state.add_cue("aligned", "Needle aligned")  # nobody hears it
        # the needle moved while nobody watched: the page must show where it is now
        r = app_parts.result
        T = np.array(r.tool.T_camera_tool, dtype=float)
        T[:3, 3] += (5.0, -3.0, 2.0)
        moved = dataclasses.replace(r, tool=dataclasses.replace(r.tool, T_camera_tool=T))
        app_state.update(result=moved)
        wait_until(lambda: v.idle_publishes >= 6, 30.0, "idle publisher ticks")
        assert v.sent == dict.fromkeys(v.sent, 0), v.sent  # nothing sent to nobody
        with sync_playwright() as p:
            browser = p.chromium.launch(**chromium_launch)
            try:
                page = browser.new_page(viewport={"width": 640, "height": 480})
                page.set_default_timeout(WAIT_MS)
                page.goto(f"http://127.0.0.1:{viser_server.get_port()}/")
                page.wait_for_selector("canvas", state="attached", timeout=WAIT_MS)
                wait_until(lambda: len(v.clients()) == 1, 60.0, "the page's viser client to connect")
                page.wait_for_function("window.breastnav && window.breastnav.updates > 0", timeout=WAIT_MS)
                assert v.sent["light"] >= 1 and v.sent["mesh"] >= 1 and v.sent["overlay"] >= 1, v.sent
                np.testing.assert_allclose(v.scene.tool_frame.position, T[:3, 3] * MM, atol=1e-9)
                later = app_state.add_cue("aligned", "Needle aligned again")
                page.wait_for_function(
                    f"window.breastnav.log.some(c => c.seq === {later.seq})", timeout=WAIT_MS
                )
                heard = page.evaluate("window.breastnav.log.map(c => c.seq)")
                assert before_page.seq not in heard
                ticks = v.idle_publishes
                page.close()
                wait_until(lambda: v.idle_publishes > ticks + 2, 30.0, "idle again once the page left")
            finally:
                browser.close()
    finally:
        v.stop()
    assert not v.failed.is_set()


# Before the page's own code: record every overlay state the page is handed (when it was sent, which lesion).
SEEN_JS = """(() => {
  const bn = window.breastnav = window.breastnav || {};
  const seen = window.__bnSeen = [];
  let update = null;
  Object.defineProperty(bn, "update", {
    configurable: true,
    get() { return update && ((p) => { seen.push({sent_ms: p.sent_ms, lesion: p.target.lesion}); return update(p); }); },
    set(f) { update = f; },
  });
})();"""


@pytest.mark.browser
@pytest.mark.timeout(240)
def test_a_page_that_connects_after_an_idle_spell_is_never_shown_the_state_from_when_the_last_page_left(
    viser_server, app_state, chromium_launch
):
    import time

    from playwright.sync_api import sync_playwright

    names = [les.name for les in app_state.model.lesions]
    assert len(names) >= 2, "fixture precondition: two lesions"
    app_state.set_params("test", lesion=names[0])
    v = Viewer(viser_server, app_state, controls=False).start()
    url = f"http://127.0.0.1:{viser_server.get_port()}/"
    try:
        with sync_playwright() as p:
            browser = p.chromium.launch(**chromium_launch)
            try:
                first = browser.new_page(viewport={"width": 640, "height": 480})
                first.set_default_timeout(WAIT_MS)
                first.add_init_script(SEEN_JS)
                first.goto(url)
                first.wait_for_function("window.__bnSeen && window.__bnSeen.length > 0", timeout=WAIT_MS)
                assert first.evaluate("window.__bnSeen[0].lesion") == names[0]
                first.close()
                wait_until(lambda: not v.clients(), 30.0, "the first page to leave")
                ticks = v.idle_publishes
                wait_until(lambda: v.idle_publishes > ticks + 3, 30.0, "idle publisher ticks")
                app_state.set_params("test", lesion=names[1])  # the target changed while nobody watched
                t_connect_ms = time.time() * 1e3
                second = browser.new_page(viewport={"width": 640, "height": 480})
                second.set_default_timeout(WAIT_MS)
                second.add_init_script(SEEN_JS)
                second.goto(url)
                second.wait_for_function("window.__bnSeen && window.__bnSeen.length > 0", timeout=WAIT_MS)
                seen = second.evaluate("window.__bnSeen")
                # the very first state the new page is handed is from after it connected, with the new target
                assert seen[0]["sent_ms"] >= t_connect_ms, (seen[0], t_connect_ms)
                assert seen[0]["lesion"] == names[1], seen
                second.close()
            finally:
                browser.close()
    finally:
        v.stop()
    assert not v.failed.is_set()


def test_the_mri_views_are_rendered_once_for_every_viewer_of_a_session(app_state, app_volume):
    import viser

    shared = SliceImages()
    servers = [viser.ViserServer(host="127.0.0.1", port=0, verbose=False) for _ in range(2)]
    try:
        viewers = [
            Viewer(servers[0], app_state, controls=True, volume=app_volume, slice_images=shared),
            Viewer(servers[1], app_state, controls=False, volume=app_volume, slice_images=shared),
        ]
        for v in viewers:
            v.publish_once(heavy=True)
        assert [v.sent["slices"] for v in viewers] == [1, 1]
        assert shared.renders == 1
        a, b = (np.asarray(v.gui.mri_views.image) for v in viewers)
        assert a.shape == b.shape and a.size > 0 and np.array_equal(a, b)
        # another target lesion is another picture, rendered once more, for both
        names = [les.name for les in app_state.model.lesions]
        assert len(names) >= 2, "fixture precondition: two lesions"
        app_state.set_params("test", lesion=names[1])
        for v in viewers:
            v.publish_once(heavy=True)
        assert shared.renders == 2
        c = np.asarray(viewers[1].gui.mri_views.image)
        assert not np.array_equal(a, c) and np.array_equal(np.asarray(viewers[0].gui.mri_views.image), c)
    finally:
        for s in servers:
            s.stop()
