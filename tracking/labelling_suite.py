"""The labelling scenario suite: many simulated sequences, scored per frame, and the reliability of the
confidences the labeller reports (pure; `app.bench.labelling` prints it, the tests run a small version).

Cases vary seeds, marker counts, distractors, occlusion patterns, deformation speed and stand-ins (a reflection
near a hidden marker, a glint near a marker hidden at start-up, two equally good stand-ins, a marker-like point
near a hidden marker's place). Each is run on point-level sequences (`tracking.labelling_eval`: what the
labeller sees) and a subset rendered as stereo pairs through the whole pipeline (`tracking.pipeline.process_frame`:
blobs, stereo, signatures from the blobs) with two marker appearances. The appearances are RenderConfig settings
of `tracking.sim.camera` (a sharp disc, and a soft one with a wide dark rim, the detector threshold set by hand
for it) until the named appearance models of issue 11 land there.

Scores per frame: fully right (every label equals the truth, occluded = -1), a wrong label (a marker labelled
with a point that is not it; a missing label is never wrong), and the confidence reported. A scene is
"ambiguous" when a stand-in sits where the marker could be (within the noise of its prediction) and looks like
it: no labeller can be sure there, so such cases are left out of the fully-right aim but not out of the
confident-wrong one.
"""

from __future__ import annotations

import functools
from collections.abc import Callable
from dataclasses import dataclass
from typing import Literal

import numpy as np

from mri.model import Lesion, PatientModel
from tracking.blobs import BlobConfig
from tracking.calibration import simulated_calibration
from tracking.geometry import unit
from tracking.labelling import LabelConfig
from tracking.labelling_eval import (
    EVAL_TOOL_MM,
    EvalResult,
    Frame,
    Hide,
    Scenario,
    Scores,
    StandIn,
    evaluate,
    simulate_sequence,
)
from tracking.pipeline import PipelineConfig, PipelineContext, process_frame
from tracking.sim.camera import RenderConfig, render_stereo
from tracking.stereo import StereoRig
from tracking.tool import ToolDefinition

# name -> (how the markers look, the detector settings for it)
APPEARANCES: dict[str, tuple[RenderConfig, BlobConfig]] = {
    "sharp": (RenderConfig(), BlobConfig()),
    "soft": (RenderConfig(edge_px=2.5, rim_falloff=0.3, noise_sigma=3.0), BlobConfig(threshold=120)),
}
STEERING_THRESHOLD = 0.5  # device.steering.SteeringConfig.min_confidence today
# confidence bins of the reliability tables (the last ones narrow: most frames are sure)
BINS: tuple[float, ...] = (0.0, 0.3, 0.5, 0.7, 0.8, 0.9, 0.95, 0.99, 0.999, 1.0)


# ------------------------------------------------------------------------------------------------ the cases


def _reflection_near_hidden(seed: int, n_frames: int) -> Scenario:
    """A smaller round reflection 1-3 mm from a marker, fixed in the camera frame, while the marker is hidden
    (from the moment it is hidden, or 30 frames later)."""
    rng = np.random.default_rng([seed, 1])
    m = int(rng.integers(10))
    start = int(0.15 * n_frames)
    appears = start + int(rng.choice([0, 30]))
    stop = int(0.75 * n_frames)
    off = tuple(unit(rng.normal(size=3)) * rng.uniform(1.0, 3.0))
    events = (Hide((m,), start, stop), StandIn(m, appears, stop, off, "camera", float(rng.uniform(2.5, 3.5))))
    return Scenario(n_frames=n_frames, n_occluded=0, n_distractors=4, events=events)


def _glint_near_startup_hidden(seed: int, n_frames: int) -> Scenario:
    """A marker-like glint on the skin 11-13 mm from a marker hidden at start-up (which appears later)."""
    rng = np.random.default_rng([seed, 3])
    m = int(rng.integers(10))
    off = tuple(unit(rng.normal(size=3)) * rng.uniform(11.0, 13.0))
    events = (Hide((m,), 0, int(0.4 * n_frames)), StandIn(m, 0, n_frames, off, "skin"))
    return Scenario(n_frames=n_frames, n_occluded=0, n_distractors=4, events=events)


