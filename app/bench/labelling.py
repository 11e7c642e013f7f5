"""Labelling bench: accuracy and per-frame time of the production labelling and the paper's two baselines, and
the issue-12 scenario suite with its reliability tables.

Scenario (issue 4): 10 breast markers on a hemi-ellipsoid, 2 occluded (the set changes every 40 frames),
6 distractors, a 4-marker tool, 0.3 mm noise, a smooth deformation changing pairwise marker distances by 5 mm
(first frame) to 10 mm (last frame) against the MRI model, small rigid motion. The tool is found first and
its points excluded, as the pipeline does; its search is timed separately (`find_tool`).

Suite (`tracking.labelling_suite`): every case on point-level sequences and a subset rendered through the whole
pipeline with two marker appearances, scored per frame (fully right, wrong-label frames and the confidence they
carried), with reliability tables (reported confidence against measured correctness, frames and markers).

`python -m app.bench.labelling --fit-calibration` refits the calibration tables on held-out seeds and prints
them for `tracking/labelling_calibration.py`.
"""

from __future__ import annotations

import argparse
import json
import sys
import time

import numpy as np

from app.bench import summary
from tracking import labelling_suite as suite
from tracking.labelling import LabelConfig, label_markers
from tracking.labelling_eval import Scenario, evaluate, simulate_sequence

N_SEQUENCES = 10
N_PERMUTATION_SEQUENCES = 5  # a tree search per frame: the first 60 frames of 5 sequences


def run(*, repeats: int, seed: int) -> dict:
    """Per method: fraction of frames labelled fully correct and ms per frame over simulated sequences, and the
    full scenario suite (see `suite_report`).

    `repeats` sets the frames per sequence for production and paper-distance (at least 300); the
    paper-permutation baseline (a tree search per frame) runs on the first 60 frames of 5 of them.
    """
    out = measure(
        n_sequences=N_SEQUENCES,
        n_frames=max(int(repeats), 300),
        n_permutation_sequences=N_PERMUTATION_SEQUENCES,
        permutation_frames=60,
        stress_sequences=3,
        seed=seed,
    )
    out.update(suite_report("full", seed=seed))
    return out


def suite_report(
    size: suite.Size,
    *,
    seed: int = 0,
    config: LabelConfig | None = None,
    cases: tuple[suite.Case, ...] = suite.CASES,
) -> dict:
    """The scenario suite (`tracking.labelling_suite.run_suite`) as a bench fragment: "labelling_suite" (per case
    and where: frames, fully right, wrong-label frames, those at >= the steering threshold and the highest
    confidence one carried), "labelling_reliability" (frames and markers, per bin: n, mean confidence, fraction
    right), "labelling_aims", and "tables" (the same as text, printed by `breastnav bench`)."""
    runs = suite.run_suite(size, config=config, seed0=seed, cases=cases)
    rows = suite.table(runs)
    rel = {"frames": suite.frame_reliability(runs), "markers": suite.marker_reliability(runs)}
    aims = suite.aims(runs)
    times = np.concatenate([r.result.times_ms for r in runs if r.where == "points"])
    return {
        "stages_ms": {"labelling_suite_points": summary(times)},
        "labelling_suite": [r.__dict__ for r in rows],
        "labelling_reliability": {k: [b.__dict__ for b in v] for k, v in rel.items()},
        "labelling_aims": aims.__dict__,
        "tables": {
            "labelling suite": suite_lines(rows),
            "labelling reliability": reliability_lines(rel, aims),
        },
    }


def suite_lines(rows: list[suite.Row]) -> list[str]:
    """The suite's table as text lines."""
    head = f"{'case':<34} {'where':<15} {'frames':>6} {'right':>6} {'wrong':>5} {'>=thr':>5} {'max conf':>8}"
    lines = [head]
    for r in rows:
        amb = " (ambiguous)" if r.ambiguous else ""
        mx = "-" if not np.isfinite(r.max_wrong_confidence) else f"{r.max_wrong_confidence:.3f}"
        lines.append(
            f"{r.case[:34]:<34} {r.where:<15} {r.frames:>6} {r.fully_right:>6.3f} {r.wrong_frames:>5} "
            f"{r.wrong_confident:>5} {mx:>8}{amb}"
        )
    return lines


def reliability_lines(rel: dict[str, list[suite.Bin]], aims: suite.Aims) -> list[str]:
    """Reliability tables (confidence bin, n, mean reported confidence, measured fraction right) as text."""
    lines = []
    for name, bins in rel.items():
        lines.append(f"{name}: {'bin':<15} {'n':>7} {'confidence':>10} {'right':>7}")
        for b in bins:
            conf = "-" if not b.n else f"{b.confidence:.4f}"
            right = "-" if not b.n else f"{b.right:.4f}"
            lines.append(f"{'':<{len(name) + 2}}[{b.lo:.3f}, {b.hi:.3f}) {b.n:>7} {conf:>10} {right:>7}")
    lines.append(
        f"aims: wrong labels at >= {suite.STEERING_THRESHOLD}: {aims.wrong_confident} (aim 0); fully right where "
        f"unambiguous: {aims.fully_right_unambiguous:.4f} (aim 0.99); largest calibration gap: frames "
        f"{aims.frame_calibration_gap:.3f}, markers {aims.marker_calibration_gap:.3f} (aim 0.05, bins >= 30)"
    )
    return lines


