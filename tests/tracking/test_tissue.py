"""tracking/sim/tissue.py: the half-space + sag deformation of the simulated breast."""

from __future__ import annotations

import math
from dataclasses import replace

import numpy as np
import pytest

from tracking.registration import fit_breast
from tracking.sim.tissue import DEFAULT_BODY, BreastBody, TissueLoads, deform, nonrigid_part, random_loads

BODY = DEFAULT_BODY


def skin_markers(rng: np.random.Generator, n: int = 10) -> np.ndarray:
    """Markers on the skin (7 mm off it), polar angle <= 80 deg, >= 16 mm apart (like mri.phantom)."""
    pts: list[np.ndarray] = []
    while len(pts) < n:
        u = math.acos(rng.uniform(math.cos(math.radians(80)), 1.0))
        v = rng.uniform(0, 2 * math.pi)
        p, nrm = BODY.skin_point(
            np.array([math.sin(u) * math.cos(v), math.cos(u), math.sin(u) * math.sin(v)]) * BODY.semi_axes_mm
        )
        p = p + 7.0 * nrm
        if all(np.linalg.norm(p - q) >= 16 for q in pts):
            pts.append(p)
    return np.array(pts)


def inner_lesion(rng: np.random.Generator) -> np.ndarray:
    """A lesion in the inner 60 % of the breast, >= 11 mm anterior of the chest wall (like mri.phantom)."""
    d = rng.normal(size=3)
    d /= np.linalg.norm(d)
    p = BODY.centre_mm + BODY.semi_axes_mm * 0.6 * d * rng.uniform() ** (1 / 3)
    p[1] = BODY.centre_mm[1] + abs(p[1] - BODY.centre_mm[1]) + 11.0
    return p


def test_zero_load_is_identity():
    rng = np.random.default_rng(0)
    pts = rng.uniform(-60, 60, (100, 3))
    loads = TissueLoads(contact_mm=BODY.skin_point(BODY.anterior)[0], push_mm=np.zeros(3))
    assert np.array_equal(deform(pts, loads), pts)
    zero = random_loads(rng, scale=0.0)
    assert np.allclose(deform(pts, zero), pts)


def test_contact_moves_by_the_push_and_field_decays_with_distance():
    contact, outward = BODY.skin_point(BODY.anterior)
    push = -10.0 * outward + np.array([2.0, 0.0, 1.0])
    loads = TissueLoads(contact_mm=contact, push_mm=push)
    assert np.allclose(deform(contact, loads) - contact, push, atol=1e-9)
    depths = np.array([5.0, 10, 20, 40, 60])
    pts = contact[None, :] - depths[:, None] * outward
    disp = np.linalg.norm(deform(pts, loads) - pts, axis=1)
    assert np.all(np.diff(disp) < 0)  # monotonic decay into the breast
    # ~1/r far from the contact (before the chest-wall anchor): doubling distance roughly halves it
    assert 0.35 < disp[3] / disp[2] < 0.65
    # along the skin too
    lateral = contact + np.array([[30.0, 0, 0], [60.0, 0, 0]])
    dl = np.linalg.norm(deform(lateral, loads) - lateral, axis=1)
    assert dl[1] < dl[0] < 10.0


def test_chest_wall_is_anchored():
    loads = random_loads(np.random.default_rng(1))
    wall = BODY.centre_mm + np.array([[30.0, 0, 0], [0, 0, -40], [-50, -1, 20]])
    still = deform(wall, nonrigid_part(loads))
    assert np.allclose(still, wall)


def test_lesion_displacement_in_the_intended_range_across_seeds():
    disp = []
    for seed in range(40):
        rng = np.random.default_rng(seed)
        lesion = inner_lesion(rng)
        loads = random_loads(rng, target_mm=lesion)
        disp.append(np.linalg.norm(deform(lesion, loads) - lesion))
    disp = np.array(disp)
    assert 2.5 < disp.mean() < 5.5
    assert 0.5 < np.median(disp) and np.percentile(disp, 90) < 8.0
    assert np.mean((disp > 1.5) & (disp < 7.0)) > 0.75


