"""The GUI panel: the clinical controls first, engineering controls behind a toggle, status, legend, images.

Built once into `GuiElements`. Callbacks run on viser's thread pool, concurrently and possibly out of order,
so each one reads the current `.value` of every handle it needs, validates, and calls
`SharedState.set_params` or `SharedState.request` (which validate again and log an Event); a ValueError is
shown in the panel instead of being raised. Callbacks never touch the scene or the pipeline.

Clinical mode (the default) shows what a radiologist uses during a case: in the demo Start / Pause / Replay
(or, without the scripted operator, "Hold the guide's button" and the needle speed), Mute and the volume,
the target lesion, the views and the MRI slices. Engineering mode (a toggle, refused while a case is in
progress and switched off when one starts) shows the detector, matcher and registration settings and the
MRI re-segmentation; their edits are held in a form and take effect only on "Apply changes" (the form's dirty
marker shows what is pending), and Re-segment asks for a second click. Every control names its unit.
"""

from __future__ import annotations

import dataclasses
import math
import time
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

import cv2
import numpy as np
import viser

from app.ui import colors, slices

IMAGE_WIDTH_PX = 320  # camera images are downscaled to this width for the panel
AREA_SLIDER_MAX_PX = 5000.0
CIRCULARITY_SLIDER_MAX = 1.5  # digital discs reach ~1.1
NEEDLE_SPEED_MAX_MM_S = 10.0
CONFIRM_S = 5.0  # a second click within this confirms Re-segment


@dataclass
class GuiElements:
    """Handles of everything in the panel. Control-only handles are None on an observer."""

    status: viser.GuiMarkdownHandle
    legend: viser.GuiHtmlHandle
    message: viser.GuiMarkdownHandle | None = None
    mri_views: viser.GuiImageHandle | None = None
    image_left: viser.GuiImageHandle | None = None
    image_right: viser.GuiImageHandle | None = None
    histogram: viser.GuiImageHandle | None = None
    images_folder: Any = None
    engineering_form: Any = None
    # clinical
    start: viser.GuiButtonHandle | None = None
    pause: viser.GuiButtonHandle | None = None
    replay: viser.GuiButtonHandle | None = None
    reset_device: viser.GuiButtonHandle | None = None
    hold_button: viser.GuiCheckboxHandle | None = None
    needle_speed: viser.GuiSliderHandle | None = None
    muted: viser.GuiCheckboxHandle | None = None
    volume: viser.GuiSliderHandle | None = None
    lesion: viser.GuiDropdownHandle | None = None
    view_overview: viser.GuiButtonHandle | None = None
    view_needle: viser.GuiButtonHandle | None = None
    view_camera: viser.GuiButtonHandle | None = None
    view_side: viser.GuiButtonHandle | None = None
    mri_placement: viser.GuiDropdownHandle | None = None
    show_slices: viser.GuiCheckboxHandle | None = None
    engineering: viser.GuiCheckboxHandle | None = None
    # engineering (in the form)
    threshold_mode: viser.GuiDropdownHandle | None = None
    threshold: viser.GuiSliderHandle | None = None
    area: viser.GuiMultiSliderHandle | None = None
    circularity: viser.GuiMultiSliderHandle | None = None
    fill: viser.GuiSliderHandle | None = None
    inertia: viser.GuiSliderHandle | None = None
    autotune: viser.GuiButtonHandle | None = None
    registration: viser.GuiDropdownHandle | None = None
    tps_smoothing: viser.GuiSliderHandle | None = None
    steering: viser.GuiCheckboxHandle | None = None
    show_images: viser.GuiCheckboxHandle | None = None
    mri_auto: viser.GuiCheckboxHandle | None = None
    mri_threshold: viser.GuiNumberHandle | None = None
    apply: viser.GuiButtonHandle | None = None
    discard: viser.GuiButtonHandle | None = None
    resegment: viser.GuiButtonHandle | None = None
    syncing: bool = False  # True while sync_from_params assigns values: callbacks then store nothing
    resegment_armed_until: float = 0.0

    _NOT_INPUTS = (
        "status",
        "legend",
        "message",
        "mri_views",
        "image_left",
        "image_right",
        "histogram",
        "images_folder",
        "engineering_form",
        "syncing",
        "resegment_armed_until",
    )

    def inputs(self) -> list[Any]:
        """Every input handle (empty on an observer)."""
        return [
            getattr(self, f.name)
            for f in dataclasses.fields(self)
            if f.name not in self._NOT_INPUTS and getattr(self, f.name) is not None
        ]


def _source(event: Any) -> str:
    cid = getattr(event, "client_id", None)
    return "gui" if cid is None else f"client{cid}"


def _lesion_options(model: Any) -> tuple[str, ...]:
    names = tuple(les.name for les in model.lesions)
    return names if names else ("(none)",)


def _in_progress(proc: Any) -> bool:
    return proc is not None and proc.t_start is not None and not proc.done


def case_in_progress(state: Any) -> bool:
    """A case has started and is not complete: the engineering controls and the target are locked."""
    return _in_progress(state.snapshot().procedure)


