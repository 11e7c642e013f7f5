"""A tetrahedral mesh of the breast volume (skin down to the chest wall), built from the segmentation's body mask.

Method: the chest wall is taken as a plane normal to the anterior axis, at the most anterior level where the body
still fills most of the field of view (the thorax; `chest_wall_plane`), or given. A regular grid of `cell_mm`
cubes is laid in a frame aligned with that plane; the cubes whose centres lie inside the body mask and anterior of
the chest wall are kept and each is split into six tetrahedra along its main diagonal (Kuhn's split, conforming
across neighbours). The skin nodes are then moved onto the 0.5 level set of the smoothed mask (a few Newton
steps along its gradient), so the skin is smooth, not a staircase; a node whose move would flatten or invert a
tetrahedron is moved back. Nodes on the chest-wall plane are the fixed boundary.

`TetMesh.locate` gives, for any point, a tetrahedron and its barycentric coordinates (extrapolated for points
just outside, e.g. surface vertices that lie a fraction of a millimetre off the mesh's skin);
`TetMesh.skin_attachment` projects points outside the body (the skin markers) onto the mesh's skin.
The mesh is saved as an `.npz` beside MODEL.json (`save_tetmesh` / `load_tetmesh`).
"""

from __future__ import annotations

import functools
import itertools
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
from scipy import ndimage
from scipy.spatial import cKDTree

FORMAT = "breastnav-tetmesh"
VERSION = 1
# a tetrahedron's four faces as node positions 0..3 (outward-facing for positively oriented tetrahedra)
_TET_FACES = np.array([[1, 2, 3], [0, 3, 2], [0, 1, 3], [0, 2, 1]])


def _unit(v: np.ndarray) -> np.ndarray:
    v = np.asarray(v, dtype=np.float64)
    n = float(np.linalg.norm(v))
    if not n > 0:
        raise ValueError(f"expected a non-zero vector, got {v.tolist()}")
    return v / n


@dataclass(frozen=True)
class PointLocation:
    """Where points sit in a TetMesh: tet (K,) int64 tetrahedron index, bary (K, 4) barycentric coordinates
    (sum 1; negative entries = outside that tetrahedron, i.e. linear extrapolation), distance_mm (K,) how far
    outside the mesh the point is (0 inside)."""

    tet: np.ndarray
    bary: np.ndarray
    distance_mm: np.ndarray