def test_deformation_is_not_a_tps_and_tps_beats_rigid():
    """A TPS through the deformed markers does not reproduce the lesion exactly, but beats rigid on average."""
    err = {"tps": [], "rigid": []}
    for seed in range(15):
        rng = np.random.default_rng(100 + seed)
        markers, lesion = skin_markers(rng), inner_lesion(rng)
        loads = random_loads(rng, target_mm=lesion)
        m2, l2 = deform(markers, loads), deform(lesion, loads)
        for mode in err:
            err[mode].append(np.linalg.norm(fit_breast(markers, m2, mode=mode).apply(lesion) - l2))
    assert np.mean(err["tps"]) > 0.2  # not a TPS
    assert np.mean(err["tps"]) < 0.8 * np.mean(err["rigid"])


def test_rigid_part_is_rigid():
    rng = np.random.default_rng(3)
    loads = replace(random_loads(rng), push_mm=np.zeros(3), sag_mm=0.0)
    pts = rng.uniform(-50, 50, (20, 3))
    out = deform(pts, loads)
    d0 = np.linalg.norm(pts[:, None] - pts[None], axis=-1)
    d1 = np.linalg.norm(out[:, None] - out[None], axis=-1)
    assert np.allclose(d0, d1) and not np.allclose(out, pts)


def test_body_from_phantom_truth_and_validation():
    body = BreastBody.from_phantom(
        {"centre_mm": [0, -50, 0], "semi_axes_mm": [70, 60, 55], "anterior_axis": [0, 1, 0]}
    )
    assert body.depth_mm == pytest.approx(60.0)
    p, n = body.skin_point(np.array([0.0, 1.0, 0.0]))
    assert np.allclose(p, [0, 10, 0]) and np.allclose(n, [0, 1, 0])
    with pytest.raises(ValueError, match="semi_axes_mm: expected 3 positive numbers"):
        BreastBody(semi_axes_mm=np.array([1.0, -1.0, 1.0]))
    with pytest.raises(ValueError, match="push_mm: expected 3 finite numbers"):
        TissueLoads(contact_mm=np.zeros(3), push_mm=np.array([np.nan, 0, 0]))
    with pytest.raises(ValueError, match=r"points_mri: expected shape \(K, 3\) or \(3,\)"):
        deform(np.zeros((3, 2)), TissueLoads(contact_mm=np.zeros(3), push_mm=np.zeros(3)))
    with pytest.raises(ValueError, match="scale: expected a number >= 0"):
        random_loads(np.random.default_rng(0), scale=-1.0)


def test_entry_keeps_clear_of_markers():
    rng = np.random.default_rng(5)
    markers = skin_markers(rng, 10)
    for seed in range(20):
        loads = random_loads(np.random.default_rng(seed), target_mm=inner_lesion(rng), avoid_mm=markers)
        assert np.min(np.linalg.norm(markers - loads.contact_mm, axis=1)) >= 20.0


def test_skin_entry_is_the_material_skin_point_the_deformed_needle_line_passes_through():
    """The needle comes along a line in the room; the point to push is the skin point that the room loads moved
    onto that line (for no deformation: where the line enters the ellipsoid)."""
    from tracking.sim.tissue import AnalyticTissue, skin_entry

    origin = BODY.centre_mm + np.array([30.0, 160.0, -20.0])
    target = BODY.centre_mm + np.array([5.0, 25.0, 8.0])
    d = (target - origin) / np.linalg.norm(target - origin)
    x0, miss0 = skin_entry(lambda p: p, BODY, origin, d)
    q = (x0 - BODY.centre_mm) / BODY.semi_axes_mm
    rel = x0 - origin
    assert miss0 < 1e-6 and q @ q == pytest.approx(1.0, abs=1e-9) and rel @ d > 0
    assert np.linalg.norm(rel - (rel @ d) * d) < 1e-6
    tissue = AnalyticTissue(random_loads(np.random.default_rng(4), body=BODY, target_mm=target))
    x, miss = skin_entry(tissue.deform, BODY, origin, d)
    y = tissue.deform(x) - origin
    q = (x - BODY.centre_mm) / BODY.semi_axes_mm
    assert miss < 1e-3 and np.linalg.norm(y - (y @ d) * d) < 1e-3 and q @ q == pytest.approx(1.0, abs=1e-9)
    assert np.linalg.norm(x - x0) > 2.0  # the loads moved the skin under the needle: another material point
    with pytest.raises(ValueError, match="misses the breast"):
        skin_entry(lambda p: p, BODY, origin + np.array([500.0, 0.0, 0.0]), np.array([0.0, 0.0, 1.0]))
