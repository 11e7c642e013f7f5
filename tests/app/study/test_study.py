"""app.study + `breastnav experiment`: the simulated phantom study writes its tables, figures and statistics."""

from __future__ import annotations

import json
import math
from pathlib import Path

import numpy as np
import pytest

from app.cli import main
from app.sim.patient import farthest_point_subset
from app.study import StudyConfig, run_study, statistics

# A phantom's ground truth as `breastnav phantom` writes it (generating one takes ~30 s on the shared machine).
TRUTH = Path(__file__).resolve().parents[2] / "data" / "study" / "phantom_seed3.truth.json"


@pytest.fixture(scope="module")
def three_trials(tmp_path_factory):
    out = tmp_path_factory.mktemp("study")
    code = main(
        [
            "experiment",
            "--trials",
            "3",
            "--out",
            str(out),
            "--seed",
            "1",
            "--phantom-truth",
            str(TRUTH),
            "--no-progress",
        ]
    )
    return code, out


def test_three_trial_run_writes_every_file(three_trials, capsys):
    code, out = three_trials
    assert code == 0
    for name in ("results.json", "report.md", "targets_needle_frame.png", "error_vs_displacement.png"):
        assert (out / name).is_file() and (out / name).stat().st_size > 0, name
    assert (out / "targets_needle_frame.png").read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    report = (out / "report.md").read_text()
    assert "Table I" in report and "Table II" in report and "Wilcoxon" in report and "Spearman" in report


def test_numbers_are_finite_and_plausible(three_trials):
    _, out = three_trials
    results = json.loads((out / "results.json").read_text())
    s = results["statistics"]
    assert s["n_trials"] == 3 and s["n_ok"] == 3, s["failures"]
    assert len(results["trials"]) == 3
    t1, t2 = s["table1"], s["table2"]
    for table in (t1["tps"], t1["rigid"], t1["displacement"], t2["needle"], t2["camera"]):
        for cell in table.values():
            assert (
                math.isfinite(cell["mean"])
                and math.isfinite(cell["max"])
                and cell["max"] >= cell["mean"] >= 0
            )
    # The navigation finds the lesion to a few mm, and the deformation moved it (the study is not trivial).
    assert t1["tps"]["norm"]["mean"] < 4.0
    assert t1["rigid"]["norm"]["mean"] < 8.0
    assert 0.5 < t1["displacement"]["norm"]["mean"] < 15.0
    assert t2["needle"]["norm"]["mean"] < 8.0
    for tr in results["trials"]:
        # Table II in the two frames is the same vector, rotated.
        assert np.linalg.norm(tr["d_needle_mm"]) == pytest.approx(np.linalg.norm(tr["d_camera_mm"]), abs=1e-6)
        err = np.array(tr["tps"]["estimate_mm"]) - np.array(tr["lesion_true_mm"])
        assert np.allclose(err, tr["tps"]["error_mm"], atol=1e-6)
    w = s["wilcoxon"]["tps_vs_rigid"]
    assert w["n"] == 3 and (w["p"] is None or 0 < w["p"] <= 1)


def test_statistics_match_scipy_on_known_numbers():
    from scipy import stats

    rng = np.random.default_rng(0)
    trials = []
    for k in range(15):
        e_t, e_r = rng.normal(0, 1.0, 3), rng.normal(0, 1.5, 3)
        trials.append(
            {
                "trial": k,
                "ok": True,
                "tps": {"error_mm": e_t},
                "rigid": {"error_mm": e_r},
                "displacement_mm": rng.normal(0, 3.0, 3),
                "d_needle_mm": rng.normal(0, 1, 3),
                "d_camera_mm": rng.normal(0, 1, 3),
            }
        )
    trials.append({"trial": 15, "ok": False, "reason": "lost tool"})
    s = statistics(trials)
    assert s["n_ok"] == 15 and s["failures"] == [{"trial": 15, "reason": "lost tool"}]
    tps = np.linalg.norm([t["tps"]["error_mm"] for t in trials[:15]], axis=1)
    rigid = np.linalg.norm([t["rigid"]["error_mm"] for t in trials[:15]], axis=1)
    ref = stats.wilcoxon(tps, rigid)
    assert s["wilcoxon"]["tps_vs_rigid"]["p"] == pytest.approx(ref.pvalue)
    assert s["wilcoxon"]["tps_vs_rigid"]["statistic"] == pytest.approx(ref.statistic)
    ex = np.abs([t["tps"]["error_mm"][0] for t in trials[:15]])
    assert s["table1"]["tps"]["x"]["mean"] == pytest.approx(ex.mean())
    assert s["table1"]["tps"]["x"]["max"] == pytest.approx(ex.max())


