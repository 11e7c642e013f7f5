"""CONFIG.toml for `breastnav run`: one frozen dataclass per section, validated when constructed.

If it is constructed, it is valid: unknown sections and keys are rejected with their name, types and ranges are
checked, paths are resolved relative to the config file and must exist. Errors are one line naming the file,
the `section.key` and the value. See `examples/config.toml` for every key with its unit.
"""

from __future__ import annotations

import dataclasses
import math
import tomllib
import types
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Literal, Union, get_args, get_origin, get_type_hints


@dataclass(frozen=True)
class CameraConfig:
    """Where stereo frames come from."""

    source: Literal["video", "folder"] = "video"
    device: int | str = (
        0  # VideoCapture index or URL/path (side-by-side), or the left camera when layout="two"
    )
    device_right: int | str | None = None
    layout: Literal["side-by-side", "two"] = "side-by-side"
    width: int | None = None  # requested capture size of one camera (px)
    height: int | None = None
    fps: float | None = None  # folder playback rate (None: as fast as processed)
    folder: Path | None = None
    working_distance_mm: float = (
        450.0  # camera to breast: sets the steering smoothing when [steering] omits it
    )

    def __post_init__(self) -> None:
        if self.source == "folder" and self.folder is None:
            raise ValueError("camera.folder: required when camera.source = 'folder'")
        if self.layout == "two" and self.device_right is None and self.source == "video":
            raise ValueError("camera.device_right: required when camera.layout = 'two'")
        for name in ("width", "height"):
            v = getattr(self, name)
            if v is not None and not (16 <= v <= 10000):
                raise ValueError(f"camera.{name}: expected 16..10000 px, got {v!r}")
        if self.fps is not None and not (0 < self.fps <= 1000):
            raise ValueError(f"camera.fps: expected 0 < fps <= 1000, got {self.fps!r}")
        if not (100.0 <= self.working_distance_mm <= 3000.0):
            raise ValueError(
                f"camera.working_distance_mm: expected 100..3000 mm, got {self.working_distance_mm!r}"
            )


@dataclass(frozen=True)
class FilesConfig:
    calib: Path
    model: Path
    tool: Path | None = None  # default: the shipped needle-guide tool
    scan: Path | None = None  # the MRI (NIfTI/DICOM) for live re-segmentation, optional


@dataclass(frozen=True)
class SerialConfig:
    port: str | None = None  # serial device path or pyserial URL; None: run without the device
    baud: int = 115200

    def __post_init__(self) -> None:
        if self.baud not in (9600, 19200, 38400, 57600, 115200, 230400, 460800, 921600):
            raise ValueError(f"serial.baud: expected a standard rate such as 115200, got {self.baud!r}")


PAGE_FPS_FIELDS = ("page_fps", "observer_page_fps", "software_page_fps", "software_observer_page_fps")
"""The page frame caps of ServerConfig (`app.ui.page.render_cap_js`)."""


def check_pixel_ratio(name: str, value: Any) -> None:
    """A canvas pixel ratio is 0 (the browser's own) or in (0, 4]; ValueError naming `name` otherwise."""
    if not (isinstance(value, (int, float)) and not isinstance(value, bool) and 0 <= value <= 4):
        raise ValueError(f"{name}: expected 0 (the browser's own) or a pixel ratio up to 4, got {value!r}")


def check_frame_cap(name: str, value: Any) -> None:
    """A page frame cap is 0 (no cap) or a rate up to 240 Hz; ValueError naming `name` otherwise."""
    if not (isinstance(value, (int, float)) and 0 <= value <= 240):
        raise ValueError(f"{name}: expected 0 (no cap) or a rate up to 240 Hz, got {value!r}")


def check_int_range(name: str, value: Any, lo: int, hi: int, note: str = "") -> None:
    """An integer (not a bool) in lo..hi; ValueError naming `name` otherwise."""
    if isinstance(value, bool) or not isinstance(value, int) or not lo <= value <= hi:
        raise ValueError(f"{name}: expected an integer {lo}..{hi}{note}, got {value!r}")


LOOPBACK_HOSTS = ("127.0.0.1", "localhost", "::1")
"""Bind addresses that keep the control UI on this computer (any other needs allow_remote_control)."""


