"""The latency bench's budget accounts for every millisecond: components add up to the total per frame, and the
pipeline's parts (stages, other, tracker overhead; cpu + not_running) add up to its wall time."""

import numpy as np

from app.bench.latency import COMPONENTS, _budget


def _frames(n: int, rng: np.random.Generator) -> list[dict]:
    frames, t = [], 100.0
    for _ in range(n):
        stages = {k: float(rng.uniform(0.1, 2.0)) for k in ("blobs", "stereo", "tool", "labelling")}
        total = sum(stages.values()) + float(rng.uniform(0.0, 0.3))  # code between the stages
        stages["total"] = total
        wall = total + float(rng.uniform(0.0, 0.2))
        f = {"t_capture": t, "t_call": t - 0.002, "t_read": t + 0.001}
        f["t_pipe0"] = f["t_read"] + 1e-5
        f["t_pipe1"] = f["t_pipe0"] + wall * 1e-3
        f["cpu_pipe"] = wall * 1e-3 * float(rng.uniform(0.5, 1.0))
        f["stages"] = stages
        f["t_steer0"] = f["t_pipe1"] + 5e-5
        f["t_steer1"] = f["t_steer0"] + 4e-4
        f["t_link0"] = f["t_steer1"] + 1e-6
        f["t_link1"] = f["t_link0"] + 1e-4
        f["t_set"] = f["t_link0"] + 9e-5
        f["search"] = ("on path", "put off", "", "", "")[len(frames) % 5]
        frames.append(f)
        t += 1.0 / 60.0
    return frames


def test_budget_parts_add_up_per_frame():
    frames = _frames(40, np.random.default_rng(3))
    out = _budget(frames, 60.0)
    assert out["frames_with_set"] == 40
    assert out["unaccounted_ms_max"] < 1e-9
    comp = out["components_ms"]
    # means add up exactly (medians of parts need not)
    assert abs(sum(comp[c]["mean"] for c in COMPONENTS) - comp["total"]["mean"]) < 1e-9
    st = out["pipeline_stages_ms"]
    named = ("blobs", "stereo", "tool", "labelling", "other", "tracker_overhead")
    assert abs(sum(st[k]["mean"] for k in named) - comp["pipeline"]["mean"]) < 1e-9
    assert abs(st["cpu"]["mean"] + st["not_running"]["mean"] - comp["pipeline"]["mean"]) < 1e-9
    assert st["other"]["median"] > 0.0  # the code between the stages is counted, not lost
    # frames with a full-frame search before their SET are counted and timed apart
    assert out["full_searches_on_path"] == 8 and out["full_searches_put_off"] == 8
    by = out["pipeline_ms_by_search"]
    assert by["search on path"]["n"] == 8 and by["no search on path"]["n"] == 32
