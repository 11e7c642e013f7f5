"""The needle tool: its marker geometry, needle tip/axis and gear centre, and its definition file.

A tool file (JSON, the role NDI's .rom files play) describes the four retro-reflective markers on the needle
carrier in the tool frame, the needle tip and axis, and the tracking tolerances:
```
{
  "format": "breastnav-tool", "version": 1,
  "name": "needle-guide",
  "markers_mm": [[x, y, z], x4],     # marker centres, tool frame, mm
  "marker_radius_mm": 6.5,
  "tip_mm": [x, y, z],                # needle tip, tool frame
  "axis": [x, y, z],                  # unit needle direction, hub -> tip
  "needle_length_mm": 100.0,
  "pivot_mm": [x, y, z],              # optional: gear centre the needle rotates about, tool frame
  "match_tolerance_mm": 2.0, "max_fre_mm": 1.5, "min_segment_gap_mm": 3.0
}
```
Required: `name`, `markers_mm`, `tip_mm`, `axis`, `needle_length_mm`. Optional, with their defaults:
`marker_radius_mm` 6.5, `pivot_mm` the needle's hub `tip_mm - needle_length_mm * axis` (the guide turns the
needle about its hub), `match_tolerance_mm` 2.0, `max_fre_mm` 1.5, `min_segment_gap_mm` 3.0; `format` and
`version` may be left out. So a file of the original format (name, markers_mm, marker_radius_mm, tip_mm, axis,
needle_length_mm) loads; `save_tool` always writes every field, `pivot_mm` included.
The geometry is validated when a `ToolDefinition` is built: the six segment lengths must differ pairwise by at
least `min_segment_gap_mm` (so the tool can be found by its segment-length table) and the marker set must not be
congruent to its mirror image (or to itself under a relabelling), otherwise its pose or labelling is ambiguous.
"""

from __future__ import annotations

import itertools
import json
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from tracking.geometry import kabsch

FORMAT = "breastnav-tool"
VERSION = 1
DEFAULT_TOOL_PATH = Path(__file__).resolve().parent / "data" / "needle_guide.tool.json"

_PAIRS: tuple[tuple[int, int], ...] = tuple(itertools.combinations(range(4), 2))
_FIELDS = (
    "name",
    "markers_mm",
    "marker_radius_mm",
    "tip_mm",
    "axis",
    "needle_length_mm",
    "pivot_mm",
    "match_tolerance_mm",
    "max_fre_mm",
    "min_segment_gap_mm",
)


def _vec3(value: Any, field: str) -> np.ndarray:
    try:
        v = np.asarray(value, dtype=np.float64)
    except (TypeError, ValueError):
        raise ValueError(f"{field}: expected 3 numbers, got {value!r}") from None
    if v.shape != (3,) or not np.all(np.isfinite(v)):
        raise ValueError(f"{field}: expected 3 finite numbers, got {value!r}")
    return v


def _positive(value: Any, field: str) -> float:
    try:
        v = float(value)
    except (TypeError, ValueError):
        raise ValueError(f"{field}: expected a positive number, got {value!r}") from None
    if not np.isfinite(v) or v <= 0:
        raise ValueError(f"{field}: expected a positive number, got {value!r}")
    return v


def segment_lengths(markers_mm: np.ndarray) -> np.ndarray:
    """(6,) distances between the 4 markers, in the order of pairs (0,1) (0,2) (0,3) (1,2) (1,3) (2,3)."""
    m = np.asarray(markers_mm, dtype=np.float64)
    return np.array([np.linalg.norm(m[i] - m[j]) for i, j in _PAIRS])