def build_status(gui: viser.GuiApi, *, mri_views: bool = False) -> GuiElements:
    """The read-only part shared by control and observer panels: the MRI slices (when the session has the
    MRI), the status details and the colour legend."""
    els_mri = None
    if mri_views:
        with gui.add_folder("MRI slices", order=300):
            blank = np.zeros((2 * slices.PANEL_PX, 2 * slices.PANEL_PX, 3), np.uint8)
            els_mri = gui.add_image(
                blank,
                label="through the lesion: axial, coronal, sagittal; and along the needle",
                format="jpeg",
                jpeg_quality=80,
            )
    with gui.add_folder("Status details", order=400, expand_by_default=False):
        status = gui.add_markdown("waiting for the first frame ...")
    with gui.add_folder("Legend", expand_by_default=False, order=1e6):  # always last
        legend = gui.add_html(colors.legend_html())
    return GuiElements(status=status, legend=legend, mri_views=els_mri)


def build_controls(
    gui: viser.GuiApi,
    state: Any,
    *,
    on_view: Callable[[str, Any], None],
    on_mri_placement: Callable[[str], None],
    mri_views: bool = False,
    demo: str | None = None,
) -> GuiElements:
    """Build the full control panel wired to `state` (app.runtime.state.SharedState).

    Args:
        gui: the control server's `server.gui` (shared by its clients).
        state: SharedState; callbacks call `state.set_params(source, ...)` and `state.request(...)`.
        on_view: called with (preset name, clicking ClientHandle or None) by the view buttons.
        on_mri_placement: called with "beside" | "overlay".
        mri_views: add the MRI slices (the session has the volume).
        demo: "operator" (Start / Pause / Replay for the scripted operator), "manual" (the button toggle and
            the needle speed stand in for the device's button and the hand; Replay), or None (hardware).
    """
    from app.runtime.state import REGISTRATION_MODES
    from tracking.blobs import THRESHOLD_MODES

    p = state.params()
    b = p.blobs
    els = build_status(gui, mri_views=mri_views)
    with gui.add_folder("Procedure", order=0):
        if demo == "operator":
            els.start = gui.add_button(
                "Start", hint="start the scripted operator (after the end: a new case)"
            )
            els.pause = gui.add_button(
                "Pause", hint="hold the scripted operator where it is; again to resume"
            )
        if demo is not None:
            els.replay = gui.add_button(
                "Replay", hint="withdraw the needle to where it started and begin again"
            )
        if demo == "manual":
            els.hold_button = gui.add_checkbox(
                "Hold the guide's button", False, hint="stands in for the button on the device"
            )
            els.needle_speed = gui.add_slider(
                "Needle speed (mm/s)",
                -NEEDLE_SPEED_MAX_MM_S,
                NEEDLE_SPEED_MAX_MM_S,
                0.5,
                0.0,
                hint="the operator's hand: > 0 pushes the needle in, < 0 pulls it back",
            )
        els.reset_device = gui.add_button(
            "Reset device fault",
            disabled=True,
            hint="after a fault (motors off) is fixed: clear it on the device (it faults again if the cause "
            "remains)",
        )
        els.muted = gui.add_checkbox("Mute", bool(p.muted), hint="no beeps or speech (captions stay)")
        els.volume = gui.add_slider("Volume (%)", 0.0, 100.0, 5.0, round(float(p.volume) * 100.0))
        options = _lesion_options(state.model)
        els.lesion = gui.add_dropdown(
            "Target lesion",
            options,
            initial_value=p.lesion if p.lesion in options else options[0],
            disabled=not state.model.lesions,
        )
    els.message = gui.add_markdown("", order=1)
    with gui.add_folder("Views", order=100):
        els.view_overview = gui.add_button("Overview", hint="the live breast and the needle")
        els.view_needle = gui.add_button("Needle's-eye view", hint="from the needle's axis, looking down it")
        els.view_camera = gui.add_button("Camera view", hint="look from the left camera")
        els.view_side = gui.add_button("Side view")
        els.mri_placement = gui.add_dropdown(
            "MRI model", ("beside", "overlay"), initial_value="beside", hint="beside: above the live breast"
        )
        if mri_views:
            els.show_slices = gui.add_checkbox("Show MRI slices", True, hint="updated when the needle moves")
    els.engineering = gui.add_checkbox(
        "Engineering mode",
        False,
        order=500,
        hint="detector, matcher and registration settings (not during a case)",
    )
    els.engineering_form = gui.add_form("Engineering (applied on Apply)", order=501, visible=False)
    with els.engineering_form:
        els.threshold_mode = gui.add_dropdown(
            "Blob threshold mode",
            THRESHOLD_MODES,
            initial_value=b.threshold_mode,
            hint="auto: each blob cut at its own height above the local background; fixed: at the grey level below",
        )
        els.threshold = gui.add_slider("Blob threshold (grey level, mode fixed)", 0, 255, 1, int(b.threshold))
        amax = max(AREA_SLIDER_MAX_PX, float(b.max_area_px))
        els.area = gui.add_multi_slider(
            "Blob area (px²)", 0.0, amax, 1.0, (float(b.min_area_px), float(min(b.max_area_px, amax)))
        )
        cmax = max(CIRCULARITY_SLIDER_MAX, float(b.max_circularity))
        els.circularity = gui.add_multi_slider(
            "Circularity (1 = disc)", 0.0, cmax, 0.01, (float(b.min_circularity), float(b.max_circularity))
        )
        els.fill = gui.add_slider("Fill (fraction of the disc)", 0.0, 1.0, 0.01, float(b.min_fill))
        els.inertia = gui.add_slider(
            "Inertia ratio (min; 1 = disc)", 0.0, 1.0, 0.01, float(b.min_inertia_ratio)
        )
        els.autotune = gui.add_button(
            "Auto-tune detector (from this frame)",
            hint="proposes the blob settings from the current camera images (staged: Apply to use)",
        )
        els.registration = gui.add_dropdown(
            "Registration (model)",
            tuple(REGISTRATION_MODES),
            initial_value=p.registration,
            hint="tps: thin-plate spline; rigid; ebs: elastic body spline; fem: finite elements of this "
            "breast; hybrid: FE + TPS on its residual (the FE model is built in the background when chosen)",
        )
        els.tps_smoothing = gui.add_slider(
            "TPS smoothing λ (mm)", 0.0, 10.0, 0.1, float(min(10.0, max(0.0, p.tps_smoothing)))
        )
        els.steering = gui.add_checkbox("Steering enabled (on/off)", bool(p.steering_enabled))
        els.mri_auto = gui.add_checkbox("MRI marker threshold: automatic (Otsu)", p.marker_threshold is None)
        els.mri_threshold = gui.add_number(
            "MRI marker threshold (scan intensity)",
            float(p.marker_threshold) if p.marker_threshold is not None else 0.0,
            min=0.0,
            step=0.01,
            disabled=p.marker_threshold is None,
        )
        els.apply = gui.add_button("Apply changes")
        els.discard = gui.add_button("Discard changes")
        els.resegment = gui.add_button("Re-segment MRI", hint="asks for a second click")
    els.show_images = gui.add_checkbox(
        "Show camera check (on/off)",
        False,
        order=501.5,
        visible=False,
        hint="both camera images with the detected and rejected blobs, and the histogram; sent only while shown",
    )
    els.images_folder = gui.add_folder("Camera check", order=502, visible=False)
    with els.images_folder:
        blank = np.zeros((180, IMAGE_WIDTH_PX, 3), np.uint8)
        els.image_left = gui.add_image(blank, label="left", format="jpeg", jpeg_quality=80)
        els.image_right = gui.add_image(blank, label="right", format="jpeg", jpeg_quality=80)
        els.histogram = gui.add_image(
            np.zeros((HIST_HEIGHT_PX, IMAGE_WIDTH_PX, 3), np.uint8),
            label="grey levels (log count)",
            format="png",
        )
    _wire(els, state, on_view=on_view, on_mri_placement=on_mri_placement)
    return els


