"""tracking/toolfind.py: the tool's 4 markers among reconstructed points, by segment lengths and a proper fit."""

from __future__ import annotations

import numpy as np
import pytest

from tracking.labelling import LabelConfig, label_markers
from tracking.labelling_eval import EVAL_TOOL_MM, _rot, static_scene
from tracking.toolfind import ToolMatch, find_tool


def _tool_scene(seed: int, n_distractors: int = 16):
    rng = np.random.default_rng(seed)
    r = _rot(rng.normal(size=3))
    tool = EVAL_TOOL_MM @ r.T + rng.uniform(-50, 50, size=3) + [0, 0, 400]
    distract = rng.uniform([-150, -150, 300], [150, 150, 500], size=(n_distractors, 3))
    pts = np.vstack([distract, tool]) + rng.normal(scale=0.3, size=(n_distractors + 4, 3))
    perm = rng.permutation(len(pts))
    inv = np.argsort(perm)
    return pts[perm], inv[n_distractors:]


@pytest.mark.parametrize("seed", range(5))
def test_find_tool_among_distractors_returns_indices_in_tool_order(seed: int) -> None:
    pts, truth = _tool_scene(seed)
    match = find_tool(pts, EVAL_TOOL_MM, tolerance_mm=2.0)
    assert isinstance(match, ToolMatch)
    np.testing.assert_array_equal(match.indices, truth)
    assert match.rms_mm < 1.0


def test_find_tool_finds_the_shipped_tool_beside_breast_markers() -> None:
    from tracking.tool import load_tool

    tool = load_tool()
    model, pts, truth = static_scene(13)
    rng = np.random.default_rng(13)
    placed = tool.markers_mm @ _rot(rng.normal(size=3)).T + np.array([30.0, -60.0, 380.0])
    allp = np.vstack([pts, placed + rng.normal(scale=0.3, size=(4, 3))])
    match = find_tool(allp, tool.markers_mm, tolerance_mm=tool.match_tolerance_mm)
    np.testing.assert_array_equal(match.indices, len(pts) + np.arange(4))
    assert match.rms_mm < 1.0
    ex = np.zeros(len(allp), dtype=bool)
    ex[match.indices] = True
    res, _ = label_markers(allp, model, None, LabelConfig(), exclude=ex)
    np.testing.assert_array_equal(res.labels, truth)


def test_find_tool_with_a_tool_marker_missing_returns_none() -> None:
    pts, truth = _tool_scene(1)
    assert find_tool(np.delete(pts, truth[2], axis=0), EVAL_TOOL_MM, tolerance_mm=2.0) is None


def test_find_tool_ignores_nan_rows_and_indexes_the_original_points() -> None:
    pts, truth = _tool_scene(2)
    pts = np.vstack([np.full((2, 3), np.nan), pts])
    match = find_tool(pts, EVAL_TOOL_MM, tolerance_mm=2.0)
    np.testing.assert_array_equal(match.indices, truth + 2)


def test_find_tool_rejects_the_mirror_image() -> None:
    pts, truth = _tool_scene(3, n_distractors=0)
    mirrored = pts * np.array([-1.0, 1.0, 1.0])  # same segment lengths, opposite handedness
    assert find_tool(mirrored, EVAL_TOOL_MM, tolerance_mm=2.0) is None
    assert find_tool(pts, EVAL_TOOL_MM, tolerance_mm=2.0) is not None


def test_find_tool_validates_inputs() -> None:
    with pytest.raises(ValueError, match=r"points_mm: expected an \(N, 3\) array"):
        find_tool(np.zeros((5, 2)), EVAL_TOOL_MM, tolerance_mm=2.0)
    with pytest.raises(ValueError, match=r"tool_markers_mm: expected 4 finite rows"):
        find_tool(np.zeros((5, 3)), EVAL_TOOL_MM[:3], tolerance_mm=2.0)
    with pytest.raises(ValueError, match=r"tolerance_mm: expected a finite number > 0, got -1"):
        find_tool(np.zeros((5, 3)), EVAL_TOOL_MM, tolerance_mm=-1.0)
    bad_tool = np.array(EVAL_TOOL_MM, dtype=np.float64)
    bad_tool[2, 1] = np.nan
    for points in (np.zeros((5, 3)), np.zeros((2, 3))):  # every call (the tool table's cache keeps no error)
        with pytest.raises(ValueError, match=r"tool_markers_mm: expected 4 finite rows .*nan"):
            find_tool(points, bad_tool, tolerance_mm=2.0)
