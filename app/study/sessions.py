"""The study's tables from recorded sessions (one trial each) instead of the simulator."""

from __future__ import annotations

import dataclasses
import time
from pathlib import Path
from typing import Any

import numpy as np

from app.study.tables import statistics
from app.study.trial import ProgressFn


def session_trial(
    path: str | Path, k: int, *, warmup_frames: int = 30, registrations: tuple[str, ...] = ("tps", "rigid")
) -> dict[str, Any]:
    """One recorded session as one trial, its `/truth` stream (`app.sim.truth.WorldTruth`) as ground truth.

    The last `warmup_frames` recorded stereo pairs are reprocessed with the first of `registrations` (building
    the labelling state); the last pair is processed with each of them (Table I against the `/truth` nearest
    that pair). Table II: that truth's lesion - tip in the true needle frame. Displacement: the true lesion's offset
    from where the MRI and the rigid placement put it. The session's metadata must carry the calibration, model
    and tool (`app.recording.session_metadata`).
    """
    from collections import deque

    from app.recording import RecordingSource, read_session, read_session_info, session_context
    from app.runtime.tracker import Tracker, pipeline_context
    from app.sim.evaluation import needle_frame_error
    from app.sim.truth import WorldTruth
    from tracking import pipeline
    from tracking.tool import T_tool_needle0

    path = Path(path)
    info = read_session_info(path)
    calib, model, tool = session_context(info.metadata, source=str(path))
    context = pipeline_context(calib, model, tool, registrations=registrations)
    truths = [
        (t, WorldTruth.from_json(p, source=f"{path}: /truth"))
        for _, t, p in read_session(path, topics={"/truth"})
    ]
    if not truths:
        raise ValueError(f"{path}: no /truth messages: nothing to compare against")
    src = RecordingSource(path)
    last: deque[Any] = deque(maxlen=warmup_frames + 1)
    while (frame := src.read()) is not None:
        last.append(frame)
    if not last:
        raise ValueError(f"{path}: no raw frames (/frames/left + /frames/right) to process")
    base = pipeline.PipelineConfig()
    configs = {r: dataclasses.replace(base, registration=r) for r in registrations}
    tracker = Tracker(context, configs[registrations[0]])
    frames = list(last)
    for f in frames[:-1]:
        tracker.process_frame(f)
    final = frames[-1]
    results = {r: tracker.process_frame(final, config=configs[r], keep=False) for r in registrations}
    name = model.lesions[0].name if model.lesions else ""
    lesions = {r: res.lesion(name) for r, res in results.items()}
    if any(les is None for les in lesions.values()):
        return {
            "trial": k,
            "session": str(path),
            "ok": False,
            "reason": "no lesion estimate in the last frame",
        }
    # The truth nearest the final frame (same time when recorded together).
    t_truth, truth = min(truths, key=lambda tp: abs(tp[0] - final.t_capture))
    lesion = truth.lesion_mm
    d_camera = lesion - truth.tip_mm
    per_registration = {}
    for r, les in lesions.items():
        est = np.asarray(les.estimate_mm, float)
        reg = results[r].registration
        per_registration[r] = {
            "estimate_mm": est,
            "error_mm": est - lesion,
            "error_norm_mm": float(np.linalg.norm(est - lesion)),
            "mode": reg.mode if reg else None,
        }
    return {
        "trial": k,
        "session": str(path),
        "ok": True,
        "t_final": final.t_capture,
        "truth_dt_s": float(t_truth - final.t_capture),
        "lesion_true_mm": lesion,
        "displacement_mm": lesion - truth.lesion_undeformed_mm,
        "displacement_norm_mm": truth.lesion_displacement_mm,
        "registrations": list(registrations),
        **per_registration,
        "d_camera_mm": d_camera,
        "d_needle_mm": needle_frame_error(lesion, truth.tip_mm, truth.T_camera_tool @ T_tool_needle0(tool)),
        "d_norm_mm": float(np.linalg.norm(d_camera)),
    }


def run_sessions(
    paths: list[str | Path],
    *,
    registrations: tuple[str, ...] = ("tps", "rigid"),
    progress: ProgressFn | None = None,
) -> dict[str, Any]:
    """The study's tables from recorded sessions (one trial each) instead of the simulator."""
    t0 = time.perf_counter()
    trials = []
    for k, p in enumerate(paths):
        trials.append(session_trial(p, k, registrations=registrations))
        if progress is not None:
            progress((k + 1) / len(paths))
    return {
        "config": {"sessions": [str(p) for p in paths]},
        "setup": {
            "n_markers": None,
            "ground_truth": "the sessions' /truth streams (app.sim.truth.WorldTruth)",
        },
        "statistics": statistics(trials),
        "trials": trials,
        "runtime_s": time.perf_counter() - t0,
    }
