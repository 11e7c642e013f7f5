"""app/report.py: the one JSON converter and the one summary-statistics helper."""

from __future__ import annotations

import json
import math
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import pytest

from app.report import jsonable, summary_stats, write_json


@dataclass(frozen=True)
class _Thing:
    a: np.ndarray
    b: float
    c: tuple


def test_jsonable_turns_numpy_dataclasses_and_nan_into_plain_json():
    doc = jsonable({"x": _Thing(np.array([1.5, np.nan]), np.float32(2.25), (np.int64(3), Path("p")))})
    assert doc == {"x": {"a": [1.5, None], "b": 2.25, "c": [3, "p"]}}
    assert json.loads(json.dumps(doc, allow_nan=False)) == doc


def test_jsonable_rounds_only_when_asked():
    v = {"v": np.array([1.234567, math.pi]), "i": 7, "flag": np.bool_(True)}
    assert jsonable(v)["v"] == [1.234567, math.pi]
    assert jsonable(v, decimals=2) == {"v": [1.23, 3.14], "i": 7, "flag": True}


def test_write_json_is_strict(tmp_path):
    path = write_json(tmp_path / "a" / "out.json", {"e": float("inf"), "x": np.arange(2)})
    assert json.loads(path.read_text()) == {"e": None, "x": [0, 1]}


def test_summary_stats_keys_and_values():
    s = summary_stats([1.0, 2.0, 3.0, 4.0, float("nan")])
    assert set(s) == {"n", "mean", "median", "p95", "p99", "max"}
    assert s["n"] == 4 and s["mean"] == pytest.approx(2.5) and s["median"] == pytest.approx(2.5)
    assert s["max"] == 4.0 and s["p95"] <= s["p99"] <= s["max"]
    assert summary_stats([]) is None and summary_stats([float("nan")]) is None
