"""The per-frame pipeline: stereo IR pair -> blobs -> 3-D points -> tool pose + breast labels -> registration ->
lesion estimate(s) and warped surface, as one immutable FrameResult.

Order inside a frame: the tool is found first (by its segment-length table) and its points are excluded, then
the breast markers are labelled (frame-to-frame tracking with re-acquisition, each point's image signature from
`point_signatures`), then Kabsch gives the tool pose and the TPS (or rigid) registration maps the lesions and the
surface from MRI to camera. Each stage's wall time goes into `FrameResult.stage_ms`.

Doubt is reported, not hidden: points whose blob touches another (`StereoPoints.flagged`) are left out of the
tool fit and the breast registration when enough others remain; a tool marker that disagrees with the other
three (leave-one-out) is left out too; every labelled marker carries its confidence (`marker_confidence`) and each
lesion the error a wrong label would cause (`LesionEstimate.labelling_error_mm`); `FrameResult.uncertain` with
`uncertain_reason` says when the lesion estimate should not be steered on.
"""

from __future__ import annotations

import math
import time
from collections.abc import Callable
from dataclasses import dataclass, field, replace
from typing import Literal

import numpy as np

from mri.model import PatientModel
from tracking.blobs import BlobConfig, Blobs
from tracking.fem import FemModel, PushReference, push_reference_step
from tracking.geometry import homogeneous, kabsch
from tracking.labelling import LabelConfig, LabelState, label_markers
from tracking.registration import (
    REGISTRATION_MODES,
    BreastRegistration,
    RegistrationMode,
    fit_breast,
    fit_rigid,
    point_design,
)
from tracking.stereo import (
    StereoConfig,
    StereoPoints,
    StereoRig,
    StereoTrackState,
    TrackedFrame,
    WindowConfig,
    finish_deferred,
    track_stereo,
)
from tracking.tool import ToolDefinition
from tracking.toolfind import find_tool

LABELLING_METHODS = ("production", "paper-distance", "paper-permutation")


