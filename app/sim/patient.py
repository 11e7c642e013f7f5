"""The simulated patient: the phantom breast's ground truth, its MRI, and the model the navigation uses.

One builder for every part that needs a simulated patient (the demo, the study, the bench, the tests):
`phantom_patient` makes the phantom (`mri.phantom`) and either segments its MRI for real (what `breastnav
segment` would give) or takes its truth as a perfect segmentation (fast, for tests and benchmarks that are not
about segmentation), with the breast's skin as an analytic surface mesh.
"""

from __future__ import annotations

import dataclasses
import json
import math
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from mri.model import Lesion, Mesh, PatientModel
from tracking.sim.tissue import DEFAULT_BODY, BreastBody


@dataclass(frozen=True)
class Patient:
    """A simulated patient.

    Attributes:
        model: what the navigation uses (MODEL.json's content), scanner RAS mm.
        truth: the phantom's ground truth (`mri.phantom` truth dict: markers_mm, marker_radii_mm, lesions, body).
        volume: the phantom's MRI (`mri.volume.Volume`), when it was synthesised.
    """

    model: PatientModel
    truth: dict[str, Any]
    volume: Any = None

    @property
    def body(self) -> BreastBody:
        """The breast shape the tissue models act on."""
        return BreastBody.from_phantom(self.truth["body"]) if "body" in self.truth else DEFAULT_BODY


def breast_surface(body: BreastBody = DEFAULT_BODY, *, n_vertices: int = 2000) -> Mesh:
    """Triangulated skin of the breast's anterior hemi-ellipsoid (polar angle 0..90 deg), ~n_vertices vertices,
    faces counter-clockwise seen from outside."""
    rings = max(4, int(math.sqrt(n_vertices / 2)))
    per = max(8, 2 * rings)
    verts = [body.skin_point(body.anterior)[0]]
    e2 = body.anterior
    helper = np.array([0.0, 0.0, 1.0]) if abs(e2[2]) < 0.9 else np.array([1.0, 0.0, 0.0])
    e1 = np.cross(e2, helper)
    e1 /= np.linalg.norm(e1)
    e3 = np.cross(e1, e2)
    for i in range(1, rings + 1):
        u = 0.5 * math.pi * i / rings
        for j in range(per):
            v = 2 * math.pi * j / per
            d = math.sin(u) * math.cos(v) * e1 + math.cos(u) * e2 + math.sin(u) * math.sin(v) * e3
            verts.append(body.skin_point(d * body.semi_axes_mm)[0])
    faces = [[0, 1 + j, 1 + (j + 1) % per] for j in range(per)]
    for i in range(rings - 1):
        a, b = 1 + i * per, 1 + (i + 1) * per
        for j in range(per):
            j1 = (j + 1) % per
            faces.append([a + j, b + j, b + j1])
            faces.append([a + j, b + j1, a + j1])
    mesh = Mesh(np.array(verts), np.array(faces))
    # Orient outwards (the ring order depends on the handedness of e1, e3).
    v, f = mesh.vertices_mm, mesh.faces
    n = np.cross(v[f[:, 1]] - v[f[:, 0]], v[f[:, 2]] - v[f[:, 0]])
    if float(np.sum(n * (v[f].mean(axis=1) - body.centre_mm))) < 0:
        mesh = Mesh(v, f[:, ::-1])
    return mesh


def model_from_truth(truth: dict[str, Any], *, surface_vertices: int | None = 2000) -> PatientModel:
    """The phantom's truth as a perfect segmentation (markers, lesions, the analytic skin surface)."""
    markers = np.asarray(truth["markers_mm"], float)
    body = BreastBody.from_phantom(truth["body"]) if "body" in truth else DEFAULT_BODY
    return PatientModel(
        markers_mm=markers,
        lesions=tuple(
            Lesion(
                name=les.get("name", f"L{k + 1}"),
                centroid_mm=np.asarray(les["centroid_mm"], float),
                volume_mm3=4.0 / 3.0 * math.pi * float(les.get("radius_mm", 4.0)) ** 3,
            )
            for k, les in enumerate(truth["lesions"])
        ),
        surface=None if surface_vertices is None else breast_surface(body, n_vertices=surface_vertices),
        marker_radii_mm=np.broadcast_to(
            np.asarray(truth.get("marker_radii_mm", 4.0), float), (len(markers),)
        ).copy(),
        provenance={"source": "phantom ground truth (perfect segmentation)", "seed": truth.get("seed")},
    )