def check_geometry(
    markers_mm: np.ndarray, *, min_segment_gap_mm: float, symmetry_tolerance_mm: float
) -> None:
    """Raise ValueError if the 4-marker geometry cannot be identified unambiguously.

    Args:
        markers_mm: (4, 3) marker centres, mm.
        min_segment_gap_mm: smallest allowed difference between any two of the six segment lengths.
        symmetry_tolerance_mm: a relabelling (or the mirror image) that fits the markers onto themselves with
            an RMS residual below this counts as a symmetry.
    Raises:
        ValueError naming the two closest segments, or the symmetry found.
    """
    m = np.asarray(markers_mm, dtype=np.float64)
    lengths = segment_lengths(m)
    for (a, la), (b, lb) in itertools.combinations(zip(_PAIRS, lengths, strict=True), 2):
        if abs(la - lb) < min_segment_gap_mm:
            raise ValueError(
                f"markers_mm: segments {a[0]}-{a[1]} ({la:.2f} mm) and {b[0]}-{b[1]} ({lb:.2f} mm) differ by "
                f"{abs(la - lb):.2f} mm, expected >= min_segment_gap_mm {min_segment_gap_mm:g}"
            )
    for perm in itertools.permutations(range(4)):
        moved = m[list(perm)]
        if perm != (0, 1, 2, 3) and kabsch(m, moved)[2] < symmetry_tolerance_mm:
            raise ValueError(
                f"markers_mm: relabelling {perm} fits the markers onto themselves by a rotation, "
                "so the labelling is ambiguous"
            )
        if kabsch(m, moved, mirrored=True)[2] < symmetry_tolerance_mm:
            what = "the markers are (nearly) coplanar" if perm == (0, 1, 2, 3) else f"relabelling {perm}"
            raise ValueError(
                f"markers_mm: geometry is mirror-symmetric ({what}: the mirror image fits within "
                f"{symmetry_tolerance_mm:g} mm), so a mirrored pose cannot be told apart"
            )


@dataclass(frozen=True)
class ToolDefinition:
    """The tracked needle tool. All vectors in the tool frame, mm.

    Attributes:
        name: tool name.
        markers_mm: (4, 3) marker centres.
        marker_radius_mm: marker sphere radius.
        tip_mm: (3,) needle tip.
        axis: (3,) unit needle direction, hub -> tip.
        needle_length_mm: needle length (hub to tip).
        pivot_mm: (3,) gear centre the needle rotates about (the device origin); None (the default) puts it
            at the needle's hub, `tip_mm - needle_length_mm * axis`.
        match_tolerance_mm: segment-length tolerance when finding the tool among reconstructed points.
        max_fre_mm: largest fiducial registration error accepted for a tool pose.
        min_segment_gap_mm: smallest allowed difference between two segment lengths.
    """

    name: str
    markers_mm: np.ndarray
    tip_mm: np.ndarray
    axis: np.ndarray
    needle_length_mm: float
    pivot_mm: np.ndarray | None = None
    marker_radius_mm: float = 6.5
    match_tolerance_mm: float = 2.0
    max_fre_mm: float = 1.5
    min_segment_gap_mm: float = 3.0

    def __post_init__(self) -> None:
        if not isinstance(self.name, str) or not self.name:
            raise ValueError(f"name: expected a non-empty string, got {self.name!r}")
        try:
            m = np.asarray(self.markers_mm, dtype=np.float64)
        except (TypeError, ValueError):
            raise ValueError(f"markers_mm: expected 4 x 3 numbers, got {self.markers_mm!r}") from None
        if m.shape != (4, 3) or not np.all(np.isfinite(m)):
            raise ValueError(f"markers_mm: expected 4 x 3 finite numbers, got shape {m.shape}")
        tip = _vec3(self.tip_mm, "tip_mm")
        axis = _vec3(self.axis, "axis")
        if abs(np.linalg.norm(axis) - 1.0) > 1e-3:
            raise ValueError(
                f"axis: expected a unit vector, got {axis.tolist()} (norm {np.linalg.norm(axis):.4f})"
            )
        axis = axis / np.linalg.norm(axis)
        for name in ("needle_length_mm", "marker_radius_mm", "match_tolerance_mm", "max_fre_mm"):
            object.__setattr__(self, name, _positive(getattr(self, name), name))
        if self.pivot_mm is None:  # the needle's hub
            pivot = tip - self.needle_length_mm * axis
        else:
            pivot = _vec3(self.pivot_mm, "pivot_mm")
        gap = float(self.min_segment_gap_mm)
        if not np.isfinite(gap) or gap < 0:
            raise ValueError(f"min_segment_gap_mm: expected a number >= 0, got {self.min_segment_gap_mm!r}")
        object.__setattr__(self, "min_segment_gap_mm", gap)
        check_geometry(m, min_segment_gap_mm=gap, symmetry_tolerance_mm=self.match_tolerance_mm)
        object.__setattr__(self, "markers_mm", m)
        object.__setattr__(self, "tip_mm", tip)
        object.__setattr__(self, "axis", axis)
        object.__setattr__(self, "pivot_mm", pivot)

    @property
    def segment_lengths_mm(self) -> np.ndarray:
        """(6,) segment lengths in pair order (0,1) (0,2) (0,3) (1,2) (1,3) (2,3)."""
        return segment_lengths(self.markers_mm)