def _wire(
    els: GuiElements,
    state: Any,
    *,
    on_view: Callable[[str, Any], None],
    on_mri_placement: Callable[[str], None],
) -> None:
    def report(text: str) -> None:
        if els.message is not None:
            els.message.content = text

    def apply(event: Any, **changes: Any) -> bool:
        if els.syncing:
            return False
        try:
            state.set_params(_source(event), **changes)
        except ValueError as exc:
            report(f"**Not applied:** {exc}")
            return False
        report("")
        return True

    def request(event: Any, action: str, **kw: Any) -> None:
        state.request(action, source=_source(event), **kw)

    # -- the procedure
    if els.start is not None:
        els.start.on_click(lambda event: request(event, "start"))
    if els.pause is not None:

        @els.pause.on_click
        def _(event: Any) -> None:
            proc = state.snapshot().procedure
            request(event, "resume" if proc is not None and proc.run == "paused" else "pause")

    if els.replay is not None:
        els.replay.on_click(lambda event: request(event, "replay"))
    if els.reset_device is not None:
        els.reset_device.on_click(lambda event: request(event, "reset_device"))
    if els.hold_button is not None:

        @els.hold_button.on_update
        def _(event: Any) -> None:
            if not els.syncing:
                request(event, "button", held=bool(els.hold_button.value))

    if els.needle_speed is not None:

        @els.needle_speed.on_update
        def _(event: Any) -> None:
            speed = float(els.needle_speed.value)
            if math.isfinite(speed) and abs(speed) <= NEEDLE_SPEED_MAX_MM_S:
                request(event, "needle_speed", mm_s=speed)

    @els.muted.on_update
    def _(event: Any) -> None:
        apply(event, muted=bool(els.muted.value))

    @els.volume.on_update
    def _(event: Any) -> None:
        apply(event, volume=float(els.volume.value) / 100.0)

    @els.lesion.on_update
    def _(event: Any) -> None:
        if els.syncing:
            return
        name = els.lesion.value
        if case_in_progress(state):
            report("**Not applied:** the target cannot change during a case")
            sync_from_params(els, state.params())
        elif name in tuple(les.name for les in state.model.lesions):
            apply(event, lesion=name)

    # -- views
    @els.mri_placement.on_update
    def _(event: Any) -> None:
        if els.syncing:
            return
        state.log_event(_source(event), "mri_placement", mode=els.mri_placement.value)
        on_mri_placement(els.mri_placement.value)

    for handle, name in (
        (els.view_overview, "overview"),
        (els.view_camera, "camera"),
        (els.view_needle, "needle"),
        (els.view_side, "side"),
    ):

        def click(event: Any, name: str = name) -> None:
            state.log_event(_source(event), "view", preset=name)
            try:
                on_view(name, event.client)
            except ValueError as exc:
                report(f"**View:** {exc}")

        handle.on_click(click)

    # -- engineering mode
    @els.engineering.on_update
    def _(event: Any) -> None:
        if els.syncing:
            return
        on = bool(els.engineering.value)
        if on and case_in_progress(state):
            report("**Engineering mode is locked during a case**")
            set_engineering(els, False)
            return
        set_engineering(els, on)
        if on:
            sync_from_params(els, state.params())  # start from the settings in use
        state.log_event(_source(event), "engineering", on=on)

    @els.show_images.on_update
    def _(event: Any) -> None:
        els.images_folder.visible = bool(els.show_images.value) and bool(els.engineering.value)

    @els.mri_auto.on_update
    def _(event: Any) -> None:
        els.mri_threshold.disabled = bool(els.mri_auto.value)

    def allowed(event: Any) -> bool:
        if not els.engineering.value:
            report("**Not applied:** engineering mode is off")
            return False
        if case_in_progress(state):
            report("**Not applied:** engineering changes are locked during a case")
            return False
        return True

    def commit(event: Any) -> None:
        if not allowed(event):
            sync_from_params(els, state.params())
            return
        try:
            changes = staged_params(els, state.params())
        except (ValueError, TypeError) as exc:
            report(f"**Not applied:** {exc}")
            return
        old = state.params()
        if apply(event, **changes):
            new = state.params()
            diff = [k for k in changes if getattr(old, k) != getattr(new, k)]
            report("Applied: " + (", ".join(diff) if diff else "no change"))

    applying: list[Any] = []

    @els.engineering_form.on_submit
    def _(event: Any) -> None:
        # Submitted by the Apply button (its click names the client) or directly by a client (Enter in the
        # form): the same checks either way.
        commit(applying[-1] if applying else event)

    @els.apply.on_click
    def _(event: Any) -> None:
        applying.append(event)
        try:
            els.engineering_form.submit()  # fires on_submit above and clears the pages' "changed" marks
        finally:
            applying.pop()

    @els.discard.on_click
    def _(event: Any) -> None:
        sync_from_params(els, state.params())
        report("Changes discarded")

    @els.autotune.on_click
    def _(event: Any) -> None:
        # Runs on viser's thread pool (a full detection of the pair, tens of ms), never in the tracking thread.
        if not allowed(event):
            return
        images = state.snapshot().images
        if images is None:
            report("**Auto-tune:** no camera images yet")
            return
        try:
            base = staged_params(els, state.params())["blobs"]
        except (ValueError, TypeError) as exc:
            report(f"**Auto-tune:** {exc}")
            return
        from tracking.blobs import tune_from_frame

        try:
            proposal, tuned = tune_from_frame(tuple(images), base)
        except ValueError as exc:  # e.g. images of different sizes
            report(f"**Auto-tune:** {exc}")
            return
        clipped = stage_blobs(els, proposal)
        state.log_event(_source(event), "autotune", changes=[c[0] for c in tuned.changes])
        extra = f" (outside the controls' range, clipped: {', '.join(clipped)})" if clipped else ""
        report(f"**Auto-tune** (staged, press Apply to use): {tuned.text()}{extra}")

    @els.resegment.on_click
    def _(event: Any) -> None:
        if not allowed(event):
            return
        now = time.monotonic()
        if now > els.resegment_armed_until:
            els.resegment_armed_until = now + CONFIRM_S
            els.resegment.label = "Confirm re-segment"
            report(f"Click **Confirm re-segment** within {CONFIRM_S:.0f} s to re-run the MRI segmentation")
            return
        els.resegment_armed_until = 0.0
        els.resegment.label = "Re-segment MRI"
        threshold = None if els.mri_auto.value else float(els.mri_threshold.value)
        if threshold is not None and not (math.isfinite(threshold) and threshold >= 0):
            report(f"**Not applied:** marker threshold must be a finite number >= 0, got {threshold!r}")
            return
        try:
            state.set_params(_source(event), marker_threshold=threshold)
            state.request("resegment", source=_source(event), threshold=threshold)
        except ValueError as exc:
            report(f"**Not applied:** {exc}")
        else:
            report("Re-segmentation requested ...")


