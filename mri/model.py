"""The patient model (MODEL.json + its surface mesh): what segmentation produces and tracking consumes.

MODEL.json layout (all coordinates scanner RAS mm):
```
{
  "format": "breastnav-model", "version": 1,
  "markers_mm": [[x, y, z], ...],                       # N x 3 skin-marker centroids
  "marker_radii_mm": [r, ...],                          # optional, N equivalent-sphere radii
  "lesions": [{"name": "L1", "centroid_mm": [x, y, z], "volume_mm3": v}, ...],
  "surface": "MODEL.surface.ply",                       # mesh file path, relative to MODEL.json
  "tetmesh": "MODEL.tetmesh.npz",                       # optional: tetrahedral mesh of the breast volume (FE)
  "provenance": {...}                                   # where it came from: scan, parameters, versions, time
}
```
Pairwise marker distances (the model's distance matrix) are derived, never stored: `tracking.geometry.pairwise_distances(markers)`.
"""

from __future__ import annotations

import json
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from mri.tetmesh import TetMesh, load_tetmesh, save_tetmesh

FORMAT = "breastnav-model"
VERSION = 1


@dataclass(frozen=True)
class Mesh:
    """A triangle mesh. vertices_mm: (V, 3) float64 mm; faces: (F, 3) int64 vertex indices, counter-clockwise
    seen from outside (normals point out of the body)."""

    vertices_mm: np.ndarray
    faces: np.ndarray

    def __post_init__(self) -> None:
        v = np.asarray(self.vertices_mm, dtype=np.float64)
        f = np.asarray(self.faces, dtype=np.int64)
        if v.ndim != 2 or v.shape[1] != 3:
            raise ValueError(f"mesh vertices must be (V, 3), got {v.shape}")
        if f.ndim != 2 or f.shape[1] != 3:
            raise ValueError(f"mesh faces must be (F, 3), got {f.shape}")
        if f.size and (f.min() < 0 or f.max() >= len(v)):
            raise ValueError(f"mesh faces index vertices 0..{len(v) - 1}, got range {f.min()}..{f.max()}")
        if not np.all(np.isfinite(v)):
            raise ValueError("mesh vertices contain NaN or inf")
        object.__setattr__(self, "vertices_mm", v)
        object.__setattr__(self, "faces", f)


@dataclass(frozen=True)
class Lesion:
    name: str
    centroid_mm: np.ndarray  # (3,) RAS mm
    volume_mm3: float

    def __post_init__(self) -> None:
        c = np.asarray(self.centroid_mm, dtype=np.float64)
        if c.shape != (3,) or not np.all(np.isfinite(c)):
            raise ValueError(
                f"lesion {self.name!r}: centroid_mm must be 3 finite numbers, got {self.centroid_mm!r}"
            )
        if not np.isfinite(self.volume_mm3) or self.volume_mm3 < 0:
            raise ValueError(f"lesion {self.name!r}: volume_mm3 must be >= 0, got {self.volume_mm3!r}")
        object.__setattr__(self, "centroid_mm", c)
        object.__setattr__(self, "volume_mm3", float(self.volume_mm3))


@dataclass(frozen=True)
class PatientModel:
    """Skin markers, lesions, breast surface and (optionally) the tetrahedral mesh of the breast, RAS mm."""

    markers_mm: np.ndarray  # (N, 3)
    lesions: tuple[Lesion, ...]
    surface: Mesh | None
    marker_radii_mm: np.ndarray | None = None  # (N,)
    provenance: dict[str, Any] = field(default_factory=dict)
    tetmesh: TetMesh | None = None  # the FE registration's mesh (mri.tetmesh); None in models made before it

    def __post_init__(self) -> None:
        m = np.asarray(self.markers_mm, dtype=np.float64)
        if m.ndim != 2 or m.shape[1] != 3:
            raise ValueError(f"markers_mm must be (N, 3), got shape {m.shape}")
        if not np.all(np.isfinite(m)):
            raise ValueError("markers_mm contains NaN or inf")
        object.__setattr__(self, "markers_mm", m)
        object.__setattr__(self, "lesions", tuple(self.lesions))
        names = [les.name for les in self.lesions]
        if len(set(names)) != len(names):
            raise ValueError(f"lesion names must be unique, got {names}")
        if self.marker_radii_mm is not None:
            r = np.asarray(self.marker_radii_mm, dtype=np.float64)
            if r.shape != (len(m),):
                raise ValueError(f"marker_radii_mm must have {len(m)} entries, got shape {r.shape}")
            object.__setattr__(self, "marker_radii_mm", r)

    def lesion(self, name: str) -> Lesion:
        for les in self.lesions:
            if les.name == name:
                return les
        raise ValueError(f"no lesion named {name!r}; the model has {[les.name for les in self.lesions]}")


# ---------------------------------------------------------------------------------------------------- PLY I/O


