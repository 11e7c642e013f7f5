"""mri/tetmesh.py: the tetrahedral mesh of the breast volume, its point location, its file, and MODEL.json."""

from __future__ import annotations

import json
import math

import numpy as np
import pytest

from mri.model import Lesion, PatientModel, load_model, save_model
from mri.tetmesh import TetMesh, breast_tetmesh, chest_wall_plane, load_tetmesh, save_tetmesh

AXES = np.array([60.0, 45.0, 50.0])
WALL_Y = -20.0


def body_mask(voxel_mm: float = 2.0) -> tuple[np.ndarray, np.ndarray]:
    """A hemi-ellipsoid (semi-axes AXES, on the plane y = WALL_Y) on a chest slab 30 mm thick spanning the grid."""
    xs = np.arange(-90.0, 90.0 + 1e-9, voxel_mm)
    ys = np.arange(-60.0, 40.0 + 1e-9, voxel_mm)
    zs = np.arange(-80.0, 80.0 + 1e-9, voxel_mm)
    X, Y, Z = np.meshgrid(xs, ys, zs, indexing="ij")  # noqa: N806
    breast = ((X / AXES[0]) ** 2 + ((Y - WALL_Y) / AXES[1]) ** 2 + (Z / AXES[2]) ** 2 <= 1.0) & (Y >= WALL_Y)
    slab = (Y >= WALL_Y - 30.0) & (Y < WALL_Y)
    T = np.diag([voxel_mm, voxel_mm, voxel_mm, 1.0])  # noqa: N806
    T[:3, 3] = [xs[0], ys[0], zs[0]]
    return breast | slab, T


@pytest.fixture(scope="module")
def mesh() -> TetMesh:
    mask, T = body_mask()  # noqa: N806
    return breast_tetmesh(mask, T, cell_mm=6.0)


def test_chest_wall_is_the_last_full_width_level():
    mask, T = body_mask()  # noqa: N806
    p = chest_wall_plane(mask, T)
    assert abs(p[1] - WALL_Y) <= 2.0  # within one voxel of the true wall


def test_mesh_fills_the_breast_and_is_valid(mesh):
    true_volume = 2.0 / 3.0 * math.pi * np.prod(AXES)
    assert mesh.volumes_mm3.min() > 0
    assert abs(mesh.volumes_mm3.sum() - true_volume) / true_volume < 0.06
    # the fixed nodes lie on the chest-wall plane, the others anterior of it
    h = (mesh.nodes_mm - mesh.chest_point_mm) @ mesh.anterior
    assert np.allclose(h[mesh.fixed], 0.0, atol=1e-9) and np.all(h[~mesh.fixed] > 0)
    # the skin nodes were snapped onto the ellipsoid (not left on the staircase)
    faces, owner = mesh.skin_faces()
    skin = np.unique(faces)
    q = (mesh.nodes_mm[skin] - [0.0, WALL_Y, 0.0]) / AXES
    r = np.linalg.norm(q, axis=1)
    assert np.percentile(np.abs(r - 1.0) * AXES.min(), 95) < 2.5
    assert len(owner) == len(faces)


def test_staircase_without_snapping_is_farther_from_the_skin():
    mask, T = body_mask()  # noqa: N806
    rough = breast_tetmesh(mask, T, cell_mm=6.0, snap_iterations=0)
    smooth = breast_tetmesh(mask, T, cell_mm=6.0)

    def skin_error(m: TetMesh) -> float:
        skin = np.unique(m.skin_faces()[0])
        q = (m.nodes_mm[skin] - [0.0, WALL_Y, 0.0]) / AXES
        return float(np.median(np.abs(np.linalg.norm(q, axis=1) - 1.0)))

    assert skin_error(smooth) < 0.5 * skin_error(rough)


def test_locate_reproduces_points_inside_and_extrapolates_outside(mesh):
    rng = np.random.default_rng(0)
    d = rng.normal(size=(200, 3))
    d /= np.linalg.norm(d, axis=1, keepdims=True)
    d[:, 1] = np.abs(d[:, 1])
    p = np.array([0.0, WALL_Y + 4.0, 0.0]) + d * AXES * rng.uniform(0, 0.7, (200, 1))
    loc = mesh.locate(p)
    assert np.all(loc.bary.min(axis=1) >= -1e-9) and np.allclose(loc.bary.sum(axis=1), 1.0)
    back = np.einsum("kj,kjd->kd", loc.bary, mesh.nodes_mm[mesh.tets[loc.tet]])
    assert np.allclose(back, p, atol=1e-9)
    assert np.all(loc.distance_mm == 0)
    outside = np.array([[0.0, WALL_Y + AXES[1] + 3.0, 0.0]])
    lo = mesh.locate(outside)
    assert lo.distance_mm[0] > 1.0
    assert np.allclose(np.einsum("kj,kjd->kd", lo.bary, mesh.nodes_mm[mesh.tets[lo.tet]]), outside)


