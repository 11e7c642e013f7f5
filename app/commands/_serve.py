"""Running a session from the command line: signals, the URL line, the wait loop, the summary file.

Shared by `demo` and `run` (and `replay` with a viewer): Ctrl-C and SIGTERM end the session cleanly (device
told to hold, port closed, threads joined); the summary JSON is written even then.
"""

from __future__ import annotations

import json
import signal
import sys
import threading
from collections.abc import Callable
from pathlib import Path
from typing import Any

from app.commands._args import info
from app.report import jsonable


def serve(
    session: Any,
    *,
    name: str,
    duration: float | None,
    stop_when_done: bool,
    summary_path: Path | None,
    on_done: Callable[[], None] | None = None,
) -> tuple[int, dict]:
    """Start `session`, wait for a signal / the duration / the end, stop it; returns (exit code, summary)."""
    stop = threading.Event()
    old = {s: signal.signal(s, lambda *_: stop.set()) for s in (signal.SIGINT, signal.SIGTERM)}
    announced = False
    try:
        session.start()
        if session.url:
            # The URL carries the session token: the control page and its websocket need it.
            info(f"{name}: open {session.url} in a browser (tap the page once to enable sound)")
            print(json.dumps({"url": session.url, "observer_url": session.observer_url}), flush=True)
        if session.observer_url:
            info(f"{name}: observers: {session.observer_url}")
        while not stop.is_set() and not session.failed.is_set():
            session.check_viewers()
            if duration is not None and session.elapsed() >= duration:
                break
            if session.done.is_set():
                if stop_when_done:
                    break
                if not announced and on_done is not None:
                    on_done()
                announced = True
            stop.wait(0.1)
    finally:
        session.stop()
        for s, h in old.items():
            signal.signal(s, h)
    summary = session.summary()
    if summary_path is not None:
        # Strict JSON: numpy values become plain numbers and NaN becomes null (the CLI convention).
        summary_path.write_text(json.dumps(jsonable(summary), indent=2) + "\n", encoding="utf-8")
        info(f"{name}: summary written to {summary_path}")
    if session.failed.is_set():
        print(f"breastnav: error: {name}: {session.error}", file=sys.stderr)
        return 1, summary
    return 0, summary
