"""The numbered examples in examples/ run (each is a script with a main())."""

from __future__ import annotations

import importlib.util
from pathlib import Path

import pytest

EXAMPLES = Path(__file__).resolve().parents[2] / "examples"


def _load(name: str):
    spec = importlib.util.spec_from_file_location(name.replace(".py", ""), EXAMPLES / name)
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


def test_one_frame_pipeline_example_estimates_the_lesion():
    errors = _load("02_one_frame_pipeline.py").main(["--seed", "1"])
    assert set(errors) == {"tps", "rigid"} and all(0 <= e < 10.0 for e in errors.values())


@pytest.mark.slow
def test_scripted_session_example_completes_the_procedure():
    s = _load("01_scripted_session.py").main(["--seed", "3", "--seconds", "45"])
    assert s["final_error_at"] == "operator stopped" and s["final_error_mm"]["norm"] < 5.0