def _two_stand_ins(seed: int, n_frames: int) -> Scenario:
    """One hidden marker, two marker-like glints 2.5 mm either side of it."""
    rng = np.random.default_rng([seed, 2])
    m = int(rng.integers(10))
    o = unit(rng.normal(size=3)) * 2.5
    start = int(rng.choice([0, int(0.2 * n_frames)]))
    stop = int(0.8 * n_frames)
    events = (
        Hide((m,), start, stop),
        StandIn(m, start, stop, tuple(o), "skin"),
        StandIn(m, start, stop, tuple(-o), "skin"),
    )
    return Scenario(n_frames=n_frames, n_occluded=0, n_distractors=4, events=events)


def _same_look_near(seed: int, n_frames: int) -> Scenario:
    """A marker-like reflection 1.5-3 mm from a hidden marker: as likely the marker as not (ambiguous)."""
    rng = np.random.default_rng([seed, 4])
    m = int(rng.integers(10))
    start, stop = int(0.15 * n_frames), int(0.75 * n_frames)
    off = tuple(unit(rng.normal(size=3)) * rng.uniform(1.5, 3.0))
    return Scenario(
        n_frames=n_frames,
        n_occluded=0,
        n_distractors=4,
        events=(Hide((m,), start, stop), StandIn(m, start, stop, off, "camera")),
    )


def _group_return(seed: int, n_frames: int) -> Scenario:
    """Six markers hidden for 40 % of the sequence while the deformation triples; they return together."""
    rng = np.random.default_rng([seed, 5])
    hidden = tuple(int(i) for i in rng.choice(10, 6, replace=False))
    a, b = int(0.27 * n_frames), int(0.67 * n_frames)
    u = n_frames - 1
    knots = ((0.0, 5.0), (a / u, 5.0), (b / u, 15.0), (1.0, 15.0))
    return Scenario(n_frames=n_frames, n_occluded=0, deform_knots=knots, events=(Hide(hidden, a, b),))


def _scenario(seed: int, n_frames: int, **kw) -> Scenario:
    return Scenario(n_frames=n_frames, **kw)


def _fixed(**kw) -> Callable[[int, int], Scenario]:
    """The same scenario for every seed (the seed varies the sequence)."""
    return functools.partial(_scenario, **kw)


@dataclass(frozen=True)
class Case:
    """A family of sequences: make(seed, n_frames) -> Scenario; ambiguous: see the module docstring;
    rendered: also run through the image pipeline."""

    name: str
    make: Callable[[int, int], Scenario]
    ambiguous: bool = False
    rendered: bool = False


CASES: tuple[Case, ...] = (
    Case("standard (issue 4)", _fixed(), rendered=True),
    Case("6 markers", _fixed(n_markers=6, n_occluded=1)),
    Case("8 markers", _fixed(n_markers=8)),
    Case("12 markers", _fixed(n_markers=12, n_occluded=3)),
    Case("no distractors", _fixed(n_distractors=0)),
    Case("12 distractors", _fixed(n_distractors=12)),
    Case("4 occluded", _fixed(n_occluded=4)),
    Case("occlusion every 5 frames", _fixed(occlusion_period=5)),
    Case("noise 0.6 mm", _fixed(noise_mm=0.6)),
    Case("deformation 5 -> 15 mm fast", _fixed(deform_knots=((0.0, 5.0), (0.4, 15.0), (1.0, 15.0)))),
    Case("deformation 5 -> 20 mm", _fixed(deform_end_mm=20.0)),
    Case("6 return after deformation", _group_return, rendered=True),
    Case("reflection near hidden marker", _reflection_near_hidden, rendered=True),
    Case("glint near marker hidden at start", _glint_near_startup_hidden, rendered=True),
    Case("two stand-ins 2.5 mm", _two_stand_ins, ambiguous=True),
    Case("marker-like point 1.5-3 mm", _same_look_near, ambiguous=True),
)

Size = Literal["small", "full"]
# (point-level seeds, frames; rendered seeds, frames)
SIZES: dict[str, tuple[int, int, int, int]] = {"small": (1, 90, 1, 60), "full": (4, 200, 2, 120)}


# ------------------------------------------------------------------------------------------------ rendered


def eval_tool() -> ToolDefinition:
    """The suite's needle tool: EVAL_TOOL_MM with a tip 100 mm out along -z."""
    return ToolDefinition(
        name="eval-tool",
        markers_mm=EVAL_TOOL_MM,
        tip_mm=np.array([20.0, 20.0, -100.0]),
        axis=np.array([0.0, 0.0, -1.0]),
        needle_length_mm=100.0,
        pivot_mm=np.array([20.0, 20.0, 0.0]),
    )


