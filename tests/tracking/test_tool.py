"""tracking/tool.py: the tool file, its validation and the needle frame."""

from __future__ import annotations

import json

import numpy as np
import pytest

from tracking.tool import (
    DEFAULT_TOOL_PATH,
    T_tool_needle0,
    ToolDefinition,
    check_geometry,
    load_tool,
    save_tool,
    segment_lengths,
    tool_to_dict,
)


@pytest.fixture()
def tool() -> ToolDefinition:
    return load_tool(DEFAULT_TOOL_PATH)


def test_shipped_tool_meets_the_design_rules(tool):
    assert tool.marker_radius_mm == 6.5
    lengths = np.sort(segment_lengths(tool.markers_mm))
    assert np.diff(lengths).min() >= 5.0  # all six distances distinct by >= 5 mm
    span = np.linalg.norm(tool.markers_mm[:, None] - tool.markers_mm[None], axis=-1).max()
    assert 60.0 <= span <= 100.0
    assert np.linalg.norm(tool.axis) == pytest.approx(1.0)
    # tip lies needle_length in front of the gear centre along the axis
    assert np.allclose(tool.tip_mm, tool.pivot_mm + tool.needle_length_mm * tool.axis)


def test_round_trip(tool, tmp_path):
    path = tmp_path / "t.tool.json"
    save_tool(tool, path)
    again = load_tool(path)
    assert again.name == tool.name
    assert np.array_equal(again.markers_mm, tool.markers_mm)
    assert again.max_fre_mm == tool.max_fre_mm


def _write(tmp_path, **changes):
    data = tool_to_dict(load_tool())
    data.update(changes)
    path = tmp_path / "bad.tool.json"
    path.write_text(json.dumps(data))
    return path


def test_close_segment_lengths_rejected_with_the_pair_named(tmp_path):
    # segments 0-1 and 2-3 both 50 mm
    markers = [[0, 0, 0], [50, 0, 0], [10, 60, 20], [10, 60, 70]]
    path = _write(tmp_path, markers_mm=markers)
    with pytest.raises(
        ValueError, match=r"bad\.tool\.json: markers_mm: segments 0-1 .* and 2-3 .*differ by 0\.00"
    ):
        load_tool(path)


def test_coplanar_geometry_is_mirror_symmetric(tmp_path):
    markers = [[0, 0, 0], [40, 0, 0], [0, 61, 0], [75, 33, 0]]
    path = _write(tmp_path, markers_mm=markers, min_segment_gap_mm=0.5)
    with pytest.raises(
        ValueError, match=r"markers_mm: geometry is mirror-symmetric \(the markers are \(nearly\) coplanar"
    ):
        load_tool(path)


def test_relabelling_symmetry_rejected():
    # chiral but with a 2-fold rotation axis (z): relabelling (1, 0, 3, 2) is a proper rotation
    m = np.array([[30, 10, 0], [-30, -10, 0], [5, 25, 40], [-5, -25, 40]], dtype=float)
    with pytest.raises(
        ValueError, match=r"relabelling \(1, 0, 3, 2\) fits the markers onto themselves by a rotation"
    ):
        check_geometry(m, min_segment_gap_mm=0.0, symmetry_tolerance_mm=2.0)


def test_mirror_relabelling_rejected():
    # mirror-symmetric about the x = 0 plane: swapping markers 0 and 1 is a reflection; not coplanar
    m = np.array([[20, 0, 0], [-20, 0, 0], [0, 50, 10], [0, 20, 60]], dtype=float)
    with pytest.raises(ValueError, match=r"mirror-symmetric \(relabelling \(1, 0, 2, 3\)"):
        check_geometry(m, min_segment_gap_mm=0.0, symmetry_tolerance_mm=2.0)


def test_non_unit_axis_rejected(tmp_path):
    with pytest.raises(ValueError, match=r"bad\.tool\.json: axis: expected a unit vector"):
        load_tool(_write(tmp_path, axis=[0, 0, 2]))