def test_what_if_options_change_the_table():
    """No deformation and no centroid noise: both registrations are near exact; fewer markers: TPS needs >= 5."""
    still = run_study(
        StudyConfig(trials=2, seed=2, noise_px=0.0, deformation_scale=0.0, phantom_truth=str(TRUTH))
    )
    s = still["statistics"]
    assert s["n_ok"] == 2
    assert s["table1"]["displacement"]["norm"]["max"] < 1e-6
    assert s["table1"]["rigid"]["norm"]["max"] < 0.5
    few = run_study(StudyConfig(trials=1, seed=2, markers=4, phantom_truth=str(TRUTH)))
    assert few["setup"]["n_markers"] == 4
    assert all(tr["tps"]["mode"] == "rigid" for tr in few["trials"] if tr["ok"])  # TPS fell back: < 5 markers


def test_farthest_point_subset_spreads():
    pts = np.array([[0, 0, 0], [1, 0, 0], [10, 0, 0], [0, 10, 0], [0.5, 0.5, 0]], float)
    idx = farthest_point_subset(pts, 3)
    assert len(set(idx.tolist())) == 3 and 2 in idx and 3 in idx


@pytest.mark.parametrize(
    "args, message",
    [
        (["--trials", "0"], "--trials"),
        (["--noise-px", "-1"], "--noise-px"),
        (["--baseline-mm", "nan"], "--baseline-mm"),
        (["--width", "100"], "width"),
        (["--markers", "2"], "markers"),
        (["--markers", "40"], "markers"),
        (["--deformation-scale", "x"], "--deformation-scale"),
        (["--registrations", "tps,affine"], "registrations"),
        (["--tissue", "jelly"], "--tissue"),
        (["--fem-needle"], "--fem-needle"),  # without fem among the registrations
        (["--fem-needle", "--registrations", "tps,fem", "--sessions", __file__], "--fem-needle"),
    ],
)
def test_bad_options_exit_2(args, message, tmp_path, capsys):
    try:
        code = main(["experiment", "--out", str(tmp_path / "o"), "--no-progress", *args])
    except SystemExit as exc:  # argparse type errors
        code = exc.code
    assert code == 2
    err = capsys.readouterr().err
    assert err.startswith("breastnav: error:") and message in err, err


def test_config_validation_messages():
    with pytest.raises(ValueError, match="noise_px"):
        StudyConfig(noise_px=float("inf"))
    with pytest.raises(ValueError, match="trials"):
        StudyConfig(trials=0)


def _record_session(path: Path, seed: int, n: int = 4):
    """A short recorded session of the simulated world: raw frames and its /truth stream."""
    from app.recording import Recorder, session_metadata
    from app.sim.world import SimWorld
    from app.study.trial import setup

    env = setup(StudyConfig(trials=1, seed=3, phantom_truth=str(TRUTH)))
    world = SimWorld(env.patient, env.tool, env.calib, config=env.config.world_config(seed))
    rng = np.random.default_rng(seed)
    meta = session_metadata(calib=env.calib, model=env.patient.model, tool=env.tool, kind="test")
    with Recorder(path, metadata=meta) as rec:
        for i in range(n):
            t = 10.0 + i / 30.0
            (left, right), truth = world.render(t, rng)
            rec.write_image("/frames/left", t, left)
            rec.write_image("/frames/right", t, right)
            rec.write("/truth", t, truth.to_json())
            world.advance(3.0)
    return truth


