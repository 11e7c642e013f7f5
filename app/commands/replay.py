"""`breastnav replay SESSION`: reprocess a recorded session's raw frames through the pipeline, new parameters.

The recording must hold the raw frames (`/frames/left`, `/frames/right`: record with frames on). The patient
model, calibration and tool come from the recording's metadata (`app.recording.session_metadata`) or from
--model/--calib/--tool. Pipeline parameters (registration, TPS smoothing, blob threshold, labelling method) can
be changed to tune offline. Headless (`--headless`): the frames run through `tracking.pipeline.process_frame`
and a summary (JSON) is printed / written: tool visibility, labelling, registration modes, per-stage times and,
where the recording has them, the change against the recorded lesion estimates and the error against the
recorded ground truth (`/truth`: the simulator, or an external tracker logged on that topic). `--record OUT`
writes the reprocessed results to a new recording. Without --headless the replayed frames feed the app (viewer,
guidance; no device) through `app.runtime.session.Session`.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import time
from pathlib import Path
from typing import Any

import numpy as np

from app.commands._args import (
    existing_file,
    info,
    non_negative_float,
    port_number,
    positive_float,
    positive_int,
    print_json,
)
from app.report import summary_stats


def add_arguments(parser: argparse.ArgumentParser) -> None:
    from tracking.registration import REGISTRATION_MODES

    arg = parser.add_argument
    arg("session", type=existing_file, help="recorded session (.mcap) with raw frames")
    arg("--as-fast-as-possible", action="store_true", help="do not pace frames at their recorded intervals")
    arg("--speed", type=positive_float, default=1.0, help="playback speed factor when paced")
    arg("--headless", action="store_true", help="no browser UI: reprocess and summarise")
    arg("--summary", type=Path, default=None, help="write the summary JSON here too")
    arg("--record", type=Path, default=None, help="write the reprocessed results to this .mcap")
    arg("--model", type=existing_file, default=None, help="MODEL.json (default: the recording's)")
    arg("--calib", type=existing_file, default=None, help="CALIB.json (default: the recording's)")
    arg("--tool", type=existing_file, default=None, help="tool file (default: the recording's)")
    arg(
        "--registration",
        choices=REGISTRATION_MODES,
        default=None,
        help="breast registration (fem needs the model's tetrahedral mesh; TPS is used without it)",
    )
    arg("--tps-smoothing", type=non_negative_float, default=None, help="TPS smoothing, mm^2")
    arg("--threshold", type=int, default=None, help="blob intensity threshold 0..255")
    arg(
        "--labelling-method",
        choices=("production", "paper-distance", "paper-permutation"),
        default=None,
        help="marker labelling method",
    )
    arg("--max-frames", type=positive_int, default=None, help="stop after this many frames")
    arg("--host", default="127.0.0.1", help="viewer bind address (without --headless)")
    arg("--port", type=port_number, default=8080, help="viewer port (without --headless), 0 = any")


def _context_parts(args: argparse.Namespace, metadata: dict[str, Any]) -> tuple[Any, Any, Any]:
    from app.recording import session_context

    return session_context(
        metadata, source=str(args.session), calib_path=args.calib, model_path=args.model, tool_path=args.tool
    )


def pipeline_config(args: argparse.Namespace, metadata: dict[str, Any]) -> Any:
    """The recording's pipeline parameters (metadata "params", when present) with the command's changes."""
    from tracking.pipeline import PipelineConfig

    config = PipelineConfig()
    params = metadata.get("params") if isinstance(metadata.get("params"), dict) else {}
    changes: dict[str, Any] = {}
    for key in ("registration", "tps_smoothing", "labelling_method"):
        if key in params:
            changes[key] = params[key]
    # The live session's detector settings (app.runtime.state.Params in the metadata), when recorded.
    if isinstance(params.get("blobs"), dict):
        from tracking.blobs import BlobConfig

        changes["blobs"] = BlobConfig(**params["blobs"])
    if isinstance(params.get("stereo"), dict):
        from tracking.stereo import StereoConfig

        changes["stereo"] = StereoConfig(**params["stereo"])
    if args.registration is not None:
        changes["registration"] = args.registration
    if args.tps_smoothing is not None:
        changes["tps_smoothing"] = float(args.tps_smoothing)
    if args.labelling_method is not None:
        changes["labelling_method"] = args.labelling_method
    if args.threshold is not None:
        if not 0 <= args.threshold <= 255:
            raise ValueError(f"--threshold: expected 0..255, got {args.threshold}")
        changes["blobs"] = dataclasses.replace(
            changes.get("blobs", config.blobs), threshold_mode="fixed", threshold=int(args.threshold)
        )
    return dataclasses.replace(config, **changes)


def _recorded_lesions(path: Path) -> dict[float, dict[str, np.ndarray]]:
    """Recorded /tracking/result lesion estimates by capture time (rounded to 1 us)."""
    from app.recording import read_session

    out: dict[float, dict[str, np.ndarray]] = {}
    for _topic, t, payload in read_session(path, topics={"/tracking/result"}):
        ests = {}
        for les in payload.get("lesions") or []:
            est = les.get("estimate_mm")
            if est is not None and None not in est:
                ests[les["name"]] = np.asarray(est, float)
        out[round(t, 6)] = ests
    return out


def replay_headless(args: argparse.Namespace) -> dict[str, Any]:
    """Reprocess every recorded stereo pair; returns the summary."""
    from app.recording import (
        Recorder,
        RecordingSource,
        frame_result_payload,
        read_session_info,
        session_metadata,
    )
    from app.runtime.tracker import Tracker, pipeline_context

    info_ = read_session_info(args.session)
    if info_.message_counts.get("/frames/left", 0) == 0 or info_.message_counts.get("/frames/right", 0) == 0:
        raise ValueError(
            f"{args.session}: no raw frames (/frames/left + /frames/right) to replay; record the session with frames"
        )
    calib, model, tool = _context_parts(args, info_.metadata)
    config = pipeline_config(args, info_.metadata)
    context = pipeline_context(calib, model, tool, registrations=(config.registration,))
    recorded = _recorded_lesions(args.session)
    recorder = None
    if args.record is not None:
        recorder = Recorder(
            args.record,
            metadata=session_metadata(
                calib=calib, model=model, tool=tool, kind="replay", source=str(args.session), params=config
            ),
        )
    source = RecordingSource(args.session, realtime=not args.as_fast_as_possible, speed=args.speed)
    tracker = Tracker(context, config)
    frames = tool_seen = registered = 0
    modes: dict[str, int] = {}
    confidences: list[float] = []
    stage_ms: dict[str, list[float]] = {}
    change_mm: list[float] = []
    truth_err: list[float] = []
    lesion_name = model.lesions[0].name if model.lesions else ""
    t0 = time.perf_counter()
    try:
        while args.max_frames is None or frames < args.max_frames:
            frame = source.read()
            if frame is None:
                break
            result = tracker.process_frame(frame)
            frames += 1
            tool_seen += result.tool is not None
            confidences.append(float(result.confidence))
            if result.registration is not None:
                registered += 1
                modes[result.registration.mode] = modes.get(result.registration.mode, 0) + 1
            for name, ms in result.stage_ms.items():
                stage_ms.setdefault(name, []).append(float(ms))
            les = result.lesion(lesion_name)
            est = None if les is None else les.estimate_mm
            if est is not None and np.all(np.isfinite(est)):
                old = recorded.get(round(frame.t_capture, 6), {}).get(lesion_name)
                if old is not None:
                    change_mm.append(float(np.linalg.norm(np.asarray(est) - old)))
                truth = (frame.truth or {}).get("world")
                if truth is not None:
                    truth_err.append(float(np.linalg.norm(np.asarray(est) - truth.lesion_mm)))
            if recorder is not None:
                recorder.write("/tracking/result", frame.t_capture, frame_result_payload(result))
                truth = (frame.truth or {}).get("world")
                if truth is not None:
                    recorder.write("/truth", frame.t_capture, truth.to_json())
    finally:
        source.close()
        if recorder is not None:
            recorder.close()
    elapsed = time.perf_counter() - t0
    return {
        "session": str(args.session),
        "session_complete": info_.complete,
        "frames": frames,
        "elapsed_s": elapsed,
        "frames_per_s": frames / elapsed if elapsed > 0 else None,
        "paced": not args.as_fast_as_possible,
        "params": {
            "registration": config.registration,
            "tps_smoothing": config.tps_smoothing,
            "labelling_method": config.labelling_method,
            "blob_threshold": config.blobs.threshold,
        },
        "tool_visible_fraction": tool_seen / frames if frames else None,
        "registered_fraction": registered / frames if frames else None,
        "registration_modes": modes,
        "labelling_confidence": summary_stats(confidences),
        "lesion_change_vs_recorded_mm": summary_stats(change_mm),
        "lesion_error_vs_truth_mm": summary_stats(truth_err),
        "stage_ms": {name: summary_stats(v) for name, v in stage_ms.items()},
        "recorded_to": str(args.record) if args.record is not None else None,
    }


def _replay_in_app(args: argparse.Namespace) -> int:
    """The replayed frames through the live app (viewer + guidance, no device) until the recording ends."""
    from app.recording import RecordingSource, read_session_info
    from app.runtime.config import RecordingConfig, ServerConfig
    from app.runtime.session import Session, SessionOptions
    from app.runtime.state import SharedState, default_params

    info_ = read_session_info(args.session)
    calib, model, tool = _context_parts(args, info_.metadata)
    changes: dict[str, Any] = {}
    if args.registration is not None:
        changes["registration"] = args.registration
    if args.tps_smoothing is not None:
        changes["tps_smoothing"] = float(args.tps_smoothing)
    state = SharedState(model=model, calib=calib, tool=tool, params=default_params(**changes))
    source = RecordingSource(
        args.session, realtime=not args.as_fast_as_possible, speed=args.speed, restamp=True
    )
    session = Session(
        state=state,
        source=source,
        link=None,
        options=SessionOptions(
            # A replay has no device link: it steers nothing, so any bind address is allowed (with a warning).
            server=ServerConfig(host=args.host, port=args.port, allow_remote_control=True),
            recording=RecordingConfig(path=args.record),
        ),
    )
    session.start()
    try:
        if session.url:
            info(f"replay: open {session.url} in a browser")
            print(json.dumps({"url": session.url}), flush=True)
        while not session.failed.is_set() and not session.done.is_set():
            if source.ended:
                time.sleep(1.0)  # let the last results reach the viewer
                break
            time.sleep(0.1)
    finally:
        session.stop()
    if args.summary is not None:
        from app.report import jsonable

        args.summary.write_text(json.dumps(jsonable(session.summary()), indent=2) + "\n", encoding="utf-8")
    if session.failed.is_set():
        info(f"replay: the session failed: {session.error}")
        return 1
    return 0


def run(args: argparse.Namespace) -> int:
    if args.summary is not None and not args.summary.parent.exists():
        raise FileNotFoundError(f"--summary: folder {args.summary.parent} does not exist")
    if not args.headless:
        return _replay_in_app(args)
    summary = replay_headless(args)
    if args.summary is not None:
        from app.report import jsonable

        args.summary.write_text(json.dumps(jsonable(summary), indent=2) + "\n", encoding="utf-8")
    err = summary["lesion_error_vs_truth_mm"]
    info(
        f"replay: {summary['frames']} frames in {summary['elapsed_s']:.1f} s; tool seen "
        f"{100 * (summary['tool_visible_fraction'] or 0):.0f}%"
        + (f"; lesion error vs truth {err['mean']:.2f} mm (max {err['max']:.2f})" if err else "")
    )
    print_json(summary)
    return 0 if summary["frames"] > 0 else 1
