"""Bench section `observers`: does the tracking rate hold with several observers connected?

A headless-rendering browser would spend this machine's cores on WebGL, which a remote observer spends on its
own computer; so each observer here is a websocket client speaking viser's protocol (subprotocol
`viser-v<version>`) that receives and discards every scene and status update, which is the server-side cost
of an observer. The demo runs for `seconds` with 0 and then with `n_observers` observers.
"""

from __future__ import annotations

import threading
import time

import viser

from app.runtime.build import build_demo
from app.runtime.session import SessionOptions


def _observer(url: str, stop: threading.Event, counts: list[int], k: int) -> None:
    from websockets.sync.client import connect

    with connect(url, subprotocols=[f"viser-v{viser.__version__}"], max_size=None, open_timeout=20) as ws:
        while not stop.is_set():
            try:
                ws.recv(timeout=0.5)
                counts[k] += 1
            except TimeoutError:
                continue


def _rate(n_observers: int, seconds: float, seed: int) -> dict:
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


def run(*, repeats: int, seed: int, seconds: float = 8.0, n_observers: int = 4) -> dict:
    base = _rate(0, seconds, seed)
    loaded = _rate(n_observers, seconds, seed)
    return {
        "observers": {
            "tracking_rate_hz_no_observers": base["tracking_rate_hz"],
            f"tracking_rate_hz_{n_observers}_observers": loaded["tracking_rate_hz"],
            "messages_received_per_observer": loaded["messages_per_observer"],
        }
    }
