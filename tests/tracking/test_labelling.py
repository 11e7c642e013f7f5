"""tracking/labelling.py: production breast-marker labelling (tracking + re-acquisition), inputs, bench section."""

from __future__ import annotations

from dataclasses import replace

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from tracking.labelling import LabelConfig, LabelResult, LabelState, label_markers
from tracking.labelling_eval import (
    Scenario,
    _rot,
    evaluate,
    hemi_ellipsoid_markers,
    simulate_sequence,
    static_scene,
)

CFG = LabelConfig()
_scene = static_scene


# ---------------------------------------------------------------------------------------------- production


@pytest.mark.parametrize("seed", range(4))
def test_startup_labels_noisy_occluded_scene_with_distractors(seed: int) -> None:
    model, pts, truth = _scene(seed)
    res, state = label_markers(pts, model, None, CFG)
    assert isinstance(res, LabelResult) and isinstance(state, LabelState)
    np.testing.assert_array_equal(res.labels, truth)
    assert res.reacquired and res.method == "production"
    assert res.missing == tuple(np.flatnonzero(truth < 0))
    # every label checked against the others and the free points: sure of each, and of the frame
    found = res.labels >= 0
    assert np.all(res.marker_confidence[found] > 0.9) and np.all(np.isnan(res.marker_confidence[~found]))
    assert 0.9 < res.confidence <= 1.0
    assert np.array_equal(res.marker_age, np.where(found, 0, -1))


def test_production_sequences_with_deformation_are_at_least_99_percent_correct() -> None:
    # a marker reappearing (the occluded set changes every 40 frames) may take a few frames to be sure of:
    # missing then, never wrong
    fractions = []
    for seed in range(7, 12):
        model, frames = simulate_sequence(Scenario(n_frames=200), seed=seed)
        res = evaluate(model, frames, method="production")
        assert not res.frame_wrong.any(), f"seed {seed}"
        assert res.correct_fraction >= 0.97, f"seed {seed}"
        assert res.reacquisitions <= 3  # start-up, then tracking
        fractions.append(res.correct_fraction)
    assert np.mean(fractions) >= 0.99


def test_tracking_absorbs_deformation_beyond_the_model_tolerance_after_startup() -> None:
    # deformation growing to 18 mm: the model tolerance alone would no longer accept the set
    model, frames = simulate_sequence(Scenario(n_frames=200, deform_start_mm=4.0, deform_end_mm=18.0), seed=3)
    cfg = replace(CFG, max_model_violation=1.0)
    res = evaluate(model, frames, method="production", config=cfg)
    assert res.correct_fraction >= 0.98
    assert res.reacquisitions == 1


def test_reacquires_after_a_jump() -> None:
    model, frames = simulate_sequence(Scenario(n_frames=60, tool=False), seed=4)
    state = None
    for fr in frames[:30]:
        res, state = label_markers(fr.points_mm, model, state, CFG)
    assert not res.reacquired
    # the patient (or the camera) moves abruptly: 60 mm and 25 degrees between two frames
    r = _rot(np.array([0.0, np.deg2rad(25.0), 0.0]))
    outcomes = []
    for fr in frames[30:40]:
        c = fr.points_mm.mean(axis=0)
        pts = (fr.points_mm - c) @ r.T + c + np.array([60.0, 0.0, 0.0])
        res, state = label_markers(pts, model, state, CFG)
        outcomes.append((res.reacquired, bool(np.array_equal(res.labels, fr.truth))))
    assert any(reacq for reacq, _ in outcomes[:2])
    assert all(ok for _, ok in outcomes[1:])


def test_a_static_reflection_standing_in_for_a_hidden_marker_is_dropped_as_the_breast_moves() -> None:
    rng = np.random.default_rng(12)
    model = hemi_ellipsoid_markers(10, rng)
    base = model @ _rot(np.array([np.pi, 0.0, 0.0])).T + np.array([0.0, 0.0, 400.0])
    state = None
    labels = []
    reflection = None
    for f in range(120):
        cam = base + np.array([0.25 * f, 0.0, 0.0])  # slow drift of the patient
        vis = np.ones(10, dtype=bool)
        if 20 <= f < 80:
            vis[0] = False  # marker 0 hidden; a reflection fixed in the camera frame right beside it
        if f == 20:
            reflection = cam[0] + np.array([0.0, 1.5, 0.0])
        pts = cam[vis]
        if reflection is not None:
            pts = np.vstack([pts, reflection])
        pts = pts + rng.normal(scale=0.3, size=pts.shape)
        res, state = label_markers(pts, model, state, CFG)
        labels.append(res.labels[0])
        if vis[0]:
            assert res.labels[0] == 0, f"frame {f}"
    # the reflection is taken while it sits on the marker's place, then dropped once it has drifted away
    assert labels[60:80] == [-1] * 20


def test_marker_hidden_at_startup_is_found_although_its_model_prediction_is_poor() -> None:
    # 4 of 10 markers hidden at start-up: markers never measured are predicted from the model only, poorly
    # where the deformation is strong; they are found when they appear, and no label is wrong meanwhile
    model, frames = simulate_sequence(Scenario(n_frames=100, n_occluded=4), seed=38)
    res = evaluate(model, frames, method="production")
    assert res.correct_fraction >= 0.97
    assert not res.frame_wrong.any()


