"""Calibration of the labeller's confidences: raw posterior -> reported probability.

The production labeller (`tracking.labelling`) computes, per labelled marker, a posterior probability that its
point is that marker under a simple model (heavy-tailed prediction error, uniform stray points). The model is
an approximation, so the raw value is mapped through a monotone table fitted on simulated sequences
(`tracking.labelling_suite.fit_calibration`, isotonic regression of "label right" on the raw value, on sequences
other than those the reliability table is measured on). The tables are per kind of evidence:

- ``"tracked"``: a marker followed from the previous frame for at least `confirm_frames` frames;
- ``"young"``: found less than `confirm_frames` frames ago (start-up or re-found);
- ``"frame"``: the frame's confidence (the product of its markers' calibrated values) -> the probability that
  every label in the frame is right.

Each table is a tuple of (raw log-odds, calibrated probability) knots, both columns non-decreasing (log-odds,
because most raw values crowd near 1 - 1e-9); values between knots are interpolated linearly, outside the
first/last knot held; an empty table leaves the raw value as it is. Regenerate with `python -m tracking.labelling_suite
--fit-calibration` and paste its output here.
"""

from __future__ import annotations

import numpy as np

KINDS: tuple[str, ...] = ("tracked", "young", "frame")

LOG_ODDS_CLIP = 30.0

# Empty (identity) until fitted: (raw log-odds, calibrated probability) knots per kind.
CALIBRATION: dict[str, tuple[tuple[float, float], ...]] = {"tracked": (), "young": (), "frame": ()}


def log_odds(p: np.ndarray | float) -> np.ndarray:
    """log(p / (1 - p)), clipped to +-LOG_ODDS_CLIP."""
    q = np.clip(np.asarray(p, dtype=np.float64), 1e-13, 1.0 - 1e-13)
    return np.clip(np.log(q) - np.log1p(-q), -LOG_ODDS_CLIP, LOG_ODDS_CLIP)


def calibrate(
    kind: str, raw: np.ndarray | float, table: dict[str, tuple[tuple[float, float], ...]] | None = None
) -> np.ndarray:
    """Reported probabilities for raw posteriors `raw` (any shape, 0..1; NaN stays NaN) of the given kind.

    Raises:
        ValueError: unknown kind, or a table whose knots are not non-decreasing.
    """
    table = CALIBRATION if table is None else table
    if kind not in table:
        raise ValueError(f"kind: expected one of {sorted(table)}, got {kind!r}")
    raw = np.asarray(raw, dtype=np.float64)
    if len(table[kind]) == 0:
        return raw.copy()
    knots = np.asarray(table[kind], dtype=np.float64)
    if knots.ndim != 2 or knots.shape[1] != 2 or len(knots) < 2 or np.any(np.diff(knots, axis=0) < 0):
        raise ValueError(f"calibration table {kind!r}: expected >= 2 non-decreasing (raw, calibrated) knots")
    return np.interp(log_odds(raw), knots[:, 0], knots[:, 1])