@dataclass(frozen=True)
class PipelineConfig:
    """Per-frame pipeline settings (every field may change between frames).

    Attributes:
        blobs, stereo, labelling: the stage configurations.
        windows: window tracking of known markers in the blob stage (`tracking.stereo.track_stereo`).
        labelling_method: "production" | "paper-distance" | "paper-permutation".
        registration: "tps" | "rigid" | "ebs" | "fem" | "hybrid" | "select" (FE, hybrid and select need
            `PipelineContext.fem`; TPS is used without it).
        tps_smoothing: TPS / EBS / FE lambda >= 0.
        poisson_ratio: the EBS tissue Poisson ratio (the FE model carries its own).
        fem_needle: "fem" and "select" also model the needle's push on the skin where the tracked needle enters it
            (`tracking.registration.fit_breast(needle_camera=...)`), sized by `fem_push`. Off by default: the
            study's gain from it is within the spread of our simulated tissues only (see the README), and the first
            entry point costs a ~120-136 ms disc solve in the tracking loop (see `fit_breast`; an entry that moves
            reuses its disc's columns).
        fem_push: with `fem_needle`, the push's size: "measured" (default: how far the markers moved since the tip
            entered the skin, `tracking.fem.measure_push`, against the reference kept in
            `PipelineState.push_reference`, kept whenever there is an FE model, so that a pipeline switched to this
            option mid-way, or scored beside another, has it) or "prior" (`NEEDLE_PUSH_MM`, grown
            with depth: a size assumed, not seen).
        fle_mm: RMS 3-D marker localisation error used for the expected lesion error, mm.
        warp_surface: map the model's surface mesh into the camera frame every frame.
        tool_track_s, tool_gate_mm: follow the tool from 3 markers this long after its last 4-marker pose, each
            marker's point within this distance of where that pose puts it.
        tool_loo_mm: a tool marker farther than this from where the other three put it (a blob biased by a
            neighbour) is left out of the fit; flagged (touching) tool points are left out when three remain.
        certain_confidence, max_labelling_error_mm: below this labelling confidence, or with a larger expected
            lesion shift from a possibly wrong label, the frame is `uncertain`.
    """

    blobs: BlobConfig = field(default_factory=BlobConfig)
    stereo: StereoConfig = field(default_factory=StereoConfig)
    windows: WindowConfig = field(default_factory=WindowConfig)
    labelling: LabelConfig = field(default_factory=LabelConfig)
    labelling_method: Literal["production", "paper-distance", "paper-permutation"] = "production"
    registration: RegistrationMode = "tps"
    tps_smoothing: float = 0.0
    poisson_ratio: float = 0.45
    fem_needle: bool = False
    fem_push: Literal["prior", "measured"] = "measured"
    fle_mm: float = 0.3
    warp_surface: bool = True
    tool_track_s: float = 0.5  # follow the tool from 3 markers for this long after it was last seen with 4
    tool_gate_mm: float = 8.0  # a marker's point must lie this close to where the last pose puts it
    tool_loo_mm: float = (
        0.4  # a tool marker this far from where the other three put it is left out of the fit
    )
    certain_confidence: float = 0.9  # a frame whose labelling confidence is lower is uncertain
    max_labelling_error_mm: float = 1.0  # ... or whose lesion would move more than this by a wrong label

    def __post_init__(self) -> None:
        if self.labelling_method not in LABELLING_METHODS:
            raise ValueError(
                f"labelling_method: expected one of {LABELLING_METHODS}, got {self.labelling_method!r}"
            )
        if self.registration not in REGISTRATION_MODES:
            raise ValueError(f"registration: expected one of {REGISTRATION_MODES}, got {self.registration!r}")
        if not np.isfinite(self.tps_smoothing) or self.tps_smoothing < 0:
            raise ValueError(f"tps_smoothing: expected a number >= 0, got {self.tps_smoothing!r}")
        if self.fem_push not in ("prior", "measured"):
            raise ValueError(f"fem_push: expected 'prior' or 'measured', got {self.fem_push!r}")
        if not np.isfinite(self.fle_mm) or self.fle_mm < 0:
            raise ValueError(f"fle_mm: expected a number >= 0, got {self.fle_mm!r}")
        if not 0.0 <= self.poisson_ratio < 0.5:
            raise ValueError(f"poisson_ratio: expected 0 <= nu < 0.5, got {self.poisson_ratio!r}")
        if not (np.isfinite(self.tool_loo_mm) and self.tool_loo_mm > 0):
            raise ValueError(f"tool_loo_mm: expected a number > 0, got {self.tool_loo_mm!r}")
        if not 0 <= self.certain_confidence <= 1:
            raise ValueError(
                f"certain_confidence: expected a number in [0, 1], got {self.certain_confidence!r}"
            )
        if not (np.isfinite(self.max_labelling_error_mm) and self.max_labelling_error_mm > 0):
            raise ValueError(
                f"max_labelling_error_mm: expected a number > 0, got {self.max_labelling_error_mm!r}"
            )


@dataclass(frozen=True)
class PipelineContext:
    """What stays fixed during a session: the stereo rig, the patient model (None: points and tool only), the
    tool and the FE registration model (`tracking.fem.fem_model_for(model)`, built once per patient model; None:
    "fem" falls back to TPS). The surface vertices' part of the registration (`tracking.registration.point_design`:
    their distances to the model markers and their coordinates) is precomputed here, so the TPS warp is one matrix
    product."""

    rig: StereoRig
    model: PatientModel | None
    tool: ToolDefinition | None
    fem: FemModel | None = None
    surface_design: np.ndarray | None = field(default=None, init=False, repr=False)

    def __post_init__(self) -> None:
        if self.model is not None and self.model.surface is not None:
            design = point_design(self.model.surface.vertices_mm, self.model.markers_mm)
            object.__setattr__(self, "surface_design", design)

    @property
    def surface_distances_mm(self) -> np.ndarray | None:
        """(V, N) distances from the surface vertices to the model markers, mm (a view of `surface_design`)."""
        if self.surface_design is None:
            return None
        return self.surface_design[:, : self.surface_design.shape[1] - 4]


