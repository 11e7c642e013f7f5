"""`breastnav pivot`: pivot-calibrate a tool tip from tracked 4x4 poses."""

from __future__ import annotations

import argparse

from app.commands._args import existing_path, info, positive_float, positive_int, print_json
from tracking.pivot import load_poses, pivot_calibration


def add_arguments(parser: argparse.ArgumentParser) -> None:
    arg = parser.add_argument
    arg(
        "poses",
        metavar="POSES",
        type=existing_path,
        help="a folder of text files with one 4x4 pose matrix each (name order), or one file of stacked 4x4 "
        "matrices; row-major, translation in mm",
    )
    arg("--method", choices=["lstsq", "ransac"], default="lstsq", help="algebraic least squares, or RANSAC")
    arg(
        "--threshold-mm",
        type=positive_float,
        default=4.0,
        help="RANSAC inlier threshold on the 3-D residual (mm)",
    )
    arg("--iterations", type=positive_int, default=200, help="RANSAC minimal samples tried")
    arg("--seed", type=int, default=0, help="RANSAC random seed")


def run(args: argparse.Namespace) -> int:
    poses = load_poses(args.poses)
    result = pivot_calibration(
        poses, method=args.method, threshold_mm=args.threshold_mm, iterations=args.iterations, seed=args.seed
    )
    info(
        f"pivot: {result.n_inliers}/{result.n_poses} poses used, RMS residual {result.rms_mm:.3f} mm "
        f"(per axis {result.rms_axis_mm:.3f} mm)"
    )
    print_json(
        {
            "tip_offset_mm": result.tip_offset_mm,
            "pivot_mm": result.pivot_mm,
            "rms_mm": result.rms_mm,
            "rms_axis_mm": result.rms_axis_mm,
            "method": result.method,
            "n_poses": result.n_poses,
            "n_inliers": result.n_inliers,
        }
    )
    return 0
