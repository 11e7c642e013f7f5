"""Bench section `latency`: where every millisecond goes, from a frame's capture timestamp to its SET written to
the serial port, in the headless demo at 30 and 60 fps (the whole system: the simulated camera, the pipeline, the
steering law with its skin-depth check, the host link writing to the device firmware behind a real pty).

The session loop is timed from outside: its frame source, tracker, steering step, skin-depth check and device link
are wrapped by recorders (nothing in the session changes), so that for every frame whose SET went out

    late      the frame was exposed (t_capture) before the loop asked for it: it waited for the loop
    readout   asked for (or exposed, whichever is later) -> delivered: the camera's readout and the render
    to_pipe   delivered -> pipeline start (the loop's bookkeeping)
    pipeline  `process_frame` through the Tracker (its stages listed under `pipeline_stages_ms`)
    to_steer  pipeline end -> steering start (lesion lookup, the device's status at the capture instant)
    steering  the steering law (`skin_check` of it: the tip's depth below the warped skin)
    to_link   steering end -> link.apply
    link      link.apply -> SET written (MOD and DST when due, then SET)

add up exactly to total = t(SET written) - t_capture (the demo summary's `latency_ms`, measured by the session
itself, is reported next to it). Per loop iteration also `after_set` (SET written -> the next read: the full-frame
search the schedule put off (`Tracker.finish_search`), cues, the shared state, recording) and the loop's work per
frame against the frame period.

The pipeline's own budget (`pipeline_stages_ms`), per frame: its named stages (blobs ... surface), `other` (its code
between them) and `tracker_overhead` (the Tracker around `process_frame`) add up to `pipeline` exactly; of that wall
time, `cpu` is the loop thread's own CPU time and `not_running` the rest (another thread of the process held the
GIL, or the OS ran another process: on a quiet machine, contention inside the process). Medians of parts do not add
up to the median of a sum (a frame with a full-frame search is slow in several stages at once); means do, and the
table shows both. The frames whose full-frame search ran before their SET ("on path": the start, a lost marker,
a put-off search not finished) are counted and timed apart from the others, and the searches put off after the SET
are counted.
"""

from __future__ import annotations

import math
import os
import time
from typing import Any

import numpy as np

from app.bench import summary

COMPONENTS = ("late", "readout", "to_pipe", "pipeline", "to_steer", "steering", "to_link", "link")


class _Source:
    """A frame source that records when each frame was asked for and delivered."""

    def __init__(self, source: Any, log: dict) -> None:
        self._source, self._log = source, log

    def read(self, timeout: float = 1.0):
        t_call = time.monotonic()
        frame = self._source.read(timeout)
        if frame is not None:
            self._log["frame"] = {"t_capture": frame.t_capture, "t_call": t_call, "t_read": time.monotonic()}
        return frame

    def close(self) -> None:
        self._source.close()

    def __getattr__(self, name: str) -> Any:  # dropped, finished, fps, ... of the wrapped source
        return getattr(self._source, name)


def _instrument(session: Any, log: dict) -> list:
    """Wrap the session's source, tracker, steering step, skin check and link.apply; returns the undo list."""
    import device.steering as steering

    frames: list[dict] = log["frames"]
    undo: list = []
    session.source = _Source(session.source, log)

    process = session.tracker.process_frame

    def process_frame(frame, **kw):
        rec = log.get("frame") or {"t_capture": frame.t_capture, "t_call": np.nan, "t_read": np.nan}
        log["frame"] = None
        rec["t_pipe0"], cpu0 = time.monotonic(), time.thread_time()
        result = process(frame, **kw)
        rec["t_pipe1"], rec["cpu_pipe"] = time.monotonic(), time.thread_time() - cpu0
        rec["stages"] = dict(result.stage_ms)
        rec["skin_ms"] = 0.0
        rec["search"] = _search_kind(session.tracker.state)
        frames.append(rec)
        return result

    session.tracker.process_frame = process_frame

    def stamped(fn, start: str, end: str):
        """`fn`, writing the monotonic times of its call and of its return into the latest frame's record."""

        def timed(*a, **kw):
            rec = frames[-1] if frames else {}
            rec[start] = time.monotonic()
            out = fn(*a, **kw)
            rec[end] = time.monotonic()
            return out

        return timed

    step, depth = steering.step, steering.tip_depth_indexed
    timed_step = stamped(step, "t_steer0", "t_steer1")

    def timed_depth(*a, **kw):
        t0 = time.perf_counter()
        out = depth(*a, **kw)
        if frames:
            frames[-1]["skin_ms"] = frames[-1].get("skin_ms", 0.0) + (time.perf_counter() - t0) * 1e3
        return out

    steering.step, steering.tip_depth_indexed = timed_step, timed_depth
    undo.append(lambda: setattr(steering, "step", step))
    undo.append(lambda: setattr(steering, "tip_depth_indexed", depth))

    link = session.link
    apply, send_target = link.apply, link.send_target
    timed_apply = stamped(apply, "t_link0", "t_link1")

    def timed_send_target(*a, **kw):
        out = send_target(*a, **kw)
        if out and frames:
            frames[-1]["t_set"] = time.monotonic()
        return out

    link.apply, link.send_target = timed_apply, timed_send_target
    return undo


