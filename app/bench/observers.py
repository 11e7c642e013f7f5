"""Bench section `observers`: does tracking hold its rate, and the device link its connection, while browsers
watch?

Two measurements of the running demo (simulated camera at 30 fps, the real pipeline, the device firmware
behind a pty, the scripted operator doing a procedure):

- `pages`: 0, 1 and 4 REAL headless Chromium pages attached (Debian's chromium driven by Playwright, software
  WebGL): the first is the bedside page on the control URL, the others watch on the observer URL. For each,
  the tracking rate, frames dropped by the camera source, device-link reconnects (and the link's last error),
  each page's longest main-thread stall (the gap between two animation frames, measured in the page), what
  each page's 3-D view drew (frames a second, canvas pixels), and the CPU of this process's threads and of
  the browser's processes (the GPU process is where software WebGL draws).
  Pages rendering WebGL in software share this machine's cores with tracking, so on a small machine this is
  a pessimistic number; a bedside PC renders on its GPU.
- `websocket`: one websocket client on the control port and 0 or 4 on the observer port, speaking viser's
  protocol and counting what they receive (messages and kB per second: what a page has to parse), without
  the browsers' rendering.
"""

from __future__ import annotations

import math
import os
import shutil
import threading
import time
from typing import Any

import numpy as np
import viser

from app.runtime.build import build_demo
from app.runtime.config import ServerConfig
from app.runtime.realtime import scheduling_text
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


# Give the page a beep plan (distance, closing speed) and block its main thread right away: the beeps the page
# schedules on its own audio clock must keep their quickening spacing through the block.
RHYTHM_JS = """([mapping, distance, closing, blockMs]) => {
  const a = window.breastnav.audio, ctx = a.ctx;
  a.setPlan({on: true, distance_mm: distance, closing_mm_s: closing, mapping, volume: 0.7, muted: false}, 0);
  const t0 = ctx.currentTime, w0 = performance.now();
  while (performance.now() - w0 < blockMs) { /* blocked */ }
  return [t0, ctx.currentTime, a.planD0t];
}"""


def measure_rhythm(
    page: Any,
    *,
    block_s: float = 1.0,
    distance_mm: float = 16.0,
    closing_mm_s: float = 10.0,
    timeout_ms: int = 120_000,
) -> dict[str, Any]:
    """Beep onsets rendered by a page (recorded by its AudioWorklet) while its main thread is blocked for
    `block_s`, right after it got a plan: `distance_mm` away, closing at `closing_mm_s`.

    Returns {"onsets_s", "gaps_s", "expected_s" (the interval at the distance extrapolated to each beep,
    `app.ui.guidance.beep_interval_s`), "max_deviation_ms", "block_s"}. Clicks the page once first (sound needs a
    user gesture)."""
    import numpy as np

    from app.ui import audio
    from app.ui.guidance import GuidanceConfig, beep_interval_s

    cfg = GuidanceConfig()
    page.mouse.click(640, 600)
    page.wait_for_function(
        "window.breastnav.audio.state === 'on' && window.breastnav.audio.worklet", timeout=timeout_ms
    )
    t0, t1, d0t = page.evaluate(RHYTHM_JS, [audio.mapping(cfg), distance_mm, closing_mm_s, block_s * 1e3])
    # the block's beeps are rendered (and their onsets recorded) once the audio clock is past its end; a plan
    # the session sends after the block may cancel later beeps, so wait on the clock, not on a later onset
    page.wait_for_function(f"window.breastnav.audio.ctx.currentTime > {t1} + 0.3", timeout=timeout_ms)
    onsets = np.array(page.evaluate("window.breastnav.audio.onsets"), dtype=float)
    inside = onsets[(onsets > t0) & (onsets < t1)]
    gaps = np.diff(inside)
    expected = np.array(
        [beep_interval_s(max(cfg.near_mm, distance_mm - closing_mm_s * (t - d0t)), cfg) for t in inside[:-1]]
    )
    dev = float(np.max(np.abs(gaps - expected)) * 1e3) if len(gaps) else math.nan
    return {
        "onsets_s": inside,
        "gaps_s": gaps,
        "expected_s": expected,
        "max_deviation_ms": dev,
        "block_s": block_s,
    }