def phantom_patient(
    seed: int = 0,
    *,
    n_markers: int = 9,
    n_lesions: int = 1,
    segment: bool = True,
    surface_vertices: int = 2000,
    segmentation: Any = None,
    progress: Any = None,
) -> Patient:
    """The built-in phantom as a patient.

    Args:
        seed: phantom seed (`mri.phantom.make_phantom`).
        n_markers, n_lesions: as `make_phantom`.
        segment: synthesise the MRI and segment it for real (`mri.segment`); False: the truth is the model
            (no volume, ~20x faster), with an analytic skin mesh of `surface_vertices`.
        segmentation: an `mri.segment.SegmentationConfig` (default settings when None).
        progress: callback(fraction) for the segmentation.
    """
    from mri import phantom

    if not segment:
        truth = phantom.phantom_truth(seed, n_markers=n_markers, n_lesions=n_lesions)
        return Patient(model_from_truth(truth, surface_vertices=surface_vertices), truth)
    from mri.segment import SegmentationConfig, segment_volume

    volume, truth = phantom.make_phantom(seed, n_markers=n_markers, n_lesions=n_lesions)
    model, _report = segment_volume(volume, segmentation or SegmentationConfig(), progress=progress)
    return Patient(model, truth, volume)


def patient_from_files(truth_path: str | Path, model_path: str | Path | None = None) -> Patient:
    """A patient from a `breastnav phantom` truth.json and, optionally, its segmented MODEL.json (default: the
    truth as a perfect segmentation)."""
    truth = json.loads(Path(truth_path).read_text())
    if not isinstance(truth, dict) or "markers_mm" not in truth or not truth.get("lesions"):
        raise ValueError(f"{truth_path}: expected a phantom truth.json with markers_mm and lesions")
    if model_path is not None:
        from mri.model import load_model

        return Patient(load_model(model_path), truth)
    return Patient(model_from_truth(truth), truth)


def farthest_point_subset(points: np.ndarray, n: int) -> np.ndarray:
    """Indices of `n` well-spread points (greedy farthest-point sampling from the point nearest the centroid).

    Args:
        points: (N, 3) mm.
        n: 1 <= n <= N.
    Returns:
        (n,) int indices, sorted.
    """
    pts = np.asarray(points, float)
    if not 1 <= n <= len(pts):
        raise ValueError(f"markers: expected 1..{len(pts)}, got {n}")
    chosen = [int(np.argmin(np.linalg.norm(pts - pts.mean(axis=0), axis=1)))]
    d = np.linalg.norm(pts - pts[chosen[0]], axis=1)
    while len(chosen) < n:
        k = int(np.argmax(d))
        chosen.append(k)
        d = np.minimum(d, np.linalg.norm(pts - pts[k], axis=1))
    return np.array(sorted(chosen))


def with_markers(patient: Patient, n: int | None) -> Patient:
    """The same patient with only `n` well-spread skin markers (a marker-count "what if" on the same breast)."""
    total = len(patient.model.markers_mm)
    if n is None or n == total:
        return patient
    if n > total:
        raise ValueError(f"--markers: the phantom has {total} markers, got {n}")
    idx = farthest_point_subset(patient.model.markers_mm, n)
    model = patient.model
    kwargs: dict[str, Any] = {"markers_mm": np.asarray(model.markers_mm)[idx]}
    if model.marker_radii_mm is not None:
        kwargs["marker_radii_mm"] = np.asarray(model.marker_radii_mm)[idx]
    model = dataclasses.replace(model, **kwargs)
    # The world matches truth markers to model markers by nearest neighbour: keep only the chosen ones.
    t_markers = np.asarray(patient.truth["markers_mm"], float)
    keep = np.argmin(np.linalg.norm(model.markers_mm[:, None, :] - t_markers[None], axis=2), axis=1)
    truth = {**patient.truth, "markers_mm": t_markers[keep].tolist()}
    if truth.get("marker_radii_mm") is not None:
        radii = np.broadcast_to(np.asarray(truth["marker_radii_mm"], float), (len(t_markers),))
        truth["marker_radii_mm"] = radii[keep].tolist()
    return Patient(model, truth, patient.volume)