def _search_kind(state: Any) -> str:
    """How the frame's full-frame search went: "on path" (done before the SET), "put off" (after it,
    `Tracker.finish_search`) or "" (a window frame)."""
    if state is None or state.optics is None:
        return ""
    if state.optics_deferred is not None:
        return "put off"
    return "on path" if state.optics.since_full == 0 else ""


def _budget(frames: list[dict], fps: float) -> dict[str, Any]:
    """Per-component summaries (ms) over the frames whose SET was written, and the loop's work per frame."""
    sent = [f for f in frames if "t_set" in f and "t_steer1" in f and np.isfinite(f["t_call"])]
    parts: dict[str, list[float]] = {c: [] for c in (*COMPONENTS, "total", "skin_check")}
    for f in sent:
        asked = max(f["t_call"], f["t_capture"])
        values = {
            "late": asked - f["t_capture"],
            "readout": f["t_read"] - asked,
            "to_pipe": f["t_pipe0"] - f["t_read"],
            "pipeline": f["t_pipe1"] - f["t_pipe0"],
            "to_steer": f["t_steer0"] - f["t_pipe1"],
            "steering": f["t_steer1"] - f["t_steer0"],
            "to_link": f["t_link0"] - f["t_steer1"],
            "link": f["t_set"] - f["t_link0"],
            "total": f["t_set"] - f["t_capture"],
        }
        for k, v in values.items():
            parts[k].append(v * 1e3)
        parts["skin_check"].append(f.get("skin_ms", 0.0))
    stages: dict[str, list[float]] = {}
    by_kind: dict[str, list[float]] = {"search on path": [], "no search on path": []}
    for f in sent:
        for k, v in f["stages"].items():
            stages.setdefault(k, []).append(v)
        wall = (f["t_pipe1"] - f["t_pipe0"]) * 1e3
        # per frame, the named stages + other + tracker_overhead add up to the pipeline's wall time exactly
        stages.setdefault("other", []).append(
            f["stages"]["total"] - sum(v for k, v in f["stages"].items() if k != "total")
        )
        stages.setdefault("tracker_overhead", []).append(wall - f["stages"]["total"])
        # the loop thread's own CPU time in the pipeline, and the rest of its wall time, when it was not running
        # (another thread held the GIL, or the OS ran another process)
        stages.setdefault("cpu", []).append(f["cpu_pipe"] * 1e3)
        stages.setdefault("not_running", []).append(wall - f["cpu_pipe"] * 1e3)
        # the pipeline on the frames with a full-frame search before their SET, and on the others
        by_kind["search on path" if f.get("search") == "on path" else "no search on path"].append(wall)
    # the loop's own time per frame: from asking for a frame to asking for the next, less the wait in read()
    work, after = [], []
    for f, g in zip(frames, frames[1:], strict=False):
        if "t_link1" in f and np.isfinite(g["t_call"]) and np.isfinite(f["t_call"]):
            busy = (g["t_call"] - f["t_call"]) - max(0.0, f["t_capture"] - f["t_call"])
            work.append(busy * 1e3)
            after.append((g["t_call"] - f.get("t_set", f["t_link1"])) * 1e3)
    out: dict[str, Any] = {
        "frames": len(frames),
        "frames_with_set": len(sent),
        "full_searches_on_path": sum(f.get("search") == "on path" for f in frames),
        "full_searches_put_off": sum(f.get("search") == "put off" for f in frames),
        "pipeline_ms_by_search": {k: summary(np.array(v)) for k, v in by_kind.items() if v},
        "components_ms": {k: summary(np.array(v)) for k, v in parts.items() if v},
        "pipeline_stages_ms": {k: summary(np.array(v)) for k, v in stages.items() if v},
        "frame_period_ms": 1e3 / fps,
    }
    if work:
        out["loop_work_per_frame_ms"] = summary(np.array(work))
        out["after_set_ms"] = summary(np.array(after))
    if sent:
        total = np.array(parts["total"])
        summed = sum(np.array(parts[c]) for c in COMPONENTS)
        out["unaccounted_ms_max"] = float(np.max(np.abs(total - summed)))
    return out


