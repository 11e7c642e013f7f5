"""The real demo in the browser: the scripted procedure runs while a bedside page and an observer page watch.

Headless Chromium through Playwright (Debian's chromium; `.ci/run` installs it). This is the whole system:
phantom segmentation, simulated camera, the pipeline, the device firmware behind a pty, viser, audio cues.
"""

from __future__ import annotations

import time

import numpy as np
import pytest

from app.runtime.build import build_demo
from app.runtime.session import SessionOptions

pytestmark = [pytest.mark.browser, pytest.mark.slow, pytest.mark.timeout(240)]

CONTROLS_JS = "() => document.querySelectorAll('[role=slider], input[type=range], select').length"


def test_demo_procedure_seen_from_the_bedside_and_by_observers(tmp_path, chromium_launch):
    from playwright.sync_api import sync_playwright

    session = build_demo(seed=0, options=SessionOptions(port=0, observe_port=0), operator=False)
    session.start()
    try:
        with sync_playwright() as p:
            browser = p.chromium.launch(**chromium_launch)
            bedside = browser.new_page(viewport={"width": 1100, "height": 700})
            bedside.goto(session.url)
            bedside.wait_for_selector("canvas", state="attached", timeout=90_000)
            bedside.wait_for_function("window.breastnav !== undefined", timeout=90_000)
            bedside.mouse.click(550, 350)  # the user's first click unlocks audio
            # Every page renders in software here, so one observer (the unit tests check several clients).
            observer = browser.new_page(viewport={"width": 640, "height": 480})
            observer.goto(session.observer_url)
            observer.wait_for_selector("canvas", state="attached", timeout=90_000)
            observers = [observer]
            # Now the scripted operator aligns and inserts while both pages watch; the bedside page hears the cues.
            session.start_operator()
            assert session.done.wait(150), (
                "timed out after 150 s waiting for the scripted procedure to finish"
            )
            # A cue travels session -> viewer thread -> websocket -> page: give the last one time to arrive.
            sent = {c.kind for c in session.state.all_cues()}
            deadline = time.monotonic() + 30.0
            while True:
                log = bedside.evaluate("() => window.breastnav.log.map(c => c.kind)")
                if sent <= set(log) or time.monotonic() > deadline:
                    break
                time.sleep(0.2)
            shot = np.frombuffer(bedside.screenshot(type="png"), dtype=np.uint8)
            obs_controls = [o.evaluate(CONTROLS_JS) for o in observers]
            bed_controls = bedside.evaluate(CONTROLS_JS)
            (tmp_path / "bedside.png").write_bytes(shot.tobytes())
            browser.close()
    finally:
        session.stop()
    s = session.summary()
    assert s["error"] is None, s["error"]
    assert "aligned" in log and "beep" in log and "target_reached" in log, (
        f"page heard {sorted(set(log))}, session sent {sorted(sent)}"
    )
    assert bed_controls > 0 and obs_controls == [0], (bed_controls, obs_controls)
    assert s["final_error_mm"]["norm"] < 5.0, (s["final_error_mm"], s["operator_phases"])
    assert s["frames"] > 150, s["frames"]
