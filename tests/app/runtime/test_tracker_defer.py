"""Tracker(defer_search=True) + finish_search: the full-frame search due by the schedule runs after the frame's
results, and the stream's state is the one the search made inline (the session's capture -> SET path)."""

from __future__ import annotations

import numpy as np

from app.runtime.tracker import Tracker
from app.sim.snapshot import snapshot
from app.sim.world import WorldConfig


def test_deferred_searches_leave_the_stream_as_inline_ones():
    snap = snapshot(3, config=WorldConfig(seed=3, n_distractors=2, occlusions_per_s=0.0))
    world, ctx = snap.world, snap.context()
    inline, deferred = Tracker(ctx), Tracker(ctx)
    rng = np.random.default_rng(3)
    put_off = 0
    for k in range(24):
        (left, right), _ = world.render(snap.world.config.approach_s + k / 30.0, rng)
        a = inline.process(left, right, index=k, t_capture=k / 30.0)
        b = deferred.process(left, right, index=k, t_capture=k / 30.0, defer_search=True)
        pending = deferred.state.optics_deferred is not None
        put_off += pending
        deferred.finish_search()
        assert deferred.state.optics_deferred is None
        sa, sb = inline.state.optics, deferred.state.optics
        np.testing.assert_array_equal(sa.left.uv_px, sb.left.uv_px)
        np.testing.assert_array_equal(sa.right.uv_px, sb.right.uv_px)
        assert sa.since_full == sb.since_full
        # every marker tracked in both: the same labels and lesion estimate, put off or not
        if not pending or len(a.points) == len(b.points):
            np.testing.assert_array_equal(a.labels, b.labels)
            np.testing.assert_allclose(a.lesion().estimate_mm, b.lesion().estimate_mm, atol=1e-9)
    assert put_off >= 2  # frames 10 and 20 (the schedule)
    deferred.finish_search()  # nothing pending: no-op
