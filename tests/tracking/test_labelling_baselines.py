"""tracking/labelling_baselines.py: the paper's two labelling methods (through label_markers and directly)."""

from __future__ import annotations

import itertools

import numpy as np
import pytest

from tracking.labelling import LabelConfig, label_markers
from tracking.labelling_baselines import paper_permutation
from tracking.labelling_eval import Scenario, evaluate, simulate_sequence, static_scene

CFG = LabelConfig()


def test_paper_distance_labels_a_rigidstatic_scene() -> None:
    model, pts, truth = static_scene(8, n_distractors=2, occluded=0, noise=0.2)
    res, _ = label_markers(pts, model, None, CFG, method="paper-distance")
    np.testing.assert_array_equal(res.labels, truth)
    assert res.method == "paper-distance"


def test_paper_permutation_labels_an_occluded_scene_with_distractors() -> None:
    for seed in range(3):
        model, pts, truth = static_scene(seed)
        res, _ = label_markers(pts, model, None, CFG, method="paper-permutation")
        np.testing.assert_array_equal(res.labels, truth)
        assert res.search_nodes > 0


def test_paper_baselines_on_a_short_deforming_sequence() -> None:
    model, frames = simulate_sequence(Scenario(n_frames=25, n_markers=8), seed=11)
    perm = evaluate(model, frames, method="paper-permutation")
    dist = evaluate(model, frames, method="paper-distance")
    assert perm.correct_fraction >= 0.8
    assert 0.0 <= dist.correct_fraction <= 1.0 and dist.times_ms.size == 25


@pytest.mark.parametrize("seed", range(6))
def test_permutation_branch_and_bound_equals_exhaustive_search(seed: int) -> None:
    rng = np.random.default_rng(seed)
    n, k = 4, 5
    model = rng.uniform(-50, 50, size=(n, 3))
    pts = np.vstack([model[:3] + rng.normal(scale=3.0, size=(3, 3)), rng.uniform(-50, 50, size=(2, 3))])
    dm = np.linalg.norm(model[:, None] - model[None], axis=-1)
    dp = np.linalg.norm(pts[:, None] - pts[None], axis=-1)
    lam2 = CFG.missing_penalty_mm**2

    def cost(lab) -> float:
        s = 0.0
        for a, b in itertools.combinations(range(n), 2):
            s += lam2 if lab[a] < 0 or lab[b] < 0 else (dp[lab[a], lab[b]] - dm[a, b]) ** 2
        return s

    best = min(
        cost(lab)
        for lab in itertools.product(range(-1, k), repeat=n)
        if len([j for j in lab if j >= 0]) == len({j for j in lab if j >= 0})
    )
    lab, mse, nodes = paper_permutation(
        pts,
        dm,
        -np.ones(n, dtype=np.int64),
        missing_penalty_mm=CFG.missing_penalty_mm,
        max_nodes=CFG.max_search_nodes,
    )
    assert mse * (n * (n - 1) // 2) == pytest.approx(best)
    assert cost(lab) == pytest.approx(best)
    # the starting labellings only bound the search: the optimum does not depend on them
    starts = [np.array([4, 3, 2, 1]), np.array([0, -1, 1, -1])]
    _, mse2, _ = paper_permutation(
        pts, dm, starts, missing_penalty_mm=CFG.missing_penalty_mm, max_nodes=CFG.max_search_nodes
    )
    assert mse2 == pytest.approx(mse)
