"""The GUI panel: controls (control server only), status, legend, camera images with the detected blobs.

Built once into `GuiElements`. Callbacks run on viser's thread pool, concurrently and possibly out of order,
so each one reads the current `.value` of every handle it needs, validates, and calls
`SharedState.set_params` (which validates again and logs the change as an Event); a ValueError is shown in
the panel instead of being raised. Callbacks never touch the scene or the pipeline.
"""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

import cv2
import numpy as np
import viser

from app.ui import colors

IMAGE_WIDTH_PX = 320  # camera images are downscaled to this width for the panel
AREA_SLIDER_MAX_PX = 5000.0
CIRCULARITY_SLIDER_MAX = 1.5  # digital discs reach ~1.1


@dataclass
class GuiElements:
    """Handles of everything in the panel. Control-only handles are None on an observer."""

    status: viser.GuiMarkdownHandle
    legend: viser.GuiHtmlHandle
    message: viser.GuiMarkdownHandle | None = None
    mri_slice: viser.GuiImageHandle | None = None
    image_left: viser.GuiImageHandle | None = None
    image_right: viser.GuiImageHandle | None = None
    threshold: viser.GuiSliderHandle | None = None
    area: viser.GuiMultiSliderHandle | None = None
    circularity: viser.GuiMultiSliderHandle | None = None
    fill: viser.GuiSliderHandle | None = None
    mri_auto: viser.GuiCheckboxHandle | None = None
    mri_threshold: viser.GuiNumberHandle | None = None
    resegment: viser.GuiButtonHandle | None = None
    lesion: viser.GuiDropdownHandle | None = None
    registration: viser.GuiDropdownHandle | None = None
    tps_smoothing: viser.GuiSliderHandle | None = None
    steering: viser.GuiCheckboxHandle | None = None
    volume: viser.GuiSliderHandle | None = None
    muted: viser.GuiCheckboxHandle | None = None
    mri_placement: viser.GuiDropdownHandle | None = None
    view_overview: viser.GuiButtonHandle | None = None
    view_camera: viser.GuiButtonHandle | None = None
    view_needle: viser.GuiButtonHandle | None = None
    view_side: viser.GuiButtonHandle | None = None
    syncing: bool = False  # True while sync_from_params assigns values: callbacks then store nothing

    def inputs(self) -> list[Any]:
        """Every input handle (empty on an observer)."""
        skip = {"status", "legend", "message", "mri_slice", "image_left", "image_right", "syncing"}
        return [
            getattr(self, f.name)
            for f in dataclasses.fields(self)
            if f.name not in skip and getattr(self, f.name) is not None
        ]


def _source(event: Any) -> str:
    cid = getattr(event, "client_id", None)
    return "gui" if cid is None else f"client{cid}"


def _lesion_options(model: Any) -> tuple[str, ...]:
    names = tuple(les.name for les in model.lesions)
    return names if names else ("(none)",)


def build_status(gui: viser.GuiApi, *, mri_slice: bool = False) -> GuiElements:
    """The read-only part shared by control and observer panels: status markdown, the colour legend and
    (when the session has the MRI volume) the MRI slice at the needle tip."""
    with gui.add_folder("Status"):
        status = gui.add_markdown("waiting for the first frame ...")
    with gui.add_folder("Legend", expand_by_default=False, order=1e6):  # always last
        legend = gui.add_html(colors.legend_html())
    els = GuiElements(status=status, legend=legend)
    if mri_slice:
        with gui.add_folder("MRI at the needle tip", order=5e5):
            blank = np.zeros((SLICE_SIZE_PX, SLICE_SIZE_PX, 3), np.uint8)
            els.mri_slice = gui.add_image(
                blank, label="axial slice through the tip", format="jpeg", jpeg_quality=80
            )
    return els