def test_experiment_on_recorded_sessions(tmp_path, capsys):
    truths = [_record_session(tmp_path / f"s{k}.mcap", 3001 + k) for k in range(2)]
    out = tmp_path / "out"
    code = main(
        [
            "experiment",
            "--sessions",
            str(tmp_path / "s0.mcap"),
            str(tmp_path / "s1.mcap"),
            "--out",
            str(out),
            "--no-progress",
        ]
    )
    assert code == 0
    results = json.loads((out / "results.json").read_text())
    assert results["statistics"]["n_ok"] == 2
    for tr, truth in zip(results["trials"], truths, strict=True):
        np.testing.assert_allclose(tr["d_camera_mm"], truth.lesion_mm - truth.tip_mm, atol=1e-6)
        assert tr["d_needle_mm"][2] == pytest.approx(float((truth.lesion_mm - truth.tip_mm) @ truth.axis))
        assert tr["tps"]["error_norm_mm"] < 4.0
    assert "recorded sessions" in (out / "report.md").read_text()


def test_sweep_writes_one_study_per_value_and_a_comparison(tmp_path, capsys):
    out = tmp_path / "sweep"
    args = ["experiment", "--trials", "2", "--seed", "2", "--phantom-truth", str(TRUTH), "--out", str(out)]
    assert main([*args, "--sweep", "deformation-scale=0,2", "--no-progress"]) == 0
    sweep = json.loads((out / "sweep.json").read_text())
    assert [r["deformation_scale"] for r in sweep["rows"]] == [0.0, 2.0]
    still, pushed = sweep["rows"]
    assert set(still["lesion_error_mm"]) == {"tps", "rigid"}
    assert still["displacement_mm"]["max"] < 1e-6 < pushed["displacement_mm"]["mean"]
    assert (out / "deformation_scale=2.0" / "report.md").is_file()
    table = (out / "sweep.md").read_text()
    assert "| 0.0 | 2/2 |" in table and "| 2.0 | 2/2 |" in table
    capsys.readouterr()
    assert main([*args, "--sweep", "colour=1,2", "--no-progress"]) == 2
    assert "--sweep" in capsys.readouterr().err
    assert main([*args, "--sweep", "markers=2,4", "--no-progress"]) == 2  # every value checked before running
    assert "markers" in capsys.readouterr().err


def test_default_phantom_path_segments_the_generated_scan(tmp_path, capsys):
    """Without --phantom-truth: mri.phantom makes the scan and mri.segment the model the navigation uses."""
    assert main(["experiment", "--trials", "1", "--out", str(tmp_path), "--no-progress"]) == 0
    results = json.loads((tmp_path / "results.json").read_text())
    assert results["statistics"]["n_ok"] == 1
    assert "perfect segmentation" not in results["setup"]["model_source"]
    assert results["trials"][0]["tps"]["error_norm_mm"] < 4.0


def test_every_pair_of_registrations_is_tested_and_each_against_displacement():
    """Three registrations: three Wilcoxon pairs, one Spearman each, each in the report, in the given order."""
    from app.study.tables import report_markdown

    rng = np.random.default_rng(1)
    modes = ["rigid", "tps", "tps2"]
    trials = [
        {
            "trial": k,
            "ok": True,
            "registrations": modes,
            **{m: {"error_mm": rng.normal(0, 1.0 + i, 3), "error_norm_mm": 0.0} for i, m in enumerate(modes)},
            "displacement_mm": rng.normal(0, 3.0, 3),
            "d_needle_mm": rng.normal(0, 1, 3),
            "d_camera_mm": rng.normal(0, 1, 3),
        }
        for k in range(8)
    ]
    s = statistics(trials)
    assert s["registrations"] == modes
    assert list(s["wilcoxon"]) == ["rigid_vs_tps", "rigid_vs_tps2", "tps_vs_tps2"]
    assert set(s["spearman_error_vs_displacement"]) == set(modes)
    text = report_markdown(
        {"statistics": s, "config": {"sessions": []}, "setup": {"ground_truth": "x"}, "runtime_s": 0}
    )
    assert "Rigid vs TPS error norm" in text and "TPS vs tps2" in text and "| tps2 |" in text