@dataclass(frozen=True)
class ServerConfig:
    host: str = "127.0.0.1"
    port: int = 8080  # 0: any free port (the printed URL names it)
    observe_port: int | None = None  # observers' view-only server; None: none
    observe_host: str = "127.0.0.1"
    allow_remote_control: bool = False  # must be true to bind the control UI to a non-loopback address
    page_fps: float = 20.0  # the most frames a second the bedside page's 3-D view draws (0: no cap)
    observer_page_fps: float = 10.0  # the same for observer pages
    software_page_fps: float = 5.0  # the same two in a browser drawing WebGL in software (no GPU)
    software_observer_page_fps: float = 2.0
    # canvas pixels per CSS pixel of the 3-D view in a browser drawing WebGL in software (its cost is per pixel;
    # the overlay's numbers stay sharp); 0: viser's own choice
    software_pixel_ratio: float = 0.5
    # how much lower than tracking the CPU priority of the threads that feed the pages is (the viewers'
    # publishers, the viser servers' threads): a nice increment, 0..19 (0: the same priority; Linux only)
    display_nice: int = 5
    # the SCHED_FIFO real-time priority of the latency-critical threads (tracking, the device link's reader and
    # heartbeat, the camera's capture thread; `app.runtime.realtime`): 1..99, 0 = off (normal priority). Needs
    # root, CAP_SYS_NICE or an rtprio limit; refused, they run at normal priority and the log says how to grant it
    realtime_priority: int = 10

    def __post_init__(self) -> None:
        for name in ("port", "observe_port"):
            v = getattr(self, name)
            if v is not None and not (0 <= v <= 65535):
                raise ValueError(f"server.{name}: expected 0..65535 (0: any free port), got {v!r}")
        for name in PAGE_FPS_FIELDS:
            check_frame_cap(f"server.{name}", getattr(self, name))
        check_pixel_ratio("server.software_pixel_ratio", self.software_pixel_ratio)
        check_int_range("server.display_nice", self.display_nice, 0, 19)
        check_int_range("server.realtime_priority", self.realtime_priority, 0, 99, " (0: off)")
        if self.host not in LOOPBACK_HOSTS and not self.allow_remote_control:
            raise ValueError(
                f"server.host: {self.host!r} exposes the control UI beyond this computer; set "
                "server.allow_remote_control = true to do so on purpose (observers: use observe_host)"
            )


@dataclass(frozen=True)
class RecordingConfig:
    path: Path | None = None  # session file (.mcap); None: no recording
    frames: bool = False  # also record the raw stereo images


@dataclass(frozen=True)
class IgtlConfig:
    port: int | None = None  # OpenIGTLink server port; None: off
    host: str = "127.0.0.1"


@dataclass(frozen=True)
class TrackingConfig:
    registration: Literal["tps", "rigid", "ebs", "fem", "hybrid", "select"] = (
        "tps"  # tracking.registration.REGISTRATION_MODES
    )
    tps_smoothing: float = 0.0  # approximating TPS lambda, >= 0
    labelling_method: Literal["production", "paper-distance", "paper-permutation"] = "production"

    def __post_init__(self) -> None:
        if self.tps_smoothing < 0:
            raise ValueError(f"tracking.tps_smoothing: expected a number >= 0, got {self.tps_smoothing!r}")


@dataclass(frozen=True)
class RunConfig:
    path: Path
    camera: CameraConfig
    files: FilesConfig
    serial: SerialConfig = field(default_factory=SerialConfig)
    server: ServerConfig = field(default_factory=ServerConfig)
    recording: RecordingConfig = field(default_factory=RecordingConfig)
    igtl: IgtlConfig = field(default_factory=IgtlConfig)
    steering: Any = None  # device.steering.SteeringConfig
    guidance: Any = None  # app.ui.guidance.GuidanceConfig
    blobs: Any = None  # tracking.blobs.BlobConfig
    stereo: Any = None  # tracking.stereo.StereoConfig
    tracking: TrackingConfig = field(default_factory=TrackingConfig)


def _section_types() -> dict[str, type]:
    from app.ui.guidance import GuidanceConfig
    from device.steering import SteeringConfig
    from tracking.blobs import BlobConfig
    from tracking.stereo import StereoConfig

    return {
        "camera": CameraConfig,
        "files": FilesConfig,
        "serial": SerialConfig,
        "server": ServerConfig,
        "recording": RecordingConfig,
        "igtl": IgtlConfig,
        "steering": SteeringConfig,
        "guidance": GuidanceConfig,
        "blobs": BlobConfig,
        "stereo": StereoConfig,
        "tracking": TrackingConfig,
    }


