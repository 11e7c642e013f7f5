"""tracking/blobs.py, the cheaper forms of its measures: each checked against its definition (what the detector
computed before them) on random inputs, and the regions found beside a candidate's own (spawned candidates)."""

from __future__ import annotations

import math

import numpy as np
from hypothesis import given, settings
from hypothesis import strategies as st

from tracking.blobs import (
    BlobConfig,
    _candidates,
    _passes,
    _reasons,
    _Refined,
    _shape,
    detect_blobs,
    frame_stats,
)
from tracking.sim.camera import RenderConfig, _draw_disc


@settings(max_examples=60, deadline=None)
@given(
    seed=st.integers(0, 2**31 - 1),
    k=st.integers(1, 6),
    size=st.sampled_from([7, 15, 23, 39]),
    density=st.floats(0.0, 1.0),
)
def test_shape_radius_and_edges_equal_those_of_a_distance_image(seed, k, size, density):
    rng = np.random.default_rng(seed)
    own = rng.random((k, size, size)) < density * rng.random((k, 1, 1))
    coord = np.arange(size, dtype=np.float32)
    sh = _shape(own.astype(np.float32), coord, np.ones(size, np.float32), own)
    # the definition: the largest squared distance of a region pixel from the centroid, over a distance image
    d2 = (sh.ex * sh.ex)[:, None, :] + (sh.ey * sh.ey)[:, :, None]
    radius = np.sqrt((d2 * own).reshape(k, -1).max(axis=1)) + 0.5
    np.testing.assert_array_equal(sh.radius, radius.astype(np.float32))
    edges = np.stack(
        [
            own[:, :, 0].any(axis=1),
            own[:, :, -1].any(axis=1),
            own[:, 0, :].any(axis=1),
            own[:, -1, :].any(axis=1),
        ],
        axis=1,
    )
    np.testing.assert_array_equal(sh.edges, edges)
    fill = np.minimum(sh.area / (math.pi * radius * radius), 1.0)
    np.testing.assert_allclose(sh.fill, fill, rtol=1e-6)


def _image(centres, radius, *, noise=2.0, seed=0):
    rng = np.random.default_rng(seed)
    cfg = RenderConfig(noise_sigma=noise)
    img = np.clip(cfg.background + noise * rng.standard_normal((240, 400)), 0, 255).astype(np.uint8)
    for u, v in centres:
        _draw_disc(img, u, v, radius, cfg.marker_intensity, cfg)
    return img


def test_a_marker_merged_into_its_neighbours_candidate_is_found_from_that_window():
    # two markers whose soft edges meet: one candidate region at the seed cut, two regions at their own cut
    truth = np.array([[150.3, 100.6], [169.4, 101.2]])
    img = _image(truth, 9.0)
    config = BlobConfig()
    stats, bg_map = frame_stats(img, config)
    centres, _, count, _ = _candidates(img, config, stats, bg_map)
    assert int(np.sum(count >= config.min_area_px)) == 1  # a single candidate covers both
    b = detect_blobs(img, config)
    assert len(b) == 2
    d = np.linalg.norm(b.centroids_px[:, None] - truth[None], axis=2).min(axis=0)
    assert d.max() < 0.5, d  # each at its own marker (not between them) ...
    assert b.touching.all()  # ... and flagged: their light meets, so the centroids may be biased


def test_a_lone_marker_spawns_nothing_and_is_not_flagged():
    truth = np.array([[200.2, 120.7]])
    b = detect_blobs(_image(truth, 8.0), BlobConfig())
    assert len(b) == 1 and not b.touching[0]
    assert np.linalg.norm(b.centroids_px[0] - truth[0]) < 0.05


@settings(max_examples=40, deadline=None)
@given(seed=st.integers(0, 2**31 - 1), reject_border=st.booleans())
def test_passes_agrees_with_the_reasons(seed, reject_border):
    rng = np.random.default_rng(seed)
    k = 50

    def col(lo, hi):
        v = rng.uniform(lo, hi, k)
        v[rng.random(k) < 0.05] = np.nan  # unmeasured values fail no test, in both
        return v

    nan = np.full(k, np.nan)
    r = _Refined(
        centroid=np.zeros((k, 2)),
        area=col(0, 6000),
        peak=nan,
        contrast=col(0, 100),
        background=nan,
        radius=nan,
        inertia=col(0, 1),
        circularity=col(0.8, 1.2),
        fill=col(0.3, 1),
        window_radius=nan,
        touching=np.zeros(k, bool),
        border=rng.random(k) < 0.2,
        too_small=np.zeros(k, bool),
        found=rng.random(k) < 0.9,
        coma=nan,
        asymmetry=nan,
        weight_sum=nan,
        slope=np.zeros((k, 2)),
    )
    config = BlobConfig(reject_border=reject_border)
    np.testing.assert_array_equal(_passes(r, config), _reasons(r, config) == "")