@dataclass(frozen=True)
class ToolPose:
    """The tracked needle tool. T_camera_tool (4, 4); tip_mm (3,) and axis (3,) unit in the camera frame;
    fre_mm: RMS residual of the marker fit; point_indices (4,) into FrameResult.points, tool-marker order, -1 for
    a marker not seen (the pose was tracked from three markers near the last pose); n_markers: markers fitted;
    left_out: tool markers seen but not fitted (their blob touched another, or the other three disagreed)."""

    T_camera_tool: np.ndarray
    tip_mm: np.ndarray
    axis: np.ndarray
    fre_mm: float
    point_indices: np.ndarray
    n_markers: int = 4  # markers the pose was fitted to: 3 when one was hidden, flagged or inconsistent
    left_out: tuple[
        int, ...
    ] = ()  # tool markers seen but not fitted (blob touching another, or inconsistent)


@dataclass(frozen=True)
class LesionEstimate:
    """name; estimate_mm (3,) camera frame; expected_error_mm: RMS error expected from marker noise (FLE);
    model_error_mm: RMS error expected from the deformation model itself (leave-one-marker-out, see
    `BreastRegistration.model_error`); labelling_error_mm: RMS shift expected from labels that may be wrong,
    sqrt(sum_a (1 - c_a) |d_a|^2) over the markers used, c_a a marker's confidence and d_a how far the estimate
    moves without that marker (0 when every label is sure); total_error_mm combines the three."""

    name: str
    estimate_mm: np.ndarray
    expected_error_mm: float
    model_error_mm: float = 0.0
    labelling_error_mm: float = 0.0

    @property
    def total_error_mm(self) -> float:
        return float(
            math.sqrt(self.expected_error_mm**2 + self.model_error_mm**2 + self.labelling_error_mm**2)
        )


@dataclass(frozen=True)
class FrameResult:
    """Everything one frame produced (immutable; safe to hand to other threads).

    Attributes:
        index, t_capture: the frame's index and capture time (s, monotonic).
        blobs_left, blobs_right: detected blobs.
        points: triangulated stereo points (camera frame).
        labels: (N,) per model marker: index into points, -1 missing.
        markers_camera_mm: (N, 3) labelled marker positions, NaN where missing.
        missing: model-marker indices not found.
        spurious: point indices that are neither tool nor breast marker.
        confidence: labelling confidence 0..1; reacquired: labelling restarted from scratch this frame.
        tool: the tool pose or None (not seen, or its fit worse than tool.max_fre_mm).
        registration: the breast registration or None (no model, or < 3 markers).
        lesions: per model lesion, the estimate in the camera frame.
        surface_camera_mm: (V, 3) warped surface or None.
        stage_ms: wall time per stage (blobs, stereo, tool, labelling, registration, lesions, surface, total).
        tool_message: why no tool pose (empty when there is one).
        marker_confidence: (N,) per model marker the probability that its label is right (NaN where missing).
        ambiguous: point indices that could be a missing marker but were not taken (a subset of spurious).
        uncertain: the lesion estimate should not be steered on (see uncertain_reason); uncertain_reason: why
            ("" when certain): labelling confidence, labels a lesion depends on, flagged points, too few markers.
    """

    index: int
    t_capture: float
    blobs_left: Blobs
    blobs_right: Blobs
    points: StereoPoints
    labels: np.ndarray
    markers_camera_mm: np.ndarray
    missing: tuple[int, ...]
    spurious: tuple[int, ...]
    confidence: float
    reacquired: bool
    tool: ToolPose | None
    registration: BreastRegistration | None
    lesions: tuple[LesionEstimate, ...]
    surface_camera_mm: np.ndarray | None
    stage_ms: dict[str, float]
    tool_message: str = ""
    marker_confidence: np.ndarray = field(default_factory=lambda: np.zeros(0))
    ambiguous: tuple[int, ...] = ()
    uncertain: bool = False
    uncertain_reason: str = ""

    def lesion(self, name: str = "") -> LesionEstimate | None:
        """The estimate of the lesion called `name` (the first lesion when `name` is empty); None when the frame
        has no such estimate (breast not registered, or no lesion of that name)."""
        for les in self.lesions:
            if les.name == name or not name:
                return les
        return None


