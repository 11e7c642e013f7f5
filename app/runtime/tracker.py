"""The per-frame pipeline with its frame-to-frame state: the one place the app calls `process_frame`.

`tracking.pipeline.process_frame` is pure (state in, state out). Every app part that runs it over a stream of
frames (the live session, replay, `track`, the study, the bench) needs the same bookkeeping around it: the
context, the config of the moment, the state carried to the next frame, a reset when the model changes. That
bookkeeping lives here, once.
"""

from __future__ import annotations

import threading
from typing import Any

import numpy as np

from tracking.pipeline import (
    FrameResult,
    PipelineConfig,
    PipelineContext,
    PipelineState,
    finish_search,
    process_frame,
)


def pipeline_context(
    calib: Any, model: Any, tool: Any, *, registrations: tuple[str, ...] = ()
) -> PipelineContext:
    """The pipeline's fixed context for a calibration, patient model and tool; with the FE registration model
    built (`tracking.fem.fem_model_for`: a one-off cost of seconds to a minute) when "fem" or "hybrid" is among
    `registrations` and the patient model has its tetrahedral mesh. Without it, those frames use TPS and say so.
    """
    from tracking.registration import FE_MODES
    from tracking.stereo import StereoRig

    fem = None
    if (
        any(r in FE_MODES for r in registrations)
        and model is not None
        and getattr(model, "tetmesh", None) is not None
    ):
        from tracking.fem import fem_model_for

        fem = fem_model_for(model)
    return PipelineContext(rig=StereoRig.from_calibration(calib), model=model, tool=tool, fem=fem)


class Tracker:
    """Feeds stereo pairs through the pipeline, carrying its state from frame to frame.

    Not thread-safe by design: one thread owns a tracker (the session's tracking thread); `replace_context`
    and `reset` may be called from others (they only swap references under a lock).

    Args:
        context: the rig, model and tool (`tracking.pipeline.PipelineContext`).
        config: the default pipeline settings.
    """

    def __init__(self, context: PipelineContext, config: PipelineConfig | None = None) -> None:
        self._lock = threading.Lock()
        self._context = context
        self.config = config if config is not None else PipelineConfig()
        self.state: PipelineState | None = None
        self._pending: tuple | None = None  # (left, right) of a frame whose full-frame search was put off

    @property
    def context(self) -> PipelineContext:
        with self._lock:
            return self._context

    def replace_context(self, context: PipelineContext, *, reset: bool = False) -> None:
        """Use another model/rig/tool from the next frame on; `reset` restarts labelling from scratch."""
        with self._lock:
            self._context = context
            if reset:
                self.state = None

    def reset(self) -> None:
        """Forget the frame-to-frame state (the next frame re-acquires every label)."""
        with self._lock:
            self.state = None

    def process(
        self,
        left: np.ndarray,
        right: np.ndarray,
        *,
        index: int = 0,
        t_capture: float = 0.0,
        config: PipelineConfig | None = None,
        keep: bool = True,
        defer_search: bool = False,
    ) -> FrameResult:
        """One stereo pair through the pipeline.

        Args:
            left, right: (H, W) uint8 IR images.
            index, t_capture: frame index and capture time (s, monotonic).
            config: settings for this frame (default: `self.config`).
            keep: carry the new state to the next frame; False evaluates this frame under another config
                (e.g. rigid vs TPS on the same images) without disturbing the stream.
            defer_search: put off a full-frame search due only by the schedule (`process_frame`): call
                `finish_search` once this frame's results are out (else it is done on the next frame).
        """
        with self._lock:
            context, state = self._context, self.state
        result, new_state = process_frame(
            left,
            right,
            context=context,
            config=config if config is not None else self.config,
            state=state,
            index=index,
            t_capture=t_capture,
            defer_search=defer_search and keep,
        )
        if keep:
            with self._lock:
                if self._context is context:  # a context swapped in meanwhile starts from its own state
                    self.state = new_state
                    self._pending = (left, right) if new_state.optics_deferred is not None else None
        return result

    def finish_search(self) -> None:
        """Run the full-frame search the last frame put off (`process(defer_search=True)`), if any, on that
        frame's images: the next frame starts from the state it leaves."""
        with self._lock:
            context, state, pending = self._context, self.state, self._pending
            self._pending = None
        if pending is None or state is None or state.optics_deferred is None:
            return
        new_state = finish_search(pending[0], pending[1], state, context=context)
        with self._lock:
            if self._context is context and self.state is state:  # no reset or new context meanwhile
                self.state = new_state

    def process_frame(
        self,
        frame: Any,
        *,
        config: PipelineConfig | None = None,
        keep: bool = True,
        defer_search: bool = False,
    ) -> FrameResult:
        """`process` for a `app.runtime.sources.StereoFrame` (left, right, index, t_capture)."""
        return self.process(
            frame.left,
            frame.right,
            index=frame.index,
            t_capture=frame.t_capture,
            config=config,
            keep=keep,
            defer_search=defer_search,
        )