def _thread_cpu_s() -> dict[str, float]:
    """CPU seconds used so far by each thread of this process, by thread name (Linux /proc; {} elsewhere).
    The viser server threads (unnamed) are "viser", the callback pools "callbacks"."""
    names = {t.native_id: t.name for t in threading.enumerate()}
    out: dict[str, float] = {}
    try:
        tick = os.sysconf("SC_CLK_TCK")
        tids = os.listdir("/proc/self/task")
    except (OSError, ValueError, AttributeError):
        return out
    for tid in tids:
        try:
            with open(f"/proc/self/task/{tid}/stat", encoding="ascii") as f:
                fields = f.read().rsplit(")", 1)[1].split()
        except OSError:
            continue
        name = names.get(int(tid), "other")
        if name.startswith("ThreadPoolExecutor"):
            name = "callbacks"
        elif name.startswith("Thread-"):
            name = "viser"
        out[name] = out.get(name, 0.0) + (int(fields[11]) + int(fields[12])) / tick
    return out


def _sched_ms() -> tuple[float, float, float] | None:
    """(monotonic time, CPU time, time runnable but waiting for a CPU) of the calling thread, ms (Linux
    /proc/thread-self/schedstat; None elsewhere)."""
    try:
        with open("/proc/thread-self/schedstat", encoding="ascii") as f:
            on_cpu, run_queue = f.read().split()[:2]
    except (OSError, ValueError):
        return None
    return time.monotonic() * 1e3, int(on_cpu) / 1e6, int(run_queue) / 1e6


class LoopClock:
    """Wraps the session's frame source to see where the tracking thread's time goes, loop iteration by
    iteration (from a frame handed over to the next read): on a CPU (`on_cpu`), runnable but waiting for one
    (`run_queue`: the OS ran something else), or neither (`off_cpu`: waiting for the GIL or a lock; the loop does
    no other waiting). The frames the source dropped at the next read are put down to that iteration."""

    def __init__(self, source: Any) -> None:
        self._source = source
        self._out: tuple[float, float, float] | None = None
        self.iterations: list[tuple[float, float, float, float, int]] = []  # (t end, wall, cpu, queue, drops)

    def read(self, timeout: float = 1.0):
        enter = _sched_ms()
        dropped = int(self._source.dropped)
        frame = self._source.read(timeout)
        if enter is not None and self._out is not None:
            t0, cpu0, queue0 = self._out
            self.iterations.append(
                (
                    enter[0],
                    enter[0] - t0,
                    enter[1] - cpu0,
                    enter[2] - queue0,
                    int(self._source.dropped) - dropped,
                )
            )
        self._out = _sched_ms() if frame is not None else None
        return frame

    def close(self) -> None:
        self._source.close()

    def __getattr__(self, name: str) -> Any:  # dropped, finished, pid, ... of the wrapped source
        return getattr(self._source, name)

    def report(self, t0: float, t1: float) -> dict[str, Any] | None:
        """Per-iteration summaries (ms) of those that ended in the window [t0, t1] (monotonic s), and the means
        over the iterations after which frames were dropped."""
        from app.bench import summary

        rows = [r for r in self.iterations if t0 * 1e3 <= r[0] <= t1 * 1e3]
        if not rows:
            return None
        a = np.array([r[1:] for r in rows], dtype=float)
        parts = {
            "wall": a[:, 0],
            "on_cpu": a[:, 1],
            "run_queue": a[:, 2],
            "off_cpu": a[:, 0] - a[:, 1] - a[:, 2],
        }
        late = a[:, 3] > 0
        return {
            "iterations": len(rows),
            "ms": {k: summary(v) for k, v in parts.items()},
            "before_a_drop": {
                "iterations": int(late.sum()),
                "mean_ms": {k: float(np.mean(v[late])) for k, v in parts.items()} if late.any() else None,
            },
        }