@dataclass(frozen=True)
class PipelineState:
    """Carried from frame to frame: the labelling state, the blob stage's window-tracking state and the number of
    frames processed."""

    label_state: LabelState | None = None
    optics: StereoTrackState | None = None  # blob/stereo stage: the markers tracked in windows
    optics_hints: np.ndarray | None = None  # (H, 3) camera mm: where markers missing last frame are expected
    frames: int = 0
    method: str = ""
    last_tool: ToolPose | None = None  # the last tool pose and when it was seen (for 3-marker tracking)
    last_tool_t: float = -math.inf
    # a window frame whose due full-frame search was put off (process_frame(defer_search=True)): finish_search
    optics_deferred: TrackedFrame | None = None
    # the markers before the tracked needle entered the skin (with an FE model): what its measured push is sized
    # against (`PipelineConfig.fem_push`)
    push_reference: PushReference | None = None


def _ms(t0: float) -> float:
    return (time.perf_counter() - t0) * 1e3


def process_frame(
    left: np.ndarray,
    right: np.ndarray,
    *,
    context: PipelineContext,
    config: PipelineConfig,
    state: PipelineState | None,
    index: int = 0,
    t_capture: float = 0.0,
    defer_search: bool = False,
) -> tuple[FrameResult, PipelineState]:
    """Run the whole per-frame pipeline on one stereo pair.

    Args:
        left, right: (H, W) uint8 IR images.
        context: rig, model, tool.
        config: pipeline settings.
        state: the previous frame's PipelineState, or None at start-up.
        index, t_capture: frame index and capture time (s), copied into the result.
        defer_search: a full-frame search due only by the blob stage's schedule is put off when the window
            search succeeds (`track_stereo(defer=True)`): the caller runs it with `finish_search` on the same
            images once this frame's results are out (off the latency path); new and returning markers are then
            seen one frame later.
    Returns:
        (FrameResult, new PipelineState).
    """
    stage: dict[str, float] = {}
    t_start = time.perf_counter()
    if state is None or state.method != config.labelling_method:
        state = PipelineState(method=config.labelling_method)

    # Blob and stereo stages: windows around the markers already known, a full-frame search when due.
    expected = None
    if context.model is not None:
        expected = len(context.model.markers_mm) + (4 if context.tool is not None else 0)
    tracked = track_stereo(
        context.rig,
        left,
        right,
        state.optics,
        blobs=config.blobs,
        stereo=config.stereo,
        windows=config.windows,
        expected_points=expected,
        hints_mm=state.optics_hints,
        defer=defer_search,
    )
    blobs_left, blobs_right, points = tracked.blobs_left, tracked.blobs_right, tracked.points
    stage["blobs"] = tracked.detect_ms
    stage["stereo"] = tracked.match_ms
    pts = points.points_mm
    m = len(pts)

    t0 = time.perf_counter()
    tool_pose: ToolPose | None = None
    tool_message = ""
    exclude = np.zeros(m, dtype=bool)
    tool = context.tool
    if tool is not None:
        match = find_tool(pts, tool.markers_mm, tolerance_mm=tool.match_tolerance_mm) if m >= 4 else None
        idx = None
        if match is not None:
            idx = np.asarray(match.indices, dtype=np.int64)
        elif state.last_tool is not None and float(t_capture) - state.last_tool_t <= config.tool_track_s:
            # One tool marker hidden or merged with a skin marker in an image: three markers still fix the pose,
            # but only near where the tool just was (three lengths alone could match a skin-marker triangle).
            idx = _track_tool_three(pts, tool, state.last_tool, gate_mm=config.tool_gate_mm)
        if idx is None:
            tool_message = "tool not found"
        else:
            exclude[idx[idx >= 0]] = True  # claimed even when rejected: never breast markers
            fitted, left_out = _tool_markers_to_fit(pts, points.flagged, idx, tool, loo_mm=config.tool_loo_mm)
            # Kabsch without fit_rigid's checks: a tool definition's markers are not coplanar, so no three of
            # them are collinear
            r_tool, t_tool, fre_tool = kabsch(pts[idx[fitted]], tool.markers_mm[fitted])
            if fre_tool > tool.max_fre_mm:
                tool_message = f"tool fit FRE {fre_tool:.2f} mm > max_fre_mm {tool.max_fre_mm:g}"
            else:
                T = homogeneous(r_tool, t_tool)
                tool_pose = ToolPose(
                    T_camera_tool=T,
                    tip_mm=T[:3, :3] @ tool.tip_mm + T[:3, 3],
                    axis=T[:3, :3] @ tool.axis,
                    fre_mm=fre_tool,
                    point_indices=idx,
                    n_markers=int(fitted.sum()),
                    left_out=left_out,
                )
    stage["tool"] = _ms(t0)

    model = context.model
    registration: BreastRegistration | None = None
    lesions: list[LesionEstimate] = []
    surface = None
    doubts: list[str] = []  # reasons the lesion estimate is not to be steered on
    doubts_soft: list[str] = []  # worth saying, not a reason by themselves
    if tool_pose is not None and tool_pose.left_out:
        doubts_soft.append(f"tool marker(s) {list(tool_pose.left_out)} not fitted")
    marker_conf = np.zeros(0)
    ambiguous: tuple[int, ...] = ()
    if model is None:
        labels = np.zeros(0, dtype=np.int64)
        markers_cam = np.zeros((0, 3))
        confidence, reacquired = 0.0, False
        label_state = None
        stage["labelling"] = 0.0
    else:
        t0 = time.perf_counter()
        lab, label_state = label_markers(
            pts,
            model.markers_mm,
            state.label_state,
            config.labelling,
            method=config.labelling_method,
            exclude=exclude,
            signatures=point_signatures(points, blobs_left, blobs_right, context.rig),
            flagged=points.flagged,
        )
        stage["labelling"] = _ms(t0)
        labels = np.asarray(lab.labels, dtype=np.int64)
        confidence, reacquired = float(lab.confidence), bool(lab.reacquired)
        marker_conf = np.asarray(lab.marker_confidence, dtype=np.float64)
        ambiguous = tuple(lab.ambiguous)
        if lab.uncertain_reason and confidence < config.certain_confidence:
            doubts.append(lab.uncertain_reason)
        elif confidence < config.certain_confidence:
            doubts.append(f"labelling confidence {confidence:.2f}")
        markers_cam = np.full((len(labels), 3), np.nan)
        found = labels >= 0
        markers_cam[found] = pts[labels[found]]

        t0 = time.perf_counter()
        # a marker whose blob touches another may sit off its centre: left out of the fit while enough remain
        fit_cam = markers_cam
        touching = np.zeros(len(labels), dtype=bool)
        touching[found] = points.flagged[labels[found]]
        if touching.any():
            need = 3 if config.registration == "rigid" else 5
            if int((found & ~touching).sum()) >= need:
                fit_cam = markers_cam.copy()
                fit_cam[touching] = np.nan
                doubts_soft.append(
                    f"marker(s) {np.flatnonzero(touching).tolist()} touch another blob: not fitted"
                )
            else:
                doubts.append(
                    f"marker(s) {np.flatnonzero(touching).tolist()} touch another blob and are fitted"
                )

        def refit(cam: np.ndarray) -> BreastRegistration:
            return fit_breast(
                model.markers_mm,
                cam,
                mode=config.registration,
                smoothing=config.tps_smoothing,
                fem=context.fem,
                poisson_ratio=config.poisson_ratio,
                noise_mm=config.fle_mm / math.sqrt(3.0),
                needle_camera=(tool_pose.tip_mm, tool_pose.axis)
                if config.fem_needle and tool_pose is not None
                else None,
                push_reference=state.push_reference
                if config.fem_needle and config.fem_push == "measured"
                else None,
            )

        if int(np.isfinite(fit_cam[:, 0]).sum()) >= 3:
            try:
                registration = refit(fit_cam)
            except ValueError:  # degenerate layout (e.g. collinear markers found): no registration this frame
                registration = None
        stage["registration"] = _ms(t0)

        t0 = time.perf_counter()
        if registration is not None:
            if registration.fell_back:
                doubts.append(registration.message)
            # the fits without each doubtful marker: one set per frame, shared by every lesion
            without = _fits_without_doubtful(fit_cam, marker_conf, refit) if model.lesions else []
            for les in model.lesions:
                est = registration.apply(les.centroid_mm)
                lab_err = _labelling_error(without, les.centroid_mm, est)
                if lab_err > config.max_labelling_error_mm:
                    doubts.append(f"{les.name} may move {lab_err:.1f} mm by a wrong label")
                lesions.append(
                    LesionEstimate(
                        name=les.name,
                        estimate_mm=est,
                        expected_error_mm=registration.lesion_error(
                            model.markers_mm, les.centroid_mm, fle_mm=config.fle_mm
                        ),
                        model_error_mm=registration.model_error(model.markers_mm, les.centroid_mm),
                        labelling_error_mm=lab_err,
                    )
                )
        elif model.lesions:
            doubts.append("no registration")
        stage["lesions"] = _ms(t0)

        t0 = time.perf_counter()
        if registration is not None and config.warp_surface and model.surface is not None:
            location = context.fem.surface_location if context.fem is not None else None
            surface = registration.apply_design(context.surface_design, location=location)
        stage["surface"] = _ms(t0)

    claimed = exclude.copy()
    claimed[labels[labels >= 0]] = True
    spurious = tuple(np.nonzero(~claimed)[0].tolist())
    stage["total"] = _ms(t_start)
    result = FrameResult(
        index=int(index),
        t_capture=float(t_capture),
        blobs_left=blobs_left,
        blobs_right=blobs_right,
        points=points,
        labels=labels,
        markers_camera_mm=markers_cam,
        missing=tuple(np.nonzero(labels < 0)[0].tolist()),
        spurious=spurious,
        confidence=confidence,
        reacquired=reacquired,
        tool=tool_pose,
        registration=registration,
        lesions=tuple(lesions),
        surface_camera_mm=surface,
        stage_ms=stage,
        tool_message=tool_message,
        marker_confidence=marker_conf,
        ambiguous=ambiguous,
        uncertain=bool(doubts),
        uncertain_reason="; ".join(doubts + doubts_soft) if doubts else "",
    )
    seen = tool_pose is not None
    return result, PipelineState(
        label_state=label_state,
        optics=tracked.state,
        optics_hints=_missing_marker_hints(result, context),
        frames=state.frames + 1,
        method=config.labelling_method,
        last_tool=tool_pose if seen else state.last_tool,
        last_tool_t=float(t_capture) if seen else state.last_tool_t,
        optics_deferred=tracked if tracked.deferred else None,
        push_reference=_push_reference(state.push_reference, context, registration, fit_cam, tool_pose)
        if model is not None
        else None,
    )


