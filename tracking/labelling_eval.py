"""Simulated labelling sequences and their scoring (pure; used by tests, the scenario suite and `breastnav bench`).

A scenario: N breast markers on a hemi-ellipsoid (radii ~70 x 60 x 50 mm), some occluded (the occluded set
changes over time), distractors (some static reflections, some flickering), a 4-marker tool moving near the
breast, isotropic Gaussian point noise, a smooth non-rigid deformation that changes pairwise marker distances
by `deform_start_mm` at the first frame rising to `deform_end_mm` at the last (relative to the MRI model; or any
schedule given by `deform_knots`), and a small rigid motion. Scripted events add what the issue-12 failures
need: markers hidden over a frame range (`Hide`) and stand-ins, points near a marker that are not the marker
(`StandIn`: a reflection fixed in the camera frame, or a glint moving with the skin).

Every point carries an image signature (`Frame.signatures`, (M, 1): the apparent sphere radius in mm, what
`tracking.pipeline.point_signatures` measures from the blobs): markers 5 mm with 0.15 mm noise, tool markers
6.5 mm, distractors 2-8 mm, stand-ins as scripted. Each frame's points are shuffled; the truth says which
index is which marker.
"""

from __future__ import annotations

import time
from dataclasses import dataclass, field
from typing import Literal

import numpy as np

from tracking.geometry import spaced_points
from tracking.labelling import LabelConfig, LabelState, label_markers
from tracking.toolfind import find_tool

# A 4-marker tool with six clearly distinct segment lengths (45.0, 48.5, 55.0, 60.4, 75.7, 82.8 mm).
EVAL_TOOL_MM = np.array([[0.0, 0.0, 0.0], [45.0, 0.0, 0.0], [10.0, 75.0, 0.0], [30.0, 30.0, 35.0]])


@dataclass(frozen=True)
class Hide:
    """Markers hidden (not seen by the cameras) in frames start <= f < stop."""

    markers: tuple[int, ...]
    start: int
    stop: int


@dataclass(frozen=True)
class StandIn:
    """A point that is not a marker, near `marker`, present in frames start <= f < stop.

    offset_mm: (3,) from the marker's true position. moves_with: "skin" (a glint on the skin: the offset is
    fixed in the model frame and deforms and moves with the breast) or "camera" (a reflection fixed in the camera
    frame where the marker + offset was at frame `start`). size_mm: its apparent radius (None: a marker's).
    """

    marker: int
    start: int
    stop: int
    offset_mm: tuple[float, float, float]
    moves_with: Literal["skin", "camera"] = "camera"
    size_mm: float | None = None


@dataclass(frozen=True)
class Scenario:
    n_markers: int = 10
    n_occluded: int = 2
    occlusion_period: int = 40  # frames between changes of the occluded set
    n_distractors: int = 6
    noise_mm: float = 0.3
    deform_start_mm: float = 5.0  # max pairwise distance change (vs model) at the first frame
    deform_end_mm: float = 10.0  # ... and at the last frame
    rigid_deg: float = 3.0
    rigid_mm: float = 10.0
    tool: bool = True
    n_frames: int = 300
    events: tuple[Hide | StandIn, ...] = ()
    deform_knots: tuple[tuple[float, float], ...] = ()  # (u in [0, 1] of the sequence, mm); () = smoothstep
    marker_size_mm: float = 5.0
    tool_size_mm: float = 6.5
    size_noise_mm: float = 0.15
    distractor_size_mm: tuple[float, float] = (2.0, 8.0)


