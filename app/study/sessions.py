"""The study's tables from recorded sessions (one trial each) instead of the simulator."""

from __future__ import annotations

import dataclasses
import time
from pathlib import Path
from typing import Any

import numpy as np

from app.study.tables import statistics
from app.study.trial import ProgressFn


def session_trial(path: str | Path, k: int, *, warmup_frames: int = 30) -> dict[str, Any]:
    """One recorded session as one trial, its `/truth` stream (`app.sim.truth.WorldTruth`) as ground truth.

    The last `warmup_frames` recorded stereo pairs are reprocessed with TPS (building the labelling state);
    the last pair is processed with TPS and with rigid registration (Table I against the `/truth` nearest that
    pair). Table II: that truth's lesion - tip in the true needle frame. Displacement: the true lesion's offset
    from where the MRI and the rigid placement put it. The session's metadata must carry the calibration, model
    and tool (`app.recording.session_metadata`).
    """
    from collections import deque

    from app.recording import RecordingSource, read_session, read_session_info, session_context
    from app.runtime.tracker import Tracker
    from app.sim.evaluation import needle_frame_error
    from app.sim.truth import WorldTruth
    from tracking import pipeline
    from tracking.stereo import StereoRig
    from tracking.tool import T_tool_needle0

    path = Path(path)
    info = read_session_info(path)
    calib, model, tool = session_context(info.metadata, source=str(path))
    context = pipeline.PipelineContext(rig=StereoRig.from_calibration(calib), model=model, tool=tool)
    truths = [
        (t, WorldTruth.from_json(p, source=f"{path}: /truth")) for _, t, p in read_session(path, topics={"/truth"})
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
    tracker = Tracker(context, dataclasses.replace(base, registration="tps"))
    frames = list(last)
    for f in frames[:-1]:
        tracker.process_frame(f)
    final = frames[-1]
    res_rigid = tracker.process_frame(final, config=dataclasses.replace(base, registration="rigid"), keep=False)
    res_tps = tracker.process_frame(final)
    name = model.lesions[0].name if model.lesions else ""
    les_tps, les_rigid = res_tps.lesion(name), res_rigid.lesion(name)
    if les_tps is None or les_rigid is None:
        return {"trial": k, "session": str(path), "ok": False, "reason": "no lesion estimate in the last frame"}
    est_tps, est_rigid = np.asarray(les_tps.estimate_mm, float), np.asarray(les_rigid.estimate_mm, float)
    # The truth nearest the final frame (same time when recorded together).
    t_truth, truth = min(truths, key=lambda tp: abs(tp[0] - final.t_capture))
    lesion = truth.lesion_mm
    d_camera = lesion - truth.tip_mm
    return {
        "trial": k,
        "session": str(path),
        "ok": True,
        "t_final": final.t_capture,
        "truth_dt_s": float(t_truth - final.t_capture),
        "lesion_true_mm": lesion,
        "displacement_mm": lesion - truth.lesion_undeformed_mm,
        "displacement_norm_mm": truth.lesion_displacement_mm,
        "tps": {
            "estimate_mm": est_tps,
            "error_mm": est_tps - lesion,
            "error_norm_mm": float(np.linalg.norm(est_tps - lesion)),
            "mode": res_tps.registration.mode if res_tps.registration else None,
        },
        "rigid": {
            "estimate_mm": est_rigid,
            "error_mm": est_rigid - lesion,
            "error_norm_mm": float(np.linalg.norm(est_rigid - lesion)),
        },
        "d_camera_mm": d_camera,
        "d_needle_mm": needle_frame_error(lesion, truth.tip_mm, truth.T_camera_tool @ T_tool_needle0(tool)),
        "d_norm_mm": float(np.linalg.norm(d_camera)),
    }


def run_sessions(paths: list[str | Path], *, progress: ProgressFn | None = None) -> dict[str, Any]:
    """The study's tables from recorded sessions (one trial each) instead of the simulator."""
    t0 = time.perf_counter()
    trials = []
    for k, p in enumerate(paths):
        trials.append(session_trial(p, k))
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