def _renice_children(niceness: int, keep: tuple[int | None, ...] = ()) -> int:
    """Lower the CPU priority of every process this one started (the browser and its renderers) to
    `niceness`, except those in `keep` (the simulated world's process: the camera keeps its priority); returns
    how many were changed. Linux /proc only (0 elsewhere)."""
    try:
        pids = [int(p) for p in os.listdir("/proc") if p.isdigit()]
    except OSError:
        return 0
    parent: dict[int, int] = {}
    for pid in pids:
        try:
            with open(f"/proc/{pid}/stat", encoding="ascii", errors="replace") as f:
                parent[pid] = int(f.read().rsplit(")", 1)[1].split()[1])
        except (OSError, IndexError, ValueError):
            continue
    mine, frontier = set(), {os.getpid()}
    while frontier:
        frontier = {p for p, pp in parent.items() if pp in frontier and p not in mine}
        mine |= frontier
    changed = 0
    for pid in mine - set(keep):
        try:
            os.setpriority(os.PRIO_PROCESS, pid, niceness)
            changed += 1
        except OSError:
            continue
    return changed


def _children_cpu_s() -> dict[str, float]:
    """CPU seconds used so far by the processes this one started (the browser: its main process, GPU
    process, renderers, utilities), by kind ("browser", "gpu-process", "renderer", "utility", ...). Linux /proc
    only ({} elsewhere)."""
    try:
        tick = os.sysconf("SC_CLK_TCK")
        pids = [int(p) for p in os.listdir("/proc") if p.isdigit()]
    except (OSError, ValueError, AttributeError):
        return {}
    parent: dict[int, int] = {}
    used: dict[int, tuple[str, float]] = {}
    for pid in pids:
        try:
            with open(f"/proc/{pid}/stat", encoding="ascii", errors="replace") as f:
                fields = f.read().rsplit(")", 1)[1].split()
            with open(f"/proc/{pid}/cmdline", "rb") as f:
                cmd = f.read().replace(b"\0", b" ").decode(errors="replace")
        except (OSError, IndexError, ValueError):
            continue
        parent[pid] = int(fields[1])
        kind = "browser" if "chrom" in cmd else "other"
        for arg in cmd.split():
            if arg.startswith("--type="):
                kind = arg[len("--type=") :]
        if "app.runtime.sources" in cmd:
            kind = "world process"  # the simulated room (ProcessSource's child), not the browser
        used[pid] = (kind, (int(fields[11]) + int(fields[12])) / tick)
    mine, frontier = set(), {os.getpid()}
    while frontier:
        frontier = {p for p, pp in parent.items() if pp in frontier and p not in mine}
        mine |= frontier
    out: dict[str, float] = {}
    for pid in mine:
        if pid in used:
            kind, cpu = used[pid]
            out[kind] = out.get(kind, 0.0) + cpu
    return out


# What the page's 3-D view draws: three.js renders so far, and its canvas in device pixels against CSS pixels.
DRAWN_JS = """() => {
  const t = window.__viserTestpoints, c = window.__viserMutable && window.__viserMutable.canvas;
  return {renders: t ? t.rendererInfo.render.frame : null, canvas: c ? [c.width, c.height] : null,
          css: c ? [c.clientWidth, c.clientHeight] : null,
          software: window.breastnav && window.breastnav.renderCap ? window.breastnav.renderCap.software : null};
}"""


def _page_metrics(cdp: Any) -> dict[str, float]:
    """The page's main-thread time so far (s): all tasks, script, layout, style (CDP Performance.getMetrics)."""
    metrics = {m["name"]: m["value"] for m in cdp.send("Performance.getMetrics")["metrics"]}
    names = {
        "TaskDuration": "task",
        "ScriptDuration": "script",
        "LayoutDuration": "layout",
        "RecalcStyleDuration": "style",
    }
    return {short: float(metrics.get(name, 0.0)) for name, short in names.items()}


