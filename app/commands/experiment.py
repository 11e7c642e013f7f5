"""`breastnav experiment`: the paper's phantom evaluation (Tables I and II) rerun in simulation.

Writes DIR/results.json (every per-trial figure and the statistics), DIR/report.md (the tables in the paper's
layout) and PNG figures; prints the statistics as JSON on stdout and a short summary on stderr.
"""

from __future__ import annotations

import argparse

from app.commands import _args


def add_arguments(parser: argparse.ArgumentParser) -> None:
    # The defaults are the study's own (one home: StudyConfig), the sweepable names the sweep's.
    from app.study.sweep import SWEEPABLE
    from app.study.trial import StudyConfig
    from tracking.pipeline import REGISTRATION_MODES

    arg = parser.add_argument
    arg("--trials", type=_args.positive_int, default=StudyConfig.trials, help="number of simulated biopsies")
    arg("--out", required=True, help="output folder (created; files in it are replaced)")
    arg(
        "--seed", type=_args.non_negative_int, default=StudyConfig.seed, help="phantom, camera and trial seed"
    )
    arg(
        "--noise-px",
        type=_args.non_negative_float,
        default=StudyConfig.noise_px,
        help="blob-centroid noise per camera image, px (1 sigma)",
    )
    arg("--width", type=_args.positive_int, default=StudyConfig.width, help="image width, px (>= 160)")
    arg("--height", type=_args.positive_int, default=StudyConfig.height, help="image height, px (>= 120)")
    arg(
        "--baseline-mm",
        type=_args.positive_float,
        default=StudyConfig.baseline_mm,
        help="stereo baseline, mm",
    )
    arg(
        "--markers",
        type=_args.positive_int,
        default=StudyConfig.markers,
        help="skin markers used, >= 3 (a well-spread subset); none = all of the phantom's",
    )
    arg(
        "--deformation-scale",
        type=_args.non_negative_float,
        default=StudyConfig.deformation_scale,
        help="scale of the tissue loads (gravity sag, needle push); 0 = rigid phantom",
    )
    arg(
        "--camera-distance-mm",
        type=_args.positive_float,
        default=StudyConfig.camera_distance_mm,
        help="camera to the scene centre (between the skin markers and the guide), mm",
    )
    arg(
        "--registrations",
        default=",".join(StudyConfig.registrations),
        metavar="R1,R2,...",
        help=f"breast registrations scored in Table I, the first one navigates; of {', '.join(REGISTRATION_MODES)}",
    )
    _args.add_world_model_arguments(parser)
    arg(
        "--phantom-truth",
        type=_args.existing_file,
        default=None,
        help="a `breastnav phantom` truth.json to use; none = generate the phantom from --seed",
    )
    arg(
        "--model",
        type=_args.existing_file,
        default=None,
        help="segmented MODEL.json of that phantom (with --phantom-truth)",
    )
    arg(
        "--sessions",
        nargs="+",
        type=_args.existing_file,
        default=None,
        metavar="MCAP",
        help="instead of simulating: one trial per recorded session (.mcap with raw frames and a /truth stream)",
    )
    arg(
        "--sweep",
        default=None,
        metavar="NAME=V1,V2,...",
        help=f"one study per value of one setting ({', '.join(n.replace('_', '-') for n in SWEEPABLE)}): "
        "DIR/sweep.md compares them",
    )
    arg(
        "--layout",
        choices=("fixed", "varied"),
        default=StudyConfig.layout,
        help="fixed: the phantom's lesion and markers in every trial (the paper's set-up); varied: a lesion "
        "(half of them deep, near the chest wall) and a marker layout drawn per trial",
    )
    arg(
        "--fem-needle",
        action="store_true",
        help="also score \"fem+needle\": FE with the needle's push at the tracked needle's skin entry, its size an "
        'assumed prior (tracking.fem.NEEDLE_PUSH_MM, not measured on tissue), and "fem+push": its size measured '
        "from the markers' motion since the tip entered the skin; needs fem in --registrations",
    )
    arg("--no-progress", action="store_true", help="no progress bar on stderr")


def run(args: argparse.Namespace) -> int:
    from app.commands.progress import progress_bar
    from app.study import StudyConfig, run_study, write_outputs
    from app.study.sessions import run_sessions

    if args.sessions and args.fem_needle:
        raise ValueError(
            "--fem-needle: not with --sessions (recorded sessions are scored on their registrations only)"
        )
    if args.sessions:
        with progress_bar("sessions", enabled=not args.no_progress) as cb:
            results = run_sessions(list(args.sessions), registrations=_registrations(args), progress=cb)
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
        registrations=_registrations(args),
        tissue=args.tissue,
        phantom_truth=str(args.phantom_truth) if args.phantom_truth else None,
        model=str(args.model) if args.model else None,
        layout=args.layout,
        fem_needle=args.fem_needle,
    )
    if args.fem_needle and "fem" not in config.registrations:
        raise ValueError(f"--fem-needle: needs fem in --registrations (got {args.registrations!r})")
    if args.model and not args.phantom_truth:
        raise ValueError(
            "--model: needs --phantom-truth (the ground truth of the phantom the model was made from)"
        )
    if args.sweep:
        from app.study.sweep import parse_sweep, run_sweep

        name, values = parse_sweep(args.sweep)
        with progress_bar(f"sweep {name}", enabled=not args.no_progress) as cb:
            sweep = run_sweep(config, name, values, args.out, progress=cb)
        _args.info(f"sweep of {name} over {values}: {args.out}/sweep.md")
        _args.print_json(sweep)
        return 0
    with progress_bar("trials", enabled=not args.no_progress) as cb:
        results = run_study(config, progress=cb)
    return _finish(args, results, write_outputs)


def _registrations(args: argparse.Namespace) -> tuple[str, ...]:
    """--registrations "tps, rigid" -> ("tps", "rigid"): the names in order, blanks dropped."""
    return tuple(r.strip() for r in args.registrations.split(",") if r.strip())


def _finish(args: argparse.Namespace, results: dict, write_outputs) -> int:
    from app.study.tables import LABELS

    paths = write_outputs(results, args.out)
    s = results["statistics"]
    t1, t2 = s["table1"], s["table2"]
    errors = ", ".join(
        f"{LABELS.get(m, m)} {t1[m]['norm']['mean']:.2f} (max {t1[m]['norm']['max']:.2f})"
        for m in s["registrations"]
    )
    _args.info(
        f"{s['n_ok']}/{s['n_trials']} trials: lesion error {errors} mm; tip-to-lesion "
        f"{t2['needle']['norm']['mean']:.2f} (max {t2['needle']['norm']['max']:.2f}) mm; report {paths['report']}"
    )
    _args.print_json({"out": str(args.out), "files": {k: str(v) for k, v in paths.items()}, "statistics": s})
    return 0 if s["n_ok"] > 0 else 1