def evaluate_rendered(
    model: np.ndarray,
    frames: list[Frame],
    scenario: Scenario,
    *,
    appearance: str,
    seed: int,
    config: LabelConfig | None = None,
) -> EvalResult:
    """The frames rendered as stereo pairs (markers, tool, distractors and stand-ins as spheres of their
    sizes) and run through `process_frame`. A marker's truth is the triangulated point within 2 mm of its
    centre (-1 when none: hidden, merged with another blob, or not matched)."""
    if appearance not in APPEARANCES:
        raise ValueError(f"appearance: expected one of {sorted(APPEARANCES)}, got {appearance!r}")
    render, blobs = APPEARANCES[appearance]
    calib = simulated_calibration()
    lesion = model.mean(axis=0) * np.array([1.0, 1.0, 0.3])
    patient = PatientModel(markers_mm=model, lesions=(Lesion("lesion-1", lesion, 500.0),), surface=None)
    context = PipelineContext(rig=StereoRig.from_calibration(calib), model=patient, tool=eval_tool())
    pipe = PipelineConfig(blobs=blobs, labelling=config or LabelConfig(), warp_surface=False)
    rng = np.random.default_rng([seed, 77])
    nf, n = len(frames), len(model)
    out = Scores(nf, n)
    state = None
    for i, fr in enumerate(frames):
        vis = fr.truth >= 0
        centres = [fr.markers_mm[vis], fr.distractors_mm]
        radii = [np.full(int(vis.sum()), scenario.marker_size_mm), fr.distractor_sizes_mm]
        if fr.tool_mm is not None:
            centres.append(fr.tool_mm)
            radii.append(np.full(4, scenario.tool_size_mm))
        left, right = render_stereo(calib, np.vstack(centres), np.concatenate(radii), rng=rng, config=render)
        res, state = process_frame(
            left, right, context=context, config=pipe, state=state, index=i, t_capture=i / 30
        )
        pts = res.points.points_mm
        truth = -np.ones(n, dtype=np.int64)
        if len(pts):
            for a in np.flatnonzero(vis):
                d = np.linalg.norm(pts - fr.markers_mm[a], axis=1)
                j = int(np.argmin(d))
                if d[j] <= 2.0:
                    truth[a] = j
        out.add(
            i,
            res.labels,
            truth,
            confidence=res.confidence,
            marker_confidence=res.marker_confidence,
            reacquired=res.reacquired,
            ms=res.stage_ms["labelling"],
        )
    return out.result()


# ------------------------------------------------------------------------------------------------ running


@dataclass(frozen=True)
class Run:
    """One sequence of a case: where it ran ("points" or "rendered:<appearance>"), its seed and scores."""

    case: Case
    where: str
    seed: int
    result: EvalResult


def run_suite(
    size: Size = "small",
    *,
    config: LabelConfig | None = None,
    seed0: int = 0,
    rendered: bool = True,
    cases: tuple[Case, ...] = CASES,
) -> list[Run]:
    """Every case on `size`'s seeds (seed0, seed0 + 1, ...), point-level and (rendered) through the pipeline
    with each appearance."""
    if size not in SIZES:
        raise ValueError(f"size: expected one of {sorted(SIZES)}, got {size!r}")
    n_seeds, n_frames, r_seeds, r_frames = SIZES[size]
    runs: list[Run] = []
    for case in cases:
        for k in range(n_seeds):
            seed = seed0 + k
            scenario = case.make(seed, n_frames)
            model, frames = simulate_sequence(scenario, seed=seed)
            runs.append(Run(case, "points", seed, evaluate(model, frames, config=config)))
        if not (rendered and case.rendered):
            continue
        for appearance in APPEARANCES:
            for k in range(r_seeds):
                seed = seed0 + k
                scenario = case.make(seed, r_frames)
                model, frames = simulate_sequence(scenario, seed=seed)
                res = evaluate_rendered(
                    model, frames, scenario, appearance=appearance, seed=seed, config=config
                )
                runs.append(Run(case, f"rendered:{appearance}", seed, res))
    return runs


@dataclass(frozen=True)
class Row:
    """A line of the suite's table: a case where it ran, over its sequences."""

    case: str
    where: str
    ambiguous: bool
    sequences: int
    frames: int
    fully_right: float
    wrong_frames: int
    wrong_confident: int  # wrong-label frames reported at >= the threshold
    max_wrong_confidence: float  # highest confidence a wrong-label frame carried (nan: none)
    mean_confidence: float
    median_ms: float


