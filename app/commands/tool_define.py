"""`breastnav tool-define FRAMES_DIR --calib CALIB.json --out TOOL.json`: a tool file from a recording of the tool.

The tool is held still in several poses in front of the stereo camera (FRAMES_DIR: left*/right* image pairs, as
`track` reads them). Each frame's markers are triangulated with the default detector and matcher; frames with
exactly four unflagged points are kept. Every frame's four points are fitted (Kabsch, over the 24 labellings) onto
the first frame's, and the geometry is the mean in that common frame, refitted twice onto the mean; the residual
per frame says how still the tool was and how rigid the markers are. The tool frame: origin at the markers'
centroid, axes the principal axes of the markers (largest spread first; marker 0 on the positive side of x and y).
The geometry is checked like every tool file (distinct segment lengths, no symmetry).

The tip: `--pivot POSES` (a pivot recording: a folder of image pairs of the tool swung about its resting tip, tracked
with the new geometry, or 4x4 pose files as `breastnav pivot` reads, in the new tool frame), or `--tip-mm X Y Z` (in
the new tool frame, printed with the markers). Without either the tip is unknown: TOOL.json gets the markers only
(tip_mm and axis left out, so it does not load as a tool until they are added) and a message says so.
"""

from __future__ import annotations

import argparse
import itertools
import math
from pathlib import Path

import numpy as np

from app.commands._args import (
    existing_dir,
    existing_file,
    existing_path,
    finite_float,
    info,
    positive_float,
    print_json,
)

_PERMS = np.array(list(itertools.permutations(range(4))))


def add_arguments(parser: argparse.ArgumentParser) -> None:
    arg = parser.add_argument
    arg(
        "frames",
        metavar="FRAMES_DIR",
        type=existing_dir,
        help="left*/right* image pairs of the tool held still",
    )
    arg("--calib", type=existing_file, required=True, help="stereo calibration CALIB.json (mm)")
    arg("--out", type=Path, required=True, help="tool file to write (JSON, mm)")
    arg("--name", default="tool", help="the tool's name in the file")
    tip = parser.add_mutually_exclusive_group()
    tip.add_argument(
        "--pivot",
        type=existing_path,
        default=None,
        metavar="POSES",
        help="pivot recording: a folder of image pairs of the tool swung about its tip, or 4x4 pose files",
    )
    tip.add_argument(
        "--tip-mm",
        type=finite_float,
        nargs=3,
        default=None,
        metavar=("X", "Y", "Z"),
        help="tip in the tool frame, mm",
    )
    arg(
        "--axis",
        type=finite_float,
        nargs=3,
        default=None,
        metavar=("X", "Y", "Z"),
        help="needle direction hub -> tip in the tool frame (default: from the markers' centroid to the tip)",
    )
    arg("--needle-length-mm", type=positive_float, default=100.0, help="needle length, mm")
    arg(
        "--marker-radius-mm",
        type=positive_float,
        default=None,
        help="marker sphere radius, mm (default: 6.5)",
    )
    arg(
        "--max-residual-mm",
        type=positive_float,
        default=0.5,
        help="frames whose points fit the mean geometry worse than this (RMS, mm) are left out",
    )


def _fit_onto(reference: np.ndarray, points: np.ndarray) -> tuple[np.ndarray, float]:
    """The labelling of `points` (4, 3) and rigid fit onto `reference` (4, 3) with the least RMS: (points
    reordered and moved into the reference's frame, RMS residual mm)."""
    from tracking.geometry import kabsch

    best: tuple[float, np.ndarray] | None = None
    for perm in _PERMS:
        R, t, rms = kabsch(reference, points[perm])  # noqa: N806
        if best is None or rms < best[0]:
            best = (rms, points[perm] @ R.T + t)
    return best[1], float(best[0])


def tool_frame(markers_mm: np.ndarray) -> np.ndarray:
    """(4, 3) markers expressed in the tool frame defined in the module docstring."""
    m = np.asarray(markers_mm, dtype=np.float64)
    c = m - m.mean(axis=0)
    _, _, vt = np.linalg.svd(c)
    axes = vt.copy()
    for i in (0, 1):
        if (c[0] @ axes[i]) < 0:
            axes[i] = -axes[i]
    axes[2] = np.cross(axes[0], axes[1])
    return c @ axes.T


def average_geometry(
    frames: list[np.ndarray], *, max_residual_mm: float
) -> tuple[np.ndarray, np.ndarray, list[int]]:
    """Mean marker geometry of several frames' four points (each (4, 3), any labelling).

    Returns:
        (markers (4, 3) in the tool frame, per-frame RMS residual onto it (mm), indices of the frames used).
    """
    ref = frames[0]
    mean = ref
    used = list(range(len(frames)))
    residuals = np.zeros(len(frames))
    for _ in range(3):
        fitted, res = zip(*(_fit_onto(mean, f) for f in frames), strict=True)
        residuals = np.asarray(res)
        used = [i for i, r in enumerate(residuals) if r <= max_residual_mm]
        if not used:
            raise ValueError(
                f"frames: no frame's markers fit the others within --max-residual-mm {max_residual_mm:g} "
                f"(residuals {np.round(residuals, 2).tolist()} mm); was the tool held still, the same 4 markers?"
            )
        mean = np.mean([fitted[i] for i in used], axis=0)
    return tool_frame(mean), residuals, used


def _four_points(rig, left, right) -> np.ndarray | None:
    from tracking.blobs import detect_blobs
    from tracking.stereo import match_and_triangulate

    pts = match_and_triangulate(rig, detect_blobs(left), detect_blobs(right))
    good = pts.points_mm[~pts.flagged]
    return good if len(good) == 4 else None


