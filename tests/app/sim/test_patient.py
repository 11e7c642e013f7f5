"""app/sim/patient.py: the one patient builder (segmented phantom or perfect segmentation), marker subsets."""

from __future__ import annotations

import numpy as np
import pytest

from app.sim.patient import breast_surface, farthest_point_subset, phantom_patient, with_markers
from mri.model import PatientModel


def test_perfect_segmentation_is_the_truth_with_an_outward_skin():
    p = phantom_patient(2, n_markers=10, n_lesions=2, segment=False, surface_vertices=800)
    assert isinstance(p.model, PatientModel) and p.volume is None
    np.testing.assert_allclose(p.model.markers_mm, p.truth["markers_mm"])
    assert [les.name for les in p.model.lesions] == [les["name"] for les in p.truth["lesions"]]
    mesh = p.model.surface
    assert 500 < len(mesh.vertices_mm) < 1200
    v, f = mesh.vertices_mm, mesh.faces
    n = np.cross(v[f[:, 1]] - v[f[:, 0]], v[f[:, 2]] - v[f[:, 0]])
    outward = np.einsum("ij,ij->i", n, v[f].mean(axis=1) - p.body.centre_mm)
    assert (outward > 0).mean() > 0.99  # faces counter-clockwise seen from outside


def test_segmented_phantom_matches_its_truth():
    p = phantom_patient(1)
    assert p.volume is not None and len(p.model.markers_mm) == len(p.truth["markers_mm"])
    d = np.linalg.norm(p.model.markers_mm[:, None] - np.asarray(p.truth["markers_mm"])[None], axis=2)
    assert d.min(axis=1).max() < 0.5


def test_with_markers_keeps_the_same_breast():
    p = phantom_patient(3, n_markers=10, segment=False)
    q = with_markers(p, 6)
    assert len(q.model.markers_mm) == 6 and len(q.truth["markers_mm"]) == 6
    assert q.truth["lesions"] == p.truth["lesions"]
    with pytest.raises(ValueError, match="--markers: the phantom has 10 markers, got 11"):
        with_markers(p, 11)
    assert with_markers(p, None) is p


def test_farthest_point_subset_spreads():
    pts = np.array([[0, 0, 0], [1, 0, 0], [10, 0, 0], [0, 10, 0], [0.5, 0.5, 0]], float)
    idx = farthest_point_subset(pts, 3)
    assert len(set(idx.tolist())) == 3 and 2 in idx and 3 in idx


def test_breast_surface_sits_on_the_skin():
    from tracking.sim.tissue import DEFAULT_BODY

    mesh = breast_surface(DEFAULT_BODY, n_vertices=400)
    q = (mesh.vertices_mm - DEFAULT_BODY.centre_mm) / DEFAULT_BODY.semi_axes_mm
    np.testing.assert_allclose(np.linalg.norm(q, axis=1), 1.0, atol=1e-9)