@dataclass(frozen=True)
class TetMesh:
    """Linear tetrahedra of the breast volume, scanner RAS mm.

    Attributes:
        nodes_mm: (N, 3) float64 node positions.
        tets: (T, 4) int64 node indices, positively oriented (det[p1-p0, p2-p0, p3-p0] > 0).
        fixed: (N,) bool, nodes on the chest wall (the fixed boundary).
        cell_mm: the grid size it was built with (information).
        chest_point_mm, anterior: (3,) a point on the chest-wall plane and its unit normal (towards the nipple).
    """

    nodes_mm: np.ndarray
    tets: np.ndarray
    fixed: np.ndarray
    cell_mm: float = 0.0
    chest_point_mm: np.ndarray = field(default_factory=lambda: np.zeros(3))
    anterior: np.ndarray = field(default_factory=lambda: np.array([0.0, 1.0, 0.0]))
    _inv: np.ndarray = field(init=False, repr=False, compare=False)
    _tree: cKDTree = field(init=False, repr=False, compare=False)

    def __post_init__(self) -> None:
        v = np.asarray(self.nodes_mm, dtype=np.float64)
        t = np.asarray(self.tets, dtype=np.int64)
        f = np.asarray(self.fixed, dtype=bool)
        if v.ndim != 2 or v.shape[1] != 3 or not np.all(np.isfinite(v)):
            raise ValueError(f"tetmesh nodes must be a finite (N, 3) array, got shape {v.shape}")
        if t.ndim != 2 or t.shape[1] != 4 or len(t) == 0:
            raise ValueError(f"tetmesh tets must be (T, 4) with T >= 1, got shape {t.shape}")
        if t.min() < 0 or t.max() >= len(v):
            raise ValueError(f"tetmesh tets index nodes 0..{len(v) - 1}, got range {t.min()}..{t.max()}")
        if f.shape != (len(v),):
            raise ValueError(f"tetmesh fixed must have {len(v)} entries, got shape {f.shape}")
        e = v[t[:, 1:]] - v[t[:, :1]]  # (T, 3, 3) edge vectors as rows
        det = np.linalg.det(e)
        if np.any(det <= 0):
            raise ValueError(f"tetmesh has {int(np.sum(det <= 0))} inverted or flat tetrahedra")
        object.__setattr__(self, "nodes_mm", v)
        object.__setattr__(self, "tets", t)
        object.__setattr__(self, "fixed", f)
        object.__setattr__(self, "chest_point_mm", np.asarray(self.chest_point_mm, dtype=np.float64))
        object.__setattr__(self, "anterior", _unit(self.anterior))
        # bary(x)[1:] = inv(E^T) (x - p0): precomputed per tetrahedron
        object.__setattr__(self, "_inv", np.linalg.inv(np.transpose(e, (0, 2, 1))))
        object.__setattr__(self, "_tree", cKDTree(v[t].mean(axis=1)))

    def shape_gradients(self, tet: np.ndarray | None = None) -> tuple[np.ndarray, np.ndarray]:
        """(K, 4, 3) gradients of the four linear shape functions of the tetrahedra `tet` (all when None), and
        their (K,) volumes, mm^3."""
        t = self.tets if tet is None else self.tets[tet]
        x = self.nodes_mm[t]  # (K, 4, 3)
        e = x[:, 1:] - x[:, :1]
        g123 = np.transpose(np.linalg.inv(e), (0, 2, 1))  # rows: the gradients of bary 1..3
        return np.concatenate([-g123.sum(axis=1, keepdims=True), g123], axis=1), np.linalg.det(e) / 6.0

    @property
    def volumes_mm3(self) -> np.ndarray:
        e = self.nodes_mm[self.tets[:, 1:]] - self.nodes_mm[self.tets[:, :1]]
        return np.linalg.det(e) / 6.0

    def skin_faces(self) -> tuple[np.ndarray, np.ndarray]:
        """Boundary triangles not on the chest wall: (faces (F, 3) node indices, owner (F,) tetrahedron)."""
        faces = self.tets[:, _TET_FACES].reshape(-1, 3)
        owner = np.repeat(np.arange(len(self.tets)), 4)
        key = np.sort(faces, axis=1)
        _, inv, counts = np.unique(key, axis=0, return_inverse=True, return_counts=True)
        boundary = counts[inv.ravel()] == 1
        on_wall = np.all(self.fixed[faces], axis=1)
        keep = boundary & ~on_wall
        return faces[keep], owner[keep]

    def locate(self, points_mm: np.ndarray, *, candidates: int = 12) -> PointLocation:
        """Tetrahedron and barycentric coordinates of each point (the most-inside of the nearest candidates).

        Args:
            points_mm: (K, 3) mm.
            candidates: tetrahedra (by centroid distance) tried per point.
        Returns:
            PointLocation; points outside the mesh get the least-outside nearby tetrahedron (extrapolation).
        """
        p = np.asarray(points_mm, dtype=np.float64).reshape(-1, 3)
        k = int(min(candidates, len(self.tets)))
        _, idx = self._tree.query(p, k=k)
        idx = np.asarray(idx).reshape(len(p), k)
        p0 = self.nodes_mm[self.tets[idx, 0]]  # (K, k, 3)
        b123 = np.einsum("kcij,kcj->kci", self._inv[idx], p[:, None, :] - p0)
        bary = np.concatenate([1.0 - b123.sum(axis=2, keepdims=True), b123], axis=2)  # (K, k, 4)
        score = bary.min(axis=2)
        best = np.argmax(score, axis=1)
        rows = np.arange(len(p))
        tet = idx[rows, best]
        b = bary[rows, best]
        mapped = np.einsum("kj,kjd->kd", b, self.nodes_mm[self.tets[tet]])
        inside = score[rows, best] >= -1e-9
        clipped = np.clip(b, 0.0, None)
        clipped /= clipped.sum(axis=1, keepdims=True)
        nearest = np.einsum("kj,kjd->kd", clipped, self.nodes_mm[self.tets[tet]])
        dist = np.where(inside, 0.0, np.linalg.norm(mapped - nearest, axis=1))
        return PointLocation(tet=tet.astype(np.int64), bary=b, distance_mm=dist)

    @functools.cached_property
    def _skin_index(self) -> tuple[np.ndarray, np.ndarray, cKDTree]:
        """The skin faces, their owner tetrahedra and a tree of their centroids (built once per mesh)."""
        faces, owner = self.skin_faces()
        return faces, owner, cKDTree(self.nodes_mm[faces].mean(axis=1))

    def nearest_skin(
        self, points_mm: np.ndarray, *, candidates: int = 16
    ) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        """Nearest point on the mesh's skin for each point (the closest of the `candidates` skin triangles nearest
        by centroid).

        Returns:
            (face (K, 3) node indices of its triangle, owner (K,) that triangle's tetrahedron, skin points (K, 3),
            weights (K, 3) of the skin points on the triangle's nodes, distance_mm (K,)).
        """
        p = np.asarray(points_mm, dtype=np.float64).reshape(-1, 3)
        faces, owner, tree = self._skin_index
        k = int(min(candidates, len(faces)))
        _, idx = tree.query(p, k=k)
        idx = np.asarray(idx).reshape(len(p), k)
        q, w = _closest_on_triangles(p[:, None, :], self.nodes_mm[faces[idx]])  # (K, k, 3)
        d = np.linalg.norm(q - p[:, None, :], axis=2)
        best = np.argmin(d, axis=1)
        rows = np.arange(len(p))
        face = idx[rows, best]
        return faces[face], owner[face], q[rows, best], w[rows, best], d[rows, best]

    def skin_crossing(
        self, point_mm: np.ndarray, direction: np.ndarray, *, max_back_mm: float = 250.0
    ) -> tuple[np.ndarray, float] | None:
        """Where the line through `point_mm` along unit `direction` last crosses the skin behind the point: the
        crossing farthest back (up to `max_back_mm`), i.e. where a needle coming from outside along `direction`
        enters the body.

        Returns:
            (crossing (3,), s) with crossing = point - s * direction (s > 0: the point is past the skin), or None
            when the line misses the skin.
        """
        o = np.asarray(point_mm, dtype=np.float64).reshape(3)
        d = np.asarray(direction, dtype=np.float64).reshape(3)
        faces, _owner, _tree = self._skin_index
        cen, reach = self._skin_reach
        rel = cen - o
        off = rel - np.outer(rel @ d, d)  # the face centroids' offsets from the line
        cand = np.nonzero(np.einsum("ij,ij->i", off, off) <= reach**2)[0]
        if not len(cand):
            return None
        tri = self.nodes_mm[faces[cand]]
        a, e1, e2 = tri[:, 0], tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0]
        back = -d  # Moller-Trumbore along the ray o - s d
        pv = np.cross(back, e2)
        det = np.einsum("ij,ij->i", e1, pv)
        ok = np.abs(det) > 1e-12
        inv = np.where(ok, 1.0 / np.where(ok, det, 1.0), 0.0)
        tv = o - a
        u = np.einsum("ij,ij->i", tv, pv) * inv
        qv = np.cross(tv, e1)
        v = (qv @ back) * inv
        t = np.einsum("ij,ij->i", e2, qv) * inv
        hit = ok & (u >= -1e-9) & (v >= -1e-9) & (u + v <= 1 + 1e-9) & (t <= max_back_mm)
        if not hit.any():
            return None
        s = float(t[hit].max())
        return o - s * d, s

    @functools.cached_property
    def _skin_reach(self) -> tuple[np.ndarray, float]:
        """The skin faces' centroids and the largest centroid-to-vertex distance (a line within it of a centroid
        may cross that face)."""
        faces = self._skin_index[0]
        tri = self.nodes_mm[faces]
        cen = tri.mean(axis=1)
        return cen, float(np.max(np.linalg.norm(tri - cen[:, None, :], axis=2))) + 1e-6

    def skin_attachment(
        self, points_mm: np.ndarray, *, candidates: int = 16, extrapolate: bool = False
    ) -> tuple[PointLocation, np.ndarray]:
        """Nearest point on the mesh's skin for each point (e.g. a skin marker sitting outside the body).

        Args:
            points_mm: (K, 3) mm.
            candidates: skin triangles (by centroid distance) tried per point.
            extrapolate: give the barycentric coordinates of the point itself in the tetrahedron under its skin
                point (a linear field extrapolated out to it: exact for affine motions), not of the skin point.
        Returns:
            (PointLocation in the boundary tetrahedra (bary in [0, 1] unless extrapolated; distance_mm to the
            skin), skin points (K, 3)).
        """
        p = np.asarray(points_mm, dtype=np.float64).reshape(-1, 3)
        _face, tet, skin, _w, dist = self.nearest_skin(p, candidates=candidates)
        p0 = self.nodes_mm[self.tets[tet, 0]]
        target = p if extrapolate else skin
        b123 = np.einsum("kij,kj->ki", self._inv[tet], target - p0)
        bary = np.concatenate([1.0 - b123.sum(axis=1, keepdims=True), b123], axis=1)
        if not extrapolate:
            bary = np.clip(bary, 0.0, None)
            bary /= bary.sum(axis=1, keepdims=True)
        return PointLocation(tet=tet, bary=bary, distance_mm=dist), skin


