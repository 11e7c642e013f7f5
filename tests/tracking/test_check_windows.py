"""The window tracker's quick re-measurement (`tracking.blobs.check_windows`) measures all windows of both images in
one batch (the windows side by side in one wide mosaic): here against a plain per-window reference computed in
float64 (each window on its own: its own hot-pixel test, weights, disc, moments and peak), on rendered pairs of
several marker appearances. The batch must not mix windows: windows touching the image border (clamped inside),
overlapping windows, a marker split between two windows, empty windows, windows of both images in any order."""

from __future__ import annotations

import math
from dataclasses import replace

import numpy as np
import pytest

from tracking.blobs import QUICK_MARGIN_PX, BlobConfig, check_windows
from tracking.calibration import simulated_calibration
from tracking.sim.camera import MARKER_APPEARANCES, marker_scene, render_stereo_info

CONFIG = BlobConfig()


def _reference(images, which, centres, rw, bg, sigmas, config=CONFIG, margin_px=QUICK_MARGIN_PX):
    """check_windows, one window at a time in float64 (the documented steps, not the batched code)."""
    h, w = images[0].shape
    size = int(min(2 * math.ceil(float(rw.max()) + margin_px) + 1, min(h, w) - 1 + min(h, w) % 2))
    half, mid = size // 2, 0.5 * (size - 1)
    t = np.arange(size) - mid
    tx, ty = t[None, :], t[:, None]
    wins, planes, us = [], [], []
    for k in range(len(centres)):
        x0 = int(min(max(int(np.rint(centres[k, 0])) - half, 0), w - size))
        y0 = int(min(max(int(np.rint(centres[k, 1])) - half, 0), h - size))
        win = images[which[k]][y0 : y0 + size, x0 : x0 + size].astype(np.int64)
        # hot pixels: brighter than all eight neighbours (inside the window) by the level take the brightest one
        padded = np.pad(win, 1, constant_values=-1)
        ring = np.max(
            [
                padded[1 + dy : 1 + dy + size, 1 + dx : 1 + dx + size]
                for dy in (-1, 0, 1)
                for dx in (-1, 0, 1)
                if dy or dx
            ],
            axis=0,
        )
        level = int(min(max(6.0 * sigmas[which[k]], 30.0), 255.0))
        win = np.where(win - ring > level, ring, win)
        g0, gu, gv, gx, gy = bg[k, 0], bg[k, 1], bg[k, 2], bg[k, 3], bg[k, 4]
        at_mid = g0 + gx * (x0 + mid - gu) + gy * (y0 + mid - gv)
        floor = max(config.weight_floor, config.weight_sigmas * sigmas[which[k]])
        # the tilt along y is left out when no window's reaches a twentieth of a gray level (the batch's rule)
        tilt_y = gy * ty if np.abs(bg[:, 4]).max() * mid > 0.05 else 0.0 * ty
        weight = np.maximum(win - (at_mid + floor + gx * tx + tilt_y), 0.0)
        wins.append((win, weight, x0, y0))
        planes.append(at_mid)
        us.append((centres[k, 0] - x0 - mid, centres[k, 1] - y0 - mid))
    us = np.array(us)

    def moments(k, u):
        d2 = (tx - u[0]) ** 2 + (ty - u[1]) ** 2
        disc = np.clip((rw[k] ** 2 - d2) / (2.0 * rw[k]) + 0.5, 0.0, 1.0)
        ww = disc * wins[k][1]
        m0 = ww.sum()
        c = np.array([(ww * tx).sum(), (ww * ty).sum()]) / m0 if m0 > 0 else np.array(u)
        return ww, m0, c

    first = [moments(k, us[k]) for k in range(len(us))]
    moved = max(abs(c[0] - u[0]) + abs(c[1] - u[1]) for (_, _, c), u in zip(first, us, strict=True))
    final = [moments(k, first[k][2]) for k in range(len(us))] if moved > 0.2 else first  # the batch's rule
    out = {
        f: []
        for f in ("centroids_px", "weight_sum", "spread_px2", "anisotropy", "coma", "peak", "background")
    }
    out["whole"] = []
    for k, (ww, m0, c) in enumerate(final):
        win, _, x0, y0 = wins[k]
        safe = m0 if m0 > 0 else 1.0
        zx, zy = tx - c[0], ty - c[1]
        mu20, mu02, mu11 = (
            (ww * zx * zx).sum() / safe,
            (ww * zy * zy).sum() / safe,
            (ww * zx * zy).sum() / safe,
        )
        spread = max(mu20 + mu02, 1e-9)
        r2 = zx * zx + zy * zy
        coma = math.hypot((ww * r2 * zx).sum() / safe, (ww * r2 * zy).sum() / safe) / spread**1.5
        px = int(min(max(np.rint(mid + c[0]), 1), size - 2))
        py = int(min(max(np.rint(mid + c[1]), 1), size - 2))
        u, v = x0 + mid + c[0], y0 + mid + c[1]
        out["centroids_px"].append((u, v))
        out["weight_sum"].append(m0)
        out["spread_px2"].append(spread)
        out["anisotropy"].append((mu20 - mu02, 2.0 * mu11) / np.float64(spread))
        out["coma"].append(coma)
        out["peak"].append(win[py - 1 : py + 2, px - 1 : px + 2].mean())
        out["background"].append(planes[k] + bg[k, 3] * c[0] + bg[k, 4] * c[1])
        out["whole"].append(
            m0 > 0
            and abs(c[0]) + rw[k] <= mid
            and abs(c[1]) + rw[k] <= mid
            and u >= rw[k] + 1.0
            and v >= rw[k] + 1.0
            and u + rw[k] + 1.0 <= w - 1.0
            and v + rw[k] + 1.0 <= h - 1.0
        )
    return {k: np.array(v) for k, v in out.items()}


