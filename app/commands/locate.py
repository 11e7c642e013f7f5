"""`breastnav locate`: 3-D markers (and, with a model and tool, the labels, tool pose and lesion) in one pair."""

from __future__ import annotations

import argparse
from pathlib import Path

import cv2
import numpy as np

from app.commands._args import existing_file, info, non_negative_float, print_json


def add_pipeline_arguments(parser: argparse.ArgumentParser) -> None:
    """Options shared by `locate` and `track`."""
    from tracking.registration import REGISTRATION_MODES

    parser.add_argument(
        "--calib", type=existing_file, required=True, help="stereo calibration CALIB.json (mm)"
    )
    parser.add_argument("--model", type=existing_file, default=None, help="patient model MODEL.json (MRI mm)")
    parser.add_argument(
        "--tool",
        type=existing_file,
        default=None,
        help="needle tool file (JSON, mm); default: the shipped one",
    )
    parser.add_argument(
        "--registration",
        choices=REGISTRATION_MODES,
        default="tps",
        help="breast registration MRI -> camera (fem needs the model's tetrahedral mesh; TPS is used without it)",
    )
    parser.add_argument(
        "--labelling",
        choices=["production", "paper-distance", "paper-permutation"],
        default="production",
        help="breast-marker labelling method",
    )
    parser.add_argument(
        "--tps-smoothing", type=non_negative_float, default=0.0, help="TPS smoothing lambda (0 = interpolate)"
    )
    parser.add_argument(
        "--fle-mm",
        type=non_negative_float,
        default=0.3,
        help="marker localisation error for the expected error (mm)",
    )
    parser.add_argument(
        "--threshold",
        type=int,
        default=None,
        help="a fixed blob threshold 0..255 (default: each region cut at half its own height, automatically)",
    )


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("left", metavar="LEFT", type=existing_file, help="left IR image (8-bit grey)")
    parser.add_argument("right", metavar="RIGHT", type=existing_file, help="right IR image (8-bit grey)")
    add_pipeline_arguments(parser)


def read_gray(path: Path) -> np.ndarray:
    """An image file as (H, W) uint8; errors name the file."""
    img = cv2.imread(str(path), cv2.IMREAD_UNCHANGED)
    if img is None:
        raise ValueError(f"{path}: not a readable image")
    if img.ndim == 3:
        img = cv2.cvtColor(img, cv2.COLOR_BGR2GRAY if img.shape[2] == 3 else cv2.COLOR_BGRA2GRAY)
    if img.dtype != np.uint8:
        if img.dtype == np.uint16:
            img = (img >> 8).astype(np.uint8)
        else:
            raise ValueError(f"{path}: expected an 8- or 16-bit image, got {img.dtype}")
    return img


def build_pipeline(args: argparse.Namespace):
    """(PipelineContext, PipelineConfig) from the shared options."""
    from app.runtime.tracker import pipeline_context
    from mri.model import load_model
    from tracking.blobs import BlobConfig
    from tracking.calibration import load_calibration
    from tracking.pipeline import PipelineConfig
    from tracking.tool import DEFAULT_TOOL_PATH, load_tool

    calib = load_calibration(args.calib)
    model = load_model(args.model) if args.model is not None else None
    tool = load_tool(args.tool if args.tool is not None else DEFAULT_TOOL_PATH)
    blobs = (
        BlobConfig()
        if args.threshold is None
        else BlobConfig(threshold_mode="fixed", threshold=args.threshold)
    )
    config = PipelineConfig(
        blobs=blobs,
        labelling_method=args.labelling,
        registration=args.registration,
        tps_smoothing=args.tps_smoothing,
        fle_mm=args.fle_mm,
        warp_surface=False,
    )
    return pipeline_context(calib, model, tool, registrations=(args.registration,)), config


def check_size(img: np.ndarray, context, path: Path) -> None:
    w, h = (int(s) for s in context.rig.calib.image_size)
    if img.shape != (h, w):
        raise ValueError(f"{path}: image is {img.shape[1]}x{img.shape[0]} px, the calibration is {w}x{h}")


def run(args: argparse.Namespace) -> int:
    from app.recording.payloads import frame_result_payload
    from tracking.pipeline import process_frame

    context, config = build_pipeline(args)
    left, right = read_gray(args.left), read_gray(args.right)
    check_size(left, context, args.left)
    check_size(right, context, args.right)
    result, _ = process_frame(left, right, context=context, config=config, state=None)
    doc = frame_result_payload(result, decimals=4)
    if context.model is None:
        for key in (
            "labels",
            "markers",
            "missing",
            "spurious",
            "confidence",
            "reacquired",
            "registration",
            "lesions",
        ):
            doc.pop(key, None)
    info(
        f"locate: {len(result.points.points_mm)} points, tool {'found' if result.tool else 'not found'}"
        + (
            f", {int(np.sum(result.labels >= 0))}/{len(result.labels)} markers"
            if context.model is not None
            else ""
        )
    )
    print_json(doc)
    return 0
