"""tracking/sim/hyperelastic.py: the neo-Hookean tissue simulator (a TissueModel that is not the estimator's)."""

from __future__ import annotations

import numpy as np
import pytest

from tracking.geometry import unit
from tracking.sim.hyperelastic import (
    HyperelasticTissue,
    RoomSetup,
    _contact,
    _Loads,
    _Solid,
    hemi_ellipsoid_mesh,
    random_room,
)
from tracking.sim.tissue import DEFAULT_BODY, TissueModel

BODY = DEFAULT_BODY
CELL = 14.0  # coarse: the tests check the mechanics, not the resolution


def still_room(**kw) -> RoomSetup:
    base = dict(gravity_room=BODY.anterior, gravity_scale=0.0, fat_kpa=1.0, material_seed=1)
    base.update(kw)
    return RoomSetup(**base)


@pytest.fixture(scope="module")
def entry():
    return BODY.skin_point(np.array([0.2, 1.0, 0.1]))


@pytest.fixture(scope="module")
def supine(entry):
    p, n = entry
    room = still_room(gravity_room=-BODY.anterior, gravity_scale=0.5)
    return HyperelasticTissue.simulate(BODY, room, entry_mm=p, push_mm=-10.0 * n, cell_mm=CELL, push_levels=2)


def test_mesh_covers_the_hemi_ellipsoid():
    mesh = hemi_ellipsoid_mesh(BODY, cell_mm=7.0)
    true = 2.0 / 3.0 * np.pi * np.prod(BODY.semi_axes_mm)
    assert abs(mesh.volumes_mm3.sum() - true) / true < 0.05
    h = (mesh.nodes_mm - BODY.centre_mm) @ BODY.anterior
    assert np.allclose(h[mesh.fixed], 0.0) and np.all(h[~mesh.fixed] > 0)


def test_forces_are_the_energy_gradient_and_the_tangent_their_derivative():
    mesh = hemi_ellipsoid_mesh(BODY, cell_mm=20.0)
    rng = np.random.default_rng(0)
    mu = rng.uniform(0.3, 3.0, len(mesh.tets))
    solid = _Solid(mesh, mu, 0.45)
    A = 0.15 * rng.normal(size=(3, 3))  # noqa: N806  a finite deformation (det F stays > 0)
    u = ((mesh.nodes_mm - BODY.centre_mm) @ A.T).ravel() + rng.normal(0, 0.2, 3 * len(mesh.nodes_mm))
    assert solid.min_det(u) > 0.3
    f, K = solid.forces(u)  # noqa: N806
    v = rng.normal(size=u.shape)
    h = 1e-5
    de = (solid.energy(u + h * v) - solid.energy(u - h * v)) / (2 * h)
    assert de == pytest.approx(float(f @ v), rel=1e-5)
    df = (solid.forces(u + h * v, tangent=False)[0] - solid.forces(u - h * v, tangent=False)[0]) / (2 * h)
    assert np.allclose(K @ v, df, rtol=1e-4, atol=1e-6 * np.abs(df).max())


@pytest.mark.parametrize("radius", [0.0, 40.0])  # the plate, the hand (a sphere)
def test_the_contact_tangent_is_the_derivative_of_the_contact_force(radius):
    """Newton converges quadratically only with the consistent tangent: for the hand it includes the normal's
    turning over the sphere (the old n n^T alone converged linearly and stalled at residual ~5e-4, seed 1)."""
    rng = np.random.default_rng(3)
    centre = np.array([0.0, 0.0, 0.0])
    n = np.array([0.0, 0.0, 1.0])
    lo = _Loads(np.zeros(3), centre, n, True, radius, np.zeros(3, bool), np.zeros(3))
    # nodes 1-8 mm inside the indenter (sphere: radially; plate: behind the plane), at varied positions
    d = rng.uniform(1.0, 8.0, 20)
    dirs = rng.normal(size=(20, 3))
    dirs /= np.linalg.norm(dirs, axis=1, keepdims=True)
    xs = (
        centre + dirs * (radius - d)[:, None]
        if radius > 0
        else rng.uniform(-30, 30, (20, 3)) * [1, 1, 0] - d[:, None] * n
    )
    penalty = 50.0
    act, f, k = _contact(lo, xs, penalty)
    assert act.all() and np.all(
        np.einsum("ki,ki->k", f, dirs if radius > 0 else np.broadcast_to(n, xs.shape)) > 0
    )
    h = 1e-6
    for c in range(3):
        e = np.zeros(3)
        e[c] = h
        df = (_contact(lo, xs + e, penalty)[1] - _contact(lo, xs - e, penalty)[1]) / (2 * h)
        assert np.allclose(-df, k[:, :, c], rtol=1e-6, atol=1e-6 * penalty)


