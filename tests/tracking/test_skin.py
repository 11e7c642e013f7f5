"""tracking/skin.py: the per-mesh index gives the brute-force skin depth exactly, on meshes of every kind."""

from __future__ import annotations

import math

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from tracking.skin import build_skin_index, tip_depth_indexed, tip_depth_mm, vertex_normals  # noqa: I001


def _grid(n: int, spacing: float, z, rng: np.random.Generator | None = None):
    xs = (np.arange(n) - n // 2) * spacing
    X, Y = np.meshgrid(xs, xs)
    Z = z(X, Y)
    v = np.column_stack([X.ravel(), Y.ravel(), Z.ravel()])
    if rng is not None:
        v = v + rng.normal(0.0, 0.2 * spacing, v.shape)
    i, j = np.meshgrid(np.arange(n - 1), np.arange(n - 1), indexing="ij")
    a = (i * n + j).ravel()
    f = np.concatenate([np.column_stack([a, a + 1, a + n]), np.column_stack([a + 1, a + n + 1, a + n])])
    return v, f


def _sphere(radius=50.0, n_lat=20, n_lon=40):
    lat = np.linspace(0, math.pi, n_lat)[1:-1]
    lon = np.linspace(0, 2 * math.pi, n_lon, endpoint=False)
    v = (
        [(0, 0, radius)]
        + [
            (radius * math.sin(a) * math.cos(b), radius * math.sin(a) * math.sin(b), radius * math.cos(a))
            for a in lat
            for b in lon
        ]
        + [(0, 0, -radius)]
    )
    f = [(0, 1 + j, 1 + (j + 1) % n_lon) for j in range(n_lon)]
    for i in range(len(lat) - 1):
        for j in range(n_lon):
            a, b = 1 + i * n_lon + j, 1 + i * n_lon + (j + 1) % n_lon
            f += [(a, a + n_lon, b), (b, a + n_lon, b + n_lon)]
    last, base = len(v) - 1, 1 + (len(lat) - 1) * n_lon
    f += [(base + j, last, base + (j + 1) % n_lon) for j in range(n_lon)]
    return np.array(v, dtype=float), np.array(f)


MESHES = {
    "dome": lambda rng: _grid(31, 4.0, lambda X, Y: 420.0 - np.sqrt(np.maximum(90.0**2 - X**2 - Y**2, 0.0))),
    "noisy-plane": lambda rng: _grid(25, 5.0, lambda X, Y: 250.0 + 0 * X, rng),
    "sphere": lambda rng: _sphere(),
    "saddle": lambda rng: _grid(21, 3.0, lambda X, Y: 300.0 + (X**2 - Y**2) / 80.0),
}


@settings(max_examples=40, deadline=None)
@given(st.sampled_from(sorted(MESHES)), st.integers(0, 2**31), st.booleans(), st.integers(1, 5))
def test_indexed_depth_is_the_brute_force_depth(mesh, seed, flip, n_frames):
    """Property: for any mesh, winding, warp of its vertices and tip, the index gives the same float."""
    rng = np.random.default_rng(seed)
    v, f = MESHES[mesh](rng)
    if flip:
        f = f[:, ::-1]
    index = build_skin_index(v, f)
    lo, hi = v.min(axis=0) - 10.0, v.max(axis=0) + 10.0
    for _ in range(n_frames):
        warped = v + rng.normal(0.0, 0.5, v.shape) + rng.normal(0.0, 2.0, 3)  # smooth-ish warp + motion
        for tip in rng.uniform(lo, hi, (5, 3)):
            a = tip_depth_indexed(tip, warped, index)
            b = tip_depth_mm(tip, warped, f)
            assert (math.isnan(a) and math.isnan(b)) or a == b, (a, b)


def test_index_orientation_follows_the_winding():
    v, f = _sphere()
    for faces in (f, f[:, ::-1]):
        index = build_skin_index(v, faces)
        assert tip_depth_indexed(np.array([0.0, 0.0, 40.0]), v, index) == pytest.approx(10.0, abs=0.5)
        n = vertex_normals(v, faces)
        assert np.mean(np.einsum("ij,ij->i", n, v)) > 0  # outward


def test_index_matches_only_its_mesh():
    v, f = _sphere()
    index = build_skin_index(v, f)
    assert index.matches(v, f) and index.matches(v + 1.0, f.copy())
    assert not index.matches(v, f[:, ::-1]) and not index.matches(v[:-1], f)
    with pytest.raises(ValueError, match=rf"vertices_mm: expected \({len(v)}, 3\) for this index"):
        tip_depth_indexed(np.zeros(3), v[:-1], index)


@pytest.mark.parametrize(
    ("vertices", "faces", "match"),
    [
        (np.zeros((4, 2)), np.zeros((2, 3), dtype=int), "vertices_mm: expected"),
        (np.zeros((4, 3)), np.zeros((2, 3)), "faces: expected"),
        (np.zeros((4, 3)), np.array([[0, 1, 7]]), r"faces: face indices must be in \[0, 4\)"),
    ],
)
def test_build_rejects_bad_meshes(vertices, faces, match):
    with pytest.raises(ValueError, match=match):
        build_skin_index(vertices, faces)


def test_tip_depth_sphere_inside_positive_either_winding():
    v, f = _sphere()
    for faces in (f, f[:, ::-1]):
        n = vertex_normals(v, faces)
        assert np.mean(np.einsum("ij,ij->i", n, v)) > 0.99 * 50.0  # outward
        inside = tip_depth_mm(np.array([0.0, 0.0, 40.0]), v, faces)
        outside = tip_depth_mm(np.array([30.0, 0.0, 52.0]), v, faces)
        assert inside == pytest.approx(10.0, abs=0.5)
        assert outside == pytest.approx(50.0 - math.hypot(30, 52), abs=0.5)


@pytest.mark.parametrize(
    ("vertices", "fon", "match"),
    [
        (np.zeros((4, 2)), np.zeros((4, 3)), "vertices_mm: expected"),
        (np.zeros((0, 3)), np.zeros((0, 3)), "vertices_mm: expected"),
        (np.zeros((4, 3)), np.zeros((4, 2)), "faces_or_normals: expected"),
        (np.zeros((4, 3)), np.zeros((5, 3)), "faces_or_normals: float normals must be"),
    ],
)
def test_tip_depth_rejects_bad_shapes(vertices, fon, match):
    with pytest.raises(ValueError, match=match):
        tip_depth_mm(np.zeros(3), vertices, fon)


def test_tip_depth_tree_and_brute_force_agree():
    from scipy.spatial import cKDTree

    v, f = _sphere()
    rng = np.random.default_rng(0)
    tree = cKDTree(v)
    for tip in rng.uniform(-60, 60, (20, 3)):
        assert tip_depth_mm(tip, v, f, tree=tree) == pytest.approx(tip_depth_mm(tip, v, f))


def test_tip_depth_rejects_face_index_out_of_range():
    v, f = _grid(3, 10.0, lambda X, Y: 250.0 + 0 * X)
    with pytest.raises(ValueError, match=r"faces_or_normals: face indices must be in \[0, 9\)"):
        tip_depth_mm(np.zeros(3), v, f + 5)
