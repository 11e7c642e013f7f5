"""mri/segment.py + mri/surface.py: accuracy on phantoms of several seeds, filters, seeds, mesh, bad input."""

from __future__ import annotations

import numpy as np
import pytest

from mri.phantom import make_phantom, skin_signed_distance
from mri.segment import SegmentationConfig, segment_volume
from mri.surface import signed_volume_mm3
from mri.volume import Volume

SMALL = {"shape": (160, 160, 112), "spacing_mm": 1.25}


def match_markers(truth_mm: np.ndarray, found_mm: np.ndarray) -> np.ndarray:
    """Per true marker, the distance to its nearest found marker; asserts the matching is one-to-one."""
    d = np.linalg.norm(truth_mm[:, None] - found_mm[None], axis=2)
    nearest = d.argmin(axis=1)
    assert len(set(nearest.tolist())) == len(truth_mm), "two true markers matched the same found marker"
    return d.min(axis=1)


@pytest.fixture(scope="module")
def phantoms():
    """Phantoms of four seeds at 1.25 mm voxels, segmented with the defaults."""
    out = {}
    for seed in (0, 1, 2, 3):
        vol, truth = make_phantom(seed, **SMALL)
        out[seed] = (vol, truth, *segment_volume(vol))
    return out


@pytest.mark.parametrize("seed", [0, 1, 2, 3])
def test_every_marker_found_no_false_markers_subvoxel_centroids(phantoms, seed):
    _vol, truth, model, report = phantoms[seed]
    truth_m = np.asarray(truth["markers_mm"])
    assert len(model.markers_mm) == len(truth_m) == len(report.markers)
    err = match_markers(truth_m, model.markers_mm)
    assert err.max() <= 0.2, f"seed {seed}: marker centroid errors {np.round(err, 3)} mm"
    # equivalent-sphere radii from the partial-volume sum
    order = np.linalg.norm(truth_m[:, None] - model.markers_mm[None], axis=2).argmin(axis=0)
    np.testing.assert_allclose(model.marker_radii_mm, np.asarray(truth["marker_radii_mm"])[order], atol=0.3)


@pytest.mark.parametrize("seed", [0, 1, 2, 3])
def test_lesion_centroid_within_half_a_millimetre(phantoms, seed):
    _vol, truth, model, _report = phantoms[seed]
    (les,) = model.lesions
    (true_les,) = truth["lesions"]
    assert les.name == "lesion-1"
    assert np.linalg.norm(les.centroid_mm - true_les["centroid_mm"]) <= 0.5
    true_volume = 4 / 3 * np.pi * true_les["radius_mm"] ** 3
    assert les.volume_mm3 == pytest.approx(true_volume, rel=0.3)


def test_distractors_rejected_with_reasons(phantoms):
    _vol, truth, _model, report = phantoms[0]
    assert truth["distractors"], "this phantom should hold distractors"
    reasons = {d["kind"]: None for d in truth["distractors"]}
    for d in truth["distractors"]:
        near = [r for r in report.rejected if np.linalg.norm(r.centroid_mm - d["centre_mm"]) < 5.0]
        assert len(near) == 1, f"{d['kind']} not reported as one rejected candidate"
        reasons[d["kind"]] = near[0].reason
    expected = {"bead": "too small", "tube": "not spherical", "pad": "too large"}
    for kind, reason in reasons.items():
        assert reason.startswith(expected[kind]), (kind, reason)
    text = "\n".join(report.summary_lines(verbose=True))
    assert f"markers: {len(truth['markers_mm'])} found, {len(report.rejected)} candidate(s) rejected" in text
    assert "rejected marker candidate" in text and "too small" in text


def test_full_size_phantom_at_1mm():
    """The default 256 x 256 x 160, 1 mm phantom (what `breastnav phantom` writes)."""
    vol, truth = make_phantom(7)
    model, report = segment_volume(vol)
    err = match_markers(np.asarray(truth["markers_mm"]), model.markers_mm)
    assert len(model.markers_mm) == len(truth["markers_mm"]) and err.max() <= 0.2
    assert np.linalg.norm(model.lesions[0].centroid_mm - truth["lesions"][0]["centroid_mm"]) <= 0.5
    assert 0 < report.surface_faces <= 50_000
    assert set(report.stage_ms) >= {"thresholds", "components", "markers", "lesions", "surface", "total"}