def set_engineering(els: GuiElements, on: bool) -> None:
    """Show (or hide) the engineering controls."""
    els.syncing = True
    try:
        if els.engineering.value != on:
            els.engineering.value = on
    finally:
        els.syncing = False
    els.engineering_form.visible = on
    els.show_images.visible = on
    els.images_folder.visible = on and bool(els.show_images.value)


def staged_params(els: GuiElements, params: Any) -> dict[str, Any]:
    """The parameters the engineering form holds (what Apply would store). Raises ValueError."""
    lo_a, hi_a = els.area.value
    lo_c, hi_c = els.circularity.value
    if not (lo_a <= hi_a and lo_c <= hi_c):
        raise ValueError(
            f"blob ranges must be min <= max, got area {els.area.value}, circularity {els.circularity.value}"
        )
    blobs = dataclasses.replace(
        params.blobs,
        threshold_mode=els.threshold_mode.value,
        threshold=int(round(els.threshold.value)),
        min_area_px=float(lo_a),
        max_area_px=float(hi_a),
        min_circularity=float(lo_c),
        max_circularity=float(hi_c),
        min_fill=float(els.fill.value),
        min_inertia_ratio=float(els.inertia.value),
    )
    return {
        "blobs": blobs,
        "registration": els.registration.value,
        "tps_smoothing": float(els.tps_smoothing.value),
        "steering_enabled": bool(els.steering.value),
    }


