"""Bench section `observers`: does tracking hold its rate, and the device link its connection, while browsers
watch?

Two measurements of the running demo (simulated camera at 30 fps, the real pipeline, the device firmware
behind a pty, the scripted operator doing a procedure):

- `pages`: 0, 1 and 4 REAL headless Chromium pages attached (Debian's chromium driven by Playwright, software
  WebGL): the first is the bedside page on the control URL, the others watch on the observer URL. For each,
  the tracking rate, frames dropped by the camera source, device-link reconnects (and the link's last error),
  and each page's longest main-thread stall (the gap between two animation frames, measured in the page).
  Pages rendering WebGL in software share this machine's cores with tracking, so on a small machine this is
  a pessimistic number; a bedside PC renders on its GPU.
- `websocket`: 0 and 4 websocket clients that speak viser's protocol and discard what they receive: the
  server-side cost of observers alone, without the browsers' rendering.
"""

from __future__ import annotations

import math
import os
import shutil
import threading
import time

import viser

from app.runtime.build import build_demo
from app.runtime.session import SessionOptions

# Chromium flags for a headless page on a machine without a GPU (the same as the browser tests').
CHROMIUM_ARGS = [
    "--no-sandbox",
    "--disable-gpu",
    "--disable-quic",
    "--no-first-run",
    "--disable-background-networking",
    "--disable-component-update",
    "--disable-sync",
    "--use-angle=swiftshader",
    "--enable-unsafe-swiftshader",
]

# The page's main-thread stalls: the longest gap between two requestAnimationFrame callbacks since the probe
# was installed (a blocked main thread delays them; a page that draws only on change still gets them).
STALL_PROBE_JS = """() => {
  if (window.__bnStall) { return; }
  const s = window.__bnStall = {max: 0, last: performance.now(), n: 0, over250: 0};
  function tick(t) {
    const gap = t - s.last;
    s.last = t; s.n += 1;
    if (gap > s.max) { s.max = gap; }
    if (gap > 250) { s.over250 += 1; }
    requestAnimationFrame(tick);
  }
  requestAnimationFrame(tick);
}"""


def _load() -> str:
    try:
        return " ".join(f"{x:.2f}" for x in os.getloadavg())
    except OSError:
        return "unknown"


def _with_pages(n_pages: int, seconds: float, seed: int) -> dict:
    """The demo with `n_pages` Chromium pages attached; the scripted operator starts once they are live."""
    session = build_demo(seed=seed, options=SessionOptions(port=0, observe_port=0), operator=False)
    session.start()
    pages: list = []
    playwright = browser = None
    try:
        if n_pages:
            from playwright.sync_api import sync_playwright

            path = shutil.which("chromium") or shutil.which("chromium-browser")
            if path is None:
                raise FileNotFoundError(
                    "bench observers: chromium is not installed (apt-get install chromium)"
                )
            playwright = sync_playwright().start()
            browser = playwright.chromium.launch(executable_path=path, args=CHROMIUM_ARGS)
            urls = [session.url] + [session.observer_url] * (n_pages - 1)
            for url in urls:
                page = browser.new_page(viewport={"width": 1280, "height": 800})
                page.goto(url)
                page.wait_for_selector("canvas", state="attached", timeout=120_000)
                pages.append(page)
            for page in pages:
                page.evaluate(STALL_PROBE_JS)
        session.run_for(2.0)  # settle: the pages have drawn their first frames
        stats0 = session.link.stats()
        snap0 = session.state.snapshot()
        dropped0, t0 = int(session.source.dropped), time.monotonic()
        if hasattr(session, "start_operator"):
            session.start_operator()
        deadline = t0 + seconds
        while time.monotonic() < deadline and not session.failed.is_set():
            if pages:
                pages[0].wait_for_timeout(200)  # let Playwright service the pages' events
            else:
                time.sleep(0.2)
        elapsed = time.monotonic() - t0
        snap1 = session.state.snapshot()
        stats1 = session.link.stats()
        stalls = []
        for page in pages:
            probe = page.evaluate("() => window.__bnStall")
            stalls.append({"max_ms": probe["max"], "over_250ms": probe["over250"], "frames": probe["n"]})
        out = {
            "pages": n_pages,
            "tracking_rate_hz": (snap1.frames - snap0.frames) / elapsed,
            "frames_dropped": int(session.source.dropped) - dropped0,
            "frames_processed": snap1.frames - snap0.frames,
            "link_reconnects": stats1.reconnects - stats0.reconnects,
            "link_write_errors": stats1.write_errors - stats0.write_errors,
            "link_last_error": stats1.last_error,
            "page_stalls": stalls,
            "seconds": elapsed,
            "error": session.error,
        }
    finally:
        for page in pages:
            try:
                page.close()
            except Exception:  # noqa: BLE001 - a page that died must not keep the session running
                pass
        if browser is not None:
            browser.close()
        if playwright is not None:
            playwright.stop()
        session.stop()
    return out


def _observer(url: str, stop: threading.Event, counts: list[int], k: int) -> None:
    from websockets.sync.client import connect

    with connect(url, subprotocols=[f"viser-v{viser.__version__}"], max_size=None, open_timeout=20) as ws:
        while not stop.is_set():
            try:
                ws.recv(timeout=0.5)
                counts[k] += 1
            except TimeoutError:
                continue


def _with_websockets(n_observers: int, seconds: float, seed: int) -> dict:
    session = build_demo(seed=seed, options=SessionOptions(port=0, observe_port=0), operator=False)
    session.start()
    stop = threading.Event()
    counts = [0] * n_observers
    threads = []
    try:
        ws_url = session.observer_url.replace("http://", "ws://")
        for k in range(n_observers):
            th = threading.Thread(target=_observer, args=(ws_url, stop, counts, k), daemon=True)
            th.start()
            threads.append(th)
        session.run_for(2.0)  # connect and settle
        f0, t0 = session.state.snapshot().frames, time.monotonic()
        session.run_for(seconds)
        frames = session.state.snapshot().frames - f0
        rate = frames / (time.monotonic() - t0)
    finally:
        stop.set()
        for th in threads:
            th.join(2.0)
        session.stop()
    return {"observers": n_observers, "tracking_rate_hz": rate, "messages_per_observer": counts}


def run(*, repeats: int, seed: int, seconds: float = 15.0, page_counts: tuple[int, ...] = (0, 1, 4)) -> dict:
    load_before = _load()
    pages = [_with_pages(n, seconds, seed) for n in page_counts]
    base = _with_websockets(0, 8.0, seed)
    loaded = _with_websockets(4, 8.0, seed)
    return {
        "observers": {
            "load_average_before": load_before,
            "load_average_after": _load(),
            "chromium_pages": {
                str(p["pages"]): {
                    k: (None if isinstance(v, float) and not math.isfinite(v) else v) for k, v in p.items()
                }
                for p in pages
            },
            "tracking_rate_hz_no_observers": base["tracking_rate_hz"],
            "tracking_rate_hz_4_websocket_observers": loaded["tracking_rate_hz"],
            "messages_received_per_observer": loaded["messages_per_observer"],
        }
    }
