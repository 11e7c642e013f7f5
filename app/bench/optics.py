"""Bench section `optics`: blob detection and stereo matching + triangulation on a simulated 1280x720 pair
(14 markers and 5 distractors: 2 specular streaks, 1 glare disc, 2 one-camera reflections, plus hot pixels),
next to OpenCV's SimpleBlobDetector (default parameters) on the same images in the same run.

Two figures against the reference:
- `optics_ratio_tracked_mean` / `_median`: what the system spends per frame, `tracking.stereo.track_stereo` over a
  moving sequence of such pairs (window frames, and the full-frame search every 10th frame, included), over the
  reference on the same frames (the aim: at most 1/20);
- `optics_ratio`: a full-frame search of one pair with nothing tracked yet (`detect_frames` + matching), over the
  reference on that pair.

Also home of the appearance evaluation (`appearance_table`, `shape_ranges`, `quick_ranges`): the detector's
defaults on every marker appearance of `tracking.sim.camera.MARKER_APPEARANCES`, with the standard scene's
nuisances. Print them with `python -m app.bench.optics table`, `... shapes` and `... quick`.
"""

from __future__ import annotations

import argparse
import math
import sys
import time
from dataclasses import dataclass, replace
from typing import Any

import cv2
import numpy as np

from app.bench import summary, time_ms
from tracking.blobs import BlobConfig, Blobs, check_windows, detect_blobs, detect_frames
from tracking.calibration import StereoCalibration, simulated_calibration
from tracking.sim.camera import (
    MARKER_APPEARANCES,
    RenderConfig,
    RenderedPair,
    marker_scene,
    render_stereo,
    render_stereo_info,
    with_nuisances,
)
from tracking.stereo import StereoConfig, StereoRig, match_and_triangulate, track_stereo

SCENE = RenderConfig(hot_pixels=20, specular_blobs=2, glare_discs=1, distractor_blobs=2)
# Sphere radii (mm) of the evaluation scenes, one per seed: image radii about 7-11 px at 400 mm.
EVAL_RADII_MM = (3.0, 4.0, 5.0, 4.0, 3.5, 4.5)


def _sequence(calib: StereoCalibration, seed: int, n_frames: int, config: RenderConfig):
    """Frames of 14 markers swaying by a few mm (breathing): [(left, right)]."""
    rng = np.random.default_rng(seed)
    centres, radii = marker_scene(14, rng=rng, radius_mm=5.0)
    frames = []
    for k in range(n_frames):
        shift = np.array([1.5 * math.sin(k / 8.0), 0.8 * math.cos(k / 11.0), 0.5 * math.sin(k / 5.0)])
        frames.append(
            render_stereo(calib, centres + shift, radii, rng=np.random.default_rng([seed, k]), config=config)
        )
    return centres, radii, frames