def _push_reference(
    previous: PushReference | None,
    context: PipelineContext,
    registration: BreastRegistration | None,
    markers_cam: np.ndarray,
    tool_pose: ToolPose | None,
) -> PushReference | None:
    """The push reference after this frame (`tracking.fem.push_reference_step`): kept as it was without an FE
    model, a registration or a tracked tool."""
    if context.fem is None or registration is None or tool_pose is None:
        return previous
    return push_reference_step(
        context.fem, previous, registration.T_camera_mri, markers_cam, tool_pose.tip_mm, tool_pose.axis
    )


def finish_search(
    left: np.ndarray, right: np.ndarray, state: PipelineState, *, context: PipelineContext
) -> PipelineState:
    """Run the full-frame search that `process_frame(defer_search=True)` put off on the frame of `left`, `right`
    (`state` is that call's new state): the state for the next frame, as the search would have left it. A state
    with nothing put off is returned as it is."""
    if state.optics_deferred is None:
        return state
    full = finish_deferred(context.rig, left, right, state.optics_deferred)
    return replace(state, optics=full.state, optics_deferred=None)


def _missing_marker_hints(result: FrameResult, context: PipelineContext) -> np.ndarray | None:
    """Where this frame's missing markers should be (camera mm), for the next frame's window search: missing
    breast markers mapped by the registration, tool markers not seen placed by the tool pose. None: no model, or
    missing markers with nothing to place them by (the blob stage then searches whole frames more often)."""
    if context.model is None or (result.missing and result.registration is None):
        return None
    hints = []
    if result.missing:
        hints.append(result.registration.apply(context.model.markers_mm[list(result.missing)]))
    if result.tool is not None and context.tool is not None:
        unseen = np.asarray(result.tool.point_indices) < 0
        if unseen.any():
            T = result.tool.T_camera_tool  # noqa: N806
            hints.append(context.tool.markers_mm[unseen] @ T[:3, :3].T + T[:3, 3])
    return np.vstack(hints).reshape(-1, 3) if hints else np.zeros((0, 3))