def _cpu_used(before: dict[str, float], after: dict[str, float]) -> dict[str, float]:
    """CPU seconds used in a window, by name (thread or process kind), those of at least 0.05 s."""
    return {
        k: round(v - before.get(k, 0.0), 2)
        for k, v in sorted(after.items())
        if v - before.get(k, 0.0) >= 0.05
    }


def _load() -> str:
    try:
        return " ".join(f"{x:.2f}" for x in os.getloadavg())
    except OSError:
        return "unknown"


def _with_pages(
    n_pages: int,
    seconds: float,
    seed: int,
    *,
    browser_nice: int = 0,
    options: dict | None = None,
    fps: float = 30.0,
) -> dict:
    """The demo (camera at `fps`) with `n_pages` Chromium pages attached; the scripted operator starts once
    they are live. `browser_nice` > 0 runs the browser at that lower CPU priority (the display yields to the
    navigation); `options`: more `ServerConfig` fields (e.g. the pages' frame-rate caps)."""
    session = build_demo(
        seed=seed,
        options=SessionOptions(server=ServerConfig(port=0, observe_port=0, **(options or {}))),
        operator=False,
        fps=fps,
    )
    clock = session.source = LoopClock(session.source)
    session.start()
    # Playwright drives the pages from this thread, inside the navigation's process (only in this bench; a
    # bedside browser is a program of its own): it shares Python's GIL with the tracking thread, so it gets the
    # display threads' class (`app.runtime.session.DISPLAY_PRIORITY`) when they got theirs, and the browser it
    # starts begins in the ordinary class (reset on fork). Put back at the end.
    driver = _driver_priority(session)
    pages: list = []
    cdps: list = []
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
                page.goto(url, timeout=240_000)
                page.wait_for_selector("canvas", state="attached", timeout=240_000)
                pages.append(page)
            for page in pages:
                page.evaluate(STALL_PROBE_JS)
                cdp = page.context.new_cdp_session(page)
                cdp.send("Performance.enable")
                cdps.append(cdp)
            if browser_nice:
                _renice_children(browser_nice, keep=(getattr(session.source, "pid", None),))
        session.run_for(2.0)  # settle: the pages have drawn their first frames
        # The slow probes first (a busy page answers CDP late), then the counters, so the window is exact.
        main0 = [_page_metrics(c) for c in cdps]
        drawn0 = [page.evaluate(DRAWN_JS) for page in pages]
        cpu0, browser0 = _thread_cpu_s(), _children_cpu_s()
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
        snap1 = session.state.snapshot()
        elapsed = time.monotonic() - t0
        loop = clock.report(t0, t0 + elapsed)
        dropped1 = int(session.source.dropped)  # in the window (the rhythm check below drops its own)
        stats1 = session.link.stats()
        cpu1, browser1 = _thread_cpu_s(), _children_cpu_s()
        drawn1 = [page.evaluate(DRAWN_JS) for page in pages]
        main1 = [_page_metrics(c) for c in cdps]
        rhythm = None
        if pages:  # the bedside page's beeps through a 1 s block of its main thread
            try:
                r = measure_rhythm(pages[0], block_s=1.0, timeout_ms=60_000)
                rhythm = {
                    "beeps_in_block": len(r["onsets_s"]),
                    "gaps_ms": [round(g * 1e3, 1) for g in r["gaps_s"]],
                    "scheduled_ms": [round(g * 1e3, 1) for g in r["expected_s"]],
                    "max_deviation_ms": r["max_deviation_ms"],
                }
            except Exception as exc:  # noqa: BLE001 - the rates above are measured already: keep them
                rhythm = {"failed": f"{type(exc).__name__}: {exc}"[:200]}
        stalls = []
        for page in pages:
            # The gap still open at the end counts too (a page blocked until now has drawn no frame since).
            probe = page.evaluate(
                "() => { const s = window.__bnStall;"
                " return {max: Math.max(s.max, performance.now() - s.last), n: s.n, over250: s.over250}; }"
            )
            stalls.append({"max_ms": probe["max"], "over_250ms": probe["over250"], "frames": probe["n"]})
        out = {
            "pages": n_pages,
            "browser_nice": browser_nice,
            "tracking_rate_hz": (snap1.frames - snap0.frames) / elapsed,
            "frames_dropped": dropped1 - dropped0,
            "frames_processed": snap1.frames - snap0.frames,
            "link_reconnects": stats1.reconnects - stats0.reconnects,
            "link_write_errors": stats1.write_errors - stats0.write_errors,
            "link_last_error": stats1.last_error,
            # the scheduling class the latency-critical threads got (`ServerConfig.realtime_priority`), and the
            # simulated room's (its device simulator stands in for the guide's own microcontroller)
            "scheduling": scheduling_text(session.summary()),
            # Where the tracking thread's time went, per loop iteration: on a CPU, waiting in the OS's run queue,
            # or off the CPU (the GIL, a lock); and on average in the iterations after which frames were dropped.
            "tracking_loop": loop,
            "page_stalls": stalls,
            "beep_rhythm_in_a_1s_block": rhythm,
            # Where this process spent its CPU in the window (s): tracking vs publishing vs viser's sending.
            "server_cpu_s": _cpu_used(cpu0, cpu1),
            # The browser's CPU in the window (s), by process kind: the renderers (the pages' main threads)
            # and the GPU process (where software WebGL draws).
            "browser_cpu_s": _cpu_used(browser0, browser1),
            # What each page's 3-D view drew in the window: frames a second (three.js renders; the frame caps
            # bound it), its canvas in device pixels against CSS pixels, drawn in software or not.
            "page_3d_view": [
                {
                    "frames_per_s": None
                    if d0["renders"] is None or d1["renders"] is None
                    else round((d1["renders"] - d0["renders"]) / elapsed, 2),
                    "canvas_px": d1["canvas"],
                    "css_px": d1["css"],
                    "software": d1["software"],
                }
                for d0, d1 in zip(drawn0, drawn1, strict=True)
            ],
            # Each page's main thread in the window (s): all tasks and, of them, script, layout and style.
            "page_main_thread_s": [
                {k: round(m1[k] - m0[k], 2) for k in m1} for m0, m1 in zip(main0, main1, strict=True)
            ],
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
        if driver is not None:
            _restore(driver)
    return out


def _driver_priority(session: Any) -> tuple[int, Any] | None:
    """The calling thread in the display threads' real-time class (reset on fork) if the session put them there;
    returns what to restore (None: nothing changed)."""
    from app.runtime import realtime
    from app.runtime.session import DISPLAY_PRIORITY

    if not any(p.priority == DISPLAY_PRIORITY and p.policy == "SCHED_FIFO" for p in session.scheduling):
        return None
    before = (os.sched_getscheduler(0), os.sched_getparam(0))
    got = realtime.request(0, "bench page driver", DISPLAY_PRIORITY, reset_on_fork=True)
    session.scheduling.append(got)
    return before if not got.refused else None


def _restore(before: tuple[int, Any]) -> None:
    try:
        os.sched_setscheduler(0, before[0], before[1])
    except OSError:
        pass


def _client(url: str, origin: str | None, stop: threading.Event, window: threading.Event, out: dict) -> None:
    """A websocket client speaking viser's protocol that counts what it receives while `window` is set.

    It sends one camera message first, as a page does on its first frame: viser counts a connection as a client
    (its connect callbacks, `get_clients`) only from then on, and the viewer publishes only to clients."""
    import msgspec
    from viser import _messages
    from websockets.sync.client import connect

    headers = {} if origin is None else {"Origin": origin}
    camera = _messages.ViewerCameraMessage(
        wxyz=(1.0, 0.0, 0.0, 0.0),
        position=(0.0, 0.0, -500.0),
        fov=1.0,
        near=0.01,
        far=1000.0,
        image_height=800,
        image_width=1280,
        look_at=(0.0, 0.0, 0.0),
        up_direction=(0.0, -1.0, 0.0),
    )
    with connect(
        url,
        subprotocols=[f"viser-v{viser.__version__}"],
        max_size=None,
        open_timeout=20,
        additional_headers=headers,
    ) as ws:
        ws.send(msgspec.msgpack.encode(camera.as_serializable_dict()))
        while not stop.is_set():
            try:
                data = ws.recv(timeout=0.5)
            except TimeoutError:
                continue
            if window.is_set():
                out["messages"] += 1
                out["bytes"] += len(data)


def _with_websockets(n_observers: int, seconds: float, seed: int) -> dict:
    """The demo (scripted operator running) with one websocket client on the control port and `n_observers`
    on the observer port: what each receives per second is what a page must parse."""
    session = build_demo(
        seed=seed, options=SessionOptions(server=ServerConfig(port=0, observe_port=0)), operator=False
    )
    session.start()
    stop, window = threading.Event(), threading.Event()
    # the control page's address (with the session token) from its own origin: what the guard admits
    clients = [(session.url.replace("http://", "ws://"), session.base_url)]
    clients += [(session.observer_url.replace("http://", "ws://"), None)] * n_observers
    counts = [{"messages": 0, "bytes": 0} for _ in clients]
    threads = []
    try:
        for (url, origin), out in zip(clients, counts, strict=True):
            th = threading.Thread(target=_client, args=(url, origin, stop, window, out), daemon=True)
            th.start()
            threads.append(th)
        session.run_for(2.0)  # connect and settle
        session.start_operator()
        window.set()
        f0, t0 = session.state.snapshot().frames, time.monotonic()
        session.run_for(seconds)
        window.clear()
        elapsed = time.monotonic() - t0
        rate = (session.state.snapshot().frames - f0) / elapsed
    finally:
        stop.set()
        for th in threads:
            th.join(2.0)
        session.stop()
    per_s = [
        {"messages_per_s": c["messages"] / elapsed, "kbytes_per_s": c["bytes"] / elapsed / 1e3}
        for c in counts
    ]
    return {
        "observers": n_observers,
        "tracking_rate_hz": rate,
        "control_client": per_s[0],
        "observer_clients": per_s[1:],
    }


def _measured(n_pages: int, seconds: float, seed: int, *, browser_nice: int = 0) -> dict:
    """`_with_pages`, or what went wrong (a page that does not load on an overloaded machine is a result too)."""
    try:
        return _with_pages(n_pages, seconds, seed, browser_nice=browser_nice)
    except Exception as exc:  # noqa: BLE001 - the other configurations still run
        return {
            "pages": n_pages,
            "browser_nice": browser_nice,
            "failed": f"{type(exc).__name__}: {exc}"[:300],
        }


def run(*, repeats: int, seed: int, seconds: float = 15.0, page_counts: tuple[int, ...] = (0, 1, 4)) -> dict:
    load_before = _load()
    if shutil.which("chromium") or shutil.which("chromium-browser"):
        pages = [_measured(n, seconds, seed) for n in page_counts]
        # The same with the browser at a lower CPU priority than breastnav: how a bedside PC that renders in
        # software keeps tracking at the camera's rate (the display lags instead of the navigation).
        niced = [_measured(n, seconds, seed, browser_nice=10) for n in page_counts if n > 0]
    else:  # the websocket part still runs; say why the pages are missing
        pages, niced = [_with_pages(0, seconds, seed)], []
        pages[0]["note"] = "chromium not installed: only 0 pages measured (apt-get install chromium)"
    base = _with_websockets(0, 8.0, seed)
    loaded = _with_websockets(4, 8.0, seed)
    return {
        "observers": {
            "load_average_before": load_before,
            "load_average_after": _load(),
            "chromium_pages": {
                (str(p["pages"]) + (f"_browser_nice_{p['browser_nice']}" if p["browser_nice"] else "")): {
                    k: (None if isinstance(v, float) and not math.isfinite(v) else v) for k, v in p.items()
                }
                for p in pages + niced
            },
            "tracking_rate_hz_no_observers": base["tracking_rate_hz"],
            "tracking_rate_hz_4_websocket_observers": loaded["tracking_rate_hz"],
            "received_by_the_control_client": loaded["control_client"],
            "received_by_each_websocket_observer": loaded["observer_clients"],
        }
    }
