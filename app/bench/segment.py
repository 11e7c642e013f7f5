"""Bench section `segment`: end-to-end MRI segmentation of a 256 x 256 x 160 phantom (goal: < 3 s)."""

from __future__ import annotations

import tempfile
import time
from pathlib import Path

import numpy as np

from app.bench import summary


def run(*, repeats: int, seed: int) -> dict:
    """Time loading (NIfTI), thresholds + markers, lesions, surface and the total of `segment_volume`.

    Uses min(repeats, 3) repetitions: one run takes about a second.
    """
    import nibabel as nib

    from mri.phantom import make_phantom
    from mri.segment import segment_volume
    from mri.volume import load_volume

    n = max(1, min(repeats, 3))
    volume, truth = make_phantom(seed)
    stages: dict[str, list[float]] = {}
    with tempfile.TemporaryDirectory() as tmp:
        path = Path(tmp) / "scan.nii.gz"
        nib.save(nib.Nifti1Image(np.round(volume.data).astype(np.int16), volume.affine), str(path))
        for _ in range(n):
            t0 = time.perf_counter()
            loaded = load_volume(path)
            load_ms = (time.perf_counter() - t0) * 1e3
            t0 = time.perf_counter()
            model, report = segment_volume(loaded)
            seg_ms = (time.perf_counter() - t0) * 1e3
            sm = report.stage_ms
            for key, value in (
                ("segment.load_nifti", load_ms),
                ("segment.markers", sm["thresholds"] + sm["components"] + sm["markers"]),
                ("segment.lesions", sm["lesions"]),
                ("segment.surface", sm["surface"]),
                ("segment.total", seg_ms),
                ("segment.total_with_load", load_ms + seg_ms),
            ):
                stages.setdefault(key, []).append(value)
    err = np.linalg.norm(np.asarray(truth["markers_mm"])[:, None] - model.markers_mm[None], axis=2)
    return {
        "stages_ms": {k: summary(np.array(v)) for k, v in stages.items()},
        "segment_volume": {
            "shape": list(volume.shape),
            "markers_true": len(truth["markers_mm"]),
            "markers_found": int(len(model.markers_mm)),
            "max_marker_error_mm": float(err.min(axis=1).max()) if err.size else None,
            "surface_faces": report.surface_faces,
        },
    }