def write_ply(mesh: Mesh, path: str | Path) -> None:
    """Binary little-endian PLY with float32 vertices (x, y, z) and int32 triangle faces."""
    path = Path(path)
    v = mesh.vertices_mm.astype("<f4")
    f = mesh.faces.astype("<i4")
    header = (
        "ply\nformat binary_little_endian 1.0\ncomment breastnav surface, scanner RAS mm\n"
        f"element vertex {len(v)}\nproperty float x\nproperty float y\nproperty float z\n"
        f"element face {len(f)}\nproperty list uchar int vertex_indices\nend_header\n"
    ).encode("ascii")
    faces = np.empty(len(f), dtype=[("n", "u1"), ("idx", "<i4", (3,))])
    faces["n"] = 3
    faces["idx"] = f
    tmp = path.with_name(path.name + ".tmp")
    with open(tmp, "wb") as fh:
        fh.write(header)
        fh.write(v.tobytes())
        fh.write(faces.tobytes())
    tmp.replace(path)


def read_ply(path: str | Path) -> Mesh:
    """Read a triangle PLY (binary little-endian or ASCII) with x, y, z vertices and triangle faces."""
    path = Path(path)
    data = path.read_bytes()
    end = data.find(b"end_header")
    if not data.startswith(b"ply") or end < 0:
        raise ValueError(f"{path}: not a PLY file")
    header_end = data.index(b"\n", end) + 1
    lines = data[:header_end].decode("ascii", errors="replace").splitlines()
    fmt = next((ln.split()[1] for ln in lines if ln.startswith("format")), "")
    elements: list[tuple[str, int, list[list[str]]]] = []
    for ln in lines:
        parts = ln.split()
        if parts and parts[0] == "element":
            elements.append((parts[1], int(parts[2]), []))
        elif parts and parts[0] == "property" and elements:
            elements[-1][2].append(parts[1:])
    counts = {name: n for name, n, _ in elements}
    if "vertex" not in counts or "face" not in counts:
        raise ValueError(f"{path}: PLY needs vertex and face elements, has {list(counts)}")
    body = data[header_end:]
    if fmt == "ascii":
        rows = body.decode("ascii").split("\n")
        nv, nf = counts["vertex"], counts["face"]
        verts = np.array([[float(x) for x in r.split()[:3]] for r in rows[:nv]])
        faces = []
        for r in rows[nv : nv + nf]:
            vals = [int(x) for x in r.split()]
            if vals[0] != 3:
                raise ValueError(f"{path}: only triangle faces are supported, got a {vals[0]}-gon")
            faces.append(vals[1:4])
        return Mesh(verts, np.array(faces, dtype=np.int64).reshape(-1, 3))
    if fmt != "binary_little_endian":
        raise ValueError(f"{path}: unsupported PLY format {fmt!r}")
    type_map = {
        "float": "<f4",
        "float32": "<f4",
        "double": "<f8",
        "float64": "<f8",
        "uchar": "u1",
        "uint8": "u1",
        "int": "<i4",
        "int32": "<i4",
        "uint": "<u4",
        "uint32": "<u4",
        "short": "<i2",
        "ushort": "<u2",
        "char": "i1",
        "int8": "i1",
        "int16": "<i2",
        "uint16": "<u2",
    }
    offset = 0
    verts = faces_arr = None
    for name, n, props in elements:
        if name == "vertex":
            dtype = np.dtype([(p[1], type_map[p[0]]) for p in props])
            arr = np.frombuffer(body, dtype=dtype, count=n, offset=offset)
            offset += n * dtype.itemsize
            verts = np.stack([arr["x"], arr["y"], arr["z"]], axis=1).astype(np.float64)
        elif name == "face":
            p = props[0]
            if p[0] != "list":
                raise ValueError(f"{path}: face property must be a list, got {p}")
            dtype = np.dtype([("n", type_map[p[1]]), ("idx", type_map[p[2]], (3,))])
            arr = np.frombuffer(body, dtype=dtype, count=n, offset=offset)
            if n and np.any(arr["n"] != 3):
                raise ValueError(f"{path}: only triangle faces are supported")
            offset += n * dtype.itemsize
            faces_arr = arr["idx"].astype(np.int64)
        else:
            raise ValueError(f"{path}: unsupported PLY element {name!r}")
    return Mesh(verts, faces_arr)


# ---------------------------------------------------------------------------------------------- MODEL.json I/O


def model_to_dict(
    model: PatientModel, *, surface: str | None = "inline", decimals: int | None = None
) -> dict[str, Any]:
    """The patient model as one JSON object: MODEL.json's fields.

    Args:
        model: the model.
        surface: "inline" puts the mesh in the object ({"vertices_mm", "faces"}: a recording's self-contained
            copy); any other string is stored as the mesh file's path (MODEL.json); None leaves it out.
        decimals: round coordinates to this many decimals (None: full precision).
    """

    def num(a: Any) -> Any:
        a = np.asarray(a, dtype=np.float64)
        return (a if decimals is None else np.round(a, decimals)).tolist()

    doc: dict[str, Any] = {
        "format": FORMAT,
        "version": VERSION,
        "markers_mm": num(model.markers_mm),
        "marker_radii_mm": None if model.marker_radii_mm is None else num(model.marker_radii_mm),
        "lesions": [
            {"name": les.name, "centroid_mm": num(les.centroid_mm), "volume_mm3": float(num(les.volume_mm3))}
            for les in model.lesions
        ],
        "surface": None,
        "provenance": dict(model.provenance),
    }
    if surface == "inline" and model.surface is not None:
        doc["surface"] = {
            "vertices_mm": np.round(model.surface.vertices_mm, 3).tolist(),
            "faces": np.asarray(model.surface.faces, np.int64).tolist(),
        }
    elif surface is not None and surface != "inline":
        doc["surface"] = surface
    return doc


