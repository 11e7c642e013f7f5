"""Bench section `pipeline`: the whole per-frame pipeline on a 1280x720 stereo pair of the simulated world, and
the lesion accuracy of TPS vs rigid through the whole image pipeline (rendered pairs, blobs, stereo,
labelling), each trial a world of its own seed with the needle pushed in (the push deforms the tissue)."""

from __future__ import annotations

import dataclasses
from typing import Any

import numpy as np

from app.bench import summary
from app.report import summary_stats
from app.sim.snapshot import STILL, snapshot
from tracking.pipeline import PipelineConfig, PipelineState, process_frame

# The bench's standard scene: four stray reflections beside the breast, no random occlusions.
BENCH_WORLD = dataclasses.replace(STILL, n_distractors=4)


def image_accuracy_trials(n_trials: int = 30, *, seed: int = 0, max_attempts: int = 60) -> dict[str, Any]:
    """Lesion error of TPS vs rigid through the whole image pipeline.

    A trial whose labelling is wrong (a labelled marker > 1 mm from its true position) or finds < 5 markers is
    counted in "skipped" and not scored (that is the labelling's failure, reported by its own bench section).

    Returns:
        {"tps", "rigid": summary_stats of the error norms (mm), "lesion_displacement_mm": summary_stats,
        "marker_error_rms_mm", "expected_error_mm_mean", "n_trials", "skipped"}.
    """
    err: dict[str, list[float]] = {"tps": [], "rigid": []}
    disp, marker_err, expected = [], [], []
    skipped = 0
    for k in range(max_attempts):
        if len(disp) == n_trials:
            break
        frame = snapshot(seed * 1000 + k, config=BENCH_WORLD, inserted_mm=20.0)
        ctx = frame.context()
        res = {
            mode: process_frame(
                frame.left, frame.right, context=ctx, config=PipelineConfig(registration=mode), state=None
            )[0]
            for mode in err
        }
        r = res["tps"]
        ok = r.labels >= 0
        e = np.linalg.norm(r.markers_camera_mm[ok] - frame.truth.markers_mm[ok], axis=1)
        if ok.sum() < 5 or e.max() > 1.0 or not r.lesions:
            skipped += 1
            continue
        marker_err.extend(e.tolist())
        for mode in err:
            err[mode].append(float(np.linalg.norm(res[mode].lesion().estimate_mm - frame.truth.lesion_mm)))
        expected.append(r.lesion().expected_error_mm)
        disp.append(frame.truth.lesion_displacement_mm)
    return {
        "n_trials": len(disp),
        "skipped": skipped,
        "tps": summary_stats(err["tps"]),
        "rigid": summary_stats(err["rigid"]),
        "lesion_displacement_mm": summary_stats(disp),
        "marker_error_rms_mm": float(np.sqrt(np.mean(np.square(marker_err)))) if marker_err else float("nan"),
        "expected_error_mm_mean": float(np.mean(expected)) if expected else float("nan"),
    }


def run(*, repeats: int, seed: int) -> dict[str, Any]:
    """Time process_frame on a 1280x720 pair of the world (10 markers, tool, 4 distractors, 20k-vertex surface)."""
    frame = snapshot(seed, config=BENCH_WORLD, surface_vertices=20000)
    context = frame.context()
    config = PipelineConfig()
    state: list[PipelineState | None] = [None]
    stages: dict[str, list[float]] = {}

    def once() -> None:
        result, state[0] = process_frame(
            frame.left, frame.right, context=context, config=config, state=state[0]
        )
        for k, v in result.stage_ms.items():
            stages.setdefault(k, []).append(v)

    for _ in range(3):
        once()
    stages.clear()
    for _ in range(repeats):
        once()
    result, _ = process_frame(frame.left, frame.right, context=context, config=config, state=state[0])
    les = result.lesion()
    surface = frame.model.surface
    return {
        "stages_ms": {f"pipeline_{k}": summary(np.array(v)) for k, v in stages.items()},
        "pipeline": {
            "image_size": list(frame.calib.image_size),
            "surface_vertices": int(len(surface.vertices_mm)) if surface is not None else 0,
            "points": int(len(result.points.points_mm)),
            "markers_found": int(np.sum(result.labels >= 0)),
            "tool_found": result.tool is not None,
            "lesion_error_mm": None
            if les is None
            else float(np.linalg.norm(les.estimate_mm - frame.truth.lesion_mm)),
            "total_ms_median": float(np.median(stages["total"])),
            "accuracy": image_accuracy_trials(30, seed=seed),
        },
    }