def test_registrations_and_tissue_are_checked():
    with pytest.raises(ValueError, match="registrations: expected distinct names"):
        StudyConfig(registrations=("tps", "affine"))
    with pytest.raises(ValueError, match="registrations: expected distinct names"):
        StudyConfig(registrations=("tps", "tps"))
    with pytest.raises(ValueError, match="tissue: expected one of"):
        StudyConfig(tissue="jelly")


def test_report_header_names_the_tissue_the_trials_used():
    """The trials' worlds take `StudyConfig.tissue` (`world_config`), so the header must name it, not the
    default of the world configuration it overrides (a hyperelastic study was reported as "analytic")."""
    import dataclasses

    from app.study.tables import report_markdown

    config = StudyConfig(trials=8, tissue="hyperelastic")
    assert config.world.tissue == "analytic" and config.world_config(0).tissue == "hyperelastic"
    rng = np.random.default_rng(2)
    trials = [
        {
            "trial": k,
            "ok": True,
            "registrations": ["tps", "rigid"],
            **{m: {"error_mm": rng.normal(0, 1.0, 3), "error_norm_mm": 0.0} for m in ("tps", "rigid")},
            "displacement_mm": rng.normal(0, 3.0, 3),
            "d_needle_mm": rng.normal(0, 1, 3),
            "d_camera_mm": rng.normal(0, 1, 3),
        }
        for k in range(8)
    ]
    results = {
        "config": dataclasses.asdict(config),
        "setup": {"n_markers": 10, "focal_px": 900.0, "ground_truth": "x"},
        "statistics": statistics(trials),
        "runtime_s": 0,
    }
    text = report_markdown(results)
    assert "tissue model hyperelastic" in text and "tissue model analytic" not in text


def test_varied_layout_draws_a_new_lesion_and_markers_per_trial_on_the_same_breast():
    from app.sim.patient import patient_from_files
    from app.study.trial import varied_patient

    base = patient_from_files(TRUTH)
    body = base.body
    seen, deep = [], 0
    for seed in range(12):
        p, facts = varied_patient(base, seed)
        les = p.model.lesions[0].centroid_mm
        assert np.allclose(p.truth["lesions"][0]["centroid_mm"], les)  # truth and model agree
        assert np.allclose(p.truth["markers_mm"], p.model.markers_mm)
        h = (les - body.centre_mm) @ body.anterior
        assert h == pytest.approx(facts["lesion_height_mm"])
        q = (les - body.centre_mm) / body.semi_axes_mm
        assert h >= 10.0 and np.sum(q**2) < 1.0  # inside the breast, above the chest wall
        if facts["lesion_deep"]:
            deep += 1
            assert h <= 20.0
        m = p.model.markers_mm
        d = np.linalg.norm(m[:, None] - m[None], axis=2)[np.triu_indices(len(m), 1)]
        assert d.min() >= 15.0  # the phantom's own marker spacing
        assert p.model.surface is base.model.surface  # the same breast
        seen.append(np.concatenate([les, m.ravel()]))
    assert 2 <= deep <= 10
    assert len({tuple(np.round(s, 3)) for s in seen}) == len(seen)  # every trial its own layout


def test_nonrigid_displacement_is_what_a_rigid_fit_of_the_true_markers_leaves():
    from scipy.spatial.transform import Rotation

    from app.study.trial import nonrigid_displacement_mm

    rng = np.random.default_rng(0)
    markers = rng.uniform(-60, 60, (8, 3))
    lesion = np.array([5.0, 10.0, -3.0])
    R = Rotation.from_rotvec([0.2, -0.3, 0.1]).as_matrix()  # noqa: N806
    t = np.array([10.0, -40.0, 400.0])
    assert nonrigid_displacement_mm(markers, markers @ R.T + t, lesion, R @ lesion + t) < 1e-9
    moved = R @ (lesion + [0.0, 4.0, 0.0]) + t  # the lesion moved 4 mm inside a rigidly moved breast
    assert nonrigid_displacement_mm(markers, markers @ R.T + t, lesion, moved) == pytest.approx(4.0)


