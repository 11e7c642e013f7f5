"""Topic payloads: what each recorded message holds (docs/recording.md), and the metadata that makes a
recording self-contained."""

from __future__ import annotations

import dataclasses
from typing import Any

import numpy as np

from app.report import jsonable


def _blobs_payload(blobs: Any) -> dict[str, Any]:
    return {
        "centroids_px": np.asarray(blobs.centroids_px),
        "area_px": np.asarray(blobs.area_px),
        "circularity": np.asarray(blobs.circularity),
        "fill": np.asarray(blobs.fill),
    }


def frame_result_payload(
    result: Any, *, include_surface: bool = False, decimals: int | None = None
) -> dict[str, Any]:
    """A `tracking.pipeline.FrameResult` as plain JSON: the `/tracking/result` payload, and what `breastnav
    locate` and `track` print (docs/recording.md lists the fields).

    Args:
        result: the frame result.
        include_surface: add the warped surface (V x 3; large, and recomputable from the markers).
        decimals: round floats (printed results); None keeps full precision (recordings).
    """
    points = result.points
    tool = result.tool
    reg = result.registration
    doc: dict[str, Any] = {
        "index": int(result.index),
        "t_capture": float(result.t_capture),
        "n_blobs": [len(result.blobs_left), len(result.blobs_right)],
        "blobs_left": _blobs_payload(result.blobs_left),
        "blobs_right": _blobs_payload(result.blobs_right),
        "points_mm": np.asarray(points.points_mm),
        "reprojection_px": np.asarray(points.reprojection_px),
        "left_index": np.asarray(points.left_index),
        "right_index": np.asarray(points.right_index),
        "labels": np.asarray(result.labels),
        "markers": [
            None if not np.all(np.isfinite(row)) else row for row in np.asarray(result.markers_camera_mm)
        ],
        "missing": list(result.missing),
        "spurious": list(result.spurious),
        "confidence": float(result.confidence),
        "marker_confidence": [float(c) for c in np.asarray(result.marker_confidence, dtype=np.float64)],
        "ambiguous": list(result.ambiguous),
        "uncertain": bool(result.uncertain),
        "uncertain_reason": result.uncertain_reason,
        "reacquired": bool(result.reacquired),
        "tool": None
        if tool is None
        else {
            "T_camera_tool": np.asarray(tool.T_camera_tool),
            "tip_mm": np.asarray(tool.tip_mm),
            "axis": np.asarray(tool.axis),
            "fre_mm": float(tool.fre_mm),
            "point_indices": np.asarray(tool.point_indices),
            "n_markers": int(tool.n_markers),
            "left_out": [int(i) for i in tool.left_out],
        },
        "tool_message": result.tool_message,
        "registration": None
        if reg is None
        else {
            "mode": reg.mode,
            "fell_back": bool(reg.fell_back),
            "message": reg.message,
            "fre_mm": float(reg.fre_mm),
            "rigid_fre_mm": float(reg.rigid_fre_mm),
            "n_markers": int(reg.n_markers),
        },
        "lesions": [
            {
                "name": les.name,
                "estimate_mm": np.asarray(les.estimate_mm),
                "expected_error_mm": float(les.expected_error_mm),
                "model_error_mm": float(les.model_error_mm),
                "labelling_error_mm": float(les.labelling_error_mm),
                "total_error_mm": float(les.total_error_mm),
            }
            for les in result.lesions
        ],
        "stage_ms": dict(result.stage_ms),
    }
    if include_surface and result.surface_camera_mm is not None:
        doc["surface_camera_mm"] = np.asarray(result.surface_camera_mm)
    return jsonable(doc, decimals=decimals)


def dataclass_payload(obj: Any) -> dict[str, Any]:
    """Any frozen dataclass (SteeringDecision, DeviceStatus, LinkStats, Cue, Event...) -> JSON dict."""
    if not (dataclasses.is_dataclass(obj) and not isinstance(obj, type)):
        raise ValueError(f"expected a dataclass instance, got {type(obj).__name__}")
    return jsonable(obj)


def session_metadata(*, calib: Any, model: Any, tool: Any, **extra: Any) -> dict[str, Any]:
    """Recorder metadata that makes a recording self-contained for `breastnav replay`.

    Keys: "calibration" (CALIB.json object), "tool" (tool-file object), "model" (`mri.model.model_to_dict`, surface inline), plus `extra`
    (e.g. kind="session", params=..., config path). Pass it as `Recorder(path, metadata=session_metadata(...))`.
    """
    from mri.model import model_to_dict
    from tracking.calibration import calibration_to_json
    from tracking.tool import tool_to_dict

    return {
        "calibration": calibration_to_json(calib),
        "tool": tool_to_dict(tool),
        "model": model_to_dict(model),
        **extra,
    }