def main(argv: list[str] | None = None) -> int:
    """`python -m app.bench.labelling --fit-calibration [--seed S]`: refit and print the calibration tables."""
    parser = argparse.ArgumentParser(prog="python -m app.bench.labelling", description=main.__doc__)
    parser.add_argument("--fit-calibration", action="store_true", required=True)
    parser.add_argument("--seed", type=int, default=1000, help="first seed of the fit (held out: 1000)")
    args = parser.parse_args(argv)
    runs = suite.run_suite("full", config=LabelConfig(calibrated=False), rendered=False, seed0=args.seed)
    json.dump(suite.fit_calibration(runs), sys.stdout)
    print()
    return 0


def measure(
    *,
    n_sequences: int,
    n_frames: int,
    n_permutation_sequences: int,
    permutation_frames: int,
    stress_sequences: int,
    seed: int,
) -> dict:
    """The bench fragment for a given amount of simulated data (see `run`)."""
    config = LabelConfig()
    times: dict[str, list[np.ndarray]] = {
        m: [] for m in ("production", "paper-distance", "paper-permutation")
    }
    correct: dict[str, list[float]] = {m: [] for m in times}
    wrong: dict[str, list[float]] = {m: [] for m in times}
    nframes: dict[str, int] = dict.fromkeys(times, 0)
    tool_times: list[np.ndarray] = []
    reacq_times: list[float] = []
    reacq_ok: list[bool] = []
    reacquisitions = 0
    for s in range(n_sequences):
        model, frames = simulate_sequence(Scenario(n_frames=n_frames), seed=seed * 1000 + s)
        for method in times:
            if method == "paper-permutation" and s >= n_permutation_sequences:
                continue
            fr = frames if method != "paper-permutation" else frames[:permutation_frames]
            res = evaluate(model, fr, method=method, config=config)
            times[method].append(res.times_ms)
            correct[method].append(res.correct_fraction * len(fr))
            wrong[method].append(res.marker_error_fraction * len(fr))
            nframes[method] += len(fr)
            if method == "production":
                tool_times.append(res.tool_times_ms)
                reacquisitions += res.reacquisitions
        # re-acquisition from scratch (start-up / lost track) on a few frames of the sequence
        for fr in frames[:: max(1, n_frames // 20)]:
            ex = np.zeros(len(fr.points_mm), dtype=bool)
            ex[fr.tool_truth] = True
            t0 = time.perf_counter()
            res, _ = label_markers(fr.points_mm, model, None, config, exclude=ex)
            reacq_times.append((time.perf_counter() - t0) * 1e3)
            reacq_ok.append(bool(np.array_equal(res.labels, fr.truth)))
    stage = {
        "production": "labelling_production",
        "paper-distance": "labelling_paper_distance",
        "paper-permutation": "labelling_paper_permutation",
    }
    stages = {stage[m]: summary(np.concatenate(times[m])) for m in times}
    stages["labelling_reacquire"] = summary(np.asarray(reacq_times))
    stages["find_tool"] = summary(np.concatenate(tool_times))
    return {
        "stages_ms": stages,
        "labelling_correct_fraction": {m: round(sum(correct[m]) / nframes[m], 4) for m in times},
        "labelling_marker_error_fraction": {m: round(sum(wrong[m]) / nframes[m], 4) for m in times},
        "labelling_frames": dict(nframes),
        "labelling_production_reacquisitions": reacquisitions,
        "labelling_reacquire_correct_fraction": round(float(np.mean(reacq_ok)), 4),
        "labelling_production_stress_correct_fraction": _stress(
            config, seed, n_sequences=stress_sequences, n_frames=n_frames
        ),
    }


def _stress(config: LabelConfig, seed: int, *, n_sequences: int, n_frames: int) -> dict[str, float]:
    """Production accuracy beyond the issue's scenario (n_sequences x n_frames each)."""
    cases = {
        "occluded_4": Scenario(n_frames=n_frames, n_occluded=4),
        "distractors_12": Scenario(n_frames=n_frames, n_distractors=12),
        "noise_0.6mm": Scenario(n_frames=n_frames, noise_mm=0.6),
        "deformation_20mm": Scenario(n_frames=n_frames, deform_end_mm=20.0),
        "occlusion_every_5_frames": Scenario(n_frames=n_frames, occlusion_period=5),
    }
    out = {}
    for name, scenario in cases.items():
        fractions = []
        for s in range(n_sequences):
            model, frames = simulate_sequence(scenario, seed=seed * 1000 + 500 + s)
            fractions.append(evaluate(model, frames, method="production", config=config).correct_fraction)
        out[name] = round(float(np.mean(fractions)), 4)
    return out


if __name__ == "__main__":
    raise SystemExit(main())