def model_from_dict(
    doc: Any, *, source: str = "model", surface: Mesh | None = None, tetmesh: TetMesh | None = None
) -> PatientModel:
    """Inverse of `model_to_dict`. An inline surface is read from the object; `surface` (a mesh loaded from the
    file MODEL.json names) is used otherwise; `tetmesh` is the FE mesh loaded from beside MODEL.json (recordings
    do not carry it). Errors name `source` and the bad field."""
    if not isinstance(doc, dict):
        raise ValueError(f"{source}: expected a JSON object, got {type(doc).__name__}")
    if doc.get("format", FORMAT) != FORMAT:
        raise ValueError(f"{source}: format must be {FORMAT!r}, got {doc.get('format')!r}")
    if "markers_mm" not in doc:
        raise ValueError(f"{source}: missing field 'markers_mm'")
    try:
        markers = np.asarray(doc["markers_mm"], dtype=np.float64)
    except (TypeError, ValueError):
        raise ValueError(f"{source}: markers_mm must be a list of [x, y, z] numbers") from None
    if markers.ndim != 2 or markers.shape[1] != 3 or len(markers) < 1:
        raise ValueError(f"{source}: markers_mm must be N x 3 with N >= 1, got shape {markers.shape}")
    lesions = []
    for i, les in enumerate(doc.get("lesions") or []):
        try:
            lesions.append(
                Lesion(str(les["name"]), np.asarray(les["centroid_mm"], float), float(les["volume_mm3"]))
            )
        except (KeyError, TypeError, ValueError) as exc:
            raise ValueError(f"{source}: lesions[{i}] is invalid ({exc})") from None
    inline = doc.get("surface")
    if isinstance(inline, dict):
        try:
            surface = Mesh(np.asarray(inline["vertices_mm"], float), np.asarray(inline["faces"], np.int64))
        except (KeyError, TypeError, ValueError) as exc:
            raise ValueError(f"{source}: surface is invalid ({exc})") from None
    radii = doc.get("marker_radii_mm")
    try:
        return PatientModel(
            markers_mm=markers,
            lesions=tuple(lesions),
            surface=surface,
            marker_radii_mm=None if radii is None else np.asarray(radii, dtype=np.float64),
            provenance=dict(doc.get("provenance") or {}),
            tetmesh=tetmesh,
        )
    except (TypeError, ValueError) as exc:
        raise ValueError(f"{source}: {exc}") from None


def save_model(model: PatientModel, path: str | Path) -> Path:
    """Write MODEL.json and its meshes (`<stem>.surface.ply`, `<stem>.tetmesh.npz`) beside it. Returns the JSON
    path."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    mesh_name = None
    if model.surface is not None:
        mesh_path = path.with_name(path.stem + ".surface.ply")
        write_ply(model.surface, mesh_path)
        mesh_name = mesh_path.name
    doc = model_to_dict(model, surface=mesh_name, decimals=4)
    if doc["marker_radii_mm"] is None:
        del doc["marker_radii_mm"]
    if model.tetmesh is not None:
        tet_path = path.with_name(path.stem + ".tetmesh.npz")
        save_tetmesh(model.tetmesh, tet_path)
        doc["tetmesh"] = tet_path.name
    tmp = path.with_name(path.name + ".tmp")
    tmp.write_text(json.dumps(doc, indent=2) + "\n")
    tmp.replace(path)
    return path


def load_model(path: str | Path, *, load_surface: bool = True) -> PatientModel:
    """Read MODEL.json (and its meshes; a model written before the tetrahedral mesh existed has none). Errors
    name the file and the bad field."""
    path = Path(path)
    try:
        doc = json.loads(path.read_text())
    except json.JSONDecodeError as exc:
        raise ValueError(f"{path}: not valid JSON ({exc.msg} at line {exc.lineno})") from None
    surface = None
    if load_surface and isinstance(doc, dict) and isinstance(doc.get("surface"), str) and doc["surface"]:
        mesh_path = path.parent / doc["surface"]
        if not mesh_path.is_file():
            raise ValueError(f"{path}: surface mesh {doc['surface']!r} not found beside it")
        surface = read_ply(mesh_path)
    tetmesh = None
    if load_surface and isinstance(doc, dict) and doc.get("tetmesh"):
        tet_path = path.parent / str(doc["tetmesh"])
        if not tet_path.is_file():
            raise ValueError(f"{path}: tetmesh {doc['tetmesh']!r} not found beside it")
        tetmesh = load_tetmesh(tet_path)
    if not load_surface and isinstance(doc, dict):
        doc = {**doc, "surface": None}
    return model_from_dict(doc, source=str(path), surface=surface, tetmesh=tetmesh)
