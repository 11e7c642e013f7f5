"""`breastnav segment SCAN --out MODEL.json`: markers, lesions and skin surface from an MRI.

SCAN is a NIfTI file (.nii/.nii.gz), a folder holding one DICOM series, or one DICOM slice.
"""

from __future__ import annotations

import argparse
from pathlib import Path

import numpy as np

from app.commands._args import (
    existing_path,
    finite_float,
    info,
    non_negative_int,
    positive_float,
    positive_int,
    print_json,
)
from app.commands.progress import progress_bar


def add_arguments(parser: argparse.ArgumentParser) -> None:
    arg = parser.add_argument
    arg("scan", type=existing_path, metavar="SCAN", help="NIfTI file, DICOM series folder or DICOM file")
    arg(
        "--out",
        type=Path,
        required=True,
        metavar="MODEL.json",
        help="model file to write (the surface mesh goes beside it as <stem>.surface.ply)%(default).0s",
    )
    thresholds = (
        ("marker", "marker intensity", "upper 3-class Otsu threshold"),
        ("body", "air/tissue intensity", "lower 3-class Otsu threshold"),
        ("lesion", "lesion intensity", "halfway tissue -> marker threshold"),
    )
    for name, what, default in thresholds:
        arg(
            f"--{name}-threshold",
            type=finite_float,
            default=None,
            metavar="X",
            help=f"{what} threshold, scan units (default: {default})%(default).0s",
        )
    diameters = (
        ("marker", (3.0, 15.0), "accepted marker diameters, mm"),
        ("lesion", (4.0, 40.0), "diameters of automatically found lesions, mm"),
    )
    for name, default, text in diameters:
        arg(
            f"--{name}-diameter-mm",
            type=positive_float,
            nargs=2,
            default=default,
            metavar=("MIN", "MAX"),
            help=text,
        )
    arg(
        "--lesion-seed-mm",
        type=finite_float,
        nargs=3,
        action="append",
        default=None,
        metavar=("X", "Y", "Z"),
        help="seed point of a lesion, scanner RAS mm (repeatable; replaces automatic detection)%(default).0s",
    )
    arg("--max-faces", type=positive_int, default=50_000, help="face budget of the skin mesh")
    arg("--surface-voxel-mm", type=positive_float, default=2.0, help="grid size used to mesh the skin, mm")
    arg("--no-surface", action="store_true", help="skip the skin mesh%(default).0s")
    arg("--frame", type=non_negative_int, default=0, help="volume index of a 4-D NIfTI (0-based)")
    arg("--json", action="store_true", help="print a JSON summary on stdout%(default).0s")


def run(args: argparse.Namespace) -> int:
    from mri.model import save_model
    from mri.segment import SegmentationConfig, segment_volume
    from mri.volume import load_volume

    verbose = bool(getattr(args, "verbose", False))
    config = SegmentationConfig(
        body_threshold=args.body_threshold,
        marker_threshold=args.marker_threshold,
        marker_diameter_mm=tuple(args.marker_diameter_mm),
        lesion_threshold=args.lesion_threshold,
        lesion_diameter_mm=tuple(args.lesion_diameter_mm),
        lesion_seeds_mm=tuple(tuple(s) for s in (args.lesion_seed_mm or ())),
        surface=not args.no_surface,
        surface_voxel_mm=args.surface_voxel_mm,
        max_faces=args.max_faces,
    )
    out = Path(args.out)
    if out.exists() and out.is_dir():
        raise ValueError(f"{out}: --out must be a file path (MODEL.json), got a folder")
    with progress_bar("loading") as cb:
        volume = load_volume(args.scan, cb, frame=args.frame)
    with progress_bar("segmenting") as cb:
        model, report = segment_volume(volume, config, cb)
    info(f"segment: {args.scan} {tuple(volume.shape)} voxels of {np.round(volume.spacing_mm, 3).tolist()} mm")
    for line in report.summary_lines(verbose=verbose):
        info(f"segment: {line}")
    if len(model.markers_mm) == 0:
        raise ValueError(
            f"{args.scan}: no skin markers found (marker threshold {report.thresholds['marker']:.4g}, "
            f"diameters {config.marker_diameter_mm[0]:g}-{config.marker_diameter_mm[1]:g} mm, "
            f"{len(report.rejected)} candidates rejected); adjust --marker-threshold / --marker-diameter-mm (see -v)"
        )
    if len(model.markers_mm) < 3:
        info(f"segment: warning: only {len(model.markers_mm)} marker(s); registration needs at least 3")
    path = save_model(model, out)
    info(
        f"segment: wrote {path}"
        + (f" and {path.with_name(path.stem + '.surface.ply')}" if model.surface else "")
    )
    if args.json:
        print_json(
            {
                "model": str(path),
                "markers_mm": model.markers_mm,
                "marker_radii_mm": model.marker_radii_mm,
                "lesions": [
                    {"name": les.name, "centroid_mm": les.centroid_mm, "volume_mm3": les.volume_mm3}
                    for les in model.lesions
                ],
                "rejected": [
                    {
                        "kind": r.kind,
                        "centroid_mm": r.centroid_mm,
                        "volume_mm3": r.volume_mm3,
                        "reason": r.reason,
                    }
                    for r in report.rejected
                ],
                "thresholds": report.thresholds,
                "surface_faces": report.surface_faces,
                "stage_ms": report.stage_ms,
            }
        )
    return 0
