"""Shared app fixtures, all from the simulator: a patient (the phantom of seed 0 with two lesions, its truth
as the model), a frame of the simulated world rendered and run through the real pipeline, the phantom's MRI,
and a real SharedState holding that frame's result."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import pytest

from mri.model import PatientModel

SEED = 0


@dataclass(frozen=True)
class AppParts:
    model: PatientModel
    calib: object
    tool: object
    result: object
    images: tuple[np.ndarray, np.ndarray]
    T_camera_tool: np.ndarray
    truth: object


def make_parts(*, hide_marker: int | None = None, seed: int = SEED) -> AppParts:
    """A frame of the simulated world (two lesions, the needle aimed at the first, 15 mm outside the skin)
    through the real pipeline."""
    from app.sim.snapshot import snapshot

    frame = snapshot(seed, n_markers=9, n_lesions=2, hidden=() if hide_marker is None else (hide_marker,))
    result = frame.process(index=7, t_capture=1.0)
    return AppParts(
        frame.model,
        frame.calib,
        frame.tool,
        result,
        (frame.left, frame.right),
        frame.truth.T_camera_tool,
        frame.truth,
    )


@pytest.fixture(scope="session")
def make_app_parts():
    """make_parts(*, hide_marker=None, seed=0) -> AppParts (a fresh rendered frame through the pipeline)."""
    return make_parts


@pytest.fixture(scope="session")
def app_parts() -> AppParts:
    return make_parts()


@pytest.fixture(scope="session")
def app_volume(app_parts: AppParts):
    """The phantom's MRI (mri.volume.Volume): the scan the fixtures' model was taken from."""
    from mri.phantom import make_phantom

    volume, _truth = make_phantom(SEED, n_markers=9, n_lesions=2)
    return volume


@pytest.fixture()
def app_state(app_parts: AppParts):
    """A fresh SharedState holding the real frame result and its camera images."""
    from app.runtime.state import SharedState, default_params

    state = SharedState(
        model=app_parts.model, calib=app_parts.calib, tool=app_parts.tool, params=default_params()
    )
    state.update(
        result=app_parts.result, images=app_parts.images, tracking_rate_hz=30.0, latency_ms=14.0, frames=8
    )
    return state


@pytest.fixture()
def viser_server():
    import viser

    server = viser.ViserServer(host="127.0.0.1", port=0, verbose=False)
    yield server
    server.stop()


# Headless Chromium for browser tests: Debian's chromium driven by Playwright (never `playwright install`),
# with the flags the bench's browser pages use.
from app.bench.observers import CHROMIUM_ARGS  # noqa: E402


@pytest.fixture(scope="session")
def chromium_launch() -> dict:
    """Keyword arguments for `playwright.chromium.launch`; skips (with the reason) where chromium is absent."""
    import shutil

    path = shutil.which("chromium") or shutil.which("chromium-browser")
    if path is None:
        pytest.skip("chromium is not installed (apt-get install chromium; .ci/run installs it)")
    return {"executable_path": path, "args": list(CHROMIUM_ARGS)}
