"""`breastnav track`: the per-frame pipeline over a recorded folder of stereo pairs, one JSON line per frame."""

from __future__ import annotations

import argparse
import json
import sys

from app.commands._args import existing_dir, info
from app.commands.locate import add_pipeline_arguments, build_pipeline, check_size, read_gray


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument(
        "frames",
        metavar="FRAMES_DIR",
        type=existing_dir,
        help="folder of left*/right* image pairs (matched by suffix)",
    )
    add_pipeline_arguments(parser)
    parser.add_argument("--out", default=None, help="write JSON lines to TRACK.jsonl (default: stdout)")


def run(args: argparse.Namespace) -> int:
    from app.recording.payloads import frame_result_payload
    from app.runtime.tracker import Tracker
    from tracking.calibration import find_image_pairs

    context, config = build_pipeline(args)
    if context.model is None:
        raise ValueError("--model: track needs the patient model MODEL.json")
    pairs = find_image_pairs(args.frames)
    out = open(args.out, "w") if args.out else sys.stdout  # noqa: SIM115 - closed below
    tracker = Tracker(context, config)
    n_full = 0
    try:
        for i, (suffix, lpath, rpath) in enumerate(pairs):
            left, right = read_gray(lpath), read_gray(rpath)
            check_size(left, context, lpath)
            check_size(right, context, rpath)
            result = tracker.process(left, right, index=i)
            doc = {"frame": suffix, **frame_result_payload(result)}
            n_full += not result.missing
            out.write(json.dumps(doc, allow_nan=False) + "\n")
    finally:
        if out is not sys.stdout:
            out.close()
    info(
        f"track: {len(pairs)} frames, {n_full} with every marker found"
        + (f", wrote {args.out}" if args.out else "")
    )
    return 0