def run(*, repeats: int, seed: int) -> dict:
    calib = simulated_calibration(width=1280, height=720)
    rig = StereoRig.from_calibration(calib)
    rng = np.random.default_rng(seed)
    centres, radii = marker_scene(14, rng=rng, radius_mm=5.0)
    left, right = render_stereo(calib, centres, radii, rng=rng, config=SCENE)
    blob_cfg, stereo_cfg = BlobConfig(), StereoConfig()
    bl, br = detect_frames((left, right), blob_cfg)

    detection = time_ms(lambda: detect_frames((left, right), blob_cfg), repeats=repeats)
    matching = time_ms(lambda: match_and_triangulate(rig, bl, br, stereo_cfg), repeats=repeats)
    detector = cv2.SimpleBlobDetector_create()
    ref_repeats = max(5, repeats // 4)  # the reference is ~10-50x slower; fewer repeats keep the bench short
    reference = time_ms(lambda: (detector.detect(left), detector.detect(right)), repeats=ref_repeats)
    render = time_ms(
        lambda: render_stereo(calib, centres, radii, rng=rng, config=SCENE), repeats=max(5, repeats // 4)
    )
    points = match_and_triangulate(rig, bl, br, stereo_cfg)

    # Window tracking over a moving sequence: every frame's detection + matching + triangulation, the full-frame
    # searches (start, then every 10th frame) included; the reference on the same frames, interleaved.
    n_frames = max(30, min(repeats, 200))
    _, _, frames = _sequence(calib, seed, n_frames, SCENE)
    tracked_ms, full_ms, window_ms, ref_seq, quick = [], [], [], [], []
    state = None
    for rep in range(2):  # the second pass is timed (caches warm)
        tracked_ms, full_ms, window_ms, ref_seq, quick = [], [], [], [], []
        state = None
        for k, (fl, fr) in enumerate(frames):
            t0 = time.perf_counter()
            tf = track_stereo(rig, fl, fr, state, blobs=blob_cfg, stereo=stereo_cfg)
            dt = (time.perf_counter() - t0) * 1e3
            state = tf.state
            tracked_ms.append(dt)
            (full_ms if tf.full_frame else window_ms).append(dt)
            if not tf.full_frame:
                quick.append(tf.quick / max(2 * len(tf.points), 1))
            if rep == 1 and k % 4 == 0:
                t0 = time.perf_counter()
                detector.detect(fl)
                detector.detect(fr)
                ref_seq.append((time.perf_counter() - t0) * 1e3)
    ref_med = float(np.median(ref_seq))

    ours = detection + matching
    return {
        "stages_ms": {
            "detection_pair": summary(detection),
            "matching_triangulation": summary(matching),
            "reference_simpleblobdetector": summary(reference),
            "sim_render_pair": summary(render),
            "tracked_frame": summary(np.array(tracked_ms)),
            "tracked_window_frame": summary(np.array(window_ms)),
            "tracked_full_frame": summary(np.array(full_ms)),
            "reference_on_sequence": summary(np.array(ref_seq)),
        },
        "total_ms": summary(ours),
        "reference_ms": summary(reference),
        "optics_ratio": float(np.median(ours) / np.median(reference)),
        "optics_ratio_tracked_median": float(np.median(tracked_ms) / ref_med),
        "optics_ratio_tracked_mean": float(np.mean(tracked_ms) / ref_med),
        "optics_scene": {
            "markers": int(len(centres)),
            "blobs_left": int(len(bl)),
            "blobs_right": int(len(br)),
            "points": int(len(points)),
            "sequence_frames": len(frames),
            "full_frame_searches": len(full_ms),
            "window_frames_quick_fraction": float(np.mean(quick)) if quick else float("nan"),
        },
    }


# ----------------------------------------------------------------------------------------------------------------
# appearance evaluation


@dataclass(frozen=True)
class AppearanceRow:
    """The detector's defaults on one marker appearance (see `appearance_table`).

    Attributes:
        name: the appearance (MARKER_APPEARANCES key).
        markers: unhidden markers drawn (both images counted).
        found: of those, found (a blob within 0.5 px of the truth).
        spurious: unflagged 3-D points farther than 2 mm from every marker, all seeds.
        flagged_off: flagged 3-D points (a blob touching or cut) farther than 2 mm from every marker.
        centroid_rms_px: RMS of the found markers' centroid errors (2-D), px.
        error_3d_rms_mm: RMS 3-D error of the triangulated markers (unflagged), mm.
        depth_rms_mm: RMS depth error along the rectified axis, mm.
        depth_predicted_mm: dZ = Z^2 / (f B) * sigma_d with sigma_d = sqrt(2) * the per-axis centroid noise
            (= the 2-D centroid RMS): the depth error the measured centroid noise predicts, mm.
        intact_flagged: found unhidden markers flagged `touching` (false alarms).
        cut: markers a bar cuts (both images counted); cut_flagged: of those, flagged `touching` or rejected;
            cut_max_error_px: the largest centroid error of a cut marker reported unflagged.
    """

    name: str
    markers: int
    found: int
    spurious: int
    flagged_off: int
    centroid_rms_px: float
    error_3d_rms_mm: float
    depth_rms_mm: float
    depth_predicted_mm: float
    intact_flagged: int = 0
    cut: int = 0
    cut_flagged: int = 0
    cut_max_error_px: float = 0.0

    @property
    def found_percent(self) -> float:
        return 100.0 * self.found / max(self.markers, 1)

    @property
    def depth_ratio(self) -> float:
        return self.depth_rms_mm / self.depth_predicted_mm if self.depth_predicted_mm > 0 else math.nan

    @property
    def error_ratio(self) -> float:
        """3-D RMS error over the dZ prediction from the centroid noise (the aim: <= 1.5)."""
        return self.error_3d_rms_mm / self.depth_predicted_mm if self.depth_predicted_mm > 0 else math.nan


def _nearest(a: np.ndarray, b: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """For each row of a: distance to and index of the nearest row of b (inf / -1 when b is empty or NaN)."""
    if len(a) == 0 or len(b) == 0:
        return np.full(len(a), np.inf), np.full(len(a), -1)
    d = np.linalg.norm(a[:, None] - b[None], axis=2)
    d = np.where(np.isnan(d), np.inf, d)
    return d.min(axis=1), d.argmin(axis=1)


def evaluate_pair(
    rig: StereoRig,
    pair: RenderedPair,
    centres_mm: np.ndarray,
    *,
    blobs: BlobConfig | None = None,
    stereo: StereoConfig | None = None,
) -> dict[str, Any]:
    """Detect and triangulate one rendered pair with the given (default) settings and score it against the
    truth: per image found / centroid errors / cut markers, and the 3-D points' errors."""
    blobs = blobs or BlobConfig()
    stereo = stereo or StereoConfig()
    out: dict[str, Any] = {
        "found": 0,
        "markers": 0,
        "centroid_err": [],
        "intact_flagged": 0,
        "cut": 0,
        "cut_flagged": 0,
        "cut_err": [],
    }
    detected: list[Blobs] = []
    for img, truth in ((pair.left, pair.truth_left), (pair.right, pair.truth_right)):
        b = detect_blobs(img, blobs)
        detected.append(b)
        d, j = _nearest(truth.uv_px, b.centroids_px)
        ok = truth.drawn & ~truth.cut
        out["markers"] += int(ok.sum())
        hit = ok & (d < 0.5)
        out["found"] += int(hit.sum())
        out["centroid_err"].extend(d[hit].tolist())
        out["intact_flagged"] += int(np.sum(b.touching[j[hit]]))
        for i in np.flatnonzero(truth.cut & truth.drawn):
            out["cut"] += 1
            if d[i] < 3.0 and not b.touching[j[i]]:
                out["cut_err"].append(float(d[i]))  # reported unflagged: how far off
            else:
                out["cut_flagged"] += 1
    points = match_and_triangulate(rig, detected[0], detected[1], stereo)
    dist, idx = _nearest(points.points_mm, centres_mm)
    out["spurious"] = int(np.sum((dist > 2.0) & ~points.flagged))
    out["flagged_off"] = int(np.sum((dist > 2.0) & points.flagged))
    good = (dist <= 2.0) & ~points.flagged
    truth_uv_l = rig.rectify(rig.project(centres_mm, camera="left"), camera="left")
    truth_uv_r = rig.rectify(rig.project(centres_mm, camera="right"), camera="right")
    d_true = truth_uv_l[:, 0] - truth_uv_r[:, 0]
    z_meas = (points.points_mm[good] @ rig.R1.T)[:, 2]
    z_true = (centres_mm[idx[good]] @ rig.R1.T)[:, 2]
    out["err3d"] = dist[good].tolist()
    out["z_err"] = (z_meas - z_true).tolist()
    out["d_err"] = (points.disparity_px[good] - d_true[idx[good]]).tolist()
    out["z"] = z_true.tolist()
    return out


def evaluate_appearance(
    name: str,
    *,
    seeds: int = 4,
    n_markers: int = 20,
    config: RenderConfig | None = None,
    calib: StereoCalibration | None = None,
    blobs: BlobConfig | None = None,
) -> AppearanceRow:
    """`appearance_table`'s row for one appearance: `seeds` scenes of n_markers at 400-440 mm (radii from
    EVAL_RADII_MM), rendered with the standard scene's nuisances (hot pixels, streaks, glare) added."""
    calib = calib or simulated_calibration()
    rig = StereoRig.from_calibration(calib)
    render = with_nuisances(config if config is not None else MARKER_APPEARANCES[name])
    acc: dict[str, Any] = {}
    for seed in range(seeds):
        rng = np.random.default_rng(seed)
        centres, radii = marker_scene(n_markers, rng=rng, radius_mm=EVAL_RADII_MM[seed % len(EVAL_RADII_MM)])
        pair = render_stereo_info(calib, centres, radii, rng=rng, config=render)
        res = evaluate_pair(rig, pair, centres, blobs=blobs)
        for k, v in res.items():
            acc[k] = acc.get(k, 0 if not isinstance(v, list) else []) + v
    err = np.asarray(acc["centroid_err"])
    z = np.asarray(acc["z"])
    sigma_d = float(np.sqrt(np.mean(np.square(acc["d_err"])))) if acc["d_err"] else math.nan
    predicted = (
        float(np.sqrt(np.mean(z**2)) ** 2 / (rig.focal_px * rig.baseline_mm) * sigma_d)
        if len(z)
        else math.nan
    )

    def rms(v) -> float:
        return float(np.sqrt(np.mean(np.square(v)))) if len(v) else math.nan

    return AppearanceRow(
        name=name,
        markers=int(acc["markers"]),
        found=int(acc["found"]),
        spurious=int(acc["spurious"]),
        flagged_off=int(acc["flagged_off"]),
        centroid_rms_px=rms(err),
        error_3d_rms_mm=rms(acc["err3d"]),
        depth_rms_mm=rms(acc["z_err"]),
        depth_predicted_mm=predicted,
        intact_flagged=int(acc["intact_flagged"]),
        cut=int(acc["cut"]),
        cut_flagged=int(acc["cut_flagged"]),
        cut_max_error_px=float(max(acc["cut_err"], default=0.0)),
    )


def appearance_table(names: list[str] | None = None, *, seeds: int = 4) -> list[AppearanceRow]:
    """The detector's defaults on each appearance (all of MARKER_APPEARANCES by default)."""
    return [evaluate_appearance(n, seeds=seeds) for n in (names or list(MARKER_APPEARANCES))]


def format_table(rows: list[AppearanceRow]) -> str:
    lines = [
        "| appearance | markers found | spurious 3-D points (flagged, off) | centroid RMS px | 3-D RMS error mm | "
        "dZ predicted mm | 3-D / dZ | depth RMS / dZ | unhidden flagged | cut markers flagged or rejected "
        "(max unflagged error px) |",
        "|---|---|---|---|---|---|---|---|---|---|",
    ]
    for r in rows:
        cut = f"{r.cut_flagged}/{r.cut} ({r.cut_max_error_px:.2f})" if r.cut else "-"
        lines.append(
            f"| {r.name} | {r.found_percent:.1f}% ({r.found}/{r.markers}) | {r.spurious} ({r.flagged_off}) "
            f"| {r.centroid_rms_px:.4f} | {r.error_3d_rms_mm:.3f} | {r.depth_predicted_mm:.3f} | {r.error_ratio:.2f} "
            f"| {r.depth_ratio:.2f} | {r.intact_flagged} | {cut} |"
        )
    return "\n".join(lines)


SHAPE_FIELDS = ("area_px", "inertia_ratio", "circularity", "fill", "asymmetry")


def shape_ranges(
    names: list[str] | None = None, *, seeds: int = 4
) -> dict[str, dict[str, tuple[float, float]]]:
    """Measured range (min, max) of each shape measure over the markers of every appearance (detected with all
    shape tests off), and over the nuisance regions (hot pixels, streaks, glare: key "nuisances") with area
    6..4000 px and contrast >= 40."""
    calib = simulated_calibration()
    loose = BlobConfig(
        min_area_px=0,
        max_area_px=1e9,
        min_inertia_ratio=0,
        min_circularity=0,
        max_circularity=10,
        min_fill=0,
        min_peak_contrast=0,
        reject_border=False,
    )
    out: dict[str, dict[str, tuple[float, float]]] = {}
    nuis: dict[str, list[float]] = {f: [] for f in SHAPE_FIELDS}
    for name in names or list(MARKER_APPEARANCES):
        render = with_nuisances(replace(MARKER_APPEARANCES[name], occlusions=0))
        vals: dict[str, list[float]] = {f: [] for f in SHAPE_FIELDS}
        for seed in range(seeds):
            rng = np.random.default_rng(seed)
            centres, radii = marker_scene(20, rng=rng, radius_mm=EVAL_RADII_MM[seed % len(EVAL_RADII_MM)])
            pair = render_stereo_info(calib, centres, radii, rng=rng, config=render)
            for img, truth in ((pair.left, pair.truth_left), (pair.right, pair.truth_right)):
                b = detect_blobs(img, loose)
                d, _ = _nearest(b.centroids_px, truth.uv_px)
                marker = d < 1.0
                nuisance = (d > 5.0) & (b.area_px >= 6) & (b.area_px <= 4000) & (b.peak - b.background >= 40)
                for f in SHAPE_FIELDS:
                    v = getattr(b, f)
                    vals[f].extend(v[marker].tolist())
                    nuis[f].extend(v[nuisance].tolist())
        out[name] = {f: (float(np.nanmin(v)), float(np.nanmax(v))) for f, v in vals.items() if v}
    out["nuisances"] = {f: (float(np.nanmin(v)), float(np.nanmax(v))) for f, v in nuis.items() if v}
    return out


def format_shapes(ranges: dict[str, dict[str, tuple[float, float]]]) -> str:
    lines = ["| appearance | " + " | ".join(SHAPE_FIELDS) + " |", "|---|" + "---|" * len(SHAPE_FIELDS)]
    for name, r in ranges.items():
        cells = [f"{r[f][0]:.3f} .. {r[f][1]:.3f}" if f in r else "-" for f in SHAPE_FIELDS]
        lines.append(f"| {name} | " + " | ".join(cells) + " |")
    return "\n".join(lines)


def quick_ranges(names: list[str] | None = None, *, seeds: int = 4) -> list[dict[str, Any]]:
    """How the quick re-measurement of the window tracker (`tracking.blobs.check_windows`) behaves on every
    appearance, next to the acceptance limits of `tracking.stereo` (_QUICK_*): per appearance, over markers moved by
    up to 1 mm from the frame of their full measurement, the largest change of light, spread, |anisotropy| and
    coma, and how many intact markers the limits would send to a full measurement; over markers a bar 2-5 px wide
    cuts, how many the limits would accept (their centroid error) next to how many the full detector leaves
    unflagged."""
    from tracking import stereo as st

    calib = simulated_calibration()
    cfg = BlobConfig()
    rows = []
    for name in names or list(MARKER_APPEARANCES):
        base = with_nuisances(replace(MARKER_APPEARANCES[name], occlusions=0))
        change = {"light": 0.0, "spread": 0.0, "anisotropy": 0.0, "coma": 0.0}
        intact = intact_rejected = cut = cut_accepted = full_unflagged = 0
        cut_err: list[float] = []
        full_err: list[float] = []
        for seed in range(seeds):
            rng = np.random.default_rng(seed)
            centres, radii = marker_scene(16, rng=rng, radius_mm=EVAL_RADII_MM[seed % len(EVAL_RADII_MM)])
            first = render_stereo_info(
                calib, centres, radii, rng=np.random.default_rng([seed, 0]), config=base
            )
            b = detect_blobs(first.left, cfg)
            bgd = np.column_stack([b.background, b.centroids_px, b.background_slope])

            def measure(img, blobs=b, bg=bgd):
                return check_windows(
                    (img,), np.zeros(len(blobs), int), blobs.centroids_px, blobs.weight_radius_px, bg, cfg,
                    noise_sigmas=(blobs.noise_sigma,),
                )  # fmt: skip

            q0 = measure(first.left)
            for k in range(1, 7):
                occ = 6 if k % 2 else 0
                shift = (
                    [0.8 * np.sin(k), 0.5 * np.cos(k), 0.5 * np.sin(k / 2)] if not occ else [0.0, 0.0, 0.0]
                )
                pair = render_stereo_info(
                    calib, centres + shift, radii, rng=np.random.default_rng([seed, k]),
                    config=replace(base, occlusions=occ),
                )  # fmt: skip
                q = measure(pair.left)
                d_truth, j = _nearest(b.centroids_px, pair.truth_left.uv_px)
                dl = np.abs(q.weight_sum / q0.weight_sum - 1.0)
                ds = np.abs(q.spread_px2 / q0.spread_px2 - 1.0)
                da = np.abs(np.hypot(*q.anisotropy.T) - np.hypot(*q0.anisotropy.T))
                dc = np.abs(q.coma - q0.coma)
                ok = (
                    q.whole & (dl <= st._QUICK_WEIGHT) & (ds <= st._QUICK_SPREAD) & (da <= st._QUICK_ANISOTROPY)
                    & (dc <= st._QUICK_COMA)
                )  # fmt: skip
                use = ~b.touching & (j >= 0)
                is_cut = pair.truth_left.cut[np.maximum(j, 0)]
                err = np.linalg.norm(q.centroids_px - pair.truth_left.uv_px[np.maximum(j, 0)], axis=1)
                for i in np.flatnonzero(use & ~is_cut):
                    intact += 1
                    intact_rejected += int(not ok[i])
                    for key, v in (("light", dl), ("spread", ds), ("anisotropy", da), ("coma", dc)):
                        change[key] = max(change[key], float(v[i]))
                for i in np.flatnonzero(use & is_cut):
                    cut += 1
                    if ok[i]:
                        cut_accepted += 1
                        cut_err.append(float(err[i]))
                if occ:
                    fb = detect_blobs(pair.left, cfg)
                    for i in np.flatnonzero(pair.truth_left.cut & pair.truth_left.drawn):
                        dd = np.linalg.norm(fb.centroids_px - pair.truth_left.uv_px[i], axis=1)
                        if len(dd) and dd.min() < 3.0 and not fb.touching[dd.argmin()]:
                            full_unflagged += 1
                            full_err.append(float(dd.min()))
        rows.append(
            {
                "name": name,
                "max_change": change,
                "intact": intact,
                "intact_rejected": intact_rejected,
                "cut": cut,
                "cut_accepted": cut_accepted,
                "cut_accepted_max_error_px": max(cut_err, default=0.0),
                "full_unflagged": full_unflagged,
                "full_unflagged_max_error_px": max(full_err, default=0.0),
            }
        )
    return rows


def format_quick(rows: list[dict[str, Any]]) -> str:
    from tracking import stereo as st

    lines = [
        f"limits: light {st._QUICK_WEIGHT:g}, spread {st._QUICK_SPREAD:g}, |anisotropy| {st._QUICK_ANISOTROPY:g}, "
        f"coma {st._QUICK_COMA:g}",
        "| appearance | max change of light / spread / anisotropy / coma (intact, moved) | intact measured in full "
        "| cut markers accepted quickly (max error px) | cut markers the full detector leaves unflagged (max error px) |",
        "|---|---|---|---|---|",
    ]
    for r in rows:
        c = r["max_change"]
        lines.append(
            f"| {r['name']} | {c['light']:.3f} / {c['spread']:.3f} / {c['anisotropy']:.3f} / {c['coma']:.3f} "
            f"| {r['intact_rejected']}/{r['intact']} | {r['cut_accepted']}/{r['cut']} "
            f"({r['cut_accepted_max_error_px']:.2f}) | {r['full_unflagged']}/{r['cut']} "
            f"({r['full_unflagged_max_error_px']:.2f}) |"
        )
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="python -m app.bench.optics", description=__doc__.splitlines()[0])
    parser.add_argument(
        "what",
        choices=["table", "shapes", "quick"],
        help="appearance table, shape-measure ranges, or the window tracker's quick re-measurement",
    )
    parser.add_argument("--seeds", type=int, default=4, help="scenes per appearance")
    parser.add_argument("--only", nargs="+", default=None, help="appearances (default: all)")
    args = parser.parse_args(argv)
    unknown = sorted(set(args.only or ()) - set(MARKER_APPEARANCES))
    if unknown:
        print(
            f"error: unknown appearance(s) {unknown}; choose from {sorted(MARKER_APPEARANCES)}",
            file=sys.stderr,
        )
        return 2
    if args.what == "table":
        print(format_table(appearance_table(args.only, seeds=args.seeds)))
    elif args.what == "quick":
        print(format_quick(quick_ranges(args.only, seeds=args.seeds)))
    else:
        print(format_shapes(shape_ranges(args.only, seeds=args.seeds)))
    return 0


if __name__ == "__main__":
    sys.exit(main())
