"""tracking/registration_eval.py: every registration mode on two tissue models (THE RULE: FE is tested against the
analytic model and the hyperelastic simulator, and its estimator mesh comes from the phantom MRI, not from either)."""

from __future__ import annotations

import numpy as np
import pytest

from mri.phantom import make_phantom
from mri.segment import SegmentationConfig, auto_thresholds
from mri.tetmesh import tetmesh_from_volume
from tracking.fem import fem_basis
from tracking.registration_eval import (
    compare,
    evaluate,
    format_tables,
    large_cases,
    sample_lesion,
    sample_skin_markers,
)
from tracking.sim.tissue import BreastBody


@pytest.fixture(scope="module")
def phantom():
    volume, truth = make_phantom(0, shape=(128, 128, 80), spacing_mm=2.0)
    mesh = tetmesh_from_volume(volume, auto_thresholds(volume, SegmentationConfig())["body"], cell_mm=7.0)
    return BreastBody.from_phantom(truth["body"]), mesh, fem_basis(mesh, patch_spacing_mm=22.0)


def test_samplers_respect_their_constraints(phantom):
    body, _mesh, _basis = phantom
    rng = np.random.default_rng(0)
    entry = body.skin_point(body.anterior)[0]
    m = sample_skin_markers(rng, body, 10, avoid_mm=entry)
    d = np.linalg.norm(m[:, None] - m[None], axis=2) + 1e9 * np.eye(10)
    assert d.min() >= 18.0 and np.min(np.linalg.norm(m - entry, axis=1)) >= 20.0
    les = sample_lesion(rng, body)
    assert (les - body.centre_mm) @ body.anterior >= 11.0 - 1e-9
    with pytest.raises(ValueError, match="cannot place 40 markers"):
        sample_skin_markers(rng, body, 40, min_separation_mm=40.0)


def test_evaluation_reports_every_mode_with_tests_and_tables(phantom):
    body, mesh, basis = phantom
    res = evaluate("small", body=body, mesh=mesh, basis=basis, n_scenarios=3, layouts_per_scenario=2, seed=1)
    modes = ("rigid", "tps", "ebs", "fem", "hybrid")
    assert set(res.errors_mm) == set(modes) and len(res.displacement_mm) == 6
    assert all(len(v) == 6 and np.all(v >= 0) for v in res.errors_mm.values())
    assert (
        np.all(res.expected_mm["fem"] > 0)
        and np.all(res.expected_mm["hybrid"] > 0)
        and res.tissue == "analytic"
    )
    c = compare(res)
    assert set(c["wilcoxon"]) == {f"{a} vs {b}" for i, a in enumerate(modes) for b in modes[i + 1 :]}
    assert all(0.0 <= t["p"] <= 1.0 for t in c["wilcoxon"].values())
    text = format_tables([c])
    assert "small deformations (analytic tissue, 6 trials)" in text and "tps vs fem" in text
    with pytest.raises(ValueError, match="regime: expected 'small' or 'large', got 'huge'"):
        evaluate("huge", body=body, mesh=mesh)


@pytest.mark.slow
@pytest.mark.timeout(1200)  # a few hyperelastic solves: minutes on a machine shared with other CPU-bound work
def test_fem_and_hybrid_beat_tps_and_rigid_on_both_tissue_models(phantom):
    body, mesh, basis = phantom
    small = evaluate(
        "small", body=body, mesh=mesh, basis=basis, n_scenarios=6, layouts_per_scenario=2, seed=0
    )
    cases = large_cases(body, 2, seed=0, sim_cell_mm=12.0)
    large = evaluate("large", body=body, mesh=mesh, basis=basis, cases=cases, layouts_per_scenario=3, seed=0)
    assert large.tissue == "hyperelastic" and np.all(np.isfinite(large.rotation_deg))
    for res in (small, large):
        e = {m: float(np.mean(v)) for m, v in res.errors_mm.items()}
        assert e["fem"] < e["tps"] and e["fem"] < e["rigid"], (res.regime, e)
        assert e["hybrid"] < e["tps"] and e["hybrid"] < e["rigid"], (res.regime, e)
    # the aim on large deformations is 0.6x TPS; measured here 0.60x (fem 0.61x): the bound keeps a margin
    e = {m: float(np.mean(v)) for m, v in large.errors_mm.items()}
    assert e["hybrid"] < 0.75 * e["tps"] and e["fem"] < 0.75 * e["tps"], e
