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
because most raw values crowd near 1 - 1e-9); values between knots are interpolated linearly, above the last
knot held, below the first (where the fit saw no samples) the raw value scaled as at the first knot; an empty
table leaves the raw value as it is. The simulated sequences set what these
tables can know: they are fitted on the scenario suite's cases, whose stand-ins are rarer than the suite's
ambiguous cases make them, and whose wrong labels are few; a model of the world the suite does not cover may
need its own fit.
"""

from __future__ import annotations

from functools import lru_cache

import numpy as np

KINDS: tuple[str, ...] = ("tracked", "young", "frame")

LOG_ODDS_CLIP = 30.0

# Fitted by `python -m app.bench.labelling --fit-calibration` (point-level suite, size "full", seeds 1000-1003,
# held out from the seeds the reliability table is measured on): (raw log-odds, calibrated probability) knots.
CALIBRATION: dict[str, tuple[tuple[float, float], ...]] = {
    "tracked": (
        (5.736, 0.9981),
        (6.587, 0.9997),
        (7.607, 1.0000),
        (9.341, 1.0000),
        (11.869, 1.0000),
        (13.123, 1.0000),
    ),
    "young": (
        (-0.574, 0.7926),
        (0.482, 0.9087),
        (1.566, 0.9738),
        (2.545, 0.9981),
        (3.544, 0.9994),
        (4.616, 0.9995),
        (5.536, 1.0000),
        (6.482, 1.0000),
        (7.445, 1.0000),
        (8.877, 1.0000),
        (10.424, 1.0000),
    ),
    "frame": (
        (-0.554, 0.4500),
        (0.457, 0.7395),
        (1.626, 0.9461),
        (2.515, 0.9825),
        (3.545, 0.9943),
        (4.636, 0.9991),
        (5.560, 0.9996),
        (6.535, 0.9996),
        (7.541, 0.9996),
        (8.757, 1.0000),
        (11.269, 1.0000),
        (15.205, 1.0000),
    ),
}


def log_odds(p: np.ndarray | float) -> np.ndarray:
    """log(p / (1 - p)), clipped to +-LOG_ODDS_CLIP."""
    q = np.clip(np.asarray(p, dtype=np.float64), 1e-13, 1.0 - 1e-13)
    return np.clip(np.log(q) - np.log1p(-q), -LOG_ODDS_CLIP, LOG_ODDS_CLIP)


def _checked_knots(rows) -> np.ndarray | None:
    """The (K, 2) knots of a table row list, None unless >= 2 non-decreasing (raw, calibrated) pairs."""
    knots = np.asarray(rows, dtype=np.float64)
    if knots.ndim != 2 or knots.shape[1] != 2 or len(knots) < 2 or np.any(np.diff(knots, axis=0) < 0):
        return None
    knots.setflags(write=False)
    return knots


@lru_cache(maxsize=32)
def _knots(rows: tuple) -> np.ndarray | None:
    """`_checked_knots` of a table's (hashable) rows, once per table (calibrate runs several times a frame)."""
    return _checked_knots(rows)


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
    rows = table[kind]
    knots = _knots(rows) if isinstance(rows, tuple) else _checked_knots(rows)
    if knots is None:
        raise ValueError(f"calibration table {kind!r}: expected >= 2 non-decreasing (raw, calibrated) knots")
    x = log_odds(raw)
    out = np.interp(x, knots[:, 0], knots[:, 1])
    # below the first knot there were no samples: scale the raw value as the first knot did, never raise it more
    p0 = 1.0 / (1.0 + np.exp(-knots[0, 0]))
    below = x < knots[0, 0]
    return np.where(below, np.minimum(raw * knots[0, 1] / p0, knots[0, 1]), out)
