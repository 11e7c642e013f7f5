"""The one place the app's threads share data: immutable snapshots behind a lock.

Writers (the tracking thread, the device thread, GUI callbacks) replace whole immutable values; readers (the
publisher, the steering loop, tests) take a `Snapshot` or `Params` and work on it without holding the lock.
GUI callbacks never run the pipeline: they validate a value and store new `Params`; the tracking thread picks
them up on its next frame. Every parameter change and every cue is also an `Event` with its time, so a session
log (and a headless test) can show what happened when.
"""

from __future__ import annotations

import dataclasses
import logging
import threading
import time
from collections import deque
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import TYPE_CHECKING, Any, Literal

import numpy as np

from app.report import jsonable
from tracking.registration import REGISTRATION_MODES, RegistrationMode  # the GUI's choices, validated below

if TYPE_CHECKING:
    from device.link import DeviceStatus, LinkStats
    from device.steering import SteeringDecision
    from mri.model import PatientModel
    from tracking.blobs import BlobConfig
    from tracking.calibration import StereoCalibration
    from tracking.pipeline import FrameResult
    from tracking.stereo import StereoConfig
    from tracking.tool import ToolDefinition

log = logging.getLogger(__name__)

CueKind = Literal["aligned", "beep", "target_reached", "warning", "info"]
CUE_KINDS: tuple[str, ...] = ("aligned", "beep", "target_reached", "warning", "info")


@dataclass(frozen=True)
class Params:
    """Live-tunable parameters. Replaced as a whole; validated on construction."""

    blobs: BlobConfig
    stereo: StereoConfig
    registration: RegistrationMode = "tps"
    tps_smoothing: float = 0.0
    lesion: str = ""
    steering_enabled: bool = True
    volume: float = 0.7
    muted: bool = False
    marker_threshold: float | None = None

    def __post_init__(self) -> None:
        if self.registration not in REGISTRATION_MODES:
            raise ValueError(f"registration: expected one of {REGISTRATION_MODES}, got {self.registration!r}")
        if not (np.isfinite(self.tps_smoothing) and self.tps_smoothing >= 0):
            raise ValueError(f"tps_smoothing: expected a finite value >= 0, got {self.tps_smoothing!r}")
        if not (0.0 <= float(self.volume) <= 1.0):
            raise ValueError(f"volume: expected 0..1, got {self.volume!r}")
        if self.marker_threshold is not None and not np.isfinite(self.marker_threshold):
            raise ValueError(
                f"marker_threshold: expected a finite number or None, got {self.marker_threshold!r}"
            )
        if not isinstance(self.lesion, str):
            raise ValueError(f"lesion: expected a lesion name, got {self.lesion!r}")


def default_params(**changes: Any) -> Params:
    """Params with the detector's and matcher's default configs."""
    from tracking.blobs import BlobConfig
    from tracking.stereo import StereoConfig

    base = {"blobs": BlobConfig(), "stereo": StereoConfig()}
    base.update(changes)
    return Params(**base)


@dataclass(frozen=True)
class Cue:
    """One guidance cue (a beep or a spoken message) as played in the browsers and written to the log."""

    seq: int
    t: float
    wall: float
    kind: CueKind
    text: str
    pitch_hz: float | None = None


@dataclass(frozen=True)
class Event:
    """Something that happened at a time: a control change, a link change, a request."""

    seq: int
    t: float
    wall: float
    source: str
    kind: str
    detail: dict


@dataclass(frozen=True)
class Snapshot:
    """Everything the display needs at one instant (all fields immutable or never mutated after publishing)."""

    result: FrameResult | None = None
    decision: SteeringDecision | None = None
    device: DeviceStatus | None = None
    link_state: str = "down"
    link_stats: LinkStats | None = None
    tracking_rate_hz: float = 0.0
    latency_ms: float | None = None
    frames: int = 0
    dropped: int = 0
    images: tuple[np.ndarray, np.ndarray] | None = None
    t: float = 0.0
    extra: dict = field(default_factory=dict)
    procedure: Any = (
        None  # app.ui.workflow.ProcedureState: the step of the case (None before the first frame)
    )