def test_no_load_no_motion(entry):
    p, n = entry
    tissue = HyperelasticTissue.simulate(
        BODY, still_room(), entry_mm=p, push_mm=np.zeros(3), cell_mm=CELL, push_levels=1
    )
    pts = np.vstack([BODY.centre_mm + [5.0, 20.0, 0.0], p + 7.0 * n])  # inside, and a marker outside the skin
    assert np.allclose(tissue.deform(pts), pts, atol=1e-9)
    assert isinstance(tissue, TissueModel) and tissue.name == "hyperelastic"


def test_supine_gravity_pushes_the_breast_towards_the_chest_and_stiffer_tissue_moves_less(entry, supine):
    p, _n = entry
    lesion = BODY.centre_mm + [0.0, 35.0, 0.0]
    d_soft = supine.deform(lesion) - lesion
    assert d_soft @ -BODY.anterior > 1.0  # towards the chest wall (gravity change is 2 g * 0.5 posterior)
    stiff = HyperelasticTissue.simulate(
        BODY,
        replace_room(supine.room, fat_kpa=3.0),
        entry_mm=p,
        push_mm=np.zeros(3),
        cell_mm=CELL,
        push_levels=1,
    )
    d_stiff = stiff.deform(lesion) - lesion
    assert 0 < np.linalg.norm(d_stiff) < 0.6 * np.linalg.norm(d_soft)


def replace_room(room: RoomSetup, **kw) -> RoomSetup:
    from dataclasses import replace

    return replace(room, **kw)


def test_the_push_moves_the_entry_and_decays_inside(entry, supine):
    p, n = entry
    push = -10.0 * n
    static = supine.deform(p)
    pushed = supine.deform(p, contact_mm=p, push_mm=push)
    assert np.linalg.norm(pushed - static - push) < 3.0  # the skin disc follows the needle (coarse mesh)
    deep = p - 40.0 * n
    moved_deep = np.linalg.norm(supine.deform(deep, contact_mm=p, push_mm=push) - supine.deform(deep))
    assert 0.3 < moved_deep < 0.8 * np.linalg.norm(push)
    half = supine.deform(deep, contact_mm=p, push_mm=0.5 * push) - supine.deform(deep)
    assert 0.2 * moved_deep < np.linalg.norm(half) < 0.8 * moved_deep
    with pytest.raises(ValueError, match="precomputed for the entry"):
        supine.deform(deep, contact_mm=p + 30.0 * np.array([1.0, 0.0, 0.0]), push_mm=push)


def test_the_push_sits_where_the_needle_from_the_guide_enters_the_skin_of_the_static_state():
    """Given where the needle comes from and the tissue point it aims at, the push cases are solved at the skin
    point that the room loads moved onto that line (not at the planned entry), along the line."""
    from tracking.sim.tissue import skin_entry

    p, n = BODY.skin_point(np.array([0.2, 1.0, 0.1]))
    target = BODY.centre_mm + 25.0 * BODY.anterior
    origin = p + 90.0 * unit(n + np.array([0.8, 0.0, 0.0]))
    room = still_room(gravity_room=-BODY.anterior, gravity_scale=1.0)
    t = HyperelasticTissue.simulate(
        BODY,
        room,
        entry_mm=p,
        push_mm=-10.0 * n,
        cell_mm=CELL,
        push_levels=1,
        needle_from_mm=origin,
        target_mm=target,
    )
    d = unit(t.deform(target) - origin)
    np.testing.assert_allclose(t.push_dir, d, atol=1e-9)
    rel = t.deform(t.entry_mm) - origin
    assert np.linalg.norm(rel - (rel @ d) * d) < 0.05 and np.linalg.norm(t.entry_mm - p) > 2.0
    np.testing.assert_allclose(t.entry_mm, skin_entry(t.deform, BODY, origin, d)[0], atol=1e-9)
    # the push moves the skin there along the line (the contact disc follows the push)
    moved = t.deform(t.entry_mm, contact_mm=t.entry_mm, push_mm=t.push_max_mm * d) - t.deform(t.entry_mm)
    assert moved @ d > 0.7 * t.push_max_mm


def test_cache_file_round_trip(entry, supine, tmp_path):
    p, n = entry
    path = supine.save(tmp_path / "tissue.npz")
    back = HyperelasticTissue.load(path)
    pts = np.array([BODY.centre_mm + [10.0, 30.0, -5.0], p + 7.0 * n])
    assert np.allclose(
        back.deform(pts, contact_mm=p, push_mm=-6.0 * n), supine.deform(pts, contact_mm=p, push_mm=-6.0 * n)
    )
    (tmp_path / "bad.npz").write_bytes(b"junk")
    with pytest.raises(ValueError, match=r"bad\.npz: not a readable hyperelastic tissue file"):
        HyperelasticTissue.load(tmp_path / "bad.npz")