def build_controls(
    gui: viser.GuiApi,
    state: Any,
    *,
    on_view: Callable[[str, Any], None],
    on_mri_placement: Callable[[str], None],
    mri_slice: bool = False,
) -> GuiElements:
    """Build the full control panel wired to `state` (app.runtime.state.SharedState).

    Args:
        gui: the control server's `server.gui` (shared by its clients).
        state: SharedState; callbacks call `state.set_params(source, ...)` and `state.request(...)`.
        on_view: called with (preset name, clicking ClientHandle or None) by the view buttons.
        on_mri_placement: called with "beside" | "overlay".
        mri_slice: add the MRI-slice-at-the-tip image (the session has the volume).
    """
    p = state.params()
    b = p.blobs
    els = build_status(gui, mri_slice=mri_slice)
    els.message = gui.add_markdown("")
    with gui.add_folder("Views"):
        els.view_overview = gui.add_button("Overview", hint="the live breast and the MRI model side by side")
        els.view_camera = gui.add_button("Camera view", hint="look from the left camera")
        els.view_needle = gui.add_button("Needle's-eye view", hint="look down the needle to its tip")
        els.view_side = gui.add_button("Side view")
        els.mri_placement = gui.add_dropdown("MRI model", ("beside", "overlay"), initial_value="beside")
    with gui.add_folder("Guidance"):
        els.lesion = gui.add_dropdown(
            "Target lesion",
            _lesion_options(state.model),
            initial_value=p.lesion
            if p.lesion in _lesion_options(state.model)
            else _lesion_options(state.model)[0],
            disabled=not state.model.lesions,
        )
        els.registration = gui.add_dropdown("Registration", ("tps", "rigid"), initial_value=p.registration)
        els.tps_smoothing = gui.add_slider(
            "TPS smoothing", 0.0, 10.0, 0.1, float(min(10.0, max(0.0, p.tps_smoothing)))
        )
        els.steering = gui.add_checkbox("Steering enabled", bool(p.steering_enabled))
        els.volume = gui.add_slider("Volume", 0.0, 1.0, 0.05, float(p.volume))
        els.muted = gui.add_checkbox("Mute", bool(p.muted))
    with gui.add_folder("Blob detection"):
        els.threshold = gui.add_slider("Threshold", 0, 255, 1, int(b.threshold))
        amax = max(AREA_SLIDER_MAX_PX, float(b.max_area_px))
        els.area = gui.add_multi_slider(
            "Area (px)", 0.0, amax, 1.0, (float(b.min_area_px), float(min(b.max_area_px, amax)))
        )
        cmax = max(CIRCULARITY_SLIDER_MAX, float(b.max_circularity))
        els.circularity = gui.add_multi_slider(
            "Circularity", 0.0, cmax, 0.01, (float(b.min_circularity), float(b.max_circularity))
        )
        els.fill = gui.add_slider("Fill (bright fraction)", 0.0, 1.0, 0.01, float(b.min_fill))
    with gui.add_folder("Camera images"):
        blank = np.zeros((180, IMAGE_WIDTH_PX, 3), np.uint8)
        els.image_left = gui.add_image(blank, label="left", format="jpeg", jpeg_quality=70)
        els.image_right = gui.add_image(blank, label="right", format="jpeg", jpeg_quality=70)
    with gui.add_folder("MRI segmentation", expand_by_default=False):
        els.mri_auto = gui.add_checkbox("Automatic threshold (Otsu)", p.marker_threshold is None)
        els.mri_threshold = gui.add_number(
            "Marker threshold",
            float(p.marker_threshold) if p.marker_threshold is not None else 0.0,
            min=0.0,
            step=0.01,
            disabled=p.marker_threshold is None,
        )
        els.resegment = gui.add_button("Re-segment")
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

    def apply(event: Any, **changes: Any) -> None:
        if els.syncing:
            return
        try:
            state.set_params(_source(event), **changes)
        except ValueError as exc:
            report(f"**Not applied:** {exc}")
        else:
            report("")

    def on_blobs(event: Any) -> None:
        if els.syncing:
            return
        lo_a, hi_a = els.area.value
        lo_c, hi_c = els.circularity.value
        try:
            if not (lo_a <= hi_a and lo_c <= hi_c):
                raise ValueError(f"blob ranges must be min <= max, got area {els.area.value}")
            blobs = dataclasses.replace(
                state.params().blobs,
                threshold=int(round(els.threshold.value)),
                min_area_px=float(lo_a),
                max_area_px=float(hi_a),
                min_circularity=float(lo_c),
                max_circularity=float(hi_c),
                min_fill=float(els.fill.value),
            )
        except (ValueError, TypeError) as exc:
            report(f"**Not applied:** {exc}")
            return
        apply(event, blobs=blobs)

    for h in (els.threshold, els.area, els.circularity, els.fill):
        h.on_update(on_blobs)

    @els.lesion.on_update
    def _(event: Any) -> None:
        name = els.lesion.value
        if name in tuple(les.name for les in state.model.lesions):
            apply(event, lesion=name)

    @els.registration.on_update
    def _(event: Any) -> None:
        apply(event, registration=els.registration.value)

    @els.tps_smoothing.on_update
    def _(event: Any) -> None:
        apply(event, tps_smoothing=float(els.tps_smoothing.value))

    @els.steering.on_update
    def _(event: Any) -> None:
        apply(event, steering_enabled=bool(els.steering.value))

    @els.volume.on_update
    def _(event: Any) -> None:
        apply(event, volume=float(els.volume.value))

    @els.muted.on_update
    def _(event: Any) -> None:
        apply(event, muted=bool(els.muted.value))

    @els.mri_auto.on_update
    def _(event: Any) -> None:
        els.mri_threshold.disabled = bool(els.mri_auto.value)

    @els.resegment.on_click
    def _(event: Any) -> None:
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