def _check_type(where: str, value: Any, hint: Any) -> Any:
    """Check `value` against a simple type hint (int, float, str, bool, Path, Literal, tuple, Optional)."""
    origin = get_origin(hint)
    args = get_args(hint)
    if hint is Any:
        return value
    if origin is Literal:
        if value not in args:
            raise ValueError(f"{where}: expected one of {list(args)}, got {value!r}")
        return value
    if origin in (types.UnionType, Union):
        if value is None and type(None) in args:
            return None
        errors = []
        for a in args:
            if a is type(None):
                continue
            try:
                return _check_type(where, value, a)
            except ValueError as exc:
                errors.append(str(exc))
        raise ValueError(errors[0] if errors else f"{where}: unexpected value {value!r}")
    if origin is tuple:
        if not isinstance(value, list | tuple):
            raise ValueError(f"{where}: expected a list of {len(args)} values, got {value!r}")
        if len(args) == 2 and args[1] is Ellipsis:
            return tuple(_check_type(where, v, args[0]) for v in value)
        if len(value) != len(args):
            raise ValueError(f"{where}: expected {len(args)} values, got {value!r}")
        return tuple(_check_type(where, v, a) for v, a in zip(value, args, strict=True))
    if hint is bool:
        if not isinstance(value, bool):
            raise ValueError(f"{where}: expected true or false, got {value!r}")
        return value
    if hint is int:
        if isinstance(value, bool) or not isinstance(value, int):
            raise ValueError(f"{where}: expected an integer, got {value!r}")
        return value
    if hint is float:
        if isinstance(value, bool) or not isinstance(value, int | float) or not math.isfinite(value):
            raise ValueError(f"{where}: expected a finite number, got {value!r}")
        return float(value)
    if hint is str:
        if not isinstance(value, str):
            raise ValueError(f"{where}: expected a string, got {value!r}")
        return value
    if hint is Path:
        if not isinstance(value, str):
            raise ValueError(f"{where}: expected a path string, got {value!r}")
        return Path(value)
    return value


def build_section(cls: type, table: Any, *, where: str) -> Any:
    """Construct dataclass `cls` from a TOML table: unknown keys and wrong types are errors naming the key."""
    if not isinstance(table, dict):
        raise ValueError(f"{where}: expected a table, got {table!r}")
    fields = {f.name: f for f in dataclasses.fields(cls)}
    unknown = sorted(set(table) - set(fields))
    if unknown:
        raise ValueError(f"{where}: unknown key(s) {unknown}; known: {sorted(fields)}")
    hints = get_type_hints(cls)
    kwargs = {k: _check_type(f"{where}.{k}", v, hints.get(k, Any)) for k, v in table.items()}
    try:
        return cls(**kwargs)
    except TypeError as exc:  # a required key is missing
        raise ValueError(f"{where}: {exc}") from None
    except ValueError as exc:
        msg = str(exc)
        raise ValueError(msg if msg.startswith(where.split(".")[-1]) else f"{where}: {msg}") from None


def load_config(path: str | Path) -> RunConfig:
    """Read and validate CONFIG.toml. Raises ValueError (one line naming the file and key) on any problem."""
    path = Path(path)
    try:
        raw = tomllib.loads(path.read_text(encoding="utf-8"))
    except FileNotFoundError:
        raise FileNotFoundError(f"{path}: config file not found") from None
    except tomllib.TOMLDecodeError as exc:
        raise ValueError(f"{path}: not valid TOML: {exc}") from None
    types = _section_types()
    unknown = sorted(set(raw) - set(types))
    if unknown:
        raise ValueError(f"{path}: unknown section(s) {unknown}; known: {sorted(types)}")
    for required in ("camera", "files"):
        if required not in raw:
            raise ValueError(f"{path}: missing section [{required}]")
    base = path.parent
    sections: dict[str, Any] = {}
    for name, cls in types.items():
        if name in raw:
            try:
                sections[name] = build_section(cls, raw[name], where=name)
            except ValueError as exc:
                raise ValueError(f"{path}: {exc}") from None

    def resolve(p: Path | None, where: str, *, must_exist: bool = True, is_dir: bool = False) -> Path | None:
        if p is None:
            return None
        p = p if p.is_absolute() else (base / p)
        if must_exist and not p.exists():
            raise ValueError(f"{path}: {where}: {p} does not exist")
        if must_exist and is_dir and not p.is_dir():
            raise ValueError(f"{path}: {where}: {p} is not a folder")
        return p

    files = sections["files"]
    files = dataclasses.replace(
        files,
        calib=resolve(files.calib, "files.calib"),
        model=resolve(files.model, "files.model"),
        tool=resolve(files.tool, "files.tool"),
        scan=resolve(files.scan, "files.scan"),
    )
    camera = sections["camera"]
    camera = dataclasses.replace(camera, folder=resolve(camera.folder, "camera.folder", is_dir=True))
    recording = sections.get("recording", RecordingConfig())
    recording = dataclasses.replace(
        recording, path=resolve(recording.path, "recording.path", must_exist=False)
    )
    return RunConfig(
        path=path,
        camera=camera,
        files=files,
        serial=sections.get("serial", SerialConfig()),
        server=sections.get("server", ServerConfig()),
        recording=recording,
        igtl=sections.get("igtl", IgtlConfig()),
        steering=sections.get("steering"),
        guidance=sections.get("guidance"),
        blobs=sections.get("blobs"),
        stereo=sections.get("stereo"),
        tracking=sections.get("tracking", TrackingConfig()),
    )