def test_layout_is_checked():
    with pytest.raises(ValueError, match="layout"):
        StudyConfig(layout="random")
    assert StudyConfig(layout="varied").layout == "varied"


def test_a_trial_whose_tissue_cannot_be_solved_is_reported_not_simulated_and_the_study_goes_on(monkeypatch):
    """A room set-up whose hyperelastic tissue does not converge costs that trial, not the whole run."""
    import app.study as study
    from tracking.sim.hyperelastic import NotConverged

    real = study.run_trial

    def run_trial(env, k):
        if k == 0:  # what `HyperelasticTissue.simulate` raises after its step splitting gives up
            raise NotConverged("hyperelastic: Newton did not converge at load step 1/1 (residual 0.000522)")
        return real(env, k)

    monkeypatch.setattr(study, "run_trial", run_trial)
    res = run_study(StudyConfig(trials=2, seed=2, phantom_truth=str(TRUTH)))
    s = res["statistics"]
    assert s["n_trials"] == 2 and s["n_ok"] == 1
    (failed,) = s["failures"]
    assert (
        failed["trial"] == 0
        and "not simulated (world seed 2000)" in failed["reason"]
        and "0.000522" in failed["reason"]
    )


@pytest.mark.slow
@pytest.mark.timeout(900)
def test_the_needle_term_is_scored_beside_fem_and_the_world_pushes_where_the_needle_enters():
    """fem_needle scores "fem+needle" (the prior's push) and "fem+push" (the push measured from the markers'
    motion since the tip entered the skin) on the same final images as "fem" (a paired comparison), each with the
    push it used recorded beside the world's own, and the world's push sits where the trial's needle really
    crossed the skin: within a few mm, against the planned entry's ~7-20 mm (issue 15's finding). With "select"
    among the registrations, "select+push" is scored too, with the same measured push as "fem+push"."""
    res = run_study(  # the generated phantom: its model carries the FE mesh
        StudyConfig(
            trials=1,
            seed=3,
            registrations=("tps", "fem", "select"),
            fem_needle=True,
            layout="varied",
        )
    )
    (tr,) = res["trials"]
    assert tr["ok"] and tr["registrations"] == [
        "tps",
        "fem",
        "select",
        "fem+needle",
        "fem+push",
        "select+push",
    ]
    assert tr["select+push"]["mode"] == "select" and tr["select+push"]["push_mm"] == tr["fem+push"]["push_mm"]
    assert "select+push" in res["statistics"]["table1"]
    assert tr["fem+needle"]["mode"] == "fem" and tr["fem"]["mode"] == "fem"
    # paired: the same final frame and markers; the push is the prior's size (NEEDLE_PUSH_MM) with the tip in the
    # tissue, so it moves the estimate
    assert tr["fem+needle"]["n_markers"] == tr["fem"]["n_markers"] >= 5
    assert math.isfinite(tr["fem+needle"]["error_norm_mm"])
    assert abs(tr["fem+needle"]["error_norm_mm"] - tr["fem"]["error_norm_mm"]) > 1e-6
    assert "fem+needle" in res["statistics"]["table1"] and "fem+push" in res["statistics"]["table1"]
    assert tr["fem+push"]["mode"] == "fem" and tr["fem+push"]["n_markers"] == tr["fem"]["n_markers"]
    assert tr["fem"]["push_mm"] is None and 0.0 < tr["fem+needle"]["push_mm"] <= 10.0
    # the tip is in the tissue: the world pushes the skin (analytic tissue: up to 8-17 mm at the lesion)
    assert tr["push_true_mm"] > 2.0
    if tr["fem+push"]["push_mm"] is not None:  # measured (None: the markers did not move with it)
        assert 0.0 < tr["fem+push"]["push_mm"] < 60.0
    assert tr["push_entry_offset_mm"] < 3.0 < tr["planned_entry_offset_mm"]
