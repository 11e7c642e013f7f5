"""A full-frame search put off (`track_stereo(defer=True)` + `finish_deferred`) leaves exactly the state the search
would have left, returns the window frame's points now, and new markers join one frame later."""

from __future__ import annotations

import dataclasses

import numpy as np

from tests.tracking.test_stereo import RIG, _moving_frames
from tracking.stereo import finish_deferred, track_stereo


def _same_state(a, b) -> None:
    for cam in ("left", "right"):
        ca, cb = getattr(a, cam), getattr(b, cam)
        for f in dataclasses.fields(ca):
            va, vb = getattr(ca, f.name), getattr(cb, f.name)
            assert np.array_equal(np.asarray(va), np.asarray(vb), equal_nan=True), (cam, f.name)
    assert a.since_full == b.since_full
    assert a.noise_left == b.noise_left and a.noise_right == b.noise_right
    assert np.array_equal(a.hint_misses, b.hint_misses)


def _hide(k: int) -> np.ndarray:
    v = np.ones(14, bool)
    if k < 12:
        v[9] = False  # appears at frame 12
    if 5 <= k < 8:
        v[3] = False  # hidden for three frames: lost at once (a full search never put off), back at frame 8
    return v


def test_deferred_search_leaves_the_state_the_search_would_have_left():
    frames = _moving_frames("default", 24, hide=_hide)
    inline, deferred = None, None
    kinds, counts = [], []
    for left, right, _, _ in frames:
        a = track_stereo(RIG, left, right, inline)
        b = track_stereo(RIG, left, right, deferred, defer=True)
        kinds.append((a.reason, b.reason, b.deferred))
        counts.append((len(a.points), len(b.points)))
        if b.deferred:
            assert not b.full_frame and a.full_frame and a.reason == b.deferred
            # now: the window frame's points, the tracked ones, the same as the search's own for them
            assert len(b.points) <= len(a.points)
            done = finish_deferred(RIG, left, right, b)
            assert done.full_frame and done.reason == b.deferred and not done.deferred
            b = done
        _same_state(a.state, b.state)
        assert finish_deferred(RIG, left, right, b) is b  # nothing left to do
        inline, deferred = a.state, b.state
    # the scheduled search (frame 15, 10 after the lost marker's) was put off; the start and frame 5's were not
    assert [k for k, (_, _, d) in enumerate(kinds) if d] == [15]
    assert kinds[0] == ("start", "start", "") and kinds[5] == ("lost", "lost", "")
    # markers 3 and 9 (in view again from frames 8 and 12) are found by the search of frame 15: inline at once,
    # deferred one frame later
    assert counts[14] == (12, 12) and counts[15] == (14, 12) and counts[16] == (14, 14)


def test_a_deferred_search_not_finished_is_done_on_the_next_frame():
    frames = _moving_frames("default", 13)
    state = None
    reasons = []
    for left, right, _, _ in frames:
        tf = track_stereo(RIG, left, right, state, defer=True)
        reasons.append((tf.reason, tf.deferred))
        state = tf.state  # finish_deferred never called
    assert reasons[10] == ("", "schedule")
    assert reasons[11] == ("schedule", "")  # due again, and not put off twice
    assert reasons[12] == ("", "")
