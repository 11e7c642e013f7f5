"""`breastnav experiment`: the paper's phantom evaluation (Tables I and II) rerun in simulation.

Writes DIR/results.json (every per-trial figure and the statistics), DIR/report.md (the tables in the paper's
layout) and PNG figures; prints the statistics as JSON on stdout and a short summary on stderr.
"""

from __future__ import annotations

import argparse

from app.commands._args import (
    add_world_model_arguments,
    existing_file,
    info,
    non_negative_float,
    non_negative_int,
    positive_float,
    positive_int,
    print_json,
)


def add_arguments(parser: argparse.ArgumentParser) -> None:
    from app.sim.world import WorldConfig
    from tracking.pipeline import REGISTRATION_MODES

    parser.add_argument("--trials", type=positive_int, default=15, help="number of simulated biopsies")
    parser.add_argument("--out", required=True, help="output folder (created; files in it are replaced)")
    parser.add_argument("--seed", type=non_negative_int, default=0, help="phantom, camera and trial seed")
    parser.add_argument(
        "--noise-px",
        type=non_negative_float,
        default=0.1,
        help="blob-centroid noise per camera image, px (1 sigma)",
    )
    parser.add_argument("--width", type=positive_int, default=1280, help="image width, px (>= 160)")
    parser.add_argument("--height", type=positive_int, default=720, help="image height, px (>= 120)")
    parser.add_argument("--baseline-mm", type=positive_float, default=65.0, help="stereo baseline, mm")
    parser.add_argument(
        "--markers",
        type=positive_int,
        default=None,
        help="skin markers used, >= 3 (a well-spread subset); none = all of the phantom's",
    )
    parser.add_argument(
        "--deformation-scale",
        type=non_negative_float,
        default=1.0,
        help="scale of the tissue loads (gravity sag, needle push); 0 = rigid phantom",
    )
    parser.add_argument(
        "--camera-distance-mm",
        type=positive_float,
        default=WorldConfig.camera_distance_mm,
        help="camera to the scene centre (between the skin markers and the guide), mm",
    )
    parser.add_argument(
        "--registrations",
        default="tps,rigid",
        metavar="R1,R2,...",
        help=f"breast registrations scored in Table I, the first one navigates; of {', '.join(REGISTRATION_MODES)}",
    )
    add_world_model_arguments(parser)
    parser.add_argument(
        "--phantom-truth",
        type=existing_file,
        default=None,
        help="a `breastnav phantom` truth.json to use; none = generate the phantom from --seed",
    )
    parser.add_argument(
        "--model",
        type=existing_file,
        default=None,
        help="segmented MODEL.json of that phantom (with --phantom-truth)",
    )
    parser.add_argument(
        "--sessions",
        nargs="+",
        type=existing_file,
        default=None,
        metavar="MCAP",
        help="instead of simulating: one trial per recorded session (.mcap with raw frames and a /truth stream)",
    )
    parser.add_argument(
        "--sweep",
        default=None,
        metavar="NAME=V1,V2,...",
        help="one study per value of one setting (noise-px, width, baseline-mm, markers, deformation-scale, "
        "camera-distance-mm): DIR/sweep.md compares them",
    )
    parser.add_argument(
        "--layout",
        choices=("fixed", "varied"),
        default="fixed",
        help="fixed: the phantom's lesion and markers in every trial (the paper's set-up); varied: a lesion "
        "(half of them deep, near the chest wall) and a marker layout drawn per trial",
    )
    parser.add_argument("--no-progress", action="store_true", help="no progress bar on stderr")


def run(args: argparse.Namespace) -> int:
    from app.commands.progress import progress_bar
    from app.study import StudyConfig, run_study, write_outputs
    from app.study.sessions import run_sessions

    if args.sessions:
        with progress_bar("sessions", enabled=not args.no_progress) as cb:
            registrations = tuple(r.strip() for r in args.registrations.split(",") if r.strip())
            results = run_sessions(list(args.sessions), registrations=registrations, progress=cb)
        return _finish(args, results, write_outputs)

    import dataclasses

    from app.study.trial import STUDY_WORLD

    config = StudyConfig(
        world=dataclasses.replace(STUDY_WORLD, appearance=args.marker_appearance),
        trials=args.trials,
        seed=args.seed,
        noise_px=args.noise_px,
        width=args.width,
        height=args.height,
        baseline_mm=args.baseline_mm,
        markers=args.markers,
        deformation_scale=args.deformation_scale,
        camera_distance_mm=args.camera_distance_mm,
        registrations=tuple(r.strip() for r in args.registrations.split(",") if r.strip()),
        tissue=args.tissue,
        phantom_truth=str(args.phantom_truth) if args.phantom_truth else None,
        model=str(args.model) if args.model else None,
        layout=args.layout,
    )
    if args.model and not args.phantom_truth:
        raise ValueError(
            "--model: needs --phantom-truth (the ground truth of the phantom the model was made from)"
        )
    if args.sweep:
        from app.study.sweep import parse_sweep, run_sweep

        name, values = parse_sweep(args.sweep)
        with progress_bar(f"sweep {name}", enabled=not args.no_progress) as cb:
            sweep = run_sweep(config, name, values, args.out, progress=cb)
        info(f"sweep of {name} over {values}: {args.out}/sweep.md")
        print_json(sweep)
        return 0
    with progress_bar("trials", enabled=not args.no_progress) as cb:
        results = run_study(config, progress=cb)
    return _finish(args, results, write_outputs)


def _finish(args: argparse.Namespace, results: dict, write_outputs) -> int:
    from app.study.tables import LABELS

    paths = write_outputs(results, args.out)
    s = results["statistics"]
    t1, t2 = s["table1"], s["table2"]
    errors = ", ".join(
        f"{LABELS.get(m, m)} {t1[m]['norm']['mean']:.2f} (max {t1[m]['norm']['max']:.2f})"
        for m in s["registrations"]
    )
    info(
        f"{s['n_ok']}/{s['n_trials']} trials: lesion error {errors} mm; tip-to-lesion "
        f"{t2['needle']['norm']['mean']:.2f} (max {t2['needle']['norm']['max']:.2f}) mm; report {paths['report']}"
    )
    print_json({"out": str(args.out), "files": {k: str(v) for k, v in paths.items()}, "statistics": s})
    return 0 if s["n_ok"] > 0 else 1