def table(runs: list[Run], *, threshold: float = STEERING_THRESHOLD) -> list[Row]:
    """Per (case, where): fully-right fraction, wrong-label frames and the confidence they carried."""
    groups: dict[tuple[str, str], list[Run]] = {}
    for r in runs:
        groups.setdefault((r.case.name, r.where), []).append(r)
    rows = []
    for (name, where), rs in groups.items():
        right = np.concatenate([r.result.frame_right for r in rs])
        wrong = np.concatenate([r.result.frame_wrong for r in rs])
        conf = np.concatenate([r.result.frame_confidence for r in rs])
        times = np.concatenate([r.result.times_ms for r in rs])
        rows.append(
            Row(
                case=name,
                where=where,
                ambiguous=rs[0].case.ambiguous,
                sequences=len(rs),
                frames=len(right),
                fully_right=float(right.mean()),
                wrong_frames=int(wrong.sum()),
                wrong_confident=int((wrong & (conf >= threshold)).sum()),
                max_wrong_confidence=float(conf[wrong].max()) if wrong.any() else float("nan"),
                mean_confidence=float(conf.mean()),
                median_ms=float(np.median(times)),
            )
        )
    return rows


@dataclass(frozen=True)
class Bin:
    """A reliability bin: confidences in [lo, hi); n samples, their mean confidence, the fraction right."""

    lo: float
    hi: float
    n: int
    confidence: float
    right: float


def reliability(confidence: np.ndarray, right: np.ndarray, bins: tuple[float, ...] = BINS) -> list[Bin]:
    """Reported confidence against measured correctness, per bin (the last bin includes 1.0)."""
    c = np.asarray(confidence, dtype=np.float64)
    r = np.asarray(right, dtype=bool)
    ok = np.isfinite(c)
    c, r = c[ok], r[ok]
    out = []
    for i, (lo, hi) in enumerate(zip(bins[:-1], bins[1:], strict=True)):
        m = (c >= lo) & ((c < hi) if i < len(bins) - 2 else (c <= hi))
        n = int(m.sum())
        out.append(
            Bin(
                lo,
                hi,
                n,
                float(c[m].mean()) if n else float("nan"),
                float(r[m].mean()) if n else float("nan"),
            )
        )
    return out


def frame_reliability(runs: list[Run]) -> list[Bin]:
    """Frames with at least one label: the frame confidence against "no label in the frame is wrong"."""
    some = np.concatenate([r.result.labelled.any(axis=1) for r in runs])
    conf = np.concatenate([r.result.frame_confidence for r in runs])[some]
    ok = ~np.concatenate([r.result.frame_wrong for r in runs])[some]
    return reliability(conf, ok)


def marker_reliability(runs: list[Run]) -> list[Bin]:
    """Labelled markers: each one's confidence against "its label is right"."""
    conf = np.concatenate([r.result.marker_confidence[r.result.labelled] for r in runs])
    ok = np.concatenate([r.result.marker_right[r.result.labelled] for r in runs])
    return reliability(conf, ok)


@dataclass(frozen=True)
class Aims:
    """The issue's aims over a suite run: wrong-label frames at >= threshold (aim 0), fully-right fraction of the
    unambiguous cases (aim >= 0.99), and the largest |confidence - correctness| over reliability bins with at
    least min_bin samples (aim <= 0.05), frames and markers."""

    wrong_confident: int
    fully_right_unambiguous: float
    frame_calibration_gap: float
    marker_calibration_gap: float


def aims(runs: list[Run], *, threshold: float = STEERING_THRESHOLD, min_bin: int = 30) -> Aims:
    wrong = np.concatenate([r.result.frame_wrong for r in runs])
    conf = np.concatenate([r.result.frame_confidence for r in runs])
    right = np.concatenate([r.result.frame_right for r in runs if not r.case.ambiguous])

    def gap(bins: list[Bin]) -> float:
        g = [abs(b.confidence - b.right) for b in bins if b.n >= min_bin]
        return float(max(g)) if g else float("nan")

    return Aims(
        wrong_confident=int((wrong & (conf >= threshold)).sum()),
        fully_right_unambiguous=float(right.mean()) if right.size else float("nan"),
        frame_calibration_gap=gap(frame_reliability(runs)),
        marker_calibration_gap=gap(marker_reliability(runs)),
    )