def test_several_lesions_largest_first():
    vol, truth = make_phantom(5, n_lesions=3, **SMALL)
    model, _ = segment_volume(vol, SegmentationConfig(surface=False))
    assert [les.name for les in model.lesions] == ["lesion-1", "lesion-2", "lesion-3"]
    volumes = [les.volume_mm3 for les in model.lesions]
    assert volumes == sorted(volumes, reverse=True)
    for t in truth["lesions"]:
        d = min(np.linalg.norm(les.centroid_mm - t["centroid_mm"]) for les in model.lesions)
        assert d <= 0.5
    assert model.surface is None


def test_lesion_from_seed_points(phantoms):
    vol, truth, _model, _ = phantoms[1]
    true_c = np.asarray(truth["lesions"][0]["centroid_mm"])
    config = SegmentationConfig(lesion_seeds_mm=(tuple(true_c + [2.0, -1.0, 1.5]),), surface=False)
    model, _ = segment_volume(vol, config)
    (les,) = model.lesions
    assert les.name == "lesion-1" and np.linalg.norm(les.centroid_mm - true_c) <= 0.5
    # a seed beside the lesion but outside it (within the search radius) still finds it
    r = truth["lesions"][0]["radius_mm"]
    config = SegmentationConfig(lesion_seeds_mm=(tuple(true_c + [r + 4.0, 0, 0]),), surface=False)
    (les,) = segment_volume(vol, config)[0].lesions
    assert np.linalg.norm(les.centroid_mm - true_c) <= 0.5


def test_seed_errors_name_the_seed(phantoms):
    vol, truth, _model, _ = phantoms[1]
    body = truth["body"]
    in_tissue = (0.0, body["chest_wall_y_mm"] + 5.0, 0.0)  # plain tissue far from the lesion
    with pytest.raises(
        ValueError, match=r"lesion seed \[0\.0, .*\] mm: no voxel above the lesion threshold .* within 10 mm"
    ):
        segment_volume(vol, SegmentationConfig(lesion_seeds_mm=(in_tissue,), surface=False))
    with pytest.raises(ValueError, match=r"lesion seed \[500\.0, 0\.0, 0\.0\] mm: outside the volume"):
        segment_volume(vol, SegmentationConfig(lesion_seeds_mm=((500.0, 0.0, 0.0),), surface=False))


def test_marker_filters_are_overridable(phantoms):
    vol, _truth, _model, report = phantoms[2]
    # a diameter range that excludes these 8-12 mm markers rejects every one, with the reason
    model, rep = segment_volume(vol, SegmentationConfig(marker_diameter_mm=(3.0, 6.0), surface=False))
    assert len(model.markers_mm) == 0
    assert sum(r.reason.startswith("too large") for r in rep.rejected) >= len(_truth["markers_mm"])
    # the fill rule
    model, rep = segment_volume(vol, SegmentationConfig(marker_min_fill=0.99, surface=False))
    assert len(model.markers_mm) == 0 and any(r.reason.startswith("fills") for r in rep.rejected)
    # a manual threshold above every marker: nothing found, thresholds reported as given
    model, rep = segment_volume(
        vol, SegmentationConfig(marker_threshold=5000.0, lesion_threshold=5000.0, surface=False)
    )
    assert len(model.markers_mm) == 0 and model.lesions == ()
    assert rep.thresholds["marker"] == 5000.0
    # a manual threshold near the automatic one gives the same markers
    model, _ = segment_volume(
        vol, SegmentationConfig(marker_threshold=report.thresholds["marker"] + 50, surface=False)
    )
    assert len(model.markers_mm) == len(_truth["markers_mm"])


def test_surface_mesh_is_the_skin(phantoms):
    vol, truth, model, report = phantoms[0]
    mesh = model.surface
    assert mesh is not None and report.surface_faces == len(mesh.faces) <= 50_000
    assert signed_volume_mm3(mesh) > 0  # closed, outward normals
    body = truth["body"]
    v = mesh.vertices_mm
    breast = v[v[:, 1] > body["chest_wall_y_mm"] + 10.0]
    assert len(breast) > 500
    sd = skin_signed_distance(breast, body)
    markers = np.asarray(truth["markers_mm"])
    away = np.min(np.linalg.norm(breast[:, None] - markers[None], axis=2), axis=1) > 12.0
    assert np.median(np.abs(sd[away])) < 0.7
    assert np.percentile(np.abs(sd[away]), 95) < 2.0
    # the mesh is the breast: the chest-wall slab behind it is cut off (a flat base at the chest wall), and
    # the enclosed volume is the breast's half ellipsoid
    assert v[:, 1].min() > body["chest_wall_y_mm"] - 2.0
    a, b, c = body["semi_axes_mm"]
    assert signed_volume_mm3(mesh) == pytest.approx(2 / 3 * np.pi * a * b * c, rel=0.05)


