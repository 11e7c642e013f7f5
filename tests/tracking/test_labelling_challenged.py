"""An established track whose own model check finds a better explanation must not stay sure.

A marker hidden at start-up, with a marker-like glint on the skin 6 mm from it: the glint is taken for the marker
from the model prediction of the others (nothing else is there) and its track becomes established. When the
marker comes into view, the leave-one-out model check of the track finds the marker's point a better explanation
than the glint (its posterior drops to a few per cent), but 9ee197d bounded only young tracks by that posterior:
the glint stayed marker 2 at confidence 1.0 in every frame after (32 of 32, each seed and noise below). A track's
continuity says its point is the one followed, not that it is the marker. The control: the same glint appearing
beside a true, established marker leaves that marker labelled and sure (the model favours it).
"""

from __future__ import annotations

import numpy as np
import pytest

from tracking.geometry import unit
from tracking.labelling import LabelConfig, label_markers
from tracking.labelling_eval import Hide, Scenario, StandIn, simulate_sequence

MARKER = 2
APPEAR = 40  # the hidden marker comes into view (or, in the control, the glint appears)
FRAMES = 72
THRESHOLD = 0.5  # the steering gate's


def _run(seed: int, noise_mm: float, hidden_at_start: bool):
    """Per frame: marker 2's point kind (-3 the glint, 2 the marker, None missing), its confidence, the frame's
    and its track's age."""
    off = tuple(unit(np.random.default_rng([seed, 7]).normal(size=3)) * 6.0)
    if hidden_at_start:
        events = (Hide((MARKER,), 0, APPEAR), StandIn(MARKER, 0, FRAMES, off, "skin"))
    else:
        events = (StandIn(MARKER, APPEAR, FRAMES, off, "skin"),)
    scenario = Scenario(
        n_frames=FRAMES, n_occluded=0, n_distractors=4, tool=False, noise_mm=noise_mm, events=events
    )
    model, frames = simulate_sequence(scenario, seed=seed)
    state = None
    rows = []
    for fr in frames:
        res, state = label_markers(fr.points_mm, model, state, LabelConfig(), signatures=fr.signatures)
        j = int(res.labels[MARKER])
        kind = int(fr.kinds[j]) if j >= 0 else None
        rows.append(
            (kind, float(res.marker_confidence[MARKER]), float(res.confidence), int(res.marker_age[MARKER]))
        )
    return rows


@pytest.mark.parametrize(("seed", "noise_mm"), [(0, 0.3), (1, 0.15), (3, 0.3), (6, 0.15)])
def test_an_established_glint_that_the_model_check_prefers_the_marker_to_is_not_reported_sure(
    seed, noise_mm
) -> None:
    rows = _run(seed, noise_mm, hidden_at_start=True)
    kind, _, _, age = rows[APPEAR - 1]
    # the situation: the glint holds the label, established, when the marker appears
    assert kind == -3 and age >= LabelConfig().confirm_frames, rows[APPEAR - 1]
    held = [(f, r) for f, r in enumerate(rows) if f >= APPEAR and r[0] == -3]
    sure = [(f, r[1], r[2]) for f, r in held if r[1] >= THRESHOLD or r[2] >= THRESHOLD]
    assert not sure, f"the glint held marker {MARKER} at confidence >= {THRESHOLD}: {sure[:5]}"


@pytest.mark.parametrize(("seed", "noise_mm"), [(0, 0.3), (1, 0.15)])
def test_the_same_glint_beside_an_established_true_marker_leaves_it_labelled_and_sure(seed, noise_mm) -> None:
    rows = _run(seed, noise_mm, hidden_at_start=False)
    after = rows[APPEAR:]
    assert all(r[0] == MARKER for r in after), [f + APPEAR for f, r in enumerate(after) if r[0] != MARKER]
    assert np.mean([r[1] >= 0.9 for r in after]) >= 0.9, [round(r[1], 3) for r in after]