# ------------------------------------------------------------------------------------------------ calibration


# bin edges of the calibration fit, raw log-odds (0 = probability 0.5, 4.6 = 0.99, 6.9 = 0.999)
CAL_EDGES: tuple[float, ...] = (-30.0, -2.0, 0.0, 1.0, 2.0, 3.0, 4.0, 5.0, 6.0, 7.0, 8.0, 10.0, 13.0, 30.0)


def _shrunk_table(raw: np.ndarray, right: np.ndarray, *, prior: float) -> tuple[tuple[float, float], ...]:
    """Calibration knots from raw probabilities and outcomes: bins of raw log-odds (CAL_EDGES), each bin's value
    the fraction right with `prior` pseudo-counts at the bin's mean raw probability (a sparse bin stays near
    what the model said; an empty one is left out), made non-decreasing by pooling adjacent violators
    (weighted by count)."""
    from tracking.labelling_calibration import log_odds

    raw = np.asarray(raw, dtype=np.float64)
    ok = np.isfinite(raw)
    lo, y, p = log_odds(raw[ok]), np.asarray(right, dtype=np.float64)[ok], raw[ok]
    xs, vals, weights = [], [], []
    for a, b in zip(CAL_EDGES[:-1], CAL_EDGES[1:], strict=True):
        m = (lo >= a) & (lo < b) if b < CAL_EDGES[-1] else (lo >= a)
        if not m.any():
            continue
        xs.append(float(np.mean(lo[m])))
        vals.append((float(y[m].sum()) + prior * float(np.mean(p[m]))) / (int(m.sum()) + prior))
        weights.append(float(m.sum()))
    if len(xs) < 2:
        return ()
    # pool adjacent violators: the map must not lower a higher raw value
    blocks: list[list[float]] = []  # [value, weight, first index, last index]
    for i, (v, w) in enumerate(zip(vals, weights, strict=True)):
        blocks.append([v, w, i, i])
        while len(blocks) > 1 and blocks[-2][0] > blocks[-1][0]:
            v2, w2, i2, _ = blocks.pop(-2)
            v1, w1, _, j1 = blocks.pop()
            blocks.append([(v1 * w1 + v2 * w2) / (w1 + w2), w1 + w2, i2, j1])
    fitted = np.empty(len(vals))
    for v, _, i, j in blocks:
        fitted[int(i) : int(j) + 1] = v
    return tuple((float(a), float(b)) for a, b in zip(xs, fitted, strict=True))


def fit_calibration(
    runs: list[Run], *, confirm_frames: int | None = None, prior: float = 20.0
) -> dict[str, tuple[tuple[float, float], ...]]:
    """Calibration tables (`tracking.labelling_calibration.CALIBRATION` format) from point-level runs made with
    LabelConfig(calibrated=False): per kind of marker (young: track age < confirm_frames) "label right" against
    the raw posterior, then per frame "no label wrong" against the product of the calibrated markers; each by
    `_shrunk_table` (bins of raw log-odds, `prior` pseudo-counts at the raw value, monotone). Rendered runs carry no
    track ages and are skipped."""
    from tracking.labelling_calibration import calibrate

    confirm = LabelConfig().confirm_frames if confirm_frames is None else confirm_frames
    runs = [r for r in runs if r.where == "points"]
    raw = np.concatenate([r.result.marker_confidence[r.result.labelled] for r in runs])
    ok = np.concatenate([r.result.marker_right[r.result.labelled] for r in runs])
    young = np.concatenate([r.result.marker_age[r.result.labelled] for r in runs]) < confirm
    tables: dict[str, tuple[tuple[float, float], ...]] = {
        "tracked": _shrunk_table(raw[~young], ok[~young], prior=prior),
        "young": _shrunk_table(raw[young], ok[young], prior=prior),
        "frame": (),
    }
    prods, nowrong = [], []
    for r in runs:
        res = r.result
        for i in range(len(res.frame_confidence)):
            lab = res.labelled[i]
            if not lab.any():
                continue
            raw_i = res.marker_confidence[i][lab]
            y_i = res.marker_age[i][lab] < confirm
            c = np.where(y_i, calibrate("young", raw_i, tables), calibrate("tracked", raw_i, tables))
            prods.append(float(np.prod(c)))
            nowrong.append(not res.frame_wrong[i])
    tables["frame"] = _shrunk_table(np.asarray(prods), np.asarray(nowrong), prior=prior)
    return tables