def test_decimation_respects_max_faces(phantoms):
    vol = phantoms[0][0]
    model, report = segment_volume(vol, SegmentationConfig(max_faces=5000))
    assert 2000 < len(model.surface.faces) <= 5000
    assert signed_volume_mm3(model.surface) > 0


def test_flipped_axes_give_the_same_ras_result(phantoms):
    """A volume stored with i reversed and j/k swapped (another scanner orientation) segments to the same
    RAS markers: segmentation works through the affine."""
    vol, truth, model, _ = phantoms[3]
    data = np.ascontiguousarray(np.transpose(vol.data[::-1], (0, 2, 1)))
    flip = np.eye(4)
    flip[0, 0], flip[0, 3] = -1.0, vol.shape[0] - 1
    swap = np.eye(4)[[0, 2, 1, 3]]
    affine = vol.affine @ flip @ swap  # new (i, j, k) -> old index -> RAS
    other = Volume.from_array(data, affine)
    m2, r2 = segment_volume(other)
    err = match_markers(np.asarray(truth["markers_mm"]), m2.markers_mm)
    assert err.max() <= 0.2
    assert signed_volume_mm3(m2.surface) > 0
    assert np.linalg.norm(m2.lesions[0].centroid_mm - model.lesions[0].centroid_mm) < 0.05


def test_constant_volume_is_an_error():
    vol = Volume.from_array(np.full((40, 40, 40), 7.0, dtype=np.float32), np.eye(4), source="flat.nii")
    with pytest.raises(ValueError, match=r"flat\.nii: constant intensity 7\.0, nothing to segment"):
        segment_volume(vol)


@pytest.mark.parametrize(
    "kwargs, match",
    [
        (
            {"marker_diameter_mm": (5.0, 3.0)},
            r"marker_diameter_mm: expected \(min, max\) with 0 < min < max mm, got \(5\.0, 3\.0\)",
        ),
        (
            {"marker_threshold": float("nan")},
            r"marker_threshold: expected a finite intensity or None, got nan",
        ),
        ({"marker_min_fill": 1.5}, r"marker_min_fill: expected 0\.\.1, got 1\.5"),
        ({"lesion_seeds_mm": ((1.0, 2.0),)}, r"lesion_seeds_mm: each seed must be 3 finite numbers"),
        ({"max_faces": 10}, r"max_faces: expected >= 100, got 10"),
    ],
)
def test_config_validation(kwargs, match):
    with pytest.raises(ValueError, match=match):
        SegmentationConfig(**kwargs)


def test_progress_is_monotonic_and_complete(phantoms):
    vol = phantoms[2][0]
    seen: list[float] = []
    segment_volume(vol, SegmentationConfig(), seen.append)
    assert seen == sorted(seen) and seen[-1] == 1.0 and len(seen) >= 5


def test_markers_touching_the_skin_still_found_and_accurate():
    """No capsule wall (bright core directly on the skin): the air shell test and the weighted centroid hold."""
    vol, truth = make_phantom(1, marker_gap_mm=0.0, **SMALL)
    model, _ = segment_volume(vol, SegmentationConfig(surface=False))
    err = match_markers(np.asarray(truth["markers_mm"]), model.markers_mm)
    assert len(model.markers_mm) == len(truth["markers_mm"]) and err.max() <= 0.2


def test_two_level_real_nifti_needs_manual_thresholds():
    """nibabel's standard.nii.gz holds too few grey levels for the 3-class Otsu: a named, actionable error."""
    import os

    from nibabel.testing import data_path

    from mri.volume import load_volume

    vol = load_volume(os.path.join(data_path, "standard.nii.gz"))
    with pytest.raises(
        ValueError, match=r"standard\.nii\.gz: cannot split the intensities into 3 classes .* set body"
    ):
        segment_volume(vol)


def test_real_head_scan_runs_and_finds_no_markers():
    """nibabel's anatomical.nii (a real head MRI, no skin markers): no false markers, a mesh, no crash."""
    import os

    from nibabel.testing import data_path

    from mri.volume import load_volume

    model, report = segment_volume(load_volume(os.path.join(data_path, "anatomical.nii")))
    assert len(model.markers_mm) == 0 and len(report.rejected) > 0
    assert all(r.reason for r in report.rejected)
    assert model.surface is not None and signed_volume_mm3(model.surface) > 0
