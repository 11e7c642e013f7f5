"""The browser view of a session: one publisher thread pushes the shared state into a viser server.

`Viewer(server, state, controls=True)` is the bedside control UI; `controls=False` is an observer: the same
scene, overlay and a read-only status, and no GUI inputs at all, so nothing an observer does can change a
parameter or trigger an action.

What goes to the browsers, and how often (a page rendering WebGL in software, or a modest bedside PC, spends
its main thread on every message; the tracking thread never sends anything):
- poses and points (tool, needle, path, markers, lesions): at `rate_hz` (<= 30), only when the result changed;
  by default no faster than the pages draw (`max_fps`: 20 Hz to the bedside, 10 Hz to observers): a pose a
  page never draws still costs it a message to decode and apply;
- the live skin: a decimated copy (`app.ui.scene.DISPLAY_FACES`), at `mesh_hz`, only when it moved;
- the overlay state (stepper, targeting, alerts, beep plan; `app.ui.page.payload`): at `status_hz`, only when
  it changed (and every `app.ui.audio.KEEPALIVE_S`, which keeps the page's beep plan alive);
- the status details text: once a second, when changed;
- the MRI slices: at `image_hz` while shown, only when the needle moved >= 1 mm in the MRI; the camera check
  (both images with every detected and rejected blob, and the histogram): at `image_hz` but at most `CHECK_HZ`,
  only while "Show camera check" is on (engineering mode). It runs a full `tracking.blobs.detect_frames` on the
  shown pair (the tracker's window frames do not record rejected regions) in this publisher thread, outside
  `server.atomic()`, never in the tracking thread;
- spoken cues: as they come (beeps are scheduled in the page from the beep plan: `app.ui.audio`).
Scene handles are created once and updated inside `server.atomic()`; viser drops unchanged values itself.
"""

from __future__ import annotations

import json
import logging
import threading
import time
from collections.abc import Callable
from typing import Any

import numpy as np
import viser

from app.runtime.config import ServerConfig, check_frame_cap, check_pixel_ratio
from app.ui import audio, gui, page, scene, slices
from app.ui.guidance import GuidanceConfig

log = logging.getLogger(__name__)
_UNSET = object()
CHECK_HZ = 2.0  # the camera check's full detection runs at most this often
MATCH_PX = 1.0  # a check blob within this of a blob the tracker matched in stereo is drawn as matched


class SliceImages:
    """The MRI views' image for the latest needle/target key, rendered once for every viewer of a session (the
    control and the observer servers show the same picture; each rendering costs ~20 ms of the publisher's
    CPU). Thread-safe: a second publisher asking for the same key waits for the first and reuses its image."""

    def __init__(self) -> None:
        self._lock = threading.Lock()
        self._key: Any = _UNSET
        self._image: np.ndarray | None = None
        self.cache: dict = {}  # `slices.mri_views`' own cache (sampling grids), shared the same way
        self.renders = 0

    def image(self, key: Any, render: Callable[[dict], np.ndarray]) -> np.ndarray:
        """The image for `key`: `render(cache)` when the key changed since the last call, else the last one."""
        with self._lock:
            if self._image is None or key != self._key:
                self._image = render(self.cache)
                self._key = key
                self.renders += 1
            return self._image


