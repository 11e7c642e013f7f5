"""Simulated labelling sequences and their scoring (pure; used by tests and `breastnav bench`).

A scenario: N breast markers on a hemi-ellipsoid (radii ~70 x 60 x 50 mm), some occluded (the occluded set
changes over time), distractors (some static reflections, some flickering), a 4-marker tool moving near the
breast, isotropic Gaussian point noise, a smooth non-rigid deformation that changes pairwise marker distances
by `deform_start_mm` at the first frame rising to `deform_end_mm` at the last (relative to the MRI model), and
a small rigid motion. Each frame's points are shuffled; the truth says which index is which marker.
"""

from __future__ import annotations

import time
from dataclasses import dataclass

import numpy as np

from tracking.labelling import LabelConfig, LabelState, label_markers
from tracking.toolfind import find_tool

# A 4-marker tool with six clearly distinct segment lengths (45.0, 48.5, 55.0, 60.4, 75.7, 82.8 mm).
EVAL_TOOL_MM = np.array([[0.0, 0.0, 0.0], [45.0, 0.0, 0.0], [10.0, 75.0, 0.0], [30.0, 30.0, 35.0]])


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


@dataclass(frozen=True)
class Frame:
    points_mm: np.ndarray  # (M, 3) camera frame, shuffled
    truth: np.ndarray  # (N,) index into points_mm per model marker, -1 occluded
    tool_truth: np.ndarray | None  # (4,) indices of the tool markers, or None
    markers_mm: np.ndarray | None = None  # (N, 3) true marker positions (occluded ones too), camera frame
    kinds: np.ndarray | None = None  # (M,) per point: marker index, 100 + tool marker, -1 static, -2 flicker


def hemi_ellipsoid_markers(
    n: int, rng: np.random.Generator, *, radii=(70.0, 60.0, 50.0), min_gap_mm=18.0
) -> np.ndarray:
    """n marker positions on the upper half (z > 10 % of height) of an ellipsoid, at least min_gap_mm apart."""
    out: list[np.ndarray] = []
    for _ in range(100_000):
        v = rng.normal(size=3)
        v /= np.linalg.norm(v)
        if v[2] < 0.1:
            continue
        x = v * np.asarray(radii)
        if all(np.linalg.norm(x - y) >= min_gap_mm for y in out):
            out.append(x)
            if len(out) == n:
                return np.array(out)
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


def simulate_sequence(scenario: Scenario, *, seed: int = 0) -> tuple[np.ndarray, list[Frame]]:
    """(model markers (N, 3) MRI mm, frames) for a scenario."""
    rng = np.random.default_rng(seed)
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
    frames: list[Frame] = []
    for f in range(s.n_frames):
        u = f / max(s.n_frames - 1, 1)
        amp = (s.deform_start_mm + (s.deform_end_mm - s.deform_start_mm) * (3 * u**2 - 2 * u**3)) * unit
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
        pts = [cam[vis]]
        kinds = [np.flatnonzero(vis)]
        if s.tool:
            ta = np.array([0.3 * np.sin(w), 0.2 * np.cos(w), np.pi / 2 + 0.3 * np.sin(0.5 * w)])
            tool_cam = EVAL_TOOL_MM @ _rot(ta).T + np.array([40 * np.sin(w), -90.0, 330.0 + 20 * np.cos(w)])
            pts.append(tool_cam)
            kinds.append(np.arange(100, 104))
        n_flicker = s.n_distractors - len(static_distractors)
        flicker = rng.uniform([-110, -100, 330], [110, 120, 480], size=(n_flicker, 3))
        pts += [static_distractors, flicker]
        kinds.append(-np.ones(len(static_distractors), dtype=np.int64))
        kinds.append(-2 * np.ones(n_flicker, dtype=np.int64))
        allp = np.vstack(pts)
        allk = np.concatenate(kinds)
        allp = allp + rng.normal(scale=s.noise_mm, size=allp.shape)
        perm = rng.permutation(len(allp))
        allp, allk = allp[perm], allk[perm]
        truth = -np.ones(s.n_markers, dtype=np.int64)
        for i, kk in enumerate(allk):
            if 0 <= kk < 100:
                truth[kk] = i
        tool_truth = None
        if s.tool:
            tool_truth = np.array([int(np.flatnonzero(allk == 100 + t)[0]) for t in range(4)])
        frames.append(Frame(points_mm=allp, truth=truth, tool_truth=tool_truth, markers_mm=cam, kinds=allk))
    return model, frames


@dataclass(frozen=True)
class EvalResult:
    correct_fraction: float  # frames whose labels equal the truth exactly (occluded = -1)
    marker_error_fraction: float  # fraction of (frame, marker) labels that are wrong
    times_ms: np.ndarray  # per-frame labelling time (tool search excluded)
    tool_times_ms: np.ndarray
    reacquisitions: int
    mean_confidence: float


def evaluate(
    model: np.ndarray,
    frames: list[Frame],
    *,
    method: str = "production",
    config: LabelConfig | None = None,
    tool_tolerance_mm: float = 2.0,
) -> EvalResult:
    """Run `label_markers` over the frames (the tool found first and excluded, as the pipeline does)."""
    config = config or LabelConfig()
    state: LabelState | None = None
    correct = 0
    wrong = 0
    times = np.empty(len(frames))
    ttimes = np.empty(len(frames))
    reacq = 0
    confs = []
    for i, fr in enumerate(frames):
        t0 = time.perf_counter()
        tm = find_tool(fr.points_mm, EVAL_TOOL_MM, tolerance_mm=tool_tolerance_mm)
        t1 = time.perf_counter()
        ex = np.zeros(len(fr.points_mm), dtype=bool)
        if tm is not None:
            ex[tm.indices] = True
        res, state = label_markers(fr.points_mm, model, state, config, method=method, exclude=ex)
        t2 = time.perf_counter()
        ttimes[i] = (t1 - t0) * 1e3
        times[i] = (t2 - t1) * 1e3
        bad = int((res.labels != fr.truth).sum())
        wrong += bad
        correct += bad == 0
        reacq += res.reacquired
        confs.append(res.confidence)
    return EvalResult(
        correct_fraction=correct / max(len(frames), 1),
        marker_error_fraction=wrong / max(len(frames) * len(model), 1),
        times_ms=times,
        tool_times_ms=ttimes,
        reacquisitions=reacq,
        mean_confidence=float(np.mean(confs)) if confs else 0.0,
    )
