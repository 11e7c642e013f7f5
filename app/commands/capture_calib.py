"""`breastnav capture-calib OUT_DIR`: chessboard pairs from a live stereo camera into the folder `calibrate` reads.

Frames come from a camera (`--camera DEVICE`, one side-by-side stream or `--camera-right` for two) or a recording
(`--frames DIR`: image pairs or a left/right video pair, as `run` plays them). A pair is kept when the board's inner
corners are found in both images and the board has moved at least `--min-move-px` since every pair kept so far
(so the views differ); it is written as OUT_DIR/leftNN.png and rightNN.png. After each kept pair the command prints
how much of each image the board's corners have covered (a grid of 8 x 6 cells) and, from the third pair on, the
running stereo RMS of a calibration of the pairs so far. It stops after `--pairs` pairs, at the end of a recording,
or after `--max-frames`; OUT_DIR/coverage.png shows the covered cells of both images; the summary is JSON on
stdout. Then: `breastnav calibrate OUT_DIR`.
"""

from __future__ import annotations

import argparse
import math
from pathlib import Path

import cv2
import numpy as np

from app.commands._args import existing_dir, info, positive_float, positive_int, print_json
from app.commands.calibrate import add_board_arguments

GRID = (8, 6)  # coverage cells across and down each image


def add_arguments(parser: argparse.ArgumentParser) -> None:
    arg = parser.add_argument
    arg("out_dir", metavar="OUT_DIR", type=Path, help="folder to write the chessboard pairs to")
    src = parser.add_mutually_exclusive_group(required=True)
    src.add_argument(
        "--camera", default=None, metavar="DEVICE", help="camera index or URL (cv2.VideoCapture)"
    )
    src.add_argument(
        "--frames",
        type=existing_dir,
        default=None,
        metavar="DIR",
        help="a recording: image pairs or a video pair",
    )
    arg(
        "--camera-right",
        default=None,
        metavar="DEVICE",
        help="the right camera (two streams; default: side by side)",
    )
    add_board_arguments(parser)
    arg("--pairs", type=positive_int, default=15, help="stop after this many pairs kept")
    arg(
        "--min-move-px",
        type=positive_float,
        default=20.0,
        help="the board must move this far from every kept view",
    )
    arg("--max-frames", type=positive_int, default=100000, help="stop after reading this many frames")


def _coverage(grid: np.ndarray) -> float:
    return float(grid.mean())


def _mark(grid: np.ndarray, corners: np.ndarray, size: tuple[int, int]) -> None:
    w, h = size
    cx = np.clip((corners[:, 0] / w * GRID[0]).astype(int), 0, GRID[0] - 1)
    cy = np.clip((corners[:, 1] / h * GRID[1]).astype(int), 0, GRID[1] - 1)
    grid[cy, cx] = True


def _ascii(grid: np.ndarray) -> str:
    return "\n".join("".join("#" if v else "." for v in row) for row in grid)


def _coverage_image(grids: list[np.ndarray], size: tuple[int, int]) -> np.ndarray:
    w, h = size
    tiles = []
    for g in grids:
        tile = np.full((h, w), 40, np.uint8)
        for j in range(GRID[1]):
            for i in range(GRID[0]):
                if g[j, i]:
                    tile[
                        j * h // GRID[1] : (j + 1) * h // GRID[1], i * w // GRID[0] : (i + 1) * w // GRID[0]
                    ] = 200
        for i in range(1, GRID[0]):
            tile[:, i * w // GRID[0]] = 0
        for j in range(1, GRID[1]):
            tile[j * h // GRID[1], :] = 0
        tiles.append(tile)
    return np.hstack(tiles)


def _source(args: argparse.Namespace):
    from app.runtime.sources import FolderSource, VideoCaptureSource

    if args.frames is not None:
        if args.camera_right is not None:
            raise ValueError("--camera-right: only with --camera")
        return FolderSource(args.frames)
    if args.camera_right is not None:
        return VideoCaptureSource(args.camera, layout="two", device_right=args.camera_right)
    return VideoCaptureSource(args.camera, layout="side-by-side")


def run(args: argparse.Namespace) -> int:
    from tracking.calibration import calibrate_stereo, find_corners

    source = _source(args)
    out = args.out_dir
    out.mkdir(parents=True, exist_ok=True)
    existing = sorted(p.name for p in out.iterdir() if p.name.lower().startswith(("left", "right")))
    if existing:
        raise ValueError(
            f"{out}: already holds image pairs ({existing[0]}, ...); give an empty or new folder"
        )
    kept_l: list[np.ndarray] = []
    kept_r: list[np.ndarray] = []
    grids = [np.zeros(GRID[::-1], bool), np.zeros(GRID[::-1], bool)]
    size: tuple[int, int] | None = None
    frames = no_board = similar = 0
    rms = math.nan
    try:
        while len(kept_l) < args.pairs and frames < args.max_frames:
            frame = source.read(timeout=5.0)
            if frame is None:
                break
            frames += 1
            left, right = frame.left, frame.right
            s = (left.shape[1], left.shape[0])
            if size is None:
                size = s
            elif s != size:
                raise ValueError(
                    f"frame {frame.index}: image size {s[0]}x{s[1]}, expected {size[0]}x{size[1]}"
                )
            cl = find_corners(left, args.board)
            cr = find_corners(right, args.board) if cl is not None else None
            if cl is None or cr is None:
                no_board += 1
                continue
            moved = min((float(np.linalg.norm(cl - k, axis=2).mean()) for k in kept_l), default=math.inf)
            if moved < args.min_move_px:
                similar += 1
                continue
            k = len(kept_l) + 1
            cv2.imwrite(str(out / f"left{k:02d}.png"), left)
            cv2.imwrite(str(out / f"right{k:02d}.png"), right)
            kept_l.append(cl)
            kept_r.append(cr)
            _mark(grids[0], cl.reshape(-1, 2), size)
            _mark(grids[1], cr.reshape(-1, 2), size)
            if len(kept_l) >= 3:
                calib, _ = calibrate_stereo(
                    kept_l,
                    kept_r,
                    image_size=size,
                    board=args.board,
                    square_mm=args.square_mm,
                    source=str(out),
                )
                rms = calib.rms_px
            info(
                f"capture-calib: pair {k:02d} (frame {frame.index}): coverage left {_coverage(grids[0]):.0%} right "
                f"{_coverage(grids[1]):.0%}" + (f", running RMS {rms:.3f} px" if math.isfinite(rms) else "")
            )
    finally:
        source.close()
    if size is not None:
        cv2.imwrite(str(out / "coverage.png"), _coverage_image(grids, size))
    info("capture-calib: coverage (left | right, # = board seen there):")
    for row_l, row_r in zip(_ascii(grids[0]).splitlines(), _ascii(grids[1]).splitlines(), strict=True):
        info(f"  {row_l}   {row_r}")
    if len(kept_l) < 3:
        info(f"capture-calib: only {len(kept_l)} pairs kept; `calibrate` needs at least 3")
    else:
        info(f"capture-calib: {len(kept_l)} pairs in {out}; next: breastnav calibrate {out}")
    print_json(
        {
            "out": str(out),
            "pairs": len(kept_l),
            "frames_read": frames,
            "frames_without_board": no_board,
            "frames_too_similar": similar,
            "coverage": {"left": _coverage(grids[0]), "right": _coverage(grids[1])},
            "rms_px": rms,
            "board": {"cols": args.board[0], "rows": args.board[1], "square_mm": args.square_mm},
        }
    )
    return 0 if len(kept_l) >= 3 else 1