def sync_from_params(els: GuiElements, params: Any) -> None:
    """Show the parameters in use in the controls (after a change elsewhere, or Discard).

    Assigning `.value` fires the callbacks; `els.syncing` makes them store nothing.
    """
    if els.threshold is None:
        return
    els.syncing = True
    try:
        _sync(els, params)
    finally:
        els.syncing = False


def _sync(els: GuiElements, params: Any) -> None:
    b = params.blobs
    pairs = (
        (els.threshold_mode, b.threshold_mode),
        (els.threshold, int(b.threshold)),
        (els.area, (float(b.min_area_px), float(b.max_area_px))),
        (els.circularity, (float(b.min_circularity), float(b.max_circularity))),
        (els.fill, float(b.min_fill)),
        (els.inertia, float(b.min_inertia_ratio)),
        (els.registration, params.registration),
        (els.tps_smoothing, float(params.tps_smoothing)),
        (els.steering, bool(params.steering_enabled)),
        (els.volume, round(float(params.volume) * 100.0)),
        (els.muted, bool(params.muted)),
        (els.mri_auto, params.marker_threshold is None),
    )
    for handle, value in pairs:
        if handle.value != value:
            try:
                handle.value = value
            except (ValueError, TypeError):  # outside the slider's range: leave the control as it is
                pass
    if params.marker_threshold is not None and els.mri_threshold.value != float(params.marker_threshold):
        els.mri_threshold.value = float(params.marker_threshold)
    shown = params.lesion or els.lesion.options[0]  # "" = the model's first lesion
    if shown in els.lesion.options and els.lesion.value != shown:
        els.lesion.value = shown


def stage_blobs(els: GuiElements, blobs: Any) -> list[str]:
    """Put a BlobConfig's settings into the engineering form (staged until Apply), lower limits rounded down and
    upper ones up to the controls' steps (never tighter than proposed). Returns the names of the settings that
    lay outside a control's range (clipped to it)."""
    clipped: list[str] = []

    def fit(handle: Any, value: float, name: str, *, up: bool) -> float:
        step = float(handle.step)
        q = (math.ceil if up else math.floor)(round(value / step, 9)) * step
        q = round(q, 6)
        lo, hi = float(handle.min), float(handle.max)
        if not lo <= q <= hi:
            clipped.append(name)
        return min(max(q, lo), hi)

    els.syncing = True
    try:
        els.threshold_mode.value = blobs.threshold_mode
        els.threshold.value = int(fit(els.threshold, float(blobs.threshold), "threshold", up=False))
        els.area.value = (
            fit(els.area, float(blobs.min_area_px), "min_area_px", up=False),
            fit(els.area, float(blobs.max_area_px), "max_area_px", up=True),
        )
        els.circularity.value = (
            fit(els.circularity, float(blobs.min_circularity), "min_circularity", up=False),
            fit(els.circularity, float(blobs.max_circularity), "max_circularity", up=True),
        )
        els.fill.value = fit(els.fill, float(blobs.min_fill), "min_fill", up=False)
        els.inertia.value = fit(els.inertia, float(blobs.min_inertia_ratio), "min_inertia_ratio", up=False)
    finally:
        els.syncing = False
    return clipped


def refresh_model(els: GuiElements, model: Any) -> None:
    """Update the lesion choices after the model was replaced (re-segmentation)."""
    if els.lesion is None:
        return
    options = _lesion_options(model)
    if tuple(els.lesion.options) != options:
        els.lesion.options = options
    els.lesion.disabled = not model.lesions


def sync_procedure(els: GuiElements, snap: Any, model: Any) -> None:
    """Follow the case in one snapshot (the publisher's): lock the engineering toggle and the target while it
    runs (switching engineering mode off if a case started with it on), and label Pause / Resume."""
    if els.engineering is None:
        return
    proc = snap.procedure
    locked = _in_progress(proc)
    if locked and els.engineering.value:
        set_engineering(els, False)
        if els.message is not None:
            els.message.content = "Engineering mode switched off: a case has started"
    if els.engineering.disabled != locked:
        els.engineering.disabled = locked
    if els.lesion.disabled != (locked or not model.lesions):
        els.lesion.disabled = locked or not model.lesions
    if els.reset_device is not None:
        fault = snap.device is not None and bool(snap.device.fault)
        if els.reset_device.disabled == fault:
            els.reset_device.disabled = not fault
    if els.pause is not None:
        label = "Resume" if proc is not None and proc.run == "paused" else "Pause"
        if els.pause.label != label:
            els.pause.label = label
        idle = proc is None or proc.done or proc.run not in ("running", "paused")
        if els.pause.disabled != idle:
            els.pause.disabled = idle
    if els.start is not None:
        label = "New case" if proc is not None and proc.done else "Start"
        if els.start.label != label:
            els.start.label = label
        waiting = proc is None or proc.run == "waiting" or proc.done
        if els.start.disabled == waiting:
            els.start.disabled = not waiting


# ------------------------------------------------------------------------------------------------- status


def _fmt(x: Any, spec: str = ".1f", unit: str = "") -> str:
    if x is None:
        return "–"
    try:
        xf = float(x)
    except (TypeError, ValueError):
        return str(x)
    if not math.isfinite(xf):
        return "–"
    return f"{xf:{spec}}{unit}"


