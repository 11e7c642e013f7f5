"""Calibration of the labeller's confidences: raw posterior -> reported probability.

The production labeller (`tracking.labelling`) computes, per labelled marker, a posterior probability that its
point is that marker under a simple model (heavy-tailed prediction error, uniform stray points). The model is
an approximation, so the raw value is mapped through a monotone table fitted on simulated sequences
(`tracking.labelling_suite.fit_calibration`: per bin of raw log-odds the fraction of labels right, shrunk
towards the raw value by pseudo-counts, made monotone; on sequences other than those the reliability table is
measured on). The tables are per kind of evidence:

- ``"tracked"``: a marker followed from the previous frame for at least `confirm_frames` frames;
- ``"young"``: found less than `confirm_frames` frames ago (start-up or re-found);
- ``"frame"``: the frame's confidence (the product of its markers' calibrated values) -> the probability that
  every label in the frame is right.

Each table is a tuple of (raw log-odds, calibrated probability) knots, both columns non-decreasing (log-odds,
because most raw values crowd near 1 - 1e-9); values between knots are interpolated linearly, outside the
first/last knot held; an empty table leaves the raw value as it is. The simulated sequences set what these
tables can know: they are fitted on the scenario suite's cases, whose stand-ins are rarer than the suite's
ambiguous cases make them, and whose wrong labels are few; a model of the world the suite does not cover may
need its own fit.
"""

from __future__ import annotations

import numpy as np

KINDS: tuple[str, ...] = ("tracked", "young", "frame")

LOG_ODDS_CLIP = 30.0

# Fitted by `python -m app.bench.labelling --fit-calibration` (point-level suite, size "full", seeds 1000-1003,
# held out from the seeds the reliability table is measured on): (raw log-odds, calibrated probability) knots.
CALIBRATION: dict[str, tuple[tuple[float, float], ...]] = {
    "tracked": (
        (4.538, 0.9896),
        (5.698, 0.9983),
        (6.640, 0.9998),
        (7.616, 1.0000),
        (9.343, 1.0000),
        (11.736, 1.0000),
        (13.122, 1.0000),
    ),
    "young": (
        (-2.290, 0.1352),
        (-0.618, 0.8288),
        (0.523, 0.9065),
        (1.568, 0.9770),
        (2.536, 0.9979),
        (3.501, 0.9995),
        (4.596, 0.9995),
        (5.515, 1.0000),
        (6.491, 1.0000),
        (7.446, 1.0000),
        (8.851, 1.0000),
        (10.382, 1.0000),
    ),
    "frame": (
        (-0.460, 0.5555),
        (0.409, 0.6919),
        (1.651, 0.9519),
        (2.547, 0.9862),
        (3.633, 0.9933),
        (4.615, 0.9991),
        (5.566, 0.9996),
        (6.555, 0.9996),
        (7.575, 0.9996),
        (8.777, 1.0000),
        (11.338, 1.0000),
        (15.236, 1.0000),
    ),
}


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
