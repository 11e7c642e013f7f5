"""Numbers for people and files: the one JSON converter and the one summary-statistics helper.

`jsonable` turns what the pipeline and the app produce (numpy arrays and scalars, frozen dataclasses, tuples,
Paths, NaN) into plain JSON values, at full precision (recordings) or rounded (printed results). `summary_stats`
is how every command and bench section summarises a sample (latencies, errors): the same keys everywhere.
"""

from __future__ import annotations

import dataclasses
import json
import math
from pathlib import Path
from typing import Any

import numpy as np


def jsonable(obj: Any, *, decimals: int | None = None) -> Any:
    """numpy arrays/scalars, dataclasses, tuples, Paths, NaN -> plain JSON values (NaN/inf -> null).

    Args:
        obj: anything the pipeline or the app produces.
        decimals: round floats to this many decimals (printed results); None keeps full precision (the
            recording is the raw record: rounding belongs to reports).
    """
    if dataclasses.is_dataclass(obj) and not isinstance(obj, type):
        return {f.name: jsonable(getattr(obj, f.name), decimals=decimals) for f in dataclasses.fields(obj)}
    if isinstance(obj, np.ndarray):
        return jsonable(obj.tolist(), decimals=decimals)
    if isinstance(obj, (bool, np.bool_)):
        return bool(obj)
    if isinstance(obj, (np.integer, int)):
        return int(obj)
    if isinstance(obj, (np.floating, float)):
        value = float(obj)
        if not math.isfinite(value):
            return None
        return value if decimals is None else round(value, decimals)
    if isinstance(obj, dict):
        return {str(k): jsonable(v, decimals=decimals) for k, v in obj.items()}
    if isinstance(obj, (list, tuple)):
        return [jsonable(v, decimals=decimals) for v in obj]
    if isinstance(obj, Path):
        return str(obj)
    if obj is None or isinstance(obj, str):
        return obj
    return str(obj)


def write_json(path: str | Path, obj: Any, *, indent: int = 2) -> Path:
    """`obj` as strict JSON (NaN written as null) to `path`, parent folders created. Returns the path."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text(json.dumps(jsonable(obj), indent=indent, allow_nan=False) + "\n", encoding="utf-8")
    return path


def summary_stats(values: Any) -> dict[str, float] | None:
    """{"n", "mean", "median", "p95", "p99", "max"} of a sample (finite values only); None when it is empty.

    The one summary of a sample of numbers (latencies in ms, errors in mm, rates in Hz): every command, the
    session summary and every bench section report these keys.
    """
    a = np.asarray(values, dtype=np.float64).reshape(-1)
    a = a[np.isfinite(a)]
    if a.size == 0:
        return None
    return {
        "n": int(a.size),
        "mean": float(a.mean()),
        "median": float(np.median(a)),
        "p95": float(np.percentile(a, 95)),
        "p99": float(np.percentile(a, 99)),
        "max": float(a.max()),
    }
