"""app/runtime/tracker.py: the per-frame pipeline with its state, on frames of the simulated world."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest

from app.runtime.tracker import Tracker
from app.sim.snapshot import snapshot
from tracking.pipeline import PipelineConfig, process_frame


@pytest.fixture(scope="module")
def frame():
    return snapshot(5)


def test_tracker_carries_the_state_like_process_frame(frame):
    ctx = frame.context()
    tracker = Tracker(ctx)
    r1 = tracker.process(frame.left, frame.right, index=0, t_capture=1.0)
    r2 = tracker.process(frame.left, frame.right, index=1, t_capture=1.1)
    ref1, s1 = process_frame(
        frame.left, frame.right, context=ctx, config=PipelineConfig(), state=None, t_capture=1.0
    )
    ref2, _ = process_frame(
        frame.left, frame.right, context=ctx, config=PipelineConfig(), state=s1, index=1, t_capture=1.1
    )
    assert r1.reacquired and not r2.reacquired and tracker.state.frames == 2
    np.testing.assert_array_equal(r2.labels, ref2.labels)
    np.testing.assert_allclose(r2.lesion().estimate_mm, ref2.lesion().estimate_mm)


def test_a_frame_under_another_config_leaves_the_stream_alone(frame):
    tracker = Tracker(frame.context())
    tracker.process(frame.left, frame.right)
    state = tracker.state
    rigid = tracker.process(frame.left, frame.right, config=PipelineConfig(registration="rigid"), keep=False)
    assert rigid.registration.mode == "rigid" and tracker.state is state
    tps = tracker.process(frame.left, frame.right)
    assert tps.registration.mode == "tps" and not tps.reacquired


def test_reset_and_a_new_model_restart_labelling(frame):
    tracker = Tracker(frame.context())
    tracker.process(frame.left, frame.right)
    tracker.reset()
    assert tracker.process(frame.left, frame.right).reacquired
    fewer = dataclasses.replace(frame.model, lesions=frame.model.lesions[:0])
    tracker.replace_context(dataclasses.replace(tracker.context, model=fewer), reset=True)
    out = tracker.process(frame.left, frame.right)
    assert out.reacquired and out.lesions == () and out.lesion() is None