def test_constant_velocity_prediction_tracks_a_steadily_moving_breast() -> None:
    model, pts0, truth = _scene(10, n_distractors=3, occluded=1)
    cfg = replace(CFG, constant_velocity=True)
    state = None
    for f in range(40):
        pts = pts0 + np.array([4.0 * f, 0.0, 0.0])  # 4 mm per frame
        res, state = label_markers(pts, model, state, cfg)
        np.testing.assert_array_equal(res.labels, truth)
        assert res.reacquired == (f == 0)


def test_exclude_is_honoured() -> None:
    model, pts, truth = _scene(5)
    ex = np.zeros(len(pts), dtype=bool)
    ex[truth[truth >= 0][0]] = True
    marker = int(np.flatnonzero(truth >= 0)[0])
    res, _ = label_markers(pts, model, None, CFG, exclude=ex)
    assert not np.any(np.isin(res.labels, np.flatnonzero(ex)))
    assert res.labels[marker] == -1
    expect = truth.copy()
    expect[marker] = -1
    np.testing.assert_array_equal(res.labels, expect)
    for method in ("paper-distance", "paper-permutation"):
        res, _ = label_markers(pts, model, None, CFG, method=method, exclude=ex)
        assert not np.any(np.isin(res.labels, np.flatnonzero(ex)))


@pytest.mark.parametrize("seed", range(3))
def test_mirror_image_is_not_labelled_with_high_confidence(seed: int) -> None:
    model, pts, truth = _scene(seed, n_distractors=0, occluded=0)
    res, _ = label_markers(pts, model, None, CFG)
    assert res.confidence > 0.9 and np.array_equal(res.labels, truth)
    # identical distance matrix, opposite handedness: distances alone would accept all 10 markers; the proper
    # rigid fit leaves at most the subset that a near-symmetric (ellipsoidal) layout happens to reproduce
    mirrored = pts * np.array([-1.0, 1.0, 1.0])
    res, _ = label_markers(mirrored, model, None, CFG)
    assert (res.labels >= 0).sum() <= 7
    assert res.confidence < 0.75


@settings(max_examples=15, deadline=None)
@given(
    seed=st.integers(0, 10_000),
    angles=st.lists(st.floats(-3.1, 3.1), min_size=3, max_size=3),
    shift=st.lists(st.floats(-200.0, 200.0), min_size=3, max_size=3),
)
def test_startup_labelling_is_invariant_to_pose_and_point_order(seed, angles, shift) -> None:
    model, pts, _ = _scene(seed % 50)
    res, _ = label_markers(pts, model, None, CFG)
    rng = np.random.default_rng(seed)
    perm = rng.permutation(len(pts))
    moved = pts[perm] @ _rot(np.asarray(angles)).T + np.asarray(shift)
    res2, _ = label_markers(moved, model, None, CFG)
    inv = np.argsort(perm)
    expect = np.where(res.labels >= 0, inv[np.maximum(res.labels, 0)], -1)
    np.testing.assert_array_equal(res2.labels, expect)
    assert res2.confidence == pytest.approx(res.confidence)


def test_a_state_from_another_model_restarts_the_labelling() -> None:
    model, pts, truth = _scene(14)
    _, state = label_markers(pts, model, None, CFG)
    res, _ = label_markers(pts, model, state, CFG)
    assert not res.reacquired
    other = model[::-1].copy()  # same size, different marker order: a different model
    res, _ = label_markers(pts, other, state, CFG)
    assert res.reacquired
    np.testing.assert_array_equal(res.labels, truth[::-1])


def test_too_few_points_gives_all_missing_and_zero_confidence() -> None:
    model, pts, truth = _scene(7, n_distractors=0)
    res, state = label_markers(pts[:3], model, None, CFG)
    assert np.all(res.labels == -1) and res.confidence == 0.0
    assert res.missing == tuple(range(10))
    res, _ = label_markers(np.zeros((0, 3)), model, state, CFG)
    assert np.all(res.labels == -1)


# ---------------------------------------------------------------------------------------------- paper baselines


def test_bench_section_reports_accuracy_and_stage_times_for_all_methods() -> None:
    from app.bench import labelling as bench

    out = bench.measure(
        n_sequences=1,
        n_frames=30,
        n_permutation_sequences=1,
        permutation_frames=5,
        stress_sequences=1,
        seed=0,
    )
    for stage in (
        "labelling_production",
        "labelling_paper_distance",
        "labelling_paper_permutation",
        "find_tool",
    ):
        assert out["stages_ms"][stage]["n"] > 0
    fractions = out["labelling_correct_fraction"]
    assert set(fractions) == {"production", "paper-distance", "paper-permutation"}
    assert fractions["production"] == 1.0
    assert out["labelling_frames"] == {"production": 30, "paper-distance": 30, "paper-permutation": 5}
    assert set(out["labelling_production_stress_correct_fraction"]) >= {"occluded_4", "distractors_12"}


