"""mri/surface.py: the skin mesh is the breast (the trunk behind it cut off), and the display decimation."""

from __future__ import annotations

import numpy as np
import pytest

from mri.model import Mesh
from mri.surface import chest_wall_slice, decimate, signed_volume_mm3, surface_mesh
from mri.volume import Volume


def _ball_volume(*, with_trunk: bool, anterior_sign: float = 1.0) -> Volume:
    """A 2 mm grid: a half ball (radius 30 mm) in front of a trunk slab filling the field of view, or the half
    ball alone. `anterior_sign` -1 stores the volume with its j axis pointing posterior."""
    n = 60
    g = (np.arange(n) - n / 2) * 2.0
    x, y, z = np.meshgrid(g, g, g, indexing="ij")
    body = (x**2 + (y + 20.0) ** 2 + z**2 <= 30.0**2) & (y >= -20.0)
    if with_trunk:
        body |= (y < -20.0) & (y >= -40.0)
    data = np.where(body, 300.0, 5.0).astype(np.float32)
    affine = np.diag([2.0, 2.0, 2.0, 1.0])
    affine[:3, 3] = g[0]
    if anterior_sign < 0:
        data = np.ascontiguousarray(data[:, ::-1, :])
        affine[1, 1], affine[1, 3] = -2.0, -g[0]
    return Volume.from_array(data, affine)


@pytest.mark.parametrize("anterior_sign", [1.0, -1.0])
def test_the_trunk_behind_the_breast_is_cut_off(anterior_sign):
    vol = _ball_volume(with_trunk=True, anterior_sign=anterior_sign)
    mesh = surface_mesh(vol, 100.0, voxel_mm=2.0, smoothing_iterations=0)
    assert mesh.vertices_mm[:, 1].min() > -24.0  # nothing of the slab (y -40..-20) is left
    half_ball = 2.0 / 3.0 * np.pi * 30.0**3
    assert signed_volume_mm3(mesh) == pytest.approx(half_ball, rel=0.1)
    whole = surface_mesh(vol, 100.0, voxel_mm=2.0, smoothing_iterations=0, cut_chest_wall=False)
    assert whole.vertices_mm[:, 1].min() < -38.0 and signed_volume_mm3(whole) > 3 * half_ball


def test_a_breast_without_trunk_is_kept_whole():
    vol = _ball_volume(with_trunk=False)
    mask = vol.data > 100.0
    assert chest_wall_slice(mask, 1, 1.0) is None
    mesh = surface_mesh(vol, 100.0, voxel_mm=2.0, smoothing_iterations=0)
    assert signed_volume_mm3(mesh) == pytest.approx(2.0 / 3.0 * np.pi * 30.0**3, rel=0.1)


def test_decimate_keeps_the_shape_and_maps_every_vertex():
    mesh = surface_mesh(_ball_volume(with_trunk=False), 100.0, voxel_mm=2.0, smoothing_iterations=0)
    assert len(mesh.faces) > 2000
    coarse, labels = decimate(mesh, 800)
    assert len(coarse.faces) <= 800 and labels.shape == (len(mesh.vertices_mm),)
    kept = labels >= 0
    assert kept.mean() > 0.95
    # A coarse vertex is the mean of the original vertices mapped to it, so a deformed copy averages the same way.
    k = int(labels[kept][0])
    np.testing.assert_allclose(coarse.vertices_mm[k], mesh.vertices_mm[labels == k].mean(axis=0), atol=1e-9)
    assert signed_volume_mm3(coarse) == pytest.approx(signed_volume_mm3(mesh), rel=0.1)
    same, identity = decimate(mesh, len(mesh.faces))
    assert same is mesh and np.array_equal(identity, np.arange(len(mesh.vertices_mm)))
    with pytest.raises(ValueError, match="max_faces: expected >= 100"):
        decimate(Mesh(mesh.vertices_mm, mesh.faces), 10)