def point_signatures(points: StereoPoints, left: Blobs, right: Blobs, rig: StereoRig) -> np.ndarray:
    """(M, 1) image signature of each triangulated point: the apparent sphere radius, mm, i.e. its blobs'
    enclosing-circle radius (px) scaled by depth over focal length, averaged over the two images (NaN where a
    blob has no radius). A marker's is steady over frames (~0.02 mm spread on the simulated renders), a stray
    reflection's need not be: the labeller compares each point with the marker's own history."""
    m = len(points)
    if m == 0:
        return np.zeros((0, 1))
    z = points.points_mm[:, 2]
    rl = np.asarray(left.radius_px)[points.left_index]
    rr = np.asarray(right.radius_px)[points.right_index]
    return (0.5 * (rl + rr) * z / rig.focal_px)[:, None]


# A tool marker is left out only when the other three fit at least this much better (RMS) than all four.
TOOL_OUTLIER_FRE_RATIO = 0.5

# Row i: the tool markers other than i.
_LEAVE_ONE_OUT = np.array([[k for k in range(4) if k != i] for i in range(4)])


def _tool_markers_to_fit(
    pts: np.ndarray, flagged: np.ndarray, idx: np.ndarray, tool: ToolDefinition, *, loo_mm: float
) -> tuple[np.ndarray, tuple[int, ...]]:
    """Which of the tool's seen markers (idx (4,), -1 unseen) the pose is fitted to, and which are left out.

    With four seen, a marker whose blob touches another (flagged) is left out, and so is an outlier: farther than
    loo_mm from where the other three put it, those three fitting at least 1/TOOL_OUTLIER_FRE_RATIO times better
    than the four (a merged or partly hidden blob biases its centroid; the needle tip, far from the markers,
    magnifies that, while the four-marker FRE hardly shows it). Three always remain."""
    seen = idx >= 0
    fitted = seen.copy()
    if int(seen.sum()) < 4:
        return fitted, ()
    out: list[int] = []
    flag = flagged[idx]
    if flag.sum() == 1:
        out.append(int(np.flatnonzero(flag)[0]))
    else:
        p = pts[idx]
        # the four fits to three at once
        r, t, fre3 = kabsch(p[_LEAVE_ONE_OUT], tool.markers_mm[_LEAVE_ONE_OUT])
        res = np.linalg.norm(p - (np.einsum("bij,bj->bi", r, tool.markers_mm) + t), axis=1)
        # The candidate is the marker whose other three agree best (not the largest leave-one-out distance: one
        # biased marker pulls every fit it is in, so another marker can sit farther from its three's prediction).
        # It is left out only if it is far from where those three put it AND they agree much better than all four
        # do: when all four are about as noisy, a three-marker pose is worse, not better (the tip, far from the
        # markers, magnifies its rotation error). The four-marker fit is only needed for a candidate that is far.
        w = int(np.argmin(fre3))
        if res[w] > loo_mm and fre3[w] < TOOL_OUTLIER_FRE_RATIO * kabsch(p, tool.markers_mm)[2]:
            out.append(w)
    fitted[out] = False
    return fitted, tuple(out)