def test_the_scenario_suite_scores_frames_and_reports_reliability() -> None:
    """A small version of the bench's suite: a clean case, a stand-in case and an ambiguous one, point-level and
    (the first) rendered with both appearances; the table, reliability bins and aims are what the bench prints."""
    from app.bench import labelling as bench
    from tracking import labelling_suite as suite

    cases = tuple(c for c in suite.CASES if c.name in ("standard (issue 4)", "reflection near hidden marker"))
    cases += tuple(c for c in suite.CASES if c.name == "two stand-ins 2.5 mm")
    out = bench.suite_report("small", cases=cases)
    rows = {(r["case"], r["where"]): r for r in out["labelling_suite"]}
    assert ("standard (issue 4)", "rendered:soft") in rows and ("two stand-ins 2.5 mm", "points") in rows
    assert rows[("standard (issue 4)", "points")]["fully_right"] >= 0.97
    assert all(r["wrong_confident"] == 0 for r in rows.values())
    bins = out["labelling_reliability"]["frames"]
    assert sum(b["n"] for b in bins) > 0 and all(0.0 <= b["lo"] < b["hi"] <= 1.0 for b in bins)
    assert out["labelling_aims"]["wrong_confident"] == 0
    text = out["tables"]["labelling suite"]
    assert text[0].startswith("case") and any("rendered:sharp" in line for line in text)
    assert any(line.startswith("aims:") for line in out["tables"]["labelling reliability"])


def test_calibration_fit_is_monotone_and_shrinks_sparse_bins_towards_the_raw_value() -> None:
    from tracking import labelling_suite as suite
    from tracking.labelling_calibration import calibrate

    rng = np.random.default_rng(0)
    raw = np.concatenate([rng.uniform(0.5, 0.7, 400), rng.uniform(0.999, 1.0, 4000), [0.05]])
    right = np.concatenate([rng.random(400) < 0.9, np.ones(4000, dtype=bool), [True]])
    table = suite._shrunk_table(raw, right, prior=20.0)
    values = [v for _, v in table]
    assert values == sorted(values)
    assert calibrate("x", np.array([0.6]), {"x": table})[0] == pytest.approx(0.88, abs=0.03)
    # a single sample at 0.05 that was right moves the bin only part of the way (20 pseudo-counts at 0.05)
    assert calibrate("x", np.array([0.05]), {"x": table})[0] < 0.2
    with pytest.raises(ValueError, match="kind: expected one of"):
        calibrate("nope", 0.5)


# ---------------------------------------------------------------------------------------------- validation


def test_label_markers_validates_inputs() -> None:
    model, pts, _ = _scene(9)
    with pytest.raises(ValueError, match=r"method: expected one of"):
        label_markers(pts, model, None, CFG, method="magic")
    with pytest.raises(ValueError, match=r"points_mm: expected an \(N, 3\) array"):
        label_markers(pts[:, :2], model, None, CFG)
    with pytest.raises(ValueError, match=r"model_markers_mm: expected an \(N, 3\) array with N >= 3"):
        label_markers(pts, model[:2], None, CFG)
    with pytest.raises(ValueError, match=r"exclude: expected a \(14,\) bool array"):
        label_markers(pts, model, None, CFG, exclude=np.zeros(3, dtype=bool))
    with pytest.raises(ValueError, match=r"config: expected a LabelConfig"):
        label_markers(pts, model, None, {"gate_mm": 3})
    _, state = label_markers(pts, model, None, CFG)
    with pytest.raises(ValueError, match=r"state: expected a state for 9 model markers, got one for 10"):
        label_markers(pts, model[:9], state, CFG)


@pytest.mark.parametrize(
    ("field", "value", "message"),
    [
        ("gate_mm", 0.0, r"LabelConfig.gate_mm: expected a finite number > 0"),
        ("strain_rel", -0.1, r"LabelConfig.strain_rel: expected a finite number >= 0"),
        ("accept_probability", 1.2, r"LabelConfig.accept_probability: expected a number in \[0, 1\]"),
        ("clutter_per_mm3", 0.0, r"LabelConfig.clutter_per_mm3: expected a finite number > 0"),
        ("drift_window", 1, r"LabelConfig.drift_window: expected an int >= 2"),
        ("calibrated", 1, r"LabelConfig.calibrated: expected a bool"),
        ("min_markers", 2, r"LabelConfig.min_markers: expected an int >= 3"),
        ("hold_markers", 1, r"LabelConfig.hold_markers: expected an int >= 2"),
        ("hold_markers", 5, r"LabelConfig.hold_markers: expected at most min_markers \(4\), got 5"),
        ("min_confidence", 1.5, r"LabelConfig.min_confidence: expected a number in \[0, 1\]"),
        ("max_search_nodes", 0, r"LabelConfig.max_search_nodes: expected an int >= 1"),
    ],
)
def test_label_config_validation(field: str, value: object, message: str) -> None:
    with pytest.raises(ValueError, match=message):
        LabelConfig(**{field: value})
