"""Shared fixtures of the tracking tests: frames of the one simulated world (app.sim.snapshot)."""

from __future__ import annotations

import dataclasses

import pytest

# A frame of the world in which every marker and the tool are seen (checked by test_pipeline.test_full_frame),
# the needle 20 mm in (its push deforms the tissue), no stray reflections.
PIPELINE_SEED = 5


@pytest.fixture(scope="session")
def pipeline_frame():
    """pipeline_frame(**changes) -> an `app.sim.snapshot.Snapshot` of the standard pipeline scene (seed 5, needle
    20 mm in, no distractors); changes go to `snapshot` (hidden=..., with_tool=..., frame_seed=...)."""
    from app.sim.snapshot import STILL, snapshot

    world = dataclasses.replace(STILL, n_distractors=0)

    def make(**kw):
        return snapshot(PIPELINE_SEED, config=world, inserted_mm=20.0, **kw)

    return make


@pytest.fixture(scope="module")
def frame(pipeline_frame):
    return pipeline_frame()


@pytest.fixture(scope="module")
def context(frame):
    return frame.context()