def _fits_without_doubtful(
    fit_cam: np.ndarray,
    marker_conf: np.ndarray,
    refit: Callable[[np.ndarray], BreastRegistration],
) -> list[tuple[float, BreastRegistration]] | None:
    """For each marker fitted whose label is not sure to 1e-3: (1 - c_a, the registration refitted without it),
    `refit` fitting the frame's registration to other markers (a degenerate refit is skipped). None when leaving
    one out leaves fewer than three markers: then nothing places the lesion without it."""
    used = np.isfinite(fit_cam[:, 0])
    c = marker_conf[: len(used)]  # NaN counts as sure (nan_to_num's rule; its inf rule gives the same test)
    doubt = used & (1.0 - np.where(np.isnan(c), 1.0, c) > 1e-3)
    out: list[tuple[float, BreastRegistration]] = []
    for a in np.flatnonzero(doubt).tolist():
        cam = fit_cam.copy()
        cam[a] = np.nan
        if int(np.isfinite(cam[:, 0]).sum()) < 3:
            return None
        try:
            other = refit(cam)
        except ValueError:
            continue
        out.append((1.0 - float(marker_conf[a]), other))
    return out


def _labelling_error(
    without: list[tuple[float, BreastRegistration]] | None, lesion_mri: np.ndarray, estimate: np.ndarray
) -> float:
    """RMS lesion shift expected from possibly wrong labels: sqrt(sum_a (1 - c_a) |d_a|^2) over the doubtful
    markers' refits `without` (`_fits_without_doubtful`), d_a the estimate's shift when marker a is left out
    (where the others put the lesion if a's point is not a); inf when `without` is None (a wrong label there is
    unbounded), 0 when every label is sure."""
    if without is None:
        return math.inf
    total = 0.0
    for weight, other in without:
        shift = np.linalg.norm(other.apply(lesion_mri) - estimate)
        total += weight * float(shift) ** 2
    return math.sqrt(total)