def test_skin_attachment_projects_markers_onto_the_skin(mesh):
    apex = np.array([0.0, WALL_Y + AXES[1] + 7.0, 0.0])
    loc, skin = mesh.skin_attachment(apex[None])
    assert abs(loc.distance_mm[0] - 7.0) < 2.0
    assert np.all(loc.bary >= 0) and np.isclose(loc.bary.sum(), 1.0)
    assert np.allclose(np.einsum("kj,kjd->kd", loc.bary, mesh.nodes_mm[mesh.tets[loc.tet]]), skin, atol=1e-6)


def test_mesh_validation_names_the_problem():
    nodes = np.array([[0, 0, 0], [1, 0, 0], [0, 1, 0], [0, 0, 1.0]])
    with pytest.raises(ValueError, match="inverted or flat"):
        TetMesh(nodes, np.array([[0, 2, 1, 3]]), np.zeros(4, bool))
    with pytest.raises(ValueError, match=r"tets index nodes 0\.\.3"):
        TetMesh(nodes, np.array([[0, 1, 2, 7]]), np.zeros(4, bool))
    with pytest.raises(ValueError, match="fixed must have 4 entries"):
        TetMesh(nodes, np.array([[0, 1, 2, 3]]), np.zeros(3, bool))
    with pytest.raises(ValueError, match="cell_mm: expected a positive size"):
        breast_tetmesh(*body_mask(), cell_mm=0.0)


def test_file_round_trip_and_bad_file(mesh, tmp_path):
    path = save_tetmesh(mesh, tmp_path / "m.tetmesh.npz")
    back = load_tetmesh(path)
    assert np.allclose(back.nodes_mm, mesh.nodes_mm) and np.array_equal(back.tets, mesh.tets)
    assert np.array_equal(back.fixed, mesh.fixed) and back.cell_mm == mesh.cell_mm
    bad = tmp_path / "bad.npz"
    bad.write_bytes(b"not a zip")
    with pytest.raises(ValueError, match=r"bad\.npz: not a readable \.npz tet mesh"):
        load_tetmesh(bad)
    np.savez(tmp_path / "other.npz", format=np.array("something-else"))
    with pytest.raises(ValueError, match=r"other\.npz: format must be 'breastnav-tetmesh'"):
        load_tetmesh(tmp_path / "other.npz")


def test_model_json_carries_the_tetmesh_and_old_models_still_load(mesh, tmp_path):
    model = PatientModel(
        markers_mm=np.zeros((3, 3)) + np.arange(3)[:, None],
        lesions=(Lesion("L1", np.array([0.0, 0.0, 1.0]), 10.0),),
        surface=None,
        tetmesh=mesh,
    )
    path = save_model(model, tmp_path / "MODEL.json")
    doc = json.loads(path.read_text())
    assert doc["tetmesh"] == "MODEL.tetmesh.npz" and (tmp_path / "MODEL.tetmesh.npz").is_file()
    back = load_model(path)
    assert back.tetmesh is not None and np.array_equal(back.tetmesh.tets, mesh.tets)
    # a MODEL.json from before the tetrahedral mesh: no "tetmesh" key
    del doc["tetmesh"]
    old = tmp_path / "OLD.json"
    old.write_text(json.dumps(doc))
    assert load_model(old).tetmesh is None
    doc["tetmesh"] = "missing.npz"
    old.write_text(json.dumps(doc))
    with pytest.raises(ValueError, match=r"OLD\.json: tetmesh 'missing\.npz' not found beside it"):
        load_model(old)


def test_skin_crossing_finds_where_a_needle_enters(mesh):
    """A line from outside through the breast: the crossing farthest back from the tip is on the skin, on that line,
    at the tip's depth; a line that misses the breast has none."""
    tip = np.array([5.0, WALL_Y + 15.0, -3.0])
    axis = np.array([0.2, -1.0, 0.1]) / np.linalg.norm([0.2, -1.0, 0.1])  # into the breast, towards the chest
    entry, s = mesh.skin_crossing(tip, axis)
    assert s > 10.0
    assert np.allclose(entry, tip - s * axis)
    assert mesh.nearest_skin(entry[None])[4][0] < 1e-6  # on the mesh's skin
    assert mesh.locate((tip - (s - 1.0) * axis)[None]).distance_mm[0] == 0.0  # inside just past it
    assert mesh.locate((tip - (s + 1.0) * axis)[None]).distance_mm[0] > 0.0  # outside just before it
    # a tip still outside the skin: the crossing lies ahead of it (s < 0)
    out = entry - 10.0 * axis
    assert mesh.skin_crossing(out, axis)[1] == pytest.approx(-10.0, abs=1e-6)
    assert mesh.skin_crossing(np.array([300.0, 0.0, 0.0]), np.array([0.0, 0.0, 1.0])) is None
