"""Skin-surface geometry for the needle guide: outward vertex normals and the needle tip's depth below the skin.

Pure: functions and one frozen dataclass on numpy arrays, no state, no I/O. Units mm.

`tip_depth_mm` is the reference (brute force: every call looks at the whole mesh). `SkinIndex` is built once per
mesh topology (the faces: the warped skin keeps them frame after frame, only the vertices move) and holds what
the brute-force version recomputes on every call: the faces around each vertex (a CSR adjacency) and the
winding's outward sign. `tip_depth_indexed` then touches only the nearest vertex's few faces and returns the
same number as `tip_depth_mm` (tests/tracking/test_skin.py checks it bit for bit against the brute force).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
from scipy.spatial import cKDTree
from scipy.spatial.distance import cdist

_ORIENTATION_FACES = (
    4000  # faces sampled to decide the orientation (an average: a subsample decides it as well)
)


def _face_normals(v: np.ndarray, f: np.ndarray) -> np.ndarray:
    """(F, 3) face normals with length = 2 x face area (right-hand winding)."""
    a = v[f[:, 1]] - v[f[:, 0]]
    b = v[f[:, 2]] - v[f[:, 0]]
    # explicit components: several times faster than np.cross on (F, 3)
    return np.column_stack(
        [
            a[:, 1] * b[:, 2] - a[:, 2] * b[:, 1],
            a[:, 2] * b[:, 0] - a[:, 0] * b[:, 2],
            a[:, 0] * b[:, 1] - a[:, 1] * b[:, 0],
        ]
    )


def _outward_sign(v: np.ndarray, f: np.ndarray, fn: np.ndarray, viewpoint_mm: np.ndarray) -> float:
    """+1 if the winding's normals point outwards, else -1 (see `vertex_normals`)."""
    centres = (v[f[:, 0]] + v[f[:, 1]] + v[f[:, 2]]) / 3.0
    area = np.linalg.norm(fn, axis=1)
    total = float(area.sum())
    if total == 0.0:
        return 1.0

    def mean_cos(towards: np.ndarray) -> float:
        d = np.linalg.norm(towards, axis=1)
        ok = d > 0
        return float(np.sum(np.einsum("ij,ij->i", fn[ok], towards[ok]) / d[ok]) / total)

    score = mean_cos(centres - v.mean(axis=0))
    if abs(score) < 0.2:  # nearly flat patch: away from the centroid is undecided
        score = mean_cos(np.asarray(viewpoint_mm, dtype=float) - centres)
    return -1.0 if score < 0 else 1.0