def status_markdown(snapshot: Any, params: Any, *, n_model_markers: int) -> str:
    """The status panel text for one Snapshot (pure; also what observers see).

    Args:
        snapshot: app.runtime.state.Snapshot.
        params: app.runtime.state.Params (selected lesion).
        n_model_markers: markers in the patient model (for "seen / total").
    """
    from device.steering import REASON_TEXT

    r = snapshot.result
    lines = []
    dec, dev = snapshot.decision, snapshot.device
    proc = snapshot.procedure
    held = dev is not None and bool(dev.button)
    if proc is not None and proc.done:
        lines.append("### Procedure complete")
    elif dec is not None and held and dec.phase != "idle":
        # The button is held: the target angles and distance are what the operator needs, so they go first, big.
        lines.append(
            f"### {dec.phase}: az {_fmt(dec.az_deg)}° · el {_fmt(dec.el_deg)}° · {_fmt(dec.distance_mm, '.1f', ' mm')}"
            + (" ✔" if dec.aligned else "")
        )
    lines.append(
        f"**Tracking** {_fmt(snapshot.tracking_rate_hz)} Hz · latency {_fmt(snapshot.latency_ms, '.0f', ' ms')}"
    )
    lines.append(f"frames {snapshot.frames} · dropped {snapshot.dropped}")
    if r is None:
        lines.append("no tracking result yet")
    else:
        missing = len(r.missing)
        seen = n_model_markers - missing
        lines.append(
            f"**Markers** {seen}/{n_model_markers} seen · missing {missing} · spurious {len(r.spurious)}"
        )
        lines.append(
            f"labelling confidence {_fmt(r.confidence, '.2f')}" + (" (re-acquired)" if r.reacquired else "")
        )
        if r.tool is None:
            lines.append("**Tool** not visible")
        else:
            lines.append(f"**Tool** visible · FRE {_fmt(r.tool.fre_mm, '.2f', ' mm')}")
        reg = r.registration
        if reg is None:
            lines.append("**Registration** none")
        else:
            extra = " (fell back)" if reg.fell_back else ""
            lines.append(
                f"**Registration** {reg.mode}{extra} · {reg.n_markers} markers · rigid-fit residual "
                f"{_fmt(reg.rigid_fre_mm, '.1f', ' mm')} (breast deformation + noise; not an accuracy)"
            )
        target = None
        if r.lesions:
            target = r.lesion(params.lesion) or r.lesion()
            lines.append(
                f"**Lesion** {target.name} · expected error {_fmt(target.total_error_mm, '.1f', ' mm')} "
                f"(marker noise {_fmt(target.expected_error_mm, '.1f', ' mm')}, model "
                f"{_fmt(target.model_error_mm, '.1f', ' mm')}, labels "
                f"{_fmt(target.labelling_error_mm, '.1f', ' mm')})"
            )
        if r.tool is not None and target is not None:
            d = float(np.linalg.norm(np.asarray(target.estimate_mm) - np.asarray(r.tool.tip_mm)))
            lines.append(f"tip to lesion {_fmt(d, '.1f', ' mm')}")
    lines.append(f"**Device** link {snapshot.link_state}")
    st = snapshot.link_stats
    if st is not None:
        errors = sum(int(getattr(st, k, 0)) for k in ("checksum_errors", "parse_errors", "overlong"))
        lines.append(
            f"sent {st.sent} · received {st.received} · errors {errors} · reconnects {st.reconnects} · "
            f"RTT {_fmt(getattr(st, 'rtt_ms', None), '.0f', ' ms')}"
        )
    if dev is not None:
        lines.append(
            f"button {'held' if dev.button else 'released'} · battery {_fmt(dev.battery_pct, '.0f', ' %')} · "
            f"az/el {_fmt(dev.az_deg)}° / {_fmt(dev.el_deg)}°"
        )
    if dec is not None:
        # The device runs "idle" while its button is released, whatever the steering law's phase.
        phase = dec.phase if held else "idle"
        lines.append(
            f"**Steering** {phase} · target az/el {_fmt(dec.az_deg)}° / {_fmt(dec.el_deg)}° · "
            f"distance {_fmt(dec.distance_mm, '.1f', ' mm')}"
            + (" · **aligned**" if dec.aligned and held else "")
        )
        if dec.reason:
            lines.append(f"_{dec.message or REASON_TEXT.get(dec.reason, dec.reason)}_")
    # Markdown hard line breaks: two trailing spaces.
    return "  \n".join(lines)


# ------------------------------------------------------------------------------------------------- images


_FONT = cv2.FONT_HERSHEY_SIMPLEX
_FONT_SCALE = 0.35
_LINE_PX = 12  # text line height at _FONT_SCALE
_TEXT: colors.RGB = (235, 235, 235)


def ring_radius(radius_px: float, area_px: float, scale: float) -> int:
    """The radius (output px) a region is circled at in `blob_image`: its enclosing radius (or the disc of its
    area) scaled, plus 3 px so the ring sits outside the spot."""
    r = radius_px if math.isfinite(radius_px) and radius_px > 0 else math.sqrt(max(area_px, 1.0) / math.pi)
    if not math.isfinite(r):
        r = 1.0
    return int(round(r * scale)) + 3


def _cuts(blobs: Any, config: Any) -> np.ndarray:
    """Every blob's cut level (tracking.blobs.cut_levels) of one Blobs or a sequence of them (None skipped)."""
    from tracking.blobs import cut_levels

    many = blobs if isinstance(blobs, (tuple, list)) else (blobs,)
    levels = [cut_levels(b, config) for b in many if b is not None and len(b)]
    out = np.concatenate(levels) if levels else np.zeros(0)
    return out[np.isfinite(out)]


