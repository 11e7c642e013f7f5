"""`breastnav phantom OUT_DIR`: write a synthetic breast-phantom MRI (scan.nii.gz) and its ground truth."""

from __future__ import annotations

import argparse
import json
from pathlib import Path

import numpy as np

from app.commands import _args
from app.commands.progress import progress_bar


def add_arguments(parser: argparse.ArgumentParser) -> None:
    arg = parser.add_argument
    arg("out_dir", type=Path, metavar="OUT_DIR", help="folder to write scan.nii.gz and truth.json")
    arg("--seed", type=_args.non_negative_int, default=0, help="random seed (same seed, same phantom)")
    arg("--markers", type=_args.positive_int, default=9, help="number of skin markers (3-12)")
    arg("--lesions", type=_args.non_negative_int, default=1, help="number of internal lesions (0-4)")
    arg(
        "--shape",
        type=_args.positive_int,
        nargs=3,
        default=(256, 256, 160),
        metavar=("I", "J", "K"),
        help="volume size in voxels along x (R), y (A), z (S)",
    )
    arg("--spacing-mm", type=_args.positive_float, default=1.0, help="isotropic voxel size, mm")
    arg(
        "--marker-gap-mm",
        type=_args.non_negative_float,
        default=2.0,
        help="MRI-invisible capsule wall between each marker's bright core and the skin, mm",
    )
    arg(
        "--no-distractors",
        action="store_true",
        help="leave out the bright non-marker objects (bead, tube, pad) that segmentation must reject%(default).0s",
    )
    arg("--json", action="store_true", help="print the truth as JSON on stdout%(default).0s")


def run(args: argparse.Namespace) -> int:
    import nibabel as nib

    from mri.phantom import make_phantom

    out = Path(args.out_dir)
    if out.exists() and not out.is_dir():
        raise ValueError(f"{out}: OUT_DIR exists and is not a folder")
    with progress_bar("phantom", enabled=not args.json) as cb:
        volume, truth = make_phantom(
            args.seed,
            n_markers=args.markers,
            n_lesions=args.lesions,
            shape=tuple(args.shape),
            spacing_mm=args.spacing_mm,
            distractors=not args.no_distractors,
            marker_gap_mm=args.marker_gap_mm,
        )
        cb(0.7)
        out.mkdir(parents=True, exist_ok=True)
        img = nib.Nifti1Image(np.round(volume.data).astype(np.int16), volume.affine)
        img.header.set_xyzt_units("mm")
        img.set_qform(volume.affine, code=1)  # scanner RAS
        img.set_sform(volume.affine, code=1)
        nib.save(img, str(out / "scan.nii.gz"))
    (out / "truth.json").write_text(json.dumps(truth, indent=2) + "\n")
    _args.info(
        f"phantom: seed {args.seed}, {len(truth['markers_mm'])} markers, {len(truth['lesions'])} lesion(s), "
        f"shape {tuple(volume.shape)} -> {out / 'scan.nii.gz'}, {out / 'truth.json'}"
    )
    if args.json:
        _args.print_json(truth)
    return 0