class Viewer:
    """Publisher of a SharedState into one viser server.

    Args:
        server: the viser server (its owner binds host/port and stops it).
        state: app.runtime.state.SharedState.
        controls: True for the control UI, False for a view-only observer.
        title: panel label.
        rate_hz: pose/point update rate (<= 30 Hz); None: 20 Hz, or `max_fps` if lower (never below the
            other rates).
        status_hz: overlay update rate (<= rate_hz).
        mesh_hz: live-skin update rate (<= rate_hz).
        image_hz: MRI slice and camera image rate (<= rate_hz).
        volume: the pre-op MRI (mri.volume.Volume) for the slices; None = no slices.
        guidance: the cue mapping (beep plan, reach distance).
        min_confidence: the steering's labelling-confidence threshold (alerts).
        demo: "operator" | "manual" | None: which demo controls the panel has (see `gui.build_controls`).
        on_first_client: called once, when the first page is live (its first camera message arrived).
        max_fps: the most frames a second each page's 3-D canvas draws (`app.ui.page.render_cap_js`; 0 = as
            many as the browser can); software_fps: the same in a browser that draws WebGL in software.
        software_pixel_ratio: canvas pixels per CSS pixel of the 3-D view in a browser that draws WebGL in
            software (its cost is per pixel; 0 = viser's own choice).
        slice_images: the MRI views' renderings shared with the session's other viewers (default: this
            viewer's own).

    With no page connected the publisher sends nothing (a page that connects gets everything at once, on the
    next publish): the scene, overlay, slices and images are for pages, and an idle publisher's CPU is the
    tracking thread's (one interpreter). Spoken cues meanwhile are passed over, as for a new viewer.
    """

    def __init__(
        self,
        server: viser.ViserServer,
        state: Any,
        *,
        controls: bool,
        title: str = "breastnav",
        rate_hz: float | None = None,
        status_hz: float = 5.0,
        mesh_hz: float = 2.0,
        image_hz: float = 2.0,
        volume: Any = None,
        guidance: GuidanceConfig | None = None,
        min_confidence: float = 0.8,
        demo: str | None = None,
        on_first_client: Callable[[], None] | None = None,
        max_fps: float = ServerConfig.page_fps,
        software_fps: float = ServerConfig.software_page_fps,
        software_pixel_ratio: float = ServerConfig.software_pixel_ratio,
        slice_images: SliceImages | None = None,
    ) -> None:
        check_frame_cap("max_fps", max_fps)
        check_frame_cap("software_fps", software_fps)
        check_pixel_ratio("software_pixel_ratio", software_pixel_ratio)
        if rate_hz is None:
            rate_hz = max(min(20.0, max_fps) if max_fps > 0 else 20.0, status_hz, mesh_hz, image_hz)
        if not (0 < rate_hz <= 30.0):
            raise ValueError(f"rate_hz: expected 0 < rate_hz <= 30, got {rate_hz!r}")
        for name, value in (("status_hz", status_hz), ("mesh_hz", mesh_hz), ("image_hz", image_hz)):
            if not (0 < value <= rate_hz):
                raise ValueError(f"{name}: expected 0 < {name} <= rate_hz ({rate_hz}), got {value!r}")
        self.server = server
        self.state = state
        self.controls = controls
        self.rate_hz = rate_hz
        self.status_hz = status_hz
        self.mesh_hz = mesh_hz
        self.image_hz = image_hz
        self.max_fps, self.software_fps = float(max_fps), float(software_fps)
        self.software_pixel_ratio = float(software_pixel_ratio)
        self.volume = volume
        self.guidance = guidance or GuidanceConfig()
        self.min_confidence = float(min_confidence)
        self.on_first_client = on_first_client
        self._window = slices.intensity_window(volume) if volume is not None else None
        self._slice_key: Any = _UNSET
        self._slices = slice_images if slice_images is not None else SliceImages()
        self._idle = False  # the last publish found no page connected (the next one with a page sends all)
        self.idle_publishes = 0
        self.failed = threading.Event()
        self.error: BaseException | None = None
        self.publishes = 0
        self.sent = {"light": 0, "mesh": 0, "overlay": 0, "status": 0, "slices": 0, "images": 0, "cues": 0}
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None
        self._clients: dict[int, viser.ClientHandle] = {}
        self._clients_lock = threading.Lock()
        self._first_client_seen = False
        self._due = {
            "mesh": -np.inf,
            "overlay": -np.inf,
            "status": -np.inf,
            "images": -np.inf,
            "camera": -np.inf,
        }
        self._last_images: Any = None
        self._last_check_config: Any = None
        self._last_status = ""
        self._last_overlay = ""
        self._last_overlay_t = -np.inf
        self._overlay_js: str | None = None
        self._closing = audio.ClosingSpeed()
        self._publish_lock = threading.RLock()
        self._last_result: Any = None
        self._last_lesion: str | None = None
        self._last_event_seq = 0
        self._initial_camera_set = False
        existing = state.cues_since(-1)
        self._last_cue_seq = existing[-1].seq if existing else 0  # a new viewer does not replay old cues

        observer_tag = "" if controls or "observer" in title else " (observer)"
        server.gui.set_panel_label(title + observer_tag)
        server.gui.configure_theme(control_width="medium", show_share_button=False)
        with server.atomic():
            self.scene = scene.SceneView(server.scene, calib=state.calib, tool=state.tool)
            self.scene.set_model(state.model)
            if controls:
                self.gui = gui.build_controls(
                    server.gui,
                    state,
                    on_view=self.set_view,
                    on_mri_placement=self._on_mri_placement,
                    mri_views=volume is not None,
                    demo=demo,
                )
            else:
                self.gui = gui.build_status(server.gui, mri_views=volume is not None)
        server.on_client_connect(self._on_connect)
        server.on_client_disconnect(self._on_disconnect)

    # ------------------------------------------------------------------------------------------- clients

    def _on_connect(self, client: viser.ClientHandle) -> None:
        page.install(
            client,
            max_fps=self.max_fps,
            software_fps=self.software_fps,
            software_pixel_ratio=self.software_pixel_ratio,
        )
        js = self._overlay_js  # None while idle: the first tick with a page sends the state of that moment
        if js is not None:
            audio.run_js(client, js)  # the latest state at once, not at the next change
        with self._clients_lock:
            self._clients[client.client_id] = client
            first = not self._first_client_seen
            self._first_client_seen = True
        if self._initial_camera_set:
            self._move_client(client, "overview")
        if first and self.on_first_client is not None:
            try:
                self.on_first_client()
            except Exception:  # noqa: BLE001 - a failing hook must not refuse the page
                log.exception("on_first_client failed")

    def _on_disconnect(self, client: viser.ClientHandle) -> None:
        with self._clients_lock:
            self._clients.pop(client.client_id, None)

    def clients(self) -> list[viser.ClientHandle]:
        """Clients whose connect callback has run (page code sent)."""
        with self._clients_lock:
            return list(self._clients.values())

    def set_view(self, name: str, client: viser.ClientHandle | None) -> None:
        """Move one client's viewport to a preset ("overview", "camera", "needle", "side"). Raises ValueError."""
        view = scene.preset_view(
            name,  # type: ignore[arg-type]
            self.state.snapshot().result,
            self.state.calib,
            self.state.tool,
        )
        if client is None:
            return
        with client.atomic():
            client.camera.up_direction = view.up
            client.camera.position = view.position
            client.camera.look_at = view.look_at
            if view.fov_rad is not None:
                client.camera.fov = view.fov_rad

    def _move_client(self, client: viser.ClientHandle, name: str) -> None:
        try:
            self.set_view(name, client)
        except Exception:  # noqa: BLE001 - a page that went away (or no tool yet) keeps its view
            log.debug("could not move client %s to %s", client.client_id, name, exc_info=True)

    def _set_initial_camera(self, result: Any) -> None:
        """New clients (and "Reset View") start from the overview framing the live breast; clients already
        there are moved to it once."""
        view = scene.preset_view("overview", result, self.state.calib, self.state.tool)
        ic = self.server.initial_camera
        ic.up = view.up
        ic.position = view.position
        ic.look_at = view.look_at
        self._initial_camera_set = True
        for client in self.clients():
            self._move_client(client, "overview")

    def _on_mri_placement(self, mode: str) -> None:
        with self._publish_lock, self.server.atomic():
            self.scene.set_mri_mode(mode, self.state.snapshot().result)  # type: ignore[arg-type]

    # ------------------------------------------------------------------------------------------- publishing

    def _due_now(self, name: str, hz: float, now: float, force: bool) -> bool:
        if force or now - self._due[name] >= 1.0 / hz:
            self._due[name] = now
            return True
        return False

    def publish_once(self, *, heavy: bool = False) -> None:
        """Push what changed of the latest snapshot into the scene, the overlay and the panel (each at its own
        rate; `heavy=True` forces everything now, as the tests do) and send new spoken cues."""
        now = time.monotonic()
        force = heavy
        snap = self.state.snapshot()
        params = self.state.params()
        model = self.state.model
        camera = None
        if self._due_now("camera", min(self.image_hz, CHECK_HZ), now, force):
            camera = self._camera_check(snap, params)  # the detection, before the atomic block
        with self._publish_lock, self.server.atomic():
            if model is not self.scene.model:
                self.scene.set_model(model)
                gui.refresh_model(self.gui, model)
                force = True
            if snap.result is not self._last_result or params.lesion != self._last_lesion or force:
                self.scene.update_light(snap.result, params.lesion)
                self._last_result, self._last_lesion = snap.result, params.lesion
                self.sent["light"] += 1
            if self._due_now("mesh", self.mesh_hz, now, force):
                if self.scene.update_heavy(snap.result):
                    self.sent["mesh"] += 1
                if not self._initial_camera_set and snap.result is not None:
                    self._set_initial_camera(snap.result)
            if self._due_now("status", 1.0, now, force):
                text = gui.status_markdown(snap, params, n_model_markers=len(model.markers_mm))
                if text != self._last_status:
                    self.gui.status.content = text
                    self._last_status = text
                    self.sent["status"] += 1
            if camera is not None:
                self.gui.image_left.image, self.gui.image_right.image, self.gui.histogram.image = camera
                self.sent["images"] += 1
            if self._due_now("images", self.image_hz, now, force):
                if self.gui.mri_views is not None and self._slices_shown():
                    self._update_slices(snap.result, model, params)
        if self._due_now("overlay", self.status_hz, now, force):
            self._send_overlay(snap, params, model, now)
            if self.controls:
                gui.sync_procedure(self.gui, snap, model)
                self._sync_controls()
        self._send_cues(params)
        self.publishes += 1

    def publish_tick(self) -> None:
        """One tick of the publisher: `publish_once` while a page is connected (everything at once on the
        first tick with a page after none), else only pass over the cues (see the class docstring)."""
        if not self.clients():
            self._idle = True
            # The overlay of when the last page left is not for the next page (`_on_connect`): forget it, so the
            # next one gets only the state of its first tick (sent even if unchanged since).
            self._overlay_js, self._last_overlay = None, ""
            self._skip_cues()
            self.idle_publishes += 1
            self.publishes += 1  # ticks, with a page or not (`idle_publishes`: those without)
            return
        heavy, self._idle = self._idle, False
        self.publish_once(heavy=heavy)

    def _slices_shown(self) -> bool:
        return self.gui.show_slices is None or bool(self.gui.show_slices.value)

    def _camera_check(self, snap: Any, params: Any) -> tuple[np.ndarray, np.ndarray, np.ndarray] | None:
        """The camera check's images (left, right, histogram) for a new camera pair (or new detector settings)
        while the check is shown, else None: a full detection of the pair with the detector settings in use (every blob and every rejected
        region, with its reason), the blobs the tracker matched in stereo drawn as matched."""
        from tracking.blobs import detect_frames, frame_stats

        shown = self.gui.show_images is not None and bool(self.gui.show_images.value)
        if (
            not shown
            or self.gui.image_left is None
            or snap.images is None
            or (snap.images is self._last_images and params.blobs == self._last_check_config)
        ):
            return None
        self._last_images, self._last_check_config = snap.images, params.blobs
        left, right = snap.images
        config = params.blobs
        found = detect_frames((left, right), config)
        stats = tuple(frame_stats(img, config)[0] for img in (left, right))
        r = snap.result
        out = []
        for img, blobs, side in zip((left, right), found, ("left", "right"), strict=True):
            matched = None
            if r is not None:
                tracked, index = getattr(r, f"blobs_{side}"), getattr(r.points, f"{side}_index")
                used = np.asarray(tracked.centroids_px, float).reshape(-1, 2)[np.asarray(index, int).ravel()]
                if len(used) and len(blobs):
                    d = np.linalg.norm(blobs.centroids_px[:, None, :] - used[None, :, :], axis=2)
                    matched = np.flatnonzero(d.min(axis=1) <= MATCH_PX)
            out.append(gui.blob_image(img, blobs, matched, config=config))
        out.append(gui.histogram_image((left, right), stats, found, config))
        return out[0], out[1], out[2]

    def _update_slices(self, result: Any, model: Any, params: Any) -> None:
        if not model.lesions:
            return
        target = model.lesion(params.lesion) if params.lesion else model.lesions[0]
        needle = None
        if result is not None and result.tool is not None and result.registration is not None:
            seg = scene.needle_segment_mm(result, self.state.tool)
            if seg is not None:
                hub, tip = scene.camera_to_mri(result.registration, np.stack(seg))
                needle = (hub, tip)
        # Redraw when the needle moved >= ~1 mm in the MRI (or the target changed).
        key = (target.name, None if needle is None else tuple(np.round(np.concatenate(needle), 0)))
        if key == self._slice_key:
            return
        self._slice_key = key
        lesions = [(les.centroid_mm, scene.lesion_radius_mm(les.volume_mm3)) for les in model.lesions]
        self.gui.mri_views.image = self._slices.image(
            (id(self.volume), id(model), self._window, key),
            lambda cache: slices.mri_views(
                self.volume, target.centroid_mm, needle, lesions, window=self._window, cache=cache
            ),
        )
        self.sent["slices"] += 1

    def _send_overlay(self, snap: Any, params: Any, model: Any, now: float) -> None:
        dec, r = snap.decision, snap.result
        closing = self._closing.update(
            r.t_capture if r is not None else now, None if dec is None else float(dec.distance_mm)
        )
        state = page.payload(
            snap,
            params,
            model,
            guidance=self.guidance,
            min_confidence=self.min_confidence,
            observer=not self.controls,
            now=now,
            closing_mm_s=closing,
        )
        key = json.dumps({k: v for k, v in state.items() if k != "sent_ms"})
        # Unchanged: resent every KEEPALIVE_S only (keeps the page's beep plan, and its beeps, alive).
        if key == self._last_overlay and now - self._last_overlay_t < audio.KEEPALIVE_S:
            return
        self._last_overlay, self._last_overlay_t = key, now
        js = page.update_js(state)
        self._overlay_js = js
        self._to_clients(self.clients(), js, "overlay")
        self.sent["overlay"] += 1

    @staticmethod
    def _to_clients(clients: list[viser.ClientHandle], js: str, what: str) -> None:
        for client in clients:
            try:
                audio.run_js(client, js)
            except Exception:  # a client that just went away must not stop the others
                log.debug("%s to client %s failed", what, client.client_id, exc_info=True)

    def _sync_controls(self) -> None:
        """Reflect parameter changes made by anything but this panel (session, scripts) in its controls."""
        events = self.state.events_since(self._last_event_seq)
        if events:
            self._last_event_seq = events[-1].seq
        if any(
            e.kind == "params" and e.source != "gui" and not e.source.startswith("client") for e in events
        ):
            gui.sync_from_params(self.gui, self.state.params())

    def _skip_cues(self) -> None:
        """Pass over the cues so far: a page that connects later does not hear old ones."""
        cues = self.state.cues_since(self._last_cue_seq)
        if cues:
            self._last_cue_seq = cues[-1].seq

    def _send_cues(self, params: Any) -> None:
        cues = self.state.cues_since(self._last_cue_seq)
        if not cues:
            return
        self._last_cue_seq = cues[-1].seq
        spoken = [c for c in cues if c.kind != "beep"]  # beeps are scheduled by the page from the beep plan
        if not spoken:
            return
        clients = self.clients()
        for cue in spoken:
            js = audio.cue_js(cue, volume=float(params.volume), muted=bool(params.muted))
            self._to_clients(clients, js, "cue")
            self.sent["cues"] += 1

    def _run(self) -> None:
        period = 1.0 / self.rate_hz
        next_t = time.monotonic()
        while not (self._stop.is_set() or self.state.stop_event.is_set()):
            try:
                self.publish_tick()
            except Exception as exc:
                log.exception("viewer publisher failed")
                self.error = exc
                self.failed.set()
                return
            next_t += period
            delay = next_t - time.monotonic()
            if delay < 0:  # late: do not try to catch up with a burst
                next_t = time.monotonic()
                delay = 0.0
            if self._stop.wait(delay):
                return

    def start(self) -> Viewer:
        """Start the publisher thread (idempotent)."""
        if self._thread is None or not self._thread.is_alive():
            self._stop.clear()
            self._thread = threading.Thread(target=self._run, name="viewer-publisher", daemon=True)
            self._thread.start()
        return self

    def stop(self, timeout: float = 1.0) -> None:
        """Stop the publisher thread and join it (the server's owner stops the server)."""
        self._stop.set()
        if self._thread is not None:
            self._thread.join(timeout)
            self._thread = None
