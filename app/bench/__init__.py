"""Benchmark helpers: time a callable repeatedly and summarise in milliseconds (median, p99).

Speed goals live here and in `breastnav bench`, never in timed tests. Each benchmark section is a module in
this package with `run(*, repeats: int, seed: int) -> dict` returning a fragment of the report
(`{"stages_ms": {...}, ...}`); `app.commands.bench` merges the sections listed in `SECTIONS`.
"""

from __future__ import annotations

import time
from collections.abc import Callable
from typing import Any

import numpy as np

from app.report import summary_stats

# Section modules in report order.
SECTIONS: list[str] = [
    "segment",
    "optics",
    "labelling",
    "registration",
    "steering",
    "pipeline",
    "e2e",
    "latency",
    "observers",
]


def time_ms(fn: Callable[[], Any], *, repeats: int, warmup: int = 3) -> np.ndarray:
    """Wall time of `fn()` in ms for each of `repeats` calls, after `warmup` untimed calls."""
    if repeats < 1:
        raise ValueError(f"repeats must be >= 1, got {repeats}")
    for _ in range(warmup):
        fn()
    out = np.empty(repeats)
    for i in range(repeats):
        t0 = time.perf_counter()
        fn()
        out[i] = (time.perf_counter() - t0) * 1e3
    return out


def summary(samples_ms: np.ndarray) -> dict[str, float]:
    """`app.report.summary_stats` of a timing sample (ms); an empty sample is a bug in the section."""
    stats = summary_stats(samples_ms)
    if stats is None:
        raise ValueError("no samples to summarise")
    return stats