def _read_frames(folder: Path, rig) -> tuple[list[np.ndarray], int]:
    from app.commands.locate import read_gray
    from tracking.calibration import find_image_pairs

    out, n = [], 0
    for _, lp, rp in find_image_pairs(folder):
        n += 1
        left, right = read_gray(lp), read_gray(rp)
        w, h = (int(v) for v in rig.calib.image_size)
        for path, img in ((lp, left), (rp, right)):
            if img.shape != (h, w):
                raise ValueError(
                    f"{path}: image is {img.shape[1]}x{img.shape[0]} px, the calibration is {w}x{h}"
                )
        pts = _four_points(rig, left, right)
        if pts is not None:
            out.append(pts)
    return out, n


def _pivot_tip(path: Path, rig, markers: np.ndarray) -> tuple[np.ndarray, dict]:
    """The tip (tool frame) from a pivot recording: image pairs tracked with `markers`, or pose files."""
    from tracking.calibration import find_image_pairs
    from tracking.geometry import homogeneous, kabsch
    from tracking.pivot import load_poses, pivot_calibration

    try:
        has_pairs = path.is_dir() and bool(find_image_pairs(path))
    except ValueError:
        has_pairs = False
    if has_pairs:
        frames, n = _read_frames(path, rig)
        poses = []
        for pts in frames:
            best = None
            for perm in _PERMS:
                R, t, rms = kabsch(pts[perm], markers)  # noqa: N806  camera <- tool
                if best is None or rms < best[0]:
                    best = (rms, homogeneous(R, t))
            if best[0] <= 1.0:
                poses.append(best[1])
        if len(poses) < 3:
            raise ValueError(
                f"--pivot {path}: the tool was found in {len(poses)} of {n} frames, expected >= 3"
            )
        poses = np.array(poses)
    else:
        poses = load_poses(path)
    result = pivot_calibration(poses, method="ransac" if len(poses) >= 8 else "lstsq")
    return np.asarray(result.tip_offset_mm, dtype=np.float64), {
        "poses": int(len(poses)),
        "used": int(result.n_inliers),
        "rms_mm": float(result.rms_mm),
        "pivot_mm": np.asarray(result.pivot_mm),
    }


def run(args: argparse.Namespace) -> int:
    import json

    from tracking.calibration import load_calibration
    from tracking.stereo import StereoRig
    from tracking.tool import ToolDefinition, check_geometry, save_tool, segment_lengths

    rig = StereoRig.from_calibration(load_calibration(args.calib))
    frames, n_frames = _read_frames(args.frames, rig)
    if len(frames) < 2:
        raise ValueError(
            f"{args.frames}: expected at least 2 frames with exactly 4 markers seen, got {len(frames)} of {n_frames}"
        )
    markers, residuals, used = average_geometry(frames, max_residual_mm=args.max_residual_mm)
    check_geometry(markers, min_segment_gap_mm=3.0, symmetry_tolerance_mm=2.0)
    info(
        f"tool-define: {len(used)} of {n_frames} frames used ({len(frames)} with 4 markers), residual RMS "
        f"{float(np.sqrt(np.mean(residuals[used] ** 2))):.3f} mm; segments "
        + ", ".join(f"{v:.2f}" for v in np.sort(segment_lengths(markers)))
        + " mm"
    )
    tip, pivot_info = None, None
    if args.pivot is not None:
        tip, pivot_info = _pivot_tip(args.pivot, rig, markers)
        info(
            f"tool-define: tip from the pivot recording, RMS {pivot_info['rms_mm']:.3f} mm over {pivot_info['used']} poses"
        )
    elif args.tip_mm is not None:
        tip = np.asarray(args.tip_mm, dtype=np.float64)
    doc: dict
    args.out.parent.mkdir(parents=True, exist_ok=True)
    if tip is None:
        doc = {"format": "breastnav-tool", "version": 1, "name": args.name, "markers_mm": markers.tolist()}
        if args.marker_radius_mm is not None:
            doc["marker_radius_mm"] = args.marker_radius_mm
        args.out.write_text(json.dumps(doc, indent=2) + "\n")
        info(
            f"tool-define: tip unknown: {args.out} has the markers only (no tip_mm, axis), so it is not a usable "
            "tool file yet; rerun with --pivot POSES (a pivot recording) or --tip-mm X Y Z"
        )
    else:
        if args.axis is not None:
            axis = np.asarray(args.axis, dtype=np.float64)
        else:
            axis = tip - markers.mean(axis=0)
            info("tool-define: axis taken from the markers' centroid to the tip (give --axis to set it)")
        norm = float(np.linalg.norm(axis))
        if not math.isfinite(norm) or norm == 0:
            raise ValueError(f"--axis: expected a non-zero direction, got {axis.tolist()}")
        kwargs = {} if args.marker_radius_mm is None else {"marker_radius_mm": args.marker_radius_mm}
        tool = ToolDefinition(
            name=args.name,
            markers_mm=markers,
            tip_mm=tip,
            axis=axis / norm,
            needle_length_mm=args.needle_length_mm,
            pivot_mm=tip - args.needle_length_mm * axis / norm,
            **kwargs,
        )
        save_tool(tool, args.out)
    print_json(
        {
            "out": str(args.out),
            "markers_mm": markers,
            "segment_lengths_mm": segment_lengths(markers),
            "frames": n_frames,
            "frames_with_four_markers": len(frames),
            "frames_used": len(used),
            "residual_mm": residuals,
            "tip_mm": tip,
            "pivot": pivot_info,
        }
    )
    return 0