def sync_from_params(els: GuiElements, params: Any) -> None:
    """Show parameters changed elsewhere (the session, a script) in the controls.

    Assigning `.value` fires the callbacks; `els.syncing` makes them store nothing (the blob callback would
    otherwise store a half-updated config between two assignments).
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
        (els.threshold, int(b.threshold)),
        (els.area, (float(b.min_area_px), float(b.max_area_px))),
        (els.circularity, (float(b.min_circularity), float(b.max_circularity))),
        (els.fill, float(b.min_fill)),
        (els.registration, params.registration),
        (els.tps_smoothing, float(params.tps_smoothing)),
        (els.steering, bool(params.steering_enabled)),
        (els.volume, float(params.volume)),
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
    if params.lesion and params.lesion in els.lesion.options and els.lesion.value != params.lesion:
        els.lesion.value = params.lesion


def refresh_model(els: GuiElements, model: Any) -> None:
    """Update the lesion choices after the model was replaced (re-segmentation)."""
    if els.lesion is None:
        return
    options = _lesion_options(model)
    if tuple(els.lesion.options) != options:
        els.lesion.options = options
    els.lesion.disabled = not model.lesions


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
    r = snapshot.result
    lines = []
    dec, dev = snapshot.decision, snapshot.device
    if dec is not None and dev is not None and dev.button and dec.phase != "idle":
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
                f"**Lesion** {target.name} · expected error from marker noise "
                f"{_fmt(target.expected_error_mm, '.1f', ' mm')} (tissue-model error not included)"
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
        lines.append(
            f"**Phase** {dec.phase} · target az/el {_fmt(dec.az_deg)}° / {_fmt(dec.el_deg)}° · "
            f"distance {_fmt(dec.distance_mm, '.1f', ' mm')}" + (" · **aligned**" if dec.aligned else "")
        )
        if dec.reason:
            lines.append(f"_{dec.reason}_")
    # Markdown hard line breaks: two trailing spaces.
    return "  \n".join(lines)


# ------------------------------------------------------------------------------------------------- images

SLICE_SIZE_PX = 240


def intensity_window(volume: Any) -> tuple[float, float]:
    """(low, high) display window of a volume: its 1st and 99.5th intensity percentiles (subsampled)."""
    d = np.asarray(volume.data)
    step = max(1, int(round((d.size / 200_000) ** (1 / 3))))
    lo, hi = np.percentile(d[::step, ::step, ::step], [1.0, 99.5])
    return float(lo), float(hi) if hi > lo else float(lo) + 1.0


def mri_slice_image(
    volume: Any,
    tip_mri: np.ndarray | None,
    lesions_mri: list[tuple[np.ndarray, float]],
    *,
    window: tuple[float, float],
    size: int = SLICE_SIZE_PX,
) -> np.ndarray:
    """The axial MRI slice through the needle tip, with the tip (cross) and lesions (circles) drawn.

    Args:
        volume: mri.volume.Volume (data (I, J, K), affine voxel -> RAS mm).
        tip_mri: (3,) tip in MRI mm, or None (no tool): the middle slice is shown.
        lesions_mri: (centroid (3,) mm, radius mm) of lesions; drawn where they cut the slice.
        window: (low, high) intensities mapped to black..white.
        size: output width and height, px.
    Returns:
        (size, size, 3) uint8 RGB.
    """
    a = np.asarray(volume.affine, dtype=float)[:3, :3]
    axis = int(np.argmax(np.abs(a[2])))  # the voxel axis closest to RAS superior: axial slices across it
    n = volume.data.shape[axis]
    ijk = None if tip_mri is None else volume.mm_to_voxel(np.asarray(tip_mri, dtype=float))
    k = n // 2 if ijk is None else int(round(float(ijk[axis])))
    inside = 0 <= k < n
    k = min(max(k, 0), n - 1)
    rest = [i for i in range(3) if i != axis]
    # Radiological display: columns along the in-plane axis closest to RAS x with the patient's right on the
    # left, rows along the other with anterior up.
    col_axis = max(rest, key=lambda i: abs(a[0, i]))
    row_axis = rest[0] if col_axis == rest[1] else rest[1]
    flip_c, flip_r = a[0, col_axis] > 0, a[1, row_axis] > 0
    sl = np.take(volume.data, k, axis=axis)  # axes: rest[0], rest[1]
    if rest.index(col_axis) == 0:
        sl = sl.T  # -> (row_axis, col_axis)
    if flip_r:
        sl = sl[::-1]
    if flip_c:
        sl = sl[:, ::-1]
    lo, hi = window
    g = np.clip((sl - lo) / (hi - lo) * 255.0, 0, 255).astype(np.uint8)
    h0, w0 = g.shape
    scale = size / float(max(h0, w0))
    g = cv2.resize(g, (max(1, round(w0 * scale)), max(1, round(h0 * scale))), interpolation=cv2.INTER_LINEAR)
    canvas = np.zeros((size, size), np.uint8)
    oy, ox = (size - g.shape[0]) // 2, (size - g.shape[1]) // 2
    canvas[oy : oy + g.shape[0], ox : ox + g.shape[1]] = g
    rgb = cv2.cvtColor(canvas, cv2.COLOR_GRAY2RGB)
    n_r, n_c = h0, w0

    def px(v: np.ndarray) -> tuple[int, int]:
        c, r = float(v[col_axis]), float(v[row_axis])
        c = n_c - 1 - c if flip_c else c
        r = n_r - 1 - r if flip_r else r
        return int(round(ox + (c + 0.5) * scale - 0.5)), int(round(oy + (r + 0.5) * scale - 0.5))

    spacing = float(np.linalg.norm(a[:, axis]))
    for c, radius in lesions_mri:
        v = volume.mm_to_voxel(np.asarray(c, dtype=float))
        dz = abs(float(v[axis]) - k) * spacing
        if dz < radius:
            r_px = max(2, int(round(math.sqrt(radius**2 - dz**2) / spacing * scale)))
            cv2.circle(rgb, px(v), r_px, colors.LESION, 1, cv2.LINE_8)
    if ijk is not None:
        x, y = px(ijk)
        col = colors.MISSING if inside else colors.SPURIOUS
        cv2.drawMarker(rgb, (x, y), col, cv2.MARKER_CROSS, 14, 1, cv2.LINE_8)
        if not inside:
            cv2.putText(
                rgb, "tip outside the scan", (6, 16), cv2.FONT_HERSHEY_SIMPLEX, 0.45, col, 1, cv2.LINE_AA
            )
    return rgb


def blob_image(
    image: np.ndarray, blobs: Any, matched: np.ndarray | None, *, width: int = IMAGE_WIDTH_PX
) -> np.ndarray:
    """A downscaled RGB copy of a camera image with its detected blobs circled.

    Args:
        image: (H, W) uint8 grey camera image.
        blobs: tracking.blobs.Blobs detected in it (centroids_px (K, 2), area_px (K,)), or None.
        matched: (M,) indices of blobs used by a stereo match (drawn in the labelled colour; others red).
        width: output width in px (height keeps the aspect).
    Returns:
        (h, width, 3) uint8 RGB.
    """
    img = np.asarray(image)
    if img.ndim != 2:
        raise ValueError(f"camera image must be (H, W) grey, got shape {img.shape}")
    h, w = img.shape
    scale = width / float(w)
    small = cv2.resize(img, (width, max(1, int(round(h * scale)))), interpolation=cv2.INTER_AREA)
    rgb = cv2.cvtColor(small, cv2.COLOR_GRAY2RGB)
    if blobs is None:
        return rgb
    used = set() if matched is None else {int(i) for i in np.asarray(matched).ravel()}
    cents = np.asarray(blobs.centroids_px, dtype=float).reshape(-1, 2)
    areas = np.asarray(blobs.area_px, dtype=float).reshape(-1)
    for k, (c, a) in enumerate(zip(cents, areas, strict=False)):
        rad = int(round(math.sqrt(max(a, 1.0) / math.pi) * scale)) + 3
        col = colors.LABELLED if k in used else colors.UNMATCHED_BLOB
        cv2.circle(rgb, (int(round(c[0] * scale)), int(round(c[1] * scale))), rad, col, 1, cv2.LINE_8)
    return rgb