class SharedState:
    """Lock-guarded latest values shared by the tracking thread, the device thread, the GUI and the publisher.

    Args:
        model: the patient model in MRI (RAS mm) coordinates.
        calib: the stereo calibration of the camera pair.
        tool: the needle tool definition.
        params: initial parameters (default_params() when None).
        max_log: how many cues/events are kept in memory for late readers (all are also passed to `sink`).
    """

    def __init__(
        self,
        *,
        model: PatientModel,
        calib: StereoCalibration,
        tool: ToolDefinition,
        params: Params | None = None,
        max_log: int = 10_000,
    ) -> None:
        self._lock = threading.Lock()
        self.model = model
        self.calib = calib
        self.tool = tool
        self._params = params if params is not None else default_params()
        self._snapshot = Snapshot(t=time.monotonic())
        self._cues: deque[Cue] = deque(maxlen=max_log)
        self._events: deque[Event] = deque(maxlen=max_log)
        self._seq = 0
        self._requests: deque[tuple[str, dict]] = deque()
        self.stop_event = threading.Event()
        self.params_changed = threading.Event()
        self.sinks: list[Callable[[str, Any], None]] = []  # e.g. the session recorder: sink("cue", cue)

    # -- params ---------------------------------------------------------------------------------------------
    def params(self) -> Params:
        with self._lock:
            return self._params

    def set_params(self, source: str, **changes: Any) -> Params:
        """Validate and store new parameters; log the change as an event. Raises ValueError on a bad value."""
        unknown = sorted(set(changes) - {f.name for f in dataclasses.fields(Params)})
        if unknown:
            raise ValueError(f"unknown parameter(s) {unknown}")
        with self._lock:
            old = self._params
            new = dataclasses.replace(old, **changes)  # __post_init__ validates
            if "lesion" in changes and changes["lesion"]:
                names = [les.name for les in self.model.lesions]
                if changes["lesion"] not in names:
                    raise ValueError(f"lesion: expected one of {names}, got {changes['lesion']!r}")
            self._params = new
        detail = {k: jsonable(v) for k, v in changes.items() if getattr(old, k) != v}
        if detail:
            self._add_event(source, "params", detail)
            self.params_changed.set()
        return new

    def selected_lesion(self) -> str:
        name = self.params().lesion
        return name or (self.model.lesions[0].name if self.model.lesions else "")

    # -- snapshot -------------------------------------------------------------------------------------------
    def snapshot(self) -> Snapshot:
        with self._lock:
            return self._snapshot

    def update(self, **changes: Any) -> Snapshot:
        """Replace some fields of the snapshot (writers call this; values must not be mutated afterwards)."""
        with self._lock:
            self._snapshot = dataclasses.replace(self._snapshot, t=time.monotonic(), **changes)
            return self._snapshot

    # -- cues and events ------------------------------------------------------------------------------------
    def add_cue(self, kind: CueKind, text: str, pitch_hz: float | None = None) -> Cue:
        if kind not in CUE_KINDS:
            raise ValueError(f"cue kind: expected one of {CUE_KINDS}, got {kind!r}")
        with self._lock:
            self._seq += 1
            cue = Cue(self._seq, time.monotonic(), time.time(), kind, text, pitch_hz)
            self._cues.append(cue)
        self._emit("cue", cue)
        return cue

    def cues_since(self, seq: int) -> list[Cue]:
        with self._lock:
            return [c for c in self._cues if c.seq > seq]

    def all_cues(self) -> list[Cue]:
        with self._lock:
            return list(self._cues)

    def events_since(self, seq: int) -> list[Event]:
        with self._lock:
            return [e for e in self._events if e.seq > seq]

    def log_event(self, source: str, kind: str, **detail: Any) -> Event:
        return self._add_event(source, kind, {k: jsonable(v) for k, v in detail.items()})

    def _add_event(self, source: str, kind: str, detail: dict) -> Event:
        with self._lock:
            self._seq += 1
            event = Event(self._seq, time.monotonic(), time.time(), source, kind, detail)
            self._events.append(event)
        log.info("%s: %s %s", source, kind, detail)
        self._emit("event", event)
        return event

    def _emit(self, kind: str, item: Any) -> None:
        for sink in list(self.sinks):
            try:
                sink(kind, item)
            except Exception:  # a broken recorder must not stop guidance
                log.exception("state sink failed")

    # -- requests (actions the session thread carries out, e.g. re-segmentation) -----------------------------
    def request(self, action: str, source: str = "gui", **kw: Any) -> None:
        with self._lock:
            self._requests.append((action, kw))
        self._add_event(source, "request", {"action": action, **{k: jsonable(v) for k, v in kw.items()}})

    def pop_requests(self) -> list[tuple[str, dict]]:
        with self._lock:
            out = list(self._requests)
            self._requests.clear()
            return out

    def replace_model(self, model: PatientModel) -> None:
        with self._lock:
            self.model = model