def cut_text(blobs: Any, config: Any, *, short: bool = False) -> str:
    """The cut the detector used, in words: "cut: fixed 200" or "cut: auto 50% of each peak: 56-130" (the range
    of the blobs' own cuts; `blobs`: a Blobs or a sequence of them); short: "cut 200", "cuts 56-130 (50%)"."""
    if config.threshold_mode == "fixed":
        return f"cut {int(config.threshold)}" if short else f"cut: fixed {int(config.threshold)}"
    levels = _cuts(blobs, config)
    span = f"{levels.min():.0f}-{levels.max():.0f}" if len(levels) else "none"
    if short:
        return f"cuts {span} ({config.cut_fraction:.0%})"
    return f"cut: auto {config.cut_fraction:.0%} of each peak: {span}"


def _legend_band(items: list[tuple[str, colors.RGB]], width: int) -> np.ndarray:
    """Coloured text items laid out in rows (wrapping at `width`) on a dark band: (h, width, 3) uint8 RGB."""
    rows: list[list[tuple[str, colors.RGB, int]]] = [[]]
    x = 4
    for text, col in items:
        (tw, _), _ = cv2.getTextSize(text, _FONT, _FONT_SCALE, 1)
        if rows[-1] and x + tw > width - 4:
            rows.append([])
            x = 4
        rows[-1].append((text, col, x))
        x += tw + 10
    band = np.full((len(rows) * _LINE_PX + 4, width, 3), 25, np.uint8)
    for r, row in enumerate(rows):
        for text, col, x0 in row:
            cv2.putText(band, text, (x0, (r + 1) * _LINE_PX), _FONT, _FONT_SCALE, col, 1, cv2.LINE_AA)
    return band


def blob_image(
    image: np.ndarray,
    blobs: Any,
    matched: np.ndarray | None,
    *,
    width: int = IMAGE_WIDTH_PX,
    config: Any = None,
) -> np.ndarray:
    """A downscaled RGB copy of a camera image with its detected blobs circled and, for the camera check, the
    regions the detector rejected circled in a colour per reason, with a legend band below (detected and
    matched counts, each reason's count in its colour, the cut).

    Args:
        image: (H, W) uint8 grey camera image.
        blobs: tracking.blobs.Blobs detected in it (centroids_px (K, 2), area_px (K,), radius_px, and
            `rejected` (drawn when not None)), or None.
        matched: (M,) indices of blobs used by a stereo match (drawn in the labelled colour; others red).
        width: output width in px (height keeps the aspect).
        config: the tracking.blobs.BlobConfig the blobs were detected with: with it, the legend band is added
            (its last item is the cut: the fixed threshold, or the range of each blob's own cut in mode auto).
    Returns:
        (h, width, 3) uint8 RGB; h = the scaled image's height, plus the legend band's with `config`.
    """
    img = np.asarray(image)
    if img.ndim != 2:
        raise ValueError(f"camera image must be (H, W) grey, got shape {img.shape}")
    h, w = img.shape
    scale = width / float(w)
    small = cv2.resize(img, (width, max(1, int(round(h * scale)))), interpolation=cv2.INTER_AREA)
    rgb = cv2.cvtColor(small, cv2.COLOR_GRAY2RGB)
    if blobs is None:
        return rgb if config is None else np.concatenate([rgb, _legend_band([("no blobs", _TEXT)], width)])
    rej = getattr(blobs, "rejected", None)
    items: list[tuple[str, colors.RGB]] = []
    used = set() if matched is None else {int(i) for i in np.asarray(matched).ravel()}
    if rej is not None and len(rej):
        rad = rej.radius_px
        for c, reason, r, a in zip(rej.centroids_px, rej.reason, rad, rej.area_px, strict=True):
            col = colors.REJECTED.get(reason, colors.REJECTED["no region"])
            centre = (int(round(c[0] * scale)), int(round(c[1] * scale)))
            cv2.circle(rgb, centre, ring_radius(float(r), float(a), scale), col, 1, cv2.LINE_8)
    cents = np.asarray(blobs.centroids_px, dtype=float).reshape(-1, 2)
    areas = np.asarray(blobs.area_px, dtype=float).reshape(-1)
    radii = getattr(blobs, "radius_px", None)
    radii = np.full(len(cents), np.nan) if radii is None else np.asarray(radii, float).reshape(-1)
    for k, (c, a, r) in enumerate(zip(cents, areas, radii, strict=False)):
        col = colors.LABELLED if k in used else colors.UNMATCHED_BLOB
        rad = ring_radius(float(r), float(a), scale)
        cv2.circle(rgb, (int(round(c[0] * scale)), int(round(c[1] * scale))), rad, col, 1, cv2.LINE_8)
    if config is None:
        return rgb
    n_used = len(used & set(range(len(cents))))
    items.append((f"detected {len(cents)} ({n_used} matched)", colors.LABELLED))
    if rej is not None:
        counts = rej.counts()
        for reason, col in colors.REJECTED.items():
            if counts.get(reason):
                items.append((f"{reason} {counts[reason]}", col))
    else:
        items.append(("rejected: not recorded", _TEXT))
    items.append((cut_text(blobs, config), colors.HIST_THRESHOLD))
    return np.concatenate([rgb, _legend_band(items, width)])