def _process_cpu_s(pid: int | None) -> float:
    """CPU seconds (user + system) used so far by process `pid`, all its threads (Linux /proc; NaN elsewhere)."""
    if pid is None:
        return float("nan")
    try:
        with open(f"/proc/{pid}/stat", encoding="ascii") as f:
            fields = f.read().rsplit(")", 1)[1].split()
        return (int(fields[11]) + int(fields[12])) / os.sysconf("SC_CLK_TCK")
    except (OSError, ValueError, IndexError):
        return float("nan")


def _cpu_by_thread(before: dict[str, float], after: dict[str, float], wall_s: float, frames: int) -> dict:
    """Per thread (and the world's process): CPU as % of one core and ms per frame processed, in a window."""
    out = {}
    for name in sorted(after, key=lambda k: -(after[k] - before.get(k, 0.0))):
        used = after[name] - before.get(name, 0.0)
        if math.isfinite(used):
            out[name] = {
                "percent_of_core": 100.0 * used / wall_s,
                "ms_per_frame": 1e3 * used / max(frames, 1),
            }
    return out


def measure(
    fps: float,
    *,
    seconds: float,
    seed: int = 0,
    marker_appearance: str = "default",
    world_process: bool | None = None,
    realtime_priority: int | None = None,
) -> dict[str, Any]:
    """Run the headless demo at `fps` for `seconds` with the recorders in place: the latency budget, the demo
    summary's own figures, the CPU each thread used (`cpu_by_thread`: this process's threads by name, and
    "world process" for the simulated world when it runs in a child process; `build_demo(world_process=...)`)
    and the scheduling class each latency-critical thread got (`scheduling`; `realtime_priority`: the
    `ServerConfig` field, None: its default)."""
    from app.bench.observers import _thread_cpu_s
    from app.runtime.build import build_demo
    from app.runtime.config import ServerConfig
    from app.runtime.realtime import scheduling_text
    from app.runtime.session import SessionOptions
    from app.sim.world import WorldConfig

    server = (
        ServerConfig() if realtime_priority is None else ServerConfig(realtime_priority=realtime_priority)
    )
    session = build_demo(
        seed=seed,
        options=SessionOptions(headless=True, server=server),
        fps=fps,
        world_config=WorldConfig(seed=seed, appearance=marker_appearance),
        world_process=world_process,
    )
    child = getattr(session.source, "pid", None)
    log: dict = {"frames": [], "frame": None}
    undo = _instrument(session, log)
    try:
        session.start()
        try:
            cpu0, t0, n0 = {**_thread_cpu_s(), "world process": _process_cpu_s(child)}, time.monotonic(), 0
            session.run_for(seconds)
            cpu1 = {**_thread_cpu_s(), "world process": _process_cpu_s(child)}
            wall, n1 = time.monotonic() - t0, session.summary()["frames"]
        finally:
            session.stop()
    finally:
        for u in undo:
            u()
    s = session.summary()
    out = _budget(log["frames"], fps)
    out["cpu_by_thread"] = _cpu_by_thread(cpu0, cpu1, wall, n1 - n0)
    out["world_process"] = child is not None
    out["scheduling"] = scheduling_text(s)
    out["demo"] = {
        "latency_ms": s["latency_ms"],
        "tracking_rate_hz": s["tracking_rate_hz"],
        "camera_fps": fps,
        "dropped_frames": s["dropped_frames"],
        "frames": s["frames"],
        "duration_s": s["duration_s"],
        "labelling_correct_fraction": s["labelling_correct_fraction"],
        "procedure_done": bool(session.done.is_set()),
        "readout_s": float(getattr(session.source, "readout_s", float("nan"))),
    }
    return out


def run(
    *,
    repeats: int,
    seed: int,
    seconds: float = 15.0,
    rates: tuple[float, ...] = (30.0, 60.0),
    world_process: bool | None = None,
    realtime_priority: int | None = None,
) -> dict:
    report: dict[str, Any] = {"stages_ms": {}, "latency": {}}
    for fps in rates:
        m = measure(
            fps, seconds=seconds, seed=seed, world_process=world_process, realtime_priority=realtime_priority
        )
        key = f"{fps:g}fps"
        report["latency"][key] = m
        for comp, stats in m["components_ms"].items():
            report["stages_ms"][f"latency_{key}_{comp}"] = stats
        lat = m["demo"]["latency_ms"]
        if lat:
            report["stages_ms"][f"latency_{key}_demo_summary"] = lat
    return report