def _sampled_outward_sign(v: np.ndarray, f: np.ndarray, viewpoint_mm: np.ndarray | tuple) -> float:
    """`_outward_sign` decided on every k-th face, k = len(f) // _ORIENTATION_FACES (at least 1)."""
    sample = f[:: max(1, len(f) // _ORIENTATION_FACES)]
    return _outward_sign(v, sample, _face_normals(v, sample), np.asarray(viewpoint_mm, dtype=float))


def vertex_normals(
    vertices_mm: np.ndarray, faces: np.ndarray, *, viewpoint_mm: np.ndarray | tuple = (0.0, 0.0, 0.0)
) -> np.ndarray:
    """(V, 3) unit area-weighted vertex normals, oriented outwards whatever the face winding.

    Outwards = pointing away from the vertex centroid on average (closed meshes, the dome of a breast); for a
    nearly flat patch, where that is undecided, towards `viewpoint_mm` (the camera, which is outside the body:
    the camera-frame origin by default).
    """
    v = np.asarray(vertices_mm, dtype=float)
    f = np.asarray(faces, dtype=np.int64)
    fn = _face_normals(v, f)
    n = np.empty_like(v)
    for c in range(3):
        n[:, c] = sum(np.bincount(f[:, k], weights=fn[:, c], minlength=len(v)) for k in range(3))
    length = np.linalg.norm(n, axis=1, keepdims=True)
    n = np.divide(n, length, out=np.zeros_like(n), where=length > 0)
    return n * _outward_sign(v, f, fn, np.asarray(viewpoint_mm, dtype=float))


def _nearest_vertex(v: np.ndarray, tip: np.ndarray) -> int:
    """Index of the vertex (V, 3) nearest `tip` (3,), brute force (squared distances by scipy's cdist: one pass,
    ~6x faster than numpy's difference and einsum on 10k vertices)."""
    return int(np.argmin(cdist(tip.reshape(1, 3), v, "sqeuclidean")[0]))


def tip_depth_mm(
    tip_mm: np.ndarray,
    vertices_mm: np.ndarray,
    faces_or_normals: np.ndarray,
    *,
    tree: cKDTree | None = None,
    viewpoint_mm: np.ndarray | tuple = (0.0, 0.0, 0.0),
) -> float:
    """Signed depth of the needle tip below the skin: > 0 inside the body, < 0 outside, mm.

    Nearest surface vertex and its outward normal: depth = (vertex - tip) . normal. Good to about the mesh
    spacing times the local curvature; exact on a plane. The nearest vertex comes from `tree` (a cKDTree of the
    vertices) when given; without one a brute-force search is used, because the warped mesh changes every frame
    and one query does not pay for building a tree (10k vertices: ~0.1 ms against ~3 ms). With faces, only the
    faces around that vertex are used for its normal; the orientation comes from the whole mesh.

    Args:
        tip_mm: (3,) tip, same frame as the vertices.
        vertices_mm: (V, 3) skin surface (the warped mesh, camera frame).
        faces_or_normals: (F, 3) int faces (normal oriented outwards, see `vertex_normals`) or (V, 3) float
            outward unit normals.
        tree: optional prebuilt cKDTree of `vertices_mm`.
        viewpoint_mm: a point outside the body (the camera), used to orient a nearly flat mesh.
    Raises:
        ValueError: on wrong shapes.
    """
    v = np.asarray(vertices_mm, dtype=float)
    if v.ndim != 2 or v.shape[1] != 3 or len(v) == 0:
        raise ValueError(f"vertices_mm: expected (V, 3) with V >= 1, got {v.shape}")
    fon = np.asarray(faces_or_normals)
    if fon.ndim != 2 or fon.shape[1] != 3:
        raise ValueError(f"faces_or_normals: expected (F, 3) int faces or (V, 3) normals, got {fon.shape}")
    is_faces = np.issubdtype(fon.dtype, np.integer)
    if not is_faces and fon.shape != v.shape:
        raise ValueError(f"faces_or_normals: float normals must be {v.shape}, got {fon.shape}")
    tip = np.asarray(tip_mm, dtype=float).reshape(3)
    if tree is not None:
        _, i = tree.query(tip)
    else:
        i = _nearest_vertex(v, tip)
    if is_faces:
        f = fon.astype(np.int64, copy=False)
        if f.size and (f.min() < 0 or f.max() >= len(v)):
            raise ValueError(
                f"faces_or_normals: face indices must be in [0, {len(v)}), got {f.min()}..{f.max()}"
            )
        n = _face_normals(v, f[(f[:, 0] == i) | (f[:, 1] == i) | (f[:, 2] == i)]).sum(axis=0)
        norm = float(np.linalg.norm(n))
        if norm == 0.0:
            return math.nan
        n = n / norm * _sampled_outward_sign(v, f, viewpoint_mm)
    else:
        n = fon[i].astype(float)
    return float((v[i] - tip) @ n)


@dataclass(frozen=True)
class SkinIndex:
    """What `tip_depth_indexed` needs of one mesh, built once by `build_skin_index`.

    Attributes:
        faces: (F, 3) int64 faces the index was built for.
        n_vertices: V.
        indptr: (V + 1,) int64: the faces around vertex i are face_ids[indptr[i]:indptr[i + 1]].
        face_ids: (3F,) int64 face indices, ascending within each vertex (the brute-force order).
        sign: +1 if the winding's normals point outwards, else -1 (decided on the vertices given at build time;
            a smooth warp of the same mesh never flips it).
    """

    faces: np.ndarray
    n_vertices: int
    indptr: np.ndarray
    face_ids: np.ndarray
    sign: float

    def matches(self, vertices_mm: np.ndarray, faces: np.ndarray) -> bool:
        """The index belongs to this mesh (same faces array, or equal faces, and the same vertex count)."""
        if len(vertices_mm) != self.n_vertices:
            return False
        return faces is self.faces or (
            faces.shape == self.faces.shape and bool(np.array_equal(faces, self.faces))
        )


def _check_mesh(vertices_mm: np.ndarray, faces: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    v = np.asarray(vertices_mm, dtype=float)
    if v.ndim != 2 or v.shape[1] != 3 or len(v) == 0:
        raise ValueError(f"vertices_mm: expected (V, 3) with V >= 1, got {v.shape}")
    f = np.asarray(faces)
    if f.ndim != 2 or f.shape[1] != 3 or not np.issubdtype(f.dtype, np.integer):
        raise ValueError(f"faces: expected (F, 3) int, got {f.shape} {f.dtype}")
    f = f.astype(np.int64, copy=False)
    if f.size and (f.min() < 0 or f.max() >= len(v)):
        raise ValueError(f"faces: face indices must be in [0, {len(v)}), got {f.min()}..{f.max()}")
    return v, f


def build_skin_index(
    vertices_mm: np.ndarray, faces: np.ndarray, *, viewpoint_mm: np.ndarray | tuple = (0.0, 0.0, 0.0)
) -> SkinIndex:
    """Index of a skin mesh for `tip_depth_indexed` (see `SkinIndex`).

    Args:
        vertices_mm: (V, 3) mesh vertices (any frame; used for the orientation only).
        faces: (F, 3) int faces.
        viewpoint_mm: a point outside the body, to orient a nearly flat mesh (see `vertex_normals`).
    Raises:
        ValueError: on wrong shapes or face indices out of range.
    """
    v, f = _check_mesh(vertices_mm, faces)
    corner_vertex = f.ravel()
    corner_face = np.repeat(np.arange(len(f), dtype=np.int64), 3)
    order = np.lexsort((corner_face, corner_vertex))  # by vertex, then face: the brute-force mask order
    counts = np.bincount(corner_vertex, minlength=len(v))
    indptr = np.zeros(len(v) + 1, dtype=np.int64)
    np.cumsum(counts, out=indptr[1:])
    # a face listing the same vertex twice appears twice around it; the brute-force mask counts it once
    face_ids = corner_face[order]
    keep = np.ones(len(face_ids), dtype=bool)
    same_vertex = corner_vertex[order][1:] == corner_vertex[order][:-1]
    keep[1:] = ~(same_vertex & (face_ids[1:] == face_ids[:-1]))
    if not keep.all():
        counts = np.bincount(corner_vertex[order][keep], minlength=len(v))
        np.cumsum(counts, out=indptr[1:])
        face_ids = face_ids[keep]
    sign = _sampled_outward_sign(v, f, viewpoint_mm)
    return SkinIndex(faces=f, n_vertices=len(v), indptr=indptr, face_ids=face_ids, sign=sign)


def tip_depth_indexed(tip_mm: np.ndarray, vertices_mm: np.ndarray, index: SkinIndex) -> float:
    """`tip_depth_mm` with faces, on a prebuilt `SkinIndex` of the same mesh (vertices may have moved).

    Same definition and the same float result; cost: one nearest-vertex search plus the faces around it.
    Raises:
        ValueError: `vertices_mm` does not have the index's vertex count.
    """
    v = np.asarray(vertices_mm, dtype=float)
    if v.ndim != 2 or v.shape != (index.n_vertices, 3):
        raise ValueError(f"vertices_mm: expected ({index.n_vertices}, 3) for this index, got {v.shape}")
    tip = np.asarray(tip_mm, dtype=float).reshape(3)
    i = _nearest_vertex(v, tip)
    around = index.faces[index.face_ids[index.indptr[i] : index.indptr[i + 1]]]
    n = _face_normals(v, around).sum(axis=0)
    norm = float(np.linalg.norm(n))
    if norm == 0.0:
        return math.nan
    return float((v[i] - tip) @ (n / norm * index.sign))
