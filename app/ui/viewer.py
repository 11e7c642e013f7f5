"""The browser view of a session: one publisher thread pushes the shared state into a viser server.

`Viewer(server, state, controls=True)` is the bedside control UI; `controls=False` is an observer: the same
scene and a read-only status, and no GUI inputs at all, so nothing an observer does can change a parameter or
trigger an action. The publisher does the same work whatever the number of clients (viser fans the messages
out), so observers do not slow tracking. Scene handles are created once and updated inside
`server.atomic()`; heavy data (the warped surface mesh, camera images, status text) go at `heavy_hz`.
Guidance cues are sent as per-client JavaScript (see app/audio.py).
"""

from __future__ import annotations

import logging
import threading
import time
from typing import Any

import numpy as np
import viser

from app.ui import audio, gui, scene

log = logging.getLogger(__name__)
_UNSET = object()


class Viewer:
    """Publisher of a SharedState into one viser server.

    Args:
        server: the viser server (its owner binds host/port and stops it).
        state: app.runtime.state.SharedState.
        controls: True for the control UI, False for a view-only observer.
        title: panel label.
        rate_hz: scene update rate (<= 30 Hz).
        heavy_hz: rate of mesh, image and status updates.
        volume: the pre-op MRI (mri.volume.Volume) to show the slice through the needle tip; None = no slice.
    """

    def __init__(
        self,
        server: viser.ViserServer,
        state: Any,
        *,
        controls: bool,
        title: str = "breastnav",
        rate_hz: float = 30.0,
        heavy_hz: float = 5.0,
        volume: Any = None,
    ) -> None:
        if not (0 < rate_hz <= 30.0):
            raise ValueError(f"rate_hz: expected 0 < rate_hz <= 30, got {rate_hz!r}")
        if not (0 < heavy_hz <= rate_hz):
            raise ValueError(f"heavy_hz: expected 0 < heavy_hz <= rate_hz ({rate_hz}), got {heavy_hz!r}")
        self.server = server
        self.state = state
        self.controls = controls
        self.rate_hz = rate_hz
        self.heavy_hz = heavy_hz
        self.volume = volume
        self._window = gui.intensity_window(volume) if volume is not None else None
        self._slice_key: Any = _UNSET
        self.failed = threading.Event()
        self.error: BaseException | None = None
        self.publishes = 0
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None
        self._clients: dict[int, viser.ClientHandle] = {}
        self._clients_lock = threading.Lock()
        self._last_heavy = -np.inf
        self._last_images: Any = None
        self._last_status = ""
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
                    mri_slice=volume is not None,
                )
            else:
                self.gui = gui.build_status(server.gui, mri_slice=volume is not None)
        server.on_client_connect(self._on_connect)
        server.on_client_disconnect(self._on_disconnect)

    # ------------------------------------------------------------------------------------------- clients

    def _on_connect(self, client: viser.ClientHandle) -> None:
        audio.install(client)
        with self._clients_lock:
            self._clients[client.client_id] = client

    def _on_disconnect(self, client: viser.ClientHandle) -> None:
        with self._clients_lock:
            self._clients.pop(client.client_id, None)

    def clients(self) -> list[viser.ClientHandle]:
        """Clients whose connect callback has run (audio bootstrap sent)."""
        with self._clients_lock:
            return list(self._clients.values())

    def set_view(self, name: str, client: viser.ClientHandle | None) -> None:
        """Move one client's viewport to a preset ("overview", "camera", "needle", "side"). Raises ValueError."""
        view = scene.preset_view(
            name,  # type: ignore[arg-type]
            self.state.snapshot().result,
            self.state.calib,
            self.state.tool,
            mri_centre_mm=self.scene.mri_centre_mm(),
        )
        if client is None:
            return
        with client.atomic():
            client.camera.up_direction = view.up
            client.camera.position = view.position
            client.camera.look_at = view.look_at
            if view.fov_rad is not None:
                client.camera.fov = view.fov_rad

    def _set_initial_camera(self, result: Any) -> None:
        """New clients (and "Reset View") start from the overview of the live breast and the MRI model."""
        view = scene.preset_view(
            "overview", result, self.state.calib, self.state.tool, mri_centre_mm=self.scene.mri_centre_mm()
        )
        ic = self.server.initial_camera
        ic.up = view.up
        ic.position = view.position
        ic.look_at = view.look_at
        self._initial_camera_set = True

    def _on_mri_placement(self, mode: str) -> None:
        with self._publish_lock, self.server.atomic():
            self.scene.set_mri_mode(mode, self.state.snapshot().result)  # type: ignore[arg-type]

    # ------------------------------------------------------------------------------------------- publishing

    def publish_once(self, *, heavy: bool | None = None) -> None:
        """Push the latest snapshot into the scene (and, when heavy is due, meshes, images, status) and send
        new cues. Called by the publisher thread; tests call it directly."""
        now = time.monotonic()
        if heavy is None:
            heavy = now - self._last_heavy >= 1.0 / self.heavy_hz
        snap = self.state.snapshot()
        params = self.state.params()
        model = self.state.model
        with self._publish_lock, self.server.atomic():
            if model is not self.scene.model:
                self.scene.set_model(model)
                gui.refresh_model(self.gui, model)
                heavy = True
            if snap.result is not self._last_result or params.lesion != self._last_lesion or heavy:
                self.scene.update_light(snap.result, params.lesion)
                self._last_result, self._last_lesion = snap.result, params.lesion
            if heavy:
                self._last_heavy = now
                self.scene.update_heavy(snap.result)
                if not self._initial_camera_set and snap.result is not None:
                    self._set_initial_camera(snap.result)
                text = gui.status_markdown(snap, params, n_model_markers=len(model.markers_mm))
                if text != self._last_status:
                    self.gui.status.content = text
                    self._last_status = text
                if (
                    self.gui.image_left is not None
                    and snap.images is not None
                    and snap.images is not self._last_images
                ):
                    self._last_images = snap.images
                    r = snap.result
                    left, right = snap.images
                    bl = None if r is None else r.blobs_left
                    br = None if r is None else r.blobs_right
                    ml = None if r is None else r.points.left_index
                    mr = None if r is None else r.points.right_index
                    self.gui.image_left.image = gui.blob_image(left, bl, ml)
                    self.gui.image_right.image = gui.blob_image(right, br, mr)
            if heavy and self.gui.mri_slice is not None:
                self._update_slice(snap.result, model)
        self._send_cues(params)
        if self.controls and heavy:
            self._sync_controls()
        self.publishes += 1

    def _update_slice(self, result: Any, model: Any) -> None:
        tip_mri = None
        if result is not None and result.tool is not None and result.registration is not None:
            tip_mri = scene.camera_to_mri(result.registration, result.tool.tip_mm)[0]
        key = None if tip_mri is None else tuple(np.round(tip_mri, 0))  # redraw when the tip moved >= ~1 mm
        if key == self._slice_key:
            return
        self._slice_key = key
        lesions = [(les.centroid_mm, scene.lesion_radius_mm(les.volume_mm3)) for les in model.lesions]
        self.gui.mri_slice.image = gui.mri_slice_image(self.volume, tip_mri, lesions, window=self._window)

    def _sync_controls(self) -> None:
        """Reflect parameter changes made by anything but this panel (session, scripts) in its controls."""
        events = self.state.events_since(self._last_event_seq)
        if events:
            self._last_event_seq = events[-1].seq
        if any(
            e.kind == "params" and e.source != "gui" and not e.source.startswith("client") for e in events
        ):
            gui.sync_from_params(self.gui, self.state.params())

    def _send_cues(self, params: Any) -> None:
        cues = self.state.cues_since(self._last_cue_seq)
        if not cues:
            return
        self._last_cue_seq = cues[-1].seq
        clients = self.clients()
        for cue in cues:
            js = audio.cue_js(cue, volume=float(params.volume), muted=bool(params.muted))
            for client in clients:
                try:
                    audio.run_js(client, js)
                except Exception:  # a client that just went away must not stop the others
                    log.debug("cue to client %s failed", client.client_id, exc_info=True)

    def _run(self) -> None:
        period = 1.0 / self.rate_hz
        next_t = time.monotonic()
        while not (self._stop.is_set() or self.state.stop_event.is_set()):
            try:
                self.publish_once()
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