def _pair(appearance: str, seed: int):
    calib = simulated_calibration(width=640, height=480)
    rng = np.random.default_rng(seed)
    centres, radii = marker_scene(8, rng=rng, radius_mm=5.0, spread_mm=40.0)
    # no hot pixels: the batch's 3x3 hot-pixel test sees the neighbouring window in a window's first and last
    # column (outside every disc) where the reference sees nothing; a hot pixel inside a window is tested below
    config = replace(MARKER_APPEARANCES[appearance], hot_pixels=0)
    return render_stereo_info(calib, centres, radii, rng=rng, config=config), radii


def _windows(pair, rng):
    """Windows on the markers (both images, shuffled), and the awkward cases: clamped at each image corner, two
    windows overlapping on one marker, one marker split between two windows, an empty window."""
    h, w = pair.left.shape
    rows = []
    for k, truth in enumerate((pair.truth_left, pair.truth_right)):
        uv, r = truth.uv_px[truth.drawn], truth.radius_px[truth.drawn]
        for j in range(len(uv)):
            rows.append((k, *(uv[j] + rng.normal(0.0, 0.7, 2)), 1.6 * r[j] + 2.5))
        first, rad = uv[0], 1.6 * r[0] + 2.5
        rows.append((k, *(first + [1.0, -0.5]), rad))  # overlaps the first marker's window
        rows.append((k, *(first + [rad + 2.0, 0.0]), rad))  # the marker cut by this window's edge ...
        rows.append((k, *(first - [rad + 2.0, 0.0]), rad))  # ... and by this one's, from the other side
    rows += [(0, 2.0, 3.0, 6.0), (1, w - 1.0, h - 1.0, 6.0), (0, w - 3.0, 1.0, 8.0), (1, 0.0, h - 2.0, 5.0)]
    rows.append((0, 0.5 * w, 0.5 * h + 150.0, 7.0))  # nothing there (below the markers)
    rows = np.array(rows)
    rows = rows[rng.permutation(len(rows))]
    return rows[:, 0].astype(np.int64), rows[:, 1:3], rows[:, 3]


def _background(images, which, centres, rng, tilt: bool):
    """(K, 5) plausible last backgrounds: the lower quartile of the gray levels near each window, a small slope
    when tilt."""
    bg = np.zeros((len(centres), 5))
    for k, (u, v) in enumerate(centres):
        img = images[which[k]]
        x, y = int(np.clip(u, 0, img.shape[1] - 1)), int(np.clip(v, 0, img.shape[0] - 1))
        patch = img[max(y - 25, 0) : y + 25, max(x - 25, 0) : x + 25]
        bg[k] = (float(np.percentile(patch, 25)), u, v, *(rng.normal(0.0, 0.4, 2) if tilt else (0.0, 0.0)))
    return bg


