"""The real demo in the browser: a whole procedure started from the bedside page while an observer page
watches; the stepper goes through every step and the completion card shows the session's final numbers.

Headless Chromium through Playwright (Debian's chromium; `.ci/run` installs it). This is the whole system:
phantom segmentation, simulated camera, the pipeline, the device firmware behind a pty, viser, audio cues.
"""

from __future__ import annotations

import time

import pytest

from app.runtime.build import build_demo
from app.runtime.config import ServerConfig
from app.runtime.session import SessionOptions

pytestmark = [pytest.mark.browser, pytest.mark.slow, pytest.mark.timeout(300)]

CONTROLS_JS = "() => document.querySelectorAll('[role=slider], input[type=range], select').length"
WAIT_MS = 120_000
# Every state the page is given, recorded as the page shows it (the DOM right after each update).
RECORD_STEPS_JS = """() => {
  const bn = window.breastnav, update = bn.update;
  window.__steps = [];
  bn.update = function (p) {
    update(p);
    const cur = document.querySelector('.bn-step.current');
    const shown = cur ? cur.dataset.step : (p.complete ? 'done' : null);
    if (window.__steps[window.__steps.length - 1] !== shown) { window.__steps.push(shown); }
  };
}"""


def _subsequence(seq: list, wanted: list) -> bool:
    it = iter(seq)
    return all(w in it for w in wanted)


def test_a_whole_procedure_started_from_the_bedside_page(tmp_path, chromium_launch):
    from playwright.sync_api import sync_playwright

    session = build_demo(
        seed=0, options=SessionOptions(server=ServerConfig(port=0, observe_port=0), operator_start="button")
    )
    session.start()
    try:
        assert "?token=" in session.url
        with sync_playwright() as p:
            browser = p.chromium.launch(**chromium_launch)
            bedside = browser.new_page(viewport={"width": 1280, "height": 800})
            bedside.set_default_timeout(WAIT_MS)
            bedside.set_default_navigation_timeout(WAIT_MS)
            bedside.goto(session.url)
            bedside.wait_for_function("window.breastnav && window.breastnav.updates > 0", timeout=WAIT_MS)
            bedside.mouse.click(640, 600)  # the user's first click: sound on
            bedside.evaluate(RECORD_STEPS_JS)
            observer = browser.new_page(viewport={"width": 640, "height": 480})
            observer.set_default_timeout(WAIT_MS)
            observer.set_default_navigation_timeout(WAIT_MS)
            observer.goto(session.observer_url)
            observer.wait_for_function("window.breastnav && window.breastnav.updates > 0", timeout=WAIT_MS)
            # Nothing runs before Start: the case waits at the alignment step (tracking and registration are in).
            bedside.wait_for_function("window.breastnav.last.step === 'align'", timeout=WAIT_MS)
            assert session.run_state == "waiting"
            assert "press Start" in bedside.inner_text("#bn-note")
            bedside.get_by_role("button", name="Start").click()
            bedside.wait_for_function("window.breastnav.last.step === 'insert'", timeout=WAIT_MS)
            (tmp_path / "inserting.png").write_bytes(bedside.screenshot(type="png", timeout=WAIT_MS))
            assert session.done.wait(180), (
                "timed out after 180 s waiting for the scripted procedure to finish"
            )
            bedside.wait_for_selector("#bn-final", timeout=WAIT_MS)
            comp = session.state.snapshot().procedure.completion
            bedside.wait_for_function(
                "window.breastnav.last.complete && window.breastnav.last.complete.truth_mm", timeout=WAIT_MS
            )
            steps = bedside.evaluate("window.__steps")
            card = bedside.inner_text("#bn-complete")
            final = bedside.inner_text("#bn-final")
            # A cue travels session -> viewer thread -> websocket -> page: give the last one time to arrive.
            sent = {c.kind for c in session.state.all_cues()}
            deadline = time.monotonic() + 30.0
            while True:
                log = bedside.evaluate("() => window.breastnav.log.map(c => c.kind)")
                if sent <= set(log) or time.monotonic() > deadline:
                    break
                time.sleep(0.2)
            obs_card = observer.inner_text("#bn-complete")
            (tmp_path / "bedside_done.png").write_bytes(bedside.screenshot(type="png", timeout=WAIT_MS))
            obs_controls = observer.evaluate(CONTROLS_JS)
            bed_controls = bedside.evaluate(CONTROLS_JS)
            browser.close()
    finally:
        session.stop()
    s = session.summary()
    assert s["error"] is None, s["error"]
    assert _subsequence(steps, ["align", "insert", "done"]), steps
    assert steps[-1] == "done"
    # The card shows the session's own final numbers, and the simulator's truth beside them.
    assert final.startswith(f"{comp.distance_mm:.1f}")
    assert (
        f"normal to the needle: {comp.normal_mm:.1f} mm" in card
        and f"along the needle: {comp.along_mm:.1f} mm" in card
    )
    assert f"simulator truth: {comp.truth_mm['norm']:.1f} mm" in card and "Procedure complete" in obs_card
    assert comp.truth_mm["norm"] == pytest.approx(s["final_error_mm"]["norm"])
    assert "aligned" in log and "beep" in log and "target_reached" in log, (
        f"page heard {sorted(set(log))}, session sent {sorted(sent)}"
    )
    assert bed_controls > 0 and obs_controls == 0, (bed_controls, obs_controls)
    assert s["final_error_mm"]["norm"] < 5.0, (s["final_error_mm"], s["operator_phases"])