def test_random_rooms_are_valid_and_varied():
    rng = np.random.default_rng(0)
    rooms = [random_room(rng, BODY) for _ in range(20)]
    tilt = [np.degrees(np.arccos(np.clip(-r.gravity_room @ BODY.anterior, -1, 1))) for r in rooms]
    assert max(tilt) > 30 and min(tilt) < 30 and max(tilt) <= 60.0 + 1e-9
    assert any(r.plate_mm > 0 for r in rooms) and any(r.plate_mm == 0 for r in rooms)
    assert all(np.linalg.norm(r.rotation_deg) <= 20.0 for r in rooms)
    with pytest.raises(ValueError, match="fat_kpa: expected a positive number"):
        still_room(fat_kpa=0.0)


def test_a_hand_indents_locally_and_a_plate_holds_the_whole_side():
    pn = np.array([1.0, 0.0, 0.0])  # pressed in from the -x side
    entry_p, entry_n = BODY.skin_point(BODY.anterior)
    cases = {}
    for indenter in ("plate", "hand"):
        room = still_room(plate_normal=pn, plate_mm=10.0, indenter=indenter)
        cases[indenter] = HyperelasticTissue.simulate(
            BODY, room, entry_mm=entry_p, push_mm=-1.0 * entry_n, cell_mm=CELL, push_levels=1
        )
    mesh = cases["hand"].mesh
    skin = np.unique(mesh.skin_faces()[0])
    x0 = mesh.nodes_mm[skin]
    # the palm: the skin under it goes in, the far side of the breast hardly moves, no skin inside the sphere
    aim, out = BODY.skin_point(-pn + BODY.anterior)
    u = cases["hand"].u_levels[0][skin]
    under = np.argmin(np.linalg.norm(x0 - aim, axis=1))
    assert -u[under] @ out > 5.0
    far = np.linalg.norm(x0 - aim, axis=1) > 100.0
    assert far.any() and np.max(np.linalg.norm(u[far], axis=1)) < 2.0
    centre = aim + (40.0 - 10.0) * out
    assert np.min(np.linalg.norm(x0 + u - centre, axis=1)) > 40.0 - 1.5  # penalty contact: within ~1 mm
    # the plate: every free skin point ends at or beyond its plane (first contact + 10 mm)
    free = ~mesh.fixed[skin]
    plane = np.min(x0 @ pn) + 10.0
    xp = x0 + cases["plate"].u_levels[0][skin]
    assert np.min(xp[free] @ pn) > plane - 1.5
    assert np.sum(x0[free] @ pn < plane) > 5  # and it did press some of them in


def test_a_palm_pressed_deep_in_one_load_step_is_solved():
    """A hand 20 mm in at once: skin nodes start deep inside the sphere, where the exact contact tangent is
    indefinite; the full Newton steps diverged (NotConverged, residual 7.6e4, even split to 1/16 of the step). The
    safeguarded step converges, and the result is the palm's indentation (no skin left inside it)."""
    pn = np.array([1.0, 0.0, 0.0])
    p, n = BODY.skin_point(BODY.anterior)
    room = still_room(
        gravity_room=-BODY.anterior, gravity_scale=1.0, plate_normal=pn, plate_mm=20.0, indenter="hand"
    )
    t = HyperelasticTissue.simulate(
        BODY, room, entry_mm=p, push_mm=-1.0 * n, cell_mm=CELL, push_levels=1, gravity_steps=1
    )
    skin = np.unique(t.mesh.skin_faces()[0])
    aim, out = BODY.skin_point(-pn + BODY.anterior)
    centre = aim + (40.0 - 20.0) * out
    x = t.mesh.nodes_mm[skin] + t.u_levels[0][skin]
    assert np.min(np.linalg.norm(x - centre, axis=1)) > 40.0 - 1.5
    under = np.argmin(np.linalg.norm(t.mesh.nodes_mm[skin] - aim, axis=1))
    assert -t.u_levels[0][skin][under] @ out > 10.0


def test_the_indenter_survives_the_cache(tmp_path):
    room = still_room(plate_normal=[1.0, 0.0, 0.0], plate_mm=5.0, indenter="hand", hand_radius_mm=35.0)
    p, n = BODY.skin_point(BODY.anterior)
    t = HyperelasticTissue.simulate(BODY, room, entry_mm=p, push_mm=-1.0 * n, cell_mm=20.0, push_levels=1)
    back = HyperelasticTissue.load(t.save(tmp_path / "hand.npz"))
    assert back.room.indenter == "hand" and back.room.hand_radius_mm == 35.0
    with pytest.raises(ValueError, match="indenter"):
        still_room(indenter="fist")