@dataclass(frozen=True)
class Frame:
    points_mm: np.ndarray  # (M, 3) camera frame, shuffled
    truth: np.ndarray  # (N,) index into points_mm per model marker, -1 occluded
    tool_truth: np.ndarray | None  # (4,) indices of the tool markers, or None
    markers_mm: np.ndarray | None = None  # (N, 3) true marker positions (occluded ones too), camera frame
    kinds: np.ndarray | None = (
        None  # (M,) per point: marker index, 100 + tool, -1 static, -2 flicker, -3 stand-in
    )
    signatures: np.ndarray | None = None  # (M, 1) apparent radius, mm
    tool_mm: np.ndarray | None = None  # (4, 3) true tool marker positions, camera frame
    distractors_mm: np.ndarray = field(default_factory=lambda: np.zeros((0, 3)))  # true, incl. stand-ins
    distractor_sizes_mm: np.ndarray = field(default_factory=lambda: np.zeros(0))


def hemi_ellipsoid_markers(
    n: int, rng: np.random.Generator, *, radii=(70.0, 60.0, 50.0), min_gap_mm=18.0
) -> np.ndarray:
    """n marker positions on the upper half (z > 10 % of height) of an ellipsoid, at least min_gap_mm apart."""

    def draw() -> np.ndarray | None:
        v = rng.normal(size=3)
        v /= np.linalg.norm(v)
        return None if v[2] < 0.1 else v * np.asarray(radii)

    points = spaced_points(draw, n, min_gap_mm, tries=100_000)
    if points is not None:
        return points
    raise ValueError(f"n: cannot place {n} markers {min_gap_mm} mm apart on the hemi-ellipsoid")


def _rot(axis_angle: np.ndarray) -> np.ndarray:
    th = float(np.linalg.norm(axis_angle))
    if th < 1e-12:
        return np.eye(3)
    k = axis_angle / th
    kx = np.array([[0, -k[2], k[1]], [k[2], 0, -k[0]], [-k[1], k[0], 0]])
    return np.eye(3) + np.sin(th) * kx + (1 - np.cos(th)) * kx @ kx


def _field(x: np.ndarray, centres: np.ndarray, vecs: np.ndarray, width: float) -> np.ndarray:
    """Smooth displacement: a sum of Gaussian bumps (not a TPS, not affine)."""
    d2 = ((x[:, None, :] - centres[None]) ** 2).sum(-1)
    return np.exp(-d2 / (2 * width**2)) @ vecs


