"""A start-up with few markers is not made sure by holding alone.

Under a deformation growing fast to 15 mm (the suite's "deformation 5 -> 15 mm fast", seed 505, point level), the
tracked configuration leaves the model's distance tolerance and the track is re-acquired from scratch at frame
78: five real markers, every one under another marker's label (a chance match; 16 of the 28 true pairs are out of
the tolerance, so the true interpretation is no better). The start-up is capped at few_cap, but 374b143 lifted the
cap once its tracks were few_frames old: five real markers move together, so the wrong match held, and frames
139-199 reported 1.0 with every label wrong (61 frames). The searches from scratch that the capped start-up runs
each frame (to revise it) see the frame another way in most frames; now each such contradiction restarts the
hold. The control: five markers in view from the start, the other five hidden throughout, the start-up right: its
cap still lifts.
"""

from __future__ import annotations

import numpy as np
import pytest

from tracking import labelling_suite as suite
from tracking.labelling import LabelConfig, label_markers
from tracking.labelling_eval import EVAL_TOOL_MM, Hide, Scenario, simulate_sequence
from tracking.toolfind import find_tool

THRESHOLD = 0.5  # the steering gate's


def _label(model, frames, tool: bool):
    """Per frame: (every label right, some label wrong, frame confidence, re-acquired, markers labelled)."""
    state = None
    rows = []
    for fr in frames:
        exclude = np.zeros(len(fr.points_mm), dtype=bool)
        if tool:
            match = find_tool(fr.points_mm, EVAL_TOOL_MM, tolerance_mm=2.0)
            if match is not None:
                exclude[match.indices] = True
        res, state = label_markers(
            fr.points_mm, model, state, LabelConfig(), exclude=exclude, signatures=fr.signatures
        )
        same = res.labels == fr.truth
        wrong = bool(((res.labels >= 0) & ~same).any())
        rows.append(
            (bool(same.all()), wrong, float(res.confidence), res.reacquired, int((res.labels >= 0).sum()))
        )
    return rows


def test_a_chance_match_of_real_markers_under_a_fast_deformation_is_never_reported_sure() -> None:
    case = next(c for c in suite.CASES if c.name == "deformation 5 -> 15 mm fast")
    model, frames = simulate_sequence(case.make(505, 200), seed=505)
    rows = _label(model, frames, tool=True)
    # the situation: a re-acquisition with fewer than 60 % of the markers, every label of it wrong, that holds
    starts = [f for f, r in enumerate(rows) if r[3] and r[1] and r[4] < 6]
    assert starts, "no wrong few-marker re-acquisition: the sequence no longer tests the cap"
    held = [f for f in range(starts[0], len(rows)) if rows[f][1]]
    assert len(held) >= LabelConfig().few_frames, (starts[0], len(held))
    sure = [(f, rows[f][2]) for f in held if rows[f][2] >= THRESHOLD]
    assert not sure, sure


@pytest.mark.parametrize("seed", [0, 2, 3])
def test_a_right_start_up_with_few_markers_still_becomes_sure(seed) -> None:
    hidden = tuple(int(i) for i in np.random.default_rng([seed, 11]).choice(10, 5, replace=False))
    scenario = Scenario(n_frames=90, n_occluded=0, n_distractors=4, tool=False, events=(Hide(hidden, 0, 90),))
    model, frames = simulate_sequence(scenario, seed=seed)
    rows = _label(model, frames, tool=False)
    few = LabelConfig().few_frames
    # capped while young, then sure once it has held; right throughout the end
    assert rows[0][4] == 5 and rows[0][2] <= LabelConfig().few_cap, rows[0]
    assert all(r[0] for r in rows[few:]), [f for f, r in enumerate(rows) if not r[0]]
    assert all(r[2] >= THRESHOLD for r in rows[few + 5 :]), [round(r[2], 3) for r in rows[few:]]