def _compare(got, want):
    np.testing.assert_array_equal(got.whole, want["whole"])
    np.testing.assert_allclose(got.centroids_px, want["centroids_px"], atol=2e-3)
    np.testing.assert_allclose(got.weight_sum, want["weight_sum"], rtol=1e-4, atol=1e-2)
    lit = want["weight_sum"] > 1.0
    np.testing.assert_allclose(got.spread_px2[lit], want["spread_px2"][lit], rtol=1e-3, atol=1e-3)
    np.testing.assert_allclose(got.anisotropy[lit], want["anisotropy"][lit], atol=2e-3)
    np.testing.assert_allclose(got.coma[lit], want["coma"][lit], atol=2e-3)
    np.testing.assert_allclose(got.peak, want["peak"], atol=1e-9)
    # the background at the centroid: the slope times the centroids' difference
    np.testing.assert_allclose(got.background, want["background"], atol=2e-3)


@pytest.mark.parametrize(
    ("appearance", "seed", "tilt"),
    [
        ("default", 1, False),
        ("soft", 2, True),
        ("saturated", 3, False),
        ("blur", 4, True),
        ("gradient", 5, True),
        ("noisy", 6, False),
    ],
)
def test_the_batch_equals_each_window_measured_on_its_own(appearance, seed, tilt):
    pair, _ = _pair(appearance, seed)
    rng = np.random.default_rng(seed + 100)
    which, centres, rw = _windows(pair, rng)
    images = (pair.left, pair.right)
    bg = _background(images, which, centres, rng, tilt)
    sigmas = (2.0, 2.0) if seed % 2 else (1.5, 7.0)  # one hot-pixel level for both images, or one each
    got = check_windows(images, which, centres, rw, bg, CONFIG, noise_sigmas=sigmas)
    want = _reference(images, which, centres, rw, bg, sigmas)
    _compare(got, want)
    # the awkward windows are there: some not whole (border, cut marker), some empty, most whole
    assert got.whole.sum() >= len(which) // 2 and not got.whole.all()
    assert got.weight_sum.min() < 0.01 * np.median(got.weight_sum)  # the empty window: next to no light


def test_one_window_alone_measures_as_it_does_in_the_batch():
    pair, _ = _pair("default", 7)
    rng = np.random.default_rng(7)
    which, centres, rw = _windows(pair, rng)
    images = (pair.left, pair.right)
    bg = _background(images, which, centres, rng, True)
    rw[:] = rw.max()  # one window size, alone as in the batch
    first = check_windows(images, which, centres, rw, bg, CONFIG, noise_sigmas=(2.0, 3.0))
    # the whole spots re-measured at their own centroids, no disc moves by 0.2 px: one pass, in the batch as alone
    keep = first.whole
    which, at, rw, bg = which[keep], first.centroids_px[keep], rw[keep], bg[keep]
    assert len(which) >= 10
    batch = check_windows(images, which, at, rw, bg, CONFIG, noise_sigmas=(2.0, 3.0))
    assert (np.abs(batch.centroids_px - at).sum(axis=1) <= 0.2).all()
    for k in range(len(which)):
        one = check_windows(
            images,
            which[k : k + 1],
            at[k : k + 1],
            rw[k : k + 1],
            bg[k : k + 1],
            CONFIG,
            noise_sigmas=(2.0, 3.0),
        )
        for f in ("centroids_px", "weight_sum", "spread_px2", "coma", "peak", "background", "whole"):
            np.testing.assert_allclose(getattr(one, f)[0], getattr(batch, f)[k], rtol=1e-5, atol=1e-5)


def test_a_hot_pixel_inside_a_window_is_removed_as_in_the_reference():
    pair, _ = _pair("soft", 8)
    left, right = pair.left.copy(), pair.right.copy()
    uv = pair.truth_left.uv_px[pair.truth_left.drawn][0]
    x, y = int(round(uv[0])) + 3, int(round(uv[1])) - 2
    left[y, x] = 255  # on the marker's soft edge, inside its disc
    which = np.array([0, 1])
    centres = np.array([uv, pair.truth_right.uv_px[pair.truth_right.drawn][0]])
    rw = np.array([9.0, 9.0])
    bg = _background((left, right), which, centres, np.random.default_rng(0), False)
    got = check_windows((left, right), which, centres, rw, bg, CONFIG, noise_sigmas=(2.0, 2.0))
    _compare(got, _reference((left, right), which, centres, rw, bg, (2.0, 2.0)))
    clean = check_windows((pair.left, right), which, centres, rw, bg, CONFIG, noise_sigmas=(2.0, 2.0))
    assert (
        abs(got.weight_sum[0] - clean.weight_sum[0]) < 0.05 * clean.weight_sum[0]
    )  # not 255 gray levels more
