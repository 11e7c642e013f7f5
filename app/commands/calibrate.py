"""`breastnav calibrate IMAGE_DIR`: chessboard stereo calibration of left*/right* image pairs into CALIB.json."""

from __future__ import annotations

import argparse
import math
from pathlib import Path

from app.commands._args import existing_dir, info, positive_float, print_json
from app.commands.progress import progress_bar
from tracking.calibration import calibrate_folder, parse_board, save_calibration


def _board(text: str) -> tuple[int, int]:
    try:
        return parse_board(text)
    except ValueError as exc:
        raise argparse.ArgumentTypeError(str(exc)) from None


def add_board_arguments(parser: argparse.ArgumentParser) -> None:
    """--board and --square-mm: the chessboard, for `calibrate` and `capture-calib`."""
    parser.add_argument(
        "--board",
        type=_board,
        default="9x6",
        metavar="COLSxROWS",
        help="inner corners of the chessboard (squares minus one per side), e.g. 9x6",
    )
    parser.add_argument("--square-mm", type=positive_float, default=25.0, help="chessboard square size, mm")


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument(
        "image_dir",
        type=existing_dir,
        metavar="IMAGE_DIR",
        help="folder of chessboard image pairs left<S>.<ext> / right<S>.<ext> (matched by suffix S)",
    )
    add_board_arguments(parser)
    parser.add_argument(
        "--out", type=Path, default=Path("CALIB.json"), help="output file (.json, or .yml/.xml for OpenCV)"
    )
    parser.add_argument(
        "--drop-views",
        nargs="+",
        default=[],
        metavar="VIEW",
        help="leave these views out (suffix such as 02, or a file name such as left02.jpg), e.g. after seeing "
        "their per-view error",
    )


def run(args: argparse.Namespace) -> int:
    with progress_bar("finding corners") as cb:
        result = calibrate_folder(
            args.image_dir,
            board=args.board,
            square_mm=args.square_mm,
            drop_views=args.drop_views,
            progress=cb,
        )
    calib = result.calibration
    args.out.parent.mkdir(parents=True, exist_ok=True)
    save_calibration(calib, args.out)
    worst = max(
        zip(calib.views, calib.per_view_px, strict=True), key=lambda v: float(max(v[1])), default=(None, None)
    )
    info(
        f"calibrate: {len(calib.views)} views, RMS {calib.rms_px:.3f} px (left {calib.rms_left_px:.3f}, right "
        f"{calib.rms_right_px:.3f}), baseline {calib.baseline_mm:.2f} mm"
        + (f"; worst view {worst[0]} ({max(worst[1]):.3f} px)" if worst[0] is not None else "")
        + f" -> {args.out}"
    )
    for view, reason in result.skipped.items():
        info(f"calibrate: view {view} not used: {reason}")
    print_json(
        {
            "out": str(args.out),
            "image_size": list(calib.image_size),
            "board": calib.board,
            "n_views": len(calib.views),
            "rms_px": calib.rms_px,
            "rms_left_px": calib.rms_left_px,
            "rms_right_px": calib.rms_right_px,
            "single_camera_rms_px": result.initial_rms_px,
            "baseline_mm": calib.baseline_mm,
            "focal_px": {"left": float(calib.K_left[0, 0]), "right": float(calib.K_right[0, 0])},
            "per_view": [
                {"view": v, "left_px": float(e[0]), "right_px": float(e[1])}
                for v, e in zip(calib.views, calib.per_view_px, strict=True)
            ],
            "skipped": [{"view": v, "reason": r} for v, r in result.skipped.items()],
        }
    )
    return 0 if math.isfinite(calib.rms_px) else 1
