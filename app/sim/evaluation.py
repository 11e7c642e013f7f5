"""Scoring the navigation against the simulated world's ground truth (the paper's EM sensors).

Used by the live demo (its summary), the study and the tests: labelling correctness per frame, the
tip-to-lesion error in the needle frame (paper Table II), and the accumulator a running session feeds.
Nothing here is used to navigate: the navigation only ever sees camera images.
"""

from __future__ import annotations

import threading
from typing import Any

import numpy as np

from app.report import summary_stats
from app.sim.truth import WorldTruth
from tracking.geometry import unit


def labelling_correct(result: Any, truth: WorldTruth, *, tolerance_mm: float = 3.0) -> bool:
    """Did labelling get every marker right in this frame (against the simulator's ground truth)?

    A labelled marker must be the point at its true position; an unlabelled marker is an error only when a
    reconstructed point was there to be labelled (markers hidden or merged in the images are the optics' loss,
    not labelling's).
    """
    points = np.asarray(result.points.points_mm, float).reshape(-1, 3)
    for i, label in enumerate(np.asarray(result.labels)):
        true = truth.markers_mm[i]
        if label >= 0:
            if np.linalg.norm(points[label] - true) > tolerance_mm:
                return False
        elif (
            truth.visible[i]
            and len(points)
            and np.min(np.linalg.norm(points - true, axis=1)) < tolerance_mm / 2
        ):
            return False
    return True


def needle_frame_error(lesion_mm: np.ndarray, tip_mm: np.ndarray, T_camera_needle: np.ndarray) -> np.ndarray:  # noqa: N803
    """(3,) lesion - tip in the needle frame: x, y normal to the needle, z along it (paper Table II)."""
    return np.asarray(T_camera_needle, float)[:3, :3].T @ (
        np.asarray(lesion_mm, float) - np.asarray(tip_mm, float)
    )


def final_error(truth: WorldTruth) -> dict[str, float]:
    """Tip-to-lesion error against ground truth: norm, normal to the needle and along it (paper Table II)."""
    v = truth.lesion_mm - truth.tip_mm
    axis = unit(truth.axis)
    along = float(v @ axis)
    normal = float(np.linalg.norm(v - along * axis))
    return {"norm": float(np.linalg.norm(v)), "normal": normal, "along": along}


class TruthScore:
    """What a running session learns from the world's truth, frame by frame (thread-safe).

    The tracking thread calls `observe` for each frame that carries truth; the operator thread calls
    `mark_final` when the scripted procedure stops (the next observed truth is the final one); `summary` gives
    the demo summary's truth-based fields.
    """

    def __init__(self) -> None:
        self._lock = threading.Lock()
        self.checked = 0
        self.correct = 0
        self._lesion_errors: list[float] = []
        self.last: WorldTruth | None = None
        self.final: WorldTruth | None = None
        self._final_pending = False

    def observe(self, result: Any, truth: WorldTruth, lesion: Any | None) -> None:
        ok = labelling_correct(result, truth)
        with self._lock:
            self.checked += 1
            self.correct += ok
            if lesion is not None:
                self._lesion_errors.append(float(np.linalg.norm(lesion.estimate_mm - truth.lesion_mm)))
            self.last = truth
            if self._final_pending and self.final is None:
                self.final = truth

    def mark_final(self) -> None:
        """The procedure has stopped: the next observed truth gives the final error."""
        with self._lock:
            self._final_pending = True

    def summary(self) -> dict[str, Any]:
        with self._lock:
            truth = self.final if self.final is not None else self.last
            out: dict[str, Any] = {
                "labelling_correct_fraction": self.correct / self.checked if self.checked else None,
                "lesion_estimate_error_mm": summary_stats(self._lesion_errors),
                "final_error_mm": None if truth is None else final_error(truth),
                "final_error_at": "operator stopped" if self.final is not None else "end of run",
            }
            if self.final is not None:
                out["lesion_displacement_mm"] = self.final.lesion_displacement_mm
        return out