def _closest_on_triangles(p: np.ndarray, tri: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Closest points on triangles tri (..., 3, 3) to points p (..., 3) (projection, then clamped to the
    triangle by checking the edges). Returns (points (..., 3), barycentric weights (..., 3))."""
    a, b, c = tri[..., 0, :], tri[..., 1, :], tri[..., 2, :]
    ab, ac = b - a, c - a
    n = np.cross(ab, ac)
    n2 = np.maximum(np.sum(n * n, axis=-1), 1e-30)
    ap = p - a
    # barycentric of the plane projection
    v = np.sum(np.cross(ap, ac) * n, axis=-1) / n2
    w = np.sum(np.cross(ab, ap) * n, axis=-1) / n2
    u = 1.0 - v - w
    wts = np.stack([u, v, w], axis=-1)
    inside = np.all(wts >= 0, axis=-1)
    best = np.einsum("...j,...jd->...d", wts, tri)
    best_d = np.where(inside, np.linalg.norm(best - p, axis=-1), np.inf)
    best_w = wts.copy()
    for i, j in ((0, 1), (1, 2), (2, 0)):
        e0, e1 = tri[..., i, :], tri[..., j, :]
        ed = e1 - e0
        t = np.clip(np.sum((p - e0) * ed, axis=-1) / np.maximum(np.sum(ed * ed, axis=-1), 1e-30), 0.0, 1.0)
        q = e0 + t[..., None] * ed
        d = np.linalg.norm(q - p, axis=-1)
        better = d < best_d
        best = np.where(better[..., None], q, best)
        best_d = np.where(better, d, best_d)
        ew = np.zeros_like(wts)
        ew[..., i] = 1.0 - t
        ew[..., j] = t
        best_w = np.where(better[..., None], ew, best_w)
    return best, best_w


# ----------------------------------------------------------------------------------------------- building

# Kuhn's split of the unit cube into six tetrahedra along the diagonal (0,0,0)-(1,1,1): one per axis order.
_CUBE_TETS = [
    [
        (0, 0, 0),
        tuple(int(a in perm[:1]) for a in range(3)),
        tuple(int(a in perm[:2]) for a in range(3)),
        (1, 1, 1),
    ]
    for perm in itertools.permutations(range(3))
]


def chest_frame(anterior: np.ndarray) -> np.ndarray:
    """(3, 3) rotation whose columns are a local x, `anterior` (a unit vector: local y) and z = x cross y: the
    frame of a chest-wall plane, local -> RAS."""
    a = np.asarray(anterior, dtype=np.float64)
    helper = np.array([1.0, 0.0, 0.0]) if abs(a[0]) < 0.9 else np.array([0.0, 0.0, 1.0])
    ex = _unit(helper - (helper @ a) * a)
    return np.stack([ex, a, np.cross(ex, a)], axis=1)


def chest_wall_plane(
    mask: np.ndarray, T_mm_index: np.ndarray, *, anterior: np.ndarray = (0.0, 1.0, 0.0), fill: float = 0.7
) -> np.ndarray:
    """A point on the chest wall: the most anterior level (along `anterior`) where the body still covers at
    least `fill` of its largest cross-section (the thorax is wider than the breast).

    Args:
        mask: (I, J, K) bool body mask.
        T_mm_index: (4, 4) mask index -> RAS mm.
        anterior: (3,) the direction from the chest wall to the nipple, RAS.
        fill: fraction of the largest cross-section.
    Returns:
        (3,) a point on the plane (the body's centroid projected onto it), mm.
    """
    a = _unit(anterior)
    idx = np.argwhere(mask)
    if len(idx) == 0:
        raise ValueError("mask: empty body mask, no chest wall to find")
    pts = idx @ T_mm_index[:3, :3].T + T_mm_index[:3, 3]
    h = pts @ a
    step = float(np.min(np.linalg.norm(T_mm_index[:3, :3], axis=0)))
    bins = np.floor((h - h.min()) / step).astype(np.int64)
    counts = np.bincount(bins)
    full = np.nonzero(counts >= fill * counts.max())[0]
    level = h.min() + (full.max() + 1) * step  # the anterior face of the last full slice
    c = pts.mean(axis=0)
    return c + (level - c @ a) * a


def breast_tetmesh(
    mask: np.ndarray,
    T_mm_index: np.ndarray,
    *,
    cell_mm: float = 6.0,
    anterior: np.ndarray = (0.0, 1.0, 0.0),
    chest_point_mm: np.ndarray | None = None,
    snap_iterations: int = 6,
) -> TetMesh:
    """Tetrahedral mesh of the body anterior of the chest wall.

    Args:
        mask: (I, J, K) bool body mask (e.g. `mri.surface.body_mask`).
        T_mm_index: (4, 4) mask index -> RAS mm.
        cell_mm: grid size (the tetrahedra's edge length), mm.
        anterior: (3,) unit direction from the chest wall to the nipple.
        chest_point_mm: (3,) a point on the chest-wall plane; None = `chest_wall_plane(mask, ...)`.
        snap_iterations: Newton steps moving the skin nodes onto the mask's 0.5 level set (0 = staircase).
    Returns:
        TetMesh with the chest-wall nodes fixed.
    Raises:
        ValueError when no cube of the grid lies inside the body anterior of the chest wall.
    """
    if not cell_mm > 0:
        raise ValueError(f"cell_mm: expected a positive size, got {cell_mm!r}")
    m = np.asarray(mask, dtype=bool)
    if m.ndim != 3:
        raise ValueError(f"mask: expected a 3-D array, got shape {m.shape}")
    T = np.asarray(T_mm_index, dtype=np.float64)
    a = _unit(anterior)
    origin = (
        chest_wall_plane(m, T, anterior=a) if chest_point_mm is None else np.asarray(chest_point_mm, float)
    )
    R = chest_frame(a)  # noqa: N806
    field_ = ndimage.gaussian_filter(m.astype(np.float32), sigma=1.0, mode="constant")
    T_index_mm = np.linalg.inv(T)

    def sample(points: np.ndarray) -> np.ndarray:
        ijk = points @ T_index_mm[:3, :3].T + T_index_mm[:3, 3]
        return ndimage.map_coordinates(field_, ijk.T, order=1, mode="constant", cval=0.0)

    body = np.argwhere(m) @ T[:3, :3].T + T[:3, 3]
    local = (body - origin) @ R
    hi = local.max(axis=0)
    lo = local.min(axis=0)
    if hi[1] <= cell_mm:
        raise ValueError(f"mask: less than one cell ({cell_mm:g} mm) of body anterior of the chest wall")
    n_lo = np.floor(lo / cell_mm).astype(int) - 1
    n_hi = np.ceil(hi / cell_mm).astype(int) + 1
    n_lo[1] = 0
    gi, gj, gk = (np.arange(n_lo[d], n_hi[d]) for d in range(3))
    cells = np.stack(np.meshgrid(gi, gj, gk, indexing="ij"), axis=-1).reshape(-1, 3)
    centres = origin + ((cells + 0.5) * cell_mm) @ R.T
    cells = cells[sample(centres) > 0.5]
    if len(cells) == 0:
        raise ValueError("mask: no grid cell inside the body anterior of the chest wall")
    corners = np.array(list(itertools.product((0, 1), repeat=3)))
    tet_corners = np.array([[corners.tolist().index(list(v)) for v in tet] for tet in _CUBE_TETS])
    cell_nodes = cells[:, None, :] + corners[None, :, :]  # (C, 8, 3) grid indices
    keys, inverse = np.unique(cell_nodes.reshape(-1, 3), axis=0, return_inverse=True)
    inverse = inverse.reshape(len(cells), 8)
    tets = inverse[:, tet_corners].reshape(-1, 4)
    nodes = origin + (keys * cell_mm).astype(np.float64) @ R.T
    fixed = keys[:, 1] == 0
    tets = _orient(nodes, tets)
    mesh_nodes = _snap_skin(nodes, tets, fixed, sample, a, cell_mm, snap_iterations)
    return TetMesh(mesh_nodes, tets, fixed, cell_mm=float(cell_mm), chest_point_mm=origin, anterior=a)


def boundary_nodes(tets: np.ndarray, n_nodes: int) -> np.ndarray:
    """(n_nodes,) bool: the nodes on a face that only one of the tetrahedra `tets` (T, 4) has (either orientation)."""
    faces = np.sort(tets[:, _TET_FACES].reshape(-1, 3), axis=1)
    uniq, counts = np.unique(faces, axis=0, return_counts=True)
    out = np.zeros(n_nodes, dtype=bool)
    out[uniq[counts == 1].ravel()] = True
    return out


def _orient(nodes: np.ndarray, tets: np.ndarray) -> np.ndarray:
    e = nodes[tets[:, 1:]] - nodes[tets[:, :1]]
    neg = np.linalg.det(e) < 0
    tets = tets.copy()
    tets[neg, 1], tets[neg, 2] = tets[neg, 2].copy(), tets[neg, 1].copy()
    return tets


def _snap_skin(nodes, tets, fixed, sample, anterior, cell_mm, iterations) -> np.ndarray:
    """Move the skin nodes onto the mask's 0.5 level set; undo moves that would flatten a tetrahedron."""
    if iterations <= 0:
        return nodes
    skin = boundary_nodes(tets, len(nodes))
    idx = np.nonzero(skin)[0]
    x = nodes[idx].copy()
    on_wall = fixed[idx]
    h = 0.25 * cell_mm
    for _ in range(iterations):
        f = sample(x) - 0.5
        grad = np.stack([(sample(x + h * e) - sample(x - h * e)) / (2 * h) for e in np.eye(3)], axis=1)
        grad[on_wall] -= (grad[on_wall] @ anterior)[:, None] * anterior  # chest-wall nodes stay on the plane
        g2 = np.maximum(np.sum(grad * grad, axis=1), 1e-9)
        step = -(f / g2)[:, None] * grad
        step_len = np.linalg.norm(step, axis=1, keepdims=True)
        step *= np.minimum(1.0, 0.3 * cell_mm / np.maximum(step_len, 1e-12))
        x += step
        move = x - nodes[idx]
        ml = np.linalg.norm(move, axis=1, keepdims=True)
        x = nodes[idx] + move * np.minimum(1.0, 0.8 * cell_mm / np.maximum(ml, 1e-12))
    out = nodes.copy()
    out[idx] = x
    min_vol = 0.08 * cell_mm**3 / 6.0
    for _ in range(20):
        e = out[tets[:, 1:]] - out[tets[:, :1]]
        bad = np.linalg.det(e) / 6.0 < min_vol
        if not bad.any():
            break
        nodes_bad = np.unique(tets[bad])
        nodes_bad = nodes_bad[skin[nodes_bad]]
        out[nodes_bad] = 0.5 * (out[nodes_bad] + nodes[nodes_bad])
    else:
        e = out[tets[:, 1:]] - out[tets[:, :1]]
        bad = np.linalg.det(e) / 6.0 < min_vol
        out[np.unique(tets[bad])] = nodes[np.unique(tets[bad])]
    return out


def tetmesh_from_volume(
    volume, threshold: float, *, cell_mm: float = 6.0, voxel_mm: float = 2.0, **kwargs
) -> TetMesh:
    """`breast_tetmesh` on the body mask of a scan (`mri.surface.body_mask` at `voxel_mm`)."""
    from mri.surface import body_mask

    mask, step = body_mask(volume, threshold, voxel_mm=voxel_mm)
    T = volume.affine @ np.diag([*step.astype(np.float64), 1.0])
    return breast_tetmesh(mask, T, cell_mm=cell_mm, **kwargs)


# -------------------------------------------------------------------------------------------------- file I/O


def save_tetmesh(mesh: TetMesh, path: str | Path) -> Path:
    """Write the mesh as a compressed .npz (nodes_mm, tets, fixed, cell_mm, chest_point_mm, anterior)."""
    path = Path(path)
    tmp = path.with_name(path.name + ".tmp.npz")
    np.savez_compressed(
        tmp,
        format=np.array(FORMAT),
        version=np.array(VERSION),
        nodes_mm=mesh.nodes_mm,
        tets=mesh.tets.astype(np.int32),
        fixed=mesh.fixed,
        cell_mm=np.array(mesh.cell_mm),
        chest_point_mm=mesh.chest_point_mm,
        anterior=mesh.anterior,
    )
    tmp.replace(path)
    return path


def load_tetmesh(path: str | Path) -> TetMesh:
    """Read a mesh written by `save_tetmesh`. Errors name the file and the bad field."""
    path = Path(path)
    try:
        z = dict(np.load(path, allow_pickle=False))
    except (OSError, EOFError, ValueError) as exc:
        raise ValueError(f"{path}: not a readable .npz tet mesh ({str(exc).split('.')[0]})") from None
    fmt = str(z.get("format", ""))
    if fmt != FORMAT:
        raise ValueError(f"{path}: format must be {FORMAT!r}, got {fmt!r}")
    try:
        return TetMesh(
            z["nodes_mm"],
            z["tets"].astype(np.int64),
            z["fixed"],
            cell_mm=float(z["cell_mm"]),
            chest_point_mm=z["chest_point_mm"],
            anterior=z["anterior"],
        )
    except KeyError as exc:
        raise ValueError(f"{path}: missing field {exc}") from None
    except ValueError as exc:
        raise ValueError(f"{path}: {exc}") from None
