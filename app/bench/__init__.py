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

# Section modules in report order; a section whose module is not built yet is skipped and reported.
SECTIONS: list[str] = [
    "segment",
    "optics",
    "labelling",
    "registration",
    "steering",
    "pipeline",
    "e2e",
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
    """{"median", "p99"} of a sample of milliseconds (and its size)."""
    samples_ms = np.asarray(samples_ms, dtype=float)
    if samples_ms.size == 0:
        raise ValueError("no samples to summarise")
    return {
        "median": float(np.median(samples_ms)),
        "p99": float(np.percentile(samples_ms, 99)),
        "n": int(samples_ms.size),
    }
