"""Labelling bench: accuracy and per-frame time of the production labelling and the paper's two baselines.

Scenario (issue 4): 10 breast markers on a hemi-ellipsoid, 2 occluded (the set changes every 40 frames),
6 distractors, a 4-marker tool, 0.3 mm noise, a smooth deformation changing pairwise marker distances by 5 mm
(first frame) to 10 mm (last frame) against the MRI model, small rigid motion. The tool is found first and
its points excluded, as the pipeline does; its search is timed separately (`find_tool`).
"""

from __future__ import annotations

import time

import numpy as np

from app.bench import summary
from tracking.labelling import LabelConfig, label_markers
from tracking.labelling_eval import Scenario, evaluate, simulate_sequence

N_SEQUENCES = 10
N_PERMUTATION_SEQUENCES = 5  # a tree search per frame: the first 60 frames of 5 sequences


def run(*, repeats: int, seed: int) -> dict:
    """Per method: fraction of frames labelled fully correct and ms per frame over simulated sequences.

    `repeats` sets the frames per sequence for production and paper-distance (at least 300); the
    paper-permutation baseline (a tree search per frame) runs on the first 60 frames of 5 of them.
    """
    return measure(
        n_sequences=N_SEQUENCES,
        n_frames=max(int(repeats), 300),
        n_permutation_sequences=N_PERMUTATION_SEQUENCES,
        permutation_frames=60,
        stress_sequences=3,
        seed=seed,
    )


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
