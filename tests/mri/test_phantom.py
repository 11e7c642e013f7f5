"""mri/phantom.py: geometry and image properties of the synthetic breast phantom, determinism per seed."""

from __future__ import annotations

import numpy as np
import pytest

from mri.phantom import make_phantom, phantom_model, skin_signed_distance
from tracking.geometry import pairwise_distances as distance_matrix

SMALL = {"shape": (160, 160, 112), "spacing_mm": 1.25}


@pytest.fixture(scope="module")
def small():
    return make_phantom(3, **SMALL)


def test_same_seed_same_phantom_other_seed_differs(small):
    vol, truth = small
    vol2, truth2 = make_phantom(3, **SMALL)
    np.testing.assert_array_equal(vol.data, vol2.data)
    assert truth == truth2
    _, truth3 = make_phantom(4, **SMALL)
    assert not np.allclose(truth["markers_mm"], truth3["markers_mm"])


def test_truth_fields_and_ranges(small):
    vol, truth = small
    m = np.asarray(truth["markers_mm"])
    assert m.shape == (9, 3) and truth["seed"] == 3  # the default: 9 keeps all distances >= 2 mm apart
    r = np.asarray(truth["marker_radii_mm"])
    assert np.all((r >= 4.0) & (r <= 6.0)) and np.ptp(r) > 0.5
    (les,) = truth["lesions"]
    assert les["name"] == "lesion-1" and 2.5 <= les["radius_mm"] <= 7.5
    body = truth["body"]
    assert body["kind"] == "hemi-ellipsoid-on-slab" and len(body["semi_axes_mm"]) == 3
    np.testing.assert_allclose(truth["affine"], vol.affine)
    assert vol.shape == (160, 160, 112)
    np.testing.assert_allclose(vol.spacing_mm, 1.25)


def test_markers_sit_on_the_skin_spread_and_not_coplanar(small):
    _, truth = small
    m = np.asarray(truth["markers_mm"])
    r = np.asarray(truth["marker_radii_mm"])
    height = skin_signed_distance(m, truth["body"])  # first-order distance, accurate to ~1 mm this far out
    np.testing.assert_allclose(height, r + truth["marker_gap_mm"], atol=1.5)
    assert np.all(m[:, 1] > truth["body"]["chest_wall_y_mm"])  # on the breast, anterior of the chest wall
    d = distance_matrix(m)[np.triu_indices(len(m), 1)]
    assert d.min() >= 15.0
    sv = np.linalg.svd(m - m.mean(axis=0), compute_uv=False)
    assert sv[-1] / np.sqrt(len(m)) > 5.0  # RMS distance from the best-fit plane


@pytest.mark.parametrize("n, kwargs", [(8, SMALL), (9, {})])
def test_pairwise_distances_differ_by_2_mm(n, kwargs):
    _, truth = make_phantom(0, n_markers=n, n_lesions=0, **kwargs)
    m = np.asarray(truth["markers_mm"])
    d = np.sort(distance_matrix(m)[np.triu_indices(n, 1)])
    assert np.diff(d).min() >= 2.0
    assert truth["min_distance_gap_mm"] == pytest.approx(np.diff(d).min())
    assert truth["lesions"] == []


def test_lesion_is_deep_inside_the_breast(small):
    _, truth = small
    (les,) = truth["lesions"]
    depth = -skin_signed_distance(np.asarray([les["centroid_mm"]]), truth["body"])[0]
    assert depth > les["radius_mm"] + 5.0


def test_image_looks_like_an_mri(small):
    vol, truth = small
    data = vol.data
    ijk = np.round(vol.mm_to_voxel(np.asarray(truth["markers_mm"]))).astype(int)
    centres = data[tuple(ijk.T)]
    np.testing.assert_allclose(centres, truth["intensities"]["marker"], rtol=0.2)  # bias field +-10 %, noise
    les = np.round(vol.mm_to_voxel(np.asarray([truth["lesions"][0]["centroid_mm"]]))).astype(int)[0]
    assert 0.8 * 650 < data[tuple(les)] < 1.2 * 650
    air = data[:, -3:, :]  # anterior edge of the field of view: air, Rician noise floor
    assert 5 < air.mean() < 40 and air.std() > 3
    # partial-volume edges: many voxels between air and tissue along the skin
    tissue = truth["intensities"]["tissue"]
    frac = np.mean((data > 0.25 * tissue) & (data < 0.75 * tissue))
    assert frac > 0.002
    # smooth bias field: tissue intensity differs between the two sides of the chest-wall slab
    slab_j = int(round(vol.mm_to_voxel([[0, truth["body"]["chest_back_y_mm"] + 10, 0]])[0, 1]))
    left, right = np.median(data[5:25, slab_j, 40:70]), np.median(data[-25:-5, slab_j, 40:70])
    assert 0.75 * tissue < left < 1.25 * tissue and 0.75 * tissue < right < 1.25 * tissue
    assert abs(left - right) > 2.0


def test_several_lesions_named_in_order():
    _, truth = make_phantom(1, n_lesions=3, **SMALL)
    names = [les["name"] for les in truth["lesions"]]
    assert names == ["lesion-1", "lesion-2", "lesion-3"]
    c = np.asarray([les["centroid_mm"] for les in truth["lesions"]])
    assert distance_matrix(c)[np.triu_indices(3, 1)].min() > 10.0


@pytest.mark.parametrize(
    "kwargs, match",
    [
        ({"n_markers": 2}, r"n_markers: expected 3\.\.12, got 2"),
        ({"n_lesions": 5}, r"n_lesions: expected 0\.\.4, got 5"),
        ({"shape": (16, 64, 64)}, r"shape: expected 3 sizes >= 32 voxels, got \(16, 64, 64\)"),
        ({"spacing_mm": -1.0}, r"spacing_mm: expected positive sizes, got -1\.0"),
    ],
)
def test_bad_arguments(kwargs, match):
    with pytest.raises(ValueError, match=match):
        make_phantom(0, **kwargs)


def test_phantom_model_runs_the_real_segmentation():
    model, truth = phantom_model(2, **SMALL)
    truth_m = np.asarray(truth["markers_mm"])
    d = np.linalg.norm(truth_m[:, None] - model.markers_mm[None], axis=2)
    assert len(model.markers_mm) == len(truth_m)
    assert d.min(axis=1).max() < 0.2
    assert model.surface is not None and len(model.surface.faces) <= 50_000
    assert [les.name for les in model.lesions] == ["lesion-1"]


def test_marker_gap_is_validated():
    with pytest.raises(ValueError, match=r"marker_gap_mm: expected 0\.\.10 mm, got -1\.0"):
        make_phantom(0, marker_gap_mm=-1.0)


def test_phantom_truth_is_make_phantoms_truth_without_the_image():
    import json

    from mri.phantom import phantom_truth

    _volume, truth = make_phantom(2, **SMALL)
    assert json.dumps(phantom_truth(2, **SMALL), sort_keys=True) == json.dumps(truth, sort_keys=True)
    none, again = make_phantom(2, render=False, **SMALL)
    assert none is None and again["markers_mm"] == truth["markers_mm"]