def static_scene(
    seed: int, *, n_distractors: int = 6, occluded: int = 2, noise: float = 0.3
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """One static frame: 10 model markers, their camera points (rigidly moved, noisy) with `occluded` of them
    hidden, and `n_distractors` random points; shuffled.

    Returns:
        (model (10, 3) MRI mm, points (M, 3) camera mm, truth (10,) index into points or -1).
    """
    rng = np.random.default_rng(seed)
    model = hemi_ellipsoid_markers(10, rng)
    r = _rot(rng.normal(size=3) * 0.5)
    cam = model @ r.T + np.array([10.0, -20.0, 400.0])
    vis = np.ones(10, dtype=bool)
    vis[rng.choice(10, size=occluded, replace=False)] = False
    distract = rng.uniform([-110, -100, 330], [110, 100, 480], size=(n_distractors, 3))
    pts = np.vstack([cam[vis], distract])
    pts = pts + rng.normal(scale=noise, size=pts.shape)
    perm = rng.permutation(len(pts))
    inv = np.argsort(perm)
    truth = -np.ones(10, dtype=np.int64)
    truth[np.flatnonzero(vis)] = inv[: vis.sum()]
    return model, pts[perm], truth


def _deform_amplitude(s: Scenario, u: float) -> float:
    """Max pairwise-distance change (mm, vs the model) at fraction u of the sequence."""
    if s.deform_knots:
        knots = np.asarray(s.deform_knots, dtype=np.float64)
        return float(np.interp(u, knots[:, 0], knots[:, 1]))
    return s.deform_start_mm + (s.deform_end_mm - s.deform_start_mm) * (3 * u**2 - 2 * u**3)


def simulate_sequence(scenario: Scenario, *, seed: int = 0) -> tuple[np.ndarray, list[Frame]]:
    """(model markers (N, 3) MRI mm, frames) for a scenario.

    The point positions of a scenario without events are those of the issue-4 scenario for the same seed
    (the signatures come from a second generator, the events are drawn after everything else)."""
    rng = np.random.default_rng(seed)
    srng = np.random.default_rng([seed, 12])  # signatures: leaves the point stream of `rng` unchanged
    s = scenario
    model = hemi_ellipsoid_markers(s.n_markers, rng)
    centres = rng.uniform([-70, -60, 0], [70, 60, 50], size=(3, 3))
    vecs = rng.normal(size=(3, 3))
    disp = _field(model, centres, vecs, 45.0)
    d0 = np.linalg.norm(model[:, None] - model[None], axis=-1)
    change = np.abs(np.linalg.norm((model + disp)[:, None] - (model + disp)[None], axis=-1) - d0).max()
    unit = 1.0 / max(change, 1e-9)  # amplitude per mm of max pairwise change (approximately linear)
    # camera placement: breast ~ 400 mm in front of the camera, facing it
    r0 = _rot(np.array([np.pi, 0.0, 0.0]))
    t0 = np.array([0.0, 20.0, 420.0])
    phase = rng.uniform(0, 2 * np.pi, size=6)
    occluded = rng.choice(s.n_markers, size=s.n_occluded, replace=False)
    static_distractors = rng.uniform([-110, -100, 330], [110, 120, 480], size=(s.n_distractors // 2, 3))
    static_sizes = srng.uniform(*s.distractor_size_mm, size=len(static_distractors))
    marker_sizes = s.marker_size_mm + srng.normal(scale=0.05, size=s.n_markers)  # small per-marker spread
    hides = [e for e in s.events if isinstance(e, Hide)]
    stand_ins = [e for e in s.events if isinstance(e, StandIn)]
    for e in s.events:
        markers = e.markers if isinstance(e, Hide) else (e.marker,)
        if any(not 0 <= m < s.n_markers for m in markers):
            raise ValueError(f"events: marker index out of range 0..{s.n_markers - 1} in {e!r}")
    camera_fixed: dict[int, np.ndarray] = {}
    frames: list[Frame] = []
    for f in range(s.n_frames):
        u = f / max(s.n_frames - 1, 1)
        amp = _deform_amplitude(s, u) * unit
        x = model + amp * disp
        w = 2 * np.pi * u
        aa = np.deg2rad(s.rigid_deg) * np.sin(w + phase[:3])
        tr = s.rigid_mm * np.sin(0.7 * w + phase[3:])
        rc = r0 @ _rot(aa)
        cam = x @ rc.T + t0 + tr
        if s.occlusion_period > 0 and f > 0 and f % s.occlusion_period == 0:
            occluded = rng.choice(s.n_markers, size=s.n_occluded, replace=False)
        vis = np.ones(s.n_markers, dtype=bool)
        vis[occluded] = False
        for h in hides:
            if h.start <= f < h.stop:
                vis[list(h.markers)] = False
        pts = [cam[vis]]
        kinds = [np.flatnonzero(vis)]
        sizes = [marker_sizes[vis]]
        tool_cam = None
        if s.tool:
            ta = np.array([0.3 * np.sin(w), 0.2 * np.cos(w), np.pi / 2 + 0.3 * np.sin(0.5 * w)])
            tool_cam = EVAL_TOOL_MM @ _rot(ta).T + np.array([40 * np.sin(w), -90.0, 330.0 + 20 * np.cos(w)])
            pts.append(tool_cam)
            kinds.append(np.arange(100, 104))
            sizes.append(np.full(4, s.tool_size_mm))
        n_flicker = s.n_distractors - len(static_distractors)
        flicker = rng.uniform([-110, -100, 330], [110, 120, 480], size=(n_flicker, 3))
        pts += [static_distractors, flicker]
        kinds.append(-np.ones(len(static_distractors), dtype=np.int64))
        kinds.append(-2 * np.ones(n_flicker, dtype=np.int64))
        sizes += [static_sizes, srng.uniform(*s.distractor_size_mm, size=n_flicker)]
        extra, extra_sizes = [], []
        for k, e in enumerate(stand_ins):
            if not e.start <= f < e.stop:
                continue
            if e.moves_with == "skin":
                q = model[e.marker] + np.asarray(e.offset_mm)
                qd = q + amp * _field(q[None], centres, vecs, 45.0)[0]
                extra.append(qd @ rc.T + t0 + tr)
            else:
                if k not in camera_fixed:
                    camera_fixed[k] = cam[e.marker] + np.asarray(e.offset_mm)
                extra.append(camera_fixed[k])
            extra_sizes.append(s.marker_size_mm if e.size_mm is None else e.size_mm)
        if extra:
            pts.append(np.array(extra))
            kinds.append(-3 * np.ones(len(extra), dtype=np.int64))
            sizes.append(np.array(extra_sizes))
        allp = np.vstack(pts)
        allk = np.concatenate(kinds)
        alls = np.concatenate(sizes)
        true_distractors = allp[allk < 0].copy()
        true_sizes = alls[allk < 0].copy()
        allp = allp + rng.normal(scale=s.noise_mm, size=allp.shape)
        alls = alls + srng.normal(scale=s.size_noise_mm, size=alls.shape)
        perm = rng.permutation(len(allp))
        allp, allk, alls = allp[perm], allk[perm], alls[perm]
        truth = -np.ones(s.n_markers, dtype=np.int64)
        for i, kk in enumerate(allk):
            if 0 <= kk < 100:
                truth[kk] = i
        tool_truth = None
        if s.tool:
            tool_truth = np.array([int(np.flatnonzero(allk == 100 + t)[0]) for t in range(4)])
        frames.append(
            Frame(
                points_mm=allp,
                truth=truth,
                tool_truth=tool_truth,
                markers_mm=cam,
                kinds=allk,
                signatures=alls[:, None],
                tool_mm=tool_cam,
                distractors_mm=true_distractors,
                distractor_sizes_mm=true_sizes,
            )
        )
    return model, frames


@dataclass(frozen=True)
class EvalResult:
    """Scores of one labelled sequence. Per-frame arrays have one row per frame; per-marker ones (F, N).

    A label is *wrong* when it names a point that is not that marker (a missing label is never wrong, only not
    right when the marker was visible). marker_confidence is NaN where a marker is missing.
    """

    correct_fraction: float  # frames whose labels equal the truth exactly (occluded = -1)
    marker_error_fraction: float  # fraction of (frame, marker) labels that are not the truth
    times_ms: np.ndarray  # per-frame labelling time (tool search excluded)
    tool_times_ms: np.ndarray
    reacquisitions: int
    mean_confidence: float
    frame_right: np.ndarray = field(default_factory=lambda: np.zeros(0, dtype=bool))  # (F,)
    frame_wrong: np.ndarray = field(default_factory=lambda: np.zeros(0, dtype=bool))  # (F,) a wrong label
    frame_confidence: np.ndarray = field(default_factory=lambda: np.zeros(0))  # (F,)
    marker_confidence: np.ndarray = field(default_factory=lambda: np.zeros((0, 0)))  # (F, N)
    labelled: np.ndarray = field(default_factory=lambda: np.zeros((0, 0), dtype=bool))  # (F, N)
    marker_right: np.ndarray = field(
        default_factory=lambda: np.zeros((0, 0), dtype=bool)
    )  # (F, N) label == truth
    labels: np.ndarray = field(default_factory=lambda: np.zeros((0, 0), dtype=np.int64))  # (F, N)
    marker_age: np.ndarray = field(
        default_factory=lambda: np.zeros((0, 0), dtype=np.int64)
    )  # (F, N), -1 missing


def score_labels(labels: np.ndarray, truth: np.ndarray) -> tuple[bool, bool, np.ndarray]:
    """(fully right, some label wrong, (N,) label == truth) for one frame's labels against the truth."""
    labels = np.asarray(labels)
    same = labels == truth
    wrong = (labels >= 0) & ~same
    return bool(same.all()), bool(wrong.any()), same


class Scores:
    """The scores of one sequence as it is labelled frame by frame, then its EvalResult (used by `evaluate` and by
    the rendered runs of `tracking.labelling_suite`)."""

    def __init__(self, nf: int, n: int) -> None:
        self.nf = nf
        self.right = np.zeros(nf, dtype=bool)
        self.wrong = np.zeros(nf, dtype=bool)
        self.conf = np.zeros(nf)
        self.mconf = np.full((nf, n), np.nan)
        self.mright = np.zeros((nf, n), dtype=bool)
        self.labels = -np.ones((nf, n), dtype=np.int64)
        self.ages = -np.ones((nf, n), dtype=np.int64)
        self.times = np.zeros(nf)
        self.tool_times = np.zeros(nf)
        self.reacq = 0

    def add(
        self,
        i: int,
        labels: np.ndarray,
        truth: np.ndarray,
        *,
        confidence: float,
        marker_confidence: np.ndarray,
        reacquired: bool,
        ms: float,
        tool_ms: float = 0.0,
        marker_age: np.ndarray | None = None,
    ) -> None:
        """Frame i: its labels (N,) against the truth (N,), the confidences reported, whether the labeller
        re-acquired, the labelling (and tool search) time in ms, the markers' track ages (None or empty: not known)."""
        self.right[i], self.wrong[i], self.mright[i] = score_labels(labels, truth)
        self.labels[i] = labels
        self.conf[i] = confidence
        if len(marker_confidence):
            self.mconf[i] = marker_confidence
        if marker_age is not None and len(marker_age):
            self.ages[i] = marker_age
        self.reacq += bool(reacquired)
        self.times[i] = ms
        self.tool_times[i] = tool_ms

    def result(self) -> EvalResult:
        return EvalResult(
            correct_fraction=float(self.right.mean()) if self.nf else 0.0,
            marker_error_fraction=float((~self.mright).mean()) if self.nf else 0.0,
            times_ms=self.times,
            tool_times_ms=self.tool_times,
            reacquisitions=self.reacq,
            mean_confidence=float(self.conf.mean()) if self.nf else 0.0,
            frame_right=self.right,
            frame_wrong=self.wrong,
            frame_confidence=self.conf,
            marker_confidence=self.mconf,
            labelled=self.labels >= 0,
            marker_right=self.mright,
            labels=self.labels,
            marker_age=self.ages,
        )


def evaluate(
    model: np.ndarray,
    frames: list[Frame],
    *,
    method: str = "production",
    config: LabelConfig | None = None,
    tool_tolerance_mm: float = 2.0,
    signatures: bool = True,
) -> EvalResult:
    """Run `label_markers` over the frames (the tool found first and excluded, as the pipeline does), with the
    points' image signatures unless `signatures` is False."""
    config = config or LabelConfig()
    state: LabelState | None = None
    scores = Scores(len(frames), len(model))
    for i, fr in enumerate(frames):
        t0 = time.perf_counter()
        tm = find_tool(fr.points_mm, EVAL_TOOL_MM, tolerance_mm=tool_tolerance_mm)
        t1 = time.perf_counter()
        ex = np.zeros(len(fr.points_mm), dtype=bool)
        if tm is not None:
            ex[tm.indices] = True
        sig = fr.signatures if signatures else None
        res, state = label_markers(
            fr.points_mm, model, state, config, method=method, exclude=ex, signatures=sig
        )
        t2 = time.perf_counter()
        scores.add(
            i,
            res.labels,
            fr.truth,
            confidence=res.confidence,
            marker_confidence=res.marker_confidence,
            reacquired=res.reacquired,
            ms=(t2 - t1) * 1e3,
            tool_ms=(t1 - t0) * 1e3,
            marker_age=res.marker_age,
        )
    return scores.result()