def tool_to_dict(tool: ToolDefinition) -> dict[str, Any]:
    """The tool-file JSON object for `tool`."""
    return {
        "format": FORMAT,
        "version": VERSION,
        "name": tool.name,
        "markers_mm": tool.markers_mm.tolist(),
        "marker_radius_mm": tool.marker_radius_mm,
        "tip_mm": tool.tip_mm.tolist(),
        "axis": tool.axis.tolist(),
        "needle_length_mm": tool.needle_length_mm,
        "pivot_mm": tool.pivot_mm.tolist(),
        "match_tolerance_mm": tool.match_tolerance_mm,
        "max_fre_mm": tool.max_fre_mm,
        "min_segment_gap_mm": tool.min_segment_gap_mm,
    }


def tool_from_dict(data: Any, *, source: str = "tool") -> ToolDefinition:
    """Build a validated ToolDefinition from a tool-file object; errors are prefixed with `source`."""
    if not isinstance(data, dict):
        raise ValueError(f"{source}: expected a JSON object, got {type(data).__name__}")
    if data.get("format", FORMAT) != FORMAT:
        raise ValueError(f"{source}: format: expected {FORMAT!r}, got {data.get('format')!r}")
    if data.get("version", VERSION) != VERSION:
        raise ValueError(f"{source}: version: expected {VERSION}, got {data.get('version')!r}")
    unknown = sorted(set(data) - set(_FIELDS) - {"format", "version"})
    if unknown:
        raise ValueError(f"{source}: unknown field(s) {unknown}; expected some of {list(_FIELDS)}")
    missing = [k for k in ("name", "markers_mm", "tip_mm", "axis", "needle_length_mm") if k not in data]
    if missing:
        raise ValueError(f"{source}: missing field(s) {missing}")
    kwargs = {k: data[k] for k in _FIELDS if k in data}
    try:
        return ToolDefinition(**kwargs)
    except ValueError as exc:
        raise ValueError(f"{source}: {exc}") from None


def load_tool(path: str | Path = DEFAULT_TOOL_PATH) -> ToolDefinition:
    """Read and validate a tool file (JSON). Errors name the file and the field."""
    path = Path(path)
    try:
        data = json.loads(path.read_text())
    except json.JSONDecodeError as exc:
        raise ValueError(f"{path}: not valid JSON ({exc.msg} at line {exc.lineno})") from None
    return tool_from_dict(data, source=str(path))


def save_tool(tool: ToolDefinition, path: str | Path) -> None:
    """Write `tool` as a tool file (JSON)."""
    path = Path(path)
    tmp = path.with_name(path.name + ".tmp")
    tmp.write_text(json.dumps(tool_to_dict(tool), indent=2) + "\n")
    tmp.replace(path)


def T_tool_needle0(tool: ToolDefinition) -> np.ndarray:  # noqa: N802 - frame naming convention
    """The needle frame at the gear centre in the tool frame (the device base frame when az = el = 0).

    Origin at `tool.pivot_mm`, z = `tool.axis`, x = the tool's x axis orthogonalised against z (the tool's y
    axis if x is parallel to the needle), y = z cross x.

    Returns:
        (4, 4) T_tool_needle0.
    """
    z = tool.axis / np.linalg.norm(tool.axis)
    ref = np.array([1.0, 0.0, 0.0])
    if abs(z @ ref) > 0.99:
        ref = np.array([0.0, 1.0, 0.0])
    x = ref - (ref @ z) * z
    x /= np.linalg.norm(x)
    y = np.cross(z, x)
    T = np.eye(4)
    T[:3, 0], T[:3, 1], T[:3, 2], T[:3, 3] = x, y, z, tool.pivot_mm
    return T