def format_budget(report: dict[str, Any]) -> str:
    """The budget as a table: one column per camera rate, median / p99 ms per component."""
    rates = list(report["latency"])
    lines = ["| ms (median / p99 / mean) | " + " | ".join(rates) + " |", "|---|" + "---|" * len(rates)]
    for comp in (*COMPONENTS, "total", "skin_check"):
        cells = []
        for r in rates:
            s = report["latency"][r]["components_ms"].get(comp)
            cells.append(f"{s['median']:.2f} / {s['p99']:.2f} / {s['mean']:.2f}" if s else "-")
        lines.append(f"| {comp} | " + " | ".join(cells) + " |")
    for stage in (
        "blobs",
        "stereo",
        "tool",
        "labelling",
        "registration",
        "lesions",
        "surface",
        "other",
        "tracker_overhead",
        "cpu",
        "not_running",
    ):
        cells = []
        for r in rates:
            s = report["latency"][r]["pipeline_stages_ms"].get(stage)
            cells.append(f"{s['median']:.2f} / {s['p99']:.2f} / {s['mean']:.2f}" if s else "-")
        lines.append(f"| pipeline: {stage} | " + " | ".join(cells) + " |")
    for key in ("loop_work_per_frame_ms", "after_set_ms"):
        cells = []
        for r in rates:
            s = report["latency"][r].get(key)
            cells.append(f"{s['median']:.2f} / {s['p99']:.2f}" if s else "-")
        lines.append(f"| loop: {key.removesuffix('_ms')} | " + " | ".join(cells) + " |")
    for kind in ("search on path", "no search on path"):
        cells = []
        for r in rates:
            s = report["latency"][r].get("pipeline_ms_by_search", {}).get(kind)
            cells.append(f"{s['median']:.2f} / {s['p99']:.2f} / {s['mean']:.2f} (n {s['n']})" if s else "-")
        lines.append(f"| pipeline, frames with {kind} | " + " | ".join(cells) + " |")
    for key in ("full_searches_on_path", "full_searches_put_off"):
        lines.append(f"| {key} | " + " | ".join(str(report["latency"][r].get(key, 0)) for r in rates) + " |")
    for key in ("tracking_rate_hz", "camera_fps", "dropped_frames", "frames"):
        lines.append(
            f"| demo: {key} | " + " | ".join(f"{report['latency'][r]['demo'][key]:.4g}" for r in rates) + " |"
        )
    names = sorted({n for r in rates for n in report["latency"][r].get("cpu_by_thread", {})})
    for name in names:
        cells = []
        for r in rates:
            c = report["latency"][r].get("cpu_by_thread", {}).get(name)
            cells.append(f"{c['percent_of_core']:.1f} % / {c['ms_per_frame']:.2f} ms" if c else "-")
        lines.append(f"| CPU (% of a core / ms per frame): {name} | " + " | ".join(cells) + " |")
    threads = sorted({n for r in rates for n in report["latency"][r].get("scheduling", {})})
    for name in threads:
        cells = []
        for r in rates:
            cells.append(report["latency"][r].get("scheduling", {}).get(name, "-"))
        lines.append(f"| scheduling: {name} | " + " | ".join(cells) + " |")
    lines.append(
        "| demo summary latency_ms | "
        + " | ".join(
            f"{report['latency'][r]['demo']['latency_ms']['median']:.2f} / {report['latency'][r]['demo']['latency_ms']['p99']:.2f}"
            if report["latency"][r]["demo"]["latency_ms"]
            else "-"
            for r in rates
        )
        + " |"
    )
    return "\n".join(lines)


if __name__ == "__main__":
    # python -m app.bench.latency [--world-process | --no-world-process] [--realtime-priority=N] [SECONDS [FPS ...]]:
    # the budget as a table (the world where `build_demo` puts it by default, unless told; N: the threads'
    # SCHED_FIFO priority, 0 = off, default ServerConfig's)
    import sys

    flags = {"--world-process": True, "--no-world-process": False}
    where = [flags[a] for a in sys.argv[1:] if a in flags]
    prio = [int(a.split("=", 1)[1]) for a in sys.argv[1:] if a.startswith("--realtime-priority=")]
    argv = [a for a in sys.argv[1:] if a not in flags and not a.startswith("--realtime-priority=")]
    secs = float(argv[0]) if argv else 15.0
    fps_list = tuple(float(a) for a in argv[1:]) or (30.0, 60.0)
    child = where[-1] if where else None
    rt = prio[-1] if prio else None
    print(
        format_budget(
            run(repeats=1, seed=0, seconds=secs, rates=fps_list, world_process=child, realtime_priority=rt)
        )
    )