def _track_tool_three(
    pts: np.ndarray, tool: ToolDefinition, last: ToolPose, *, gate_mm: float
) -> np.ndarray | None:
    """Tool markers near their positions in the last pose: (4,) point indices with -1 for a missing one.

    Each marker takes the nearest point within `gate_mm` of where the last pose puts it. The set is kept if its
    segment lengths match the tool's (within its match tolerance); otherwise (e.g. one point is a blob merged
    with a skin marker) the best consistent three of them. None when fewer than three markers are consistent.
    """
    if len(pts) < 3:
        return None
    T = last.T_camera_tool  # noqa: N806
    predicted = tool.markers_mm @ T[:3, :3].T + T[:3, 3]
    d = np.linalg.norm(predicted[:, None, :] - pts[None, :, :], axis=2)
    idx = np.where(d.min(axis=1) <= gate_mm, d.argmin(axis=1), -1).astype(np.int64)

    def consistent(ks: list[int]) -> bool:
        if len(set(idx[ks].tolist())) != len(ks):
            return False
        for a in range(len(ks)):
            for b in range(a + 1, len(ks)):
                i, j = ks[a], ks[b]
                measured = np.linalg.norm(pts[idx[i]] - pts[idx[j]])
                nominal = np.linalg.norm(tool.markers_mm[i] - tool.markers_mm[j])
                if abs(measured - nominal) > tool.match_tolerance_mm:
                    return False
        return True

    found = [k for k in range(4) if idx[k] >= 0]
    if len(found) == 4 and consistent(found):
        return idx
    best: tuple[float, list[int]] | None = None
    for drop in range(4):
        ks = [k for k in found if k != drop]
        if len(ks) == 3 and consistent(ks):
            fit = fit_rigid(pts[idx[ks]], tool.markers_mm[ks])
            if best is None or fit.fre_mm < best[0]:
                best = (fit.fre_mm, ks)
    if best is None:
        return None
    out = np.full(4, -1, dtype=np.int64)
    out[best[1]] = idx[best[1]]
    return out