HIST_HEIGHT_PX = 170
_HIST_MARGIN = (28, 8, 22, 18)  # left, right, top, bottom: the plot area inside the image


def histogram_x(level: float, width: int = IMAGE_WIDTH_PX) -> int:
    """The column of `histogram_image` at which gray level `level` (0..255) is drawn."""
    left, right = _HIST_MARGIN[0], width - 1 - _HIST_MARGIN[1]
    return int(round(left + (right - left) * min(max(float(level), 0.0), 255.0) / 255.0))


def histogram_image(
    images: tuple[np.ndarray, ...],
    stats: tuple[Any, ...],
    blobs: tuple[Any, ...],
    config: Any,
    *,
    width: int = IMAGE_WIDTH_PX,
    height: int = HIST_HEIGHT_PX,
) -> np.ndarray:
    """The gray-level histograms of the camera images (log counts, one curve per image), with the background
    level and the noise band about it (+-3 sigma, shaded), where candidates start (background + seed level),
    and the cut: the fixed threshold as a line, or in mode auto each blob's own cut as a tick at the top.

    Args:
        images: (H, W) uint8 images (left, right).
        stats: their tracking.blobs.FrameStats (background, noise_sigma, candidate_level).
        blobs: their Blobs (for the auto cuts; None allowed).
        config: the tracking.blobs.BlobConfig in use.
    Returns:
        (height, width, 3) uint8 RGB.
    """
    left, right = _HIST_MARGIN[0], width - 1 - _HIST_MARGIN[1]
    top, bottom = _HIST_MARGIN[2], height - 1 - _HIST_MARGIN[3]
    out = np.full((height, width, 3), 20, np.uint8)
    cv2.rectangle(out, (left, top), (right, bottom), (70, 70, 70), 1)
    for level in (0, 64, 128, 192, 255):
        x = histogram_x(level, width)
        cv2.line(out, (x, bottom), (x, bottom + 3), (150, 150, 150), 1)
        cv2.putText(out, str(level), (x - 8, height - 4), _FONT, 0.3, (170, 170, 170), 1, cv2.LINE_AA)
    cv2.putText(out, "log n", (1, top + 8), _FONT, 0.3, (170, 170, 170), 1, cv2.LINE_AA)
    hists = [np.bincount(np.asarray(img).ravel(), minlength=256)[:256] for img in images]
    peak = max((float(np.log10(1.0 + h.max())) for h in hists), default=1.0) or 1.0
    xs = np.array([histogram_x(v, width) for v in range(256)], np.int32)
    # background and noise bands (under the curves)
    shade = out.copy()
    for st in stats:
        lo = histogram_x(st.background - 3.0 * st.noise_sigma, width)
        hi = histogram_x(st.background + 3.0 * st.noise_sigma, width)
        cv2.rectangle(shade, (lo, top + 1), (max(hi, lo + 1), bottom - 1), (70, 70, 70), -1)
    out = cv2.addWeighted(shade, 0.6, out, 0.4, 0.0)
    for hist, col in zip(hists, (colors.HIST_LEFT, colors.HIST_RIGHT), strict=False):
        y = bottom - np.log10(1.0 + hist.astype(float)) / peak * (bottom - top - 2)
        pts = np.stack([xs, np.round(y).astype(np.int32)], axis=1).reshape(-1, 1, 2)
        cv2.polylines(out, [pts], False, col, 1, cv2.LINE_8)
    for st in stats:
        x = histogram_x(st.background, width)
        cv2.line(out, (x, top + 1), (x, bottom - 1), colors.HIST_BACKGROUND, 1)
        x = histogram_x(st.candidate_level, width)
        if config.threshold_mode == "auto":
            for y in range(top + 1, bottom, 4):  # dotted: where candidates start
                cv2.line(out, (x, y), (x, min(y + 1, bottom - 1)), colors.HIST_SEED, 1)
    if config.threshold_mode == "fixed":
        x = histogram_x(config.threshold, width)
        cv2.line(out, (x, top + 1), (x, bottom - 1), colors.HIST_THRESHOLD, 2)
    else:
        for level in _cuts(tuple(blobs), config):
            x = histogram_x(level, width)
            cv2.line(out, (x, top + 1), (x, top + 12), colors.HIST_THRESHOLD, 1)
    # the numbers, on top
    bg = "/".join(f"{st.background:.0f}" for st in stats)
    sig = "/".join(f"{st.noise_sigma:.1f}" for st in stats)
    head = [(f"bg {bg}", colors.HIST_BACKGROUND), (f"sigma {sig}", colors.HIST_BACKGROUND)]
    if config.threshold_mode == "auto":
        seed = "/".join(f"{st.candidate_level:.0f}" for st in stats)
        head.append((f"seed {seed}", colors.HIST_SEED))
    head.append((cut_text(tuple(blobs), config, short=True), colors.HIST_THRESHOLD))
    x = 4
    for text, col in head:
        cv2.putText(out, text, (x, 12), _FONT, 0.32, col, 1, cv2.LINE_AA)
        x += cv2.getTextSize(text, _FONT, 0.32, 1)[0][0] + 8
    cv2.putText(out, "left", (right - 52, top + 12), _FONT, 0.3, colors.HIST_LEFT, 1, cv2.LINE_AA)
    cv2.putText(out, "right", (right - 26, top + 12), _FONT, 0.3, colors.HIST_RIGHT, 1, cv2.LINE_AA)
    return out
