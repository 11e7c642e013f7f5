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


def labelling_errors(result: Any, truth: WorldTruth, *, tolerance_mm: float = 3.0) -> tuple[int, int]:
    """(wrong, missed) markers of one frame against the simulator's ground truth: a labelled marker not at its
    true position is wrong (a flagged point within 2 tolerances counts as its own when it is nearest to it); an unlabelled marker is missed only when a reconstructed point was there to be
    labelled (markers hidden or merged in the images are the optics' loss, not labelling's)."""
    points = np.asarray(result.points.points_mm, float).reshape(-1, 3)
    flagged = result.points.flagged
    flagged = np.zeros(len(points), bool) if flagged is None else np.asarray(flagged, bool)
    wrong = missed = 0
    for i, label in enumerate(np.asarray(result.labels)):
        true = truth.markers_mm[i]
        if label >= 0:
            d = np.linalg.norm(points[label] - true)
            # a flagged point (its blob touches another: the optics says its centre may be off, and the fits
            # leave it out) is still this marker's point when no other marker is nearer
            own = (
                bool(flagged[label])
                and int(np.argmin(np.linalg.norm(truth.markers_mm - points[label], axis=1))) == i
            )
            wrong += bool(d > tolerance_mm and not (own and d < 2 * tolerance_mm))
        elif (
            truth.visible[i]
            and len(points)
            and np.min(np.linalg.norm(points - true, axis=1)) < tolerance_mm / 2
        ):
            missed += 1
    return wrong, missed


def labelling_correct(result: Any, truth: WorldTruth, *, tolerance_mm: float = 3.0) -> bool:
    """Did labelling get every marker right in this frame (none wrong, none missed; `labelling_errors`)?"""
    return labelling_errors(result, truth, tolerance_mm=tolerance_mm) == (0, 0)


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
        self.wrong_frames = 0  # frames with a marker labelled at the wrong point
        self.missed_frames = 0  # frames with a marker left unlabelled although its point was there
        self.wrong_max_confidence = 0.0  # the highest frame confidence a wrong labelling was reported with
        self._lesion_errors: list[float] = []
        self.last: WorldTruth | None = None
        self.final: WorldTruth | None = None
        self._final_pending = False

    def observe(self, result: Any, truth: WorldTruth, lesion: Any | None) -> None:
        wrong, missed = labelling_errors(result, truth)
        with self._lock:
            self.checked += 1
            self.correct += wrong == 0 and missed == 0
            self.wrong_frames += wrong > 0
            self.missed_frames += missed > 0
            if wrong:
                self.wrong_max_confidence = max(self.wrong_max_confidence, float(result.confidence))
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
                # the two ways to be not correct: a wrong label (dangerous) and a marker left out (cautious)
                "labelling_wrong_fraction": self.wrong_frames / self.checked if self.checked else None,
                "labelling_missed_fraction": self.missed_frames / self.checked if self.checked else None,
                "labelling_wrong_max_confidence": self.wrong_max_confidence if self.wrong_frames else None,
                "lesion_estimate_error_mm": summary_stats(self._lesion_errors),
                "final_error_mm": None if truth is None else final_error(truth),
                "final_error_at": "operator stopped" if self.final is not None else "end of run",
            }
            if self.final is not None:
                out["lesion_displacement_mm"] = self.final.lesion_displacement_mm
        return out