@pytest.mark.parametrize(
    ("field", "value", "pattern"),
    [
        ("markers_mm", [[0, 0, 0]] * 3, r"markers_mm: expected 4 x 3 finite numbers, got shape \(3, 3\)"),
        ("tip_mm", [1, 2], r"tip_mm: expected 3 finite numbers"),
        ("needle_length_mm", -5, r"needle_length_mm: expected a positive number, got -5"),
        ("name", "", r"name: expected a non-empty string"),
        ("colour", "red", r"unknown field\(s\) \['colour'\]"),
    ],
)
def test_bad_fields_name_file_and_field(tmp_path, field, value, pattern):
    with pytest.raises(ValueError, match=r"bad\.tool\.json: " + pattern):
        load_tool(_write(tmp_path, **{field: value}))


def test_missing_field_and_bad_json(tmp_path):
    data = tool_to_dict(load_tool())
    del data["tip_mm"]
    p = tmp_path / "m.json"
    p.write_text(json.dumps(data))
    with pytest.raises(ValueError, match=r"m\.json: missing field\(s\) \['tip_mm'\]"):
        load_tool(p)
    p.write_text("{nope")
    with pytest.raises(ValueError, match=r"m\.json: not valid JSON"):
        load_tool(p)


def test_needle_frame(tool):
    T = T_tool_needle0(tool)
    R = T[:3, :3]
    assert np.allclose(R.T @ R, np.eye(3)) and np.linalg.det(R) == pytest.approx(1.0)
    assert np.allclose(R[:, 2], tool.axis)
    assert np.allclose(T[:3, 3], tool.pivot_mm)
    # x stays in the plane of the tool x axis and the needle axis
    assert R[:, 0] @ np.array([1.0, 0, 0]) > 0.9
    # the tip sits needle_length along the needle frame's z
    tip_in_needle = np.linalg.inv(T) @ np.append(tool.tip_mm, 1.0)
    assert np.allclose(tip_in_needle[:3], [0, 0, tool.needle_length_mm])


def test_needle_frame_when_axis_along_tool_x(tool):
    t = ToolDefinition(
        name="x",
        markers_mm=tool.markers_mm,
        tip_mm=[100, 0, 0],
        axis=[1, 0, 0],
        needle_length_mm=100,
        pivot_mm=[0, 0, 0],
    )
    R = T_tool_needle0(t)[:3, :3]
    assert np.allclose(R[:, 2], [1, 0, 0]) and np.allclose(R.T @ R, np.eye(3))


def test_tool_file_without_pivot_loads_with_the_pivot_at_the_needle_hub(tmp_path):
    """Issue 4's format (no pivot_mm, no format/version): pivot_mm = tip_mm - needle_length_mm * axis."""
    shipped = load_tool()
    axis = np.array([0.0, 0.6, 0.8])
    data = {
        "name": "guide-v1",
        "markers_mm": shipped.markers_mm.tolist(),
        "marker_radius_mm": 6.5,
        "tip_mm": [5.0, 10.0, 90.0],
        "axis": axis.tolist(),
        "needle_length_mm": 80.0,
    }
    path = tmp_path / "v1.tool.json"
    path.write_text(json.dumps(data))
    tool = load_tool(path)
    np.testing.assert_allclose(tool.pivot_mm, [5.0, 10.0 - 48.0, 90.0 - 64.0])
    np.testing.assert_allclose(T_tool_needle0(tool)[:3, 3], tool.pivot_mm)
    # saving writes the resolved pivot, so the file says where the device origin is
    save_tool(tool, tmp_path / "again.tool.json")
    written = json.loads((tmp_path / "again.tool.json").read_text())
    np.testing.assert_allclose(written["pivot_mm"], tool.pivot_mm)
    # the shipped file's explicit pivot is the same default: its gear centre is the hub of its needle
    np.testing.assert_allclose(shipped.pivot_mm, shipped.tip_mm - shipped.needle_length_mm * shipped.axis)


def test_explicit_pivot_is_kept_and_validated(tool, tmp_path):
    t = ToolDefinition(
        name="p", markers_mm=tool.markers_mm, tip_mm=[0, 0, 100], axis=[0, 0, 1], needle_length_mm=100
    )
    np.testing.assert_allclose(t.pivot_mm, [0, 0, 0])
    assert np.allclose(load_tool(_write(tmp_path, pivot_mm=[1, 2, 3])).pivot_mm, [1, 2, 3])
    with pytest.raises(ValueError, match=r"bad\.tool\.json: pivot_mm: expected 3 finite numbers"):
        load_tool(_write(tmp_path, pivot_mm=[1, 2]))
