"""Stereo camera calibration: chessboard calibration, CALIB.json, OpenCV YAML/XML files, a simulated rig.

Convention (OpenCV `stereoCalibrate`): a point in the left-camera frame maps into the right camera's frame as
`p_right = R @ p_left + T`, mm. Image sizes are (width, height) px.

CALIB.json:
```
{"format": "breastnav-calibration", "version": 1,
 "image_size": [w, h],
 "left": {"K": 3x3, "dist": [k1, k2, p1, p2, k3, ...], "rms_px": r}, "right": {...},
 "R": 3x3, "T": [tx, ty, tz] (mm), "rms_px": stereo RMS reprojection error (px),
 "per_view": [{"view": "01", "left_px": e, "right_px": e}, ...],
 "board": {"cols": 9, "rows": 6, "square_mm": 25.0}, "baseline_mm": |T|, "source": "..."}
```
OpenCV files read (`cv2.FileStorage`, .yml/.yaml/.xml): the stereo sample's `intrinsics.yml` (M1, D1, M2, D2)
with `extrinsics.yml` (R, T) beside it or in the same file, and the single-camera sample's `camera_matrix`,
`distortion_coefficients`, `image_width`, `image_height` (`load_intrinsics`).
"""

from __future__ import annotations

import json
import math
import re
from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path

import cv2
import numpy as np

FORMAT = "breastnav-calibration"
VERSION = 1
IMAGE_SUFFIXES = (".png", ".jpg", ".jpeg", ".bmp", ".tif", ".tiff", ".pgm", ".ppm")


def _matrix(value, shape: tuple[int, ...], name: str) -> np.ndarray:
    try:
        arr = np.asarray(value, dtype=np.float64)
    except (TypeError, ValueError):
        raise ValueError(f"{name}: expected a {shape} array of numbers, got {value!r}") from None
    if arr.shape != shape:
        raise ValueError(f"{name}: expected shape {shape}, got {arr.shape}")
    if not np.all(np.isfinite(arr)):
        raise ValueError(f"{name}: expected finite numbers, got {arr.tolist()!r}")
    return arr


def _dist(value, name: str) -> np.ndarray:
    arr = np.asarray(value, dtype=np.float64).reshape(-1)
    if arr.size not in (4, 5, 8, 12, 14):
        raise ValueError(f"{name}: expected 4, 5, 8, 12 or 14 distortion coefficients, got {arr.size}")
    if not np.all(np.isfinite(arr)):
        raise ValueError(f"{name}: expected finite numbers, got {arr.tolist()!r}")
    return arr


@dataclass(frozen=True)
class StereoCalibration:
    """A calibrated stereo pair.

    Attributes:
        image_size: (width, height) px of both cameras.
        K_left, K_right: (3, 3) camera matrices, px.
        dist_left, dist_right: (D,) OpenCV distortion coefficients (k1, k2, p1, p2, k3, ...).
        R: (3, 3) rotation, left-camera frame -> right-camera frame.
        T: (3,) translation, mm: p_right = R @ p_left + T.
        rms_px: stereo RMS reprojection error over both cameras, px (0 for a simulated rig).
        rms_left_px, rms_right_px: per-camera RMS reprojection error, px (NaN when unknown).
        views: names of the calibration views used (e.g. the file suffix "01").
        per_view_px: (V, 2) RMS reprojection error of each view, (left, right), px.
        board: {"cols", "rows", "square_mm"} of the chessboard, or {}.
        source: where it came from (path, "simulated", ...).
    """

    image_size: tuple[int, int]
    K_left: np.ndarray
    dist_left: np.ndarray
    K_right: np.ndarray
    dist_right: np.ndarray
    R: np.ndarray
    T: np.ndarray
    rms_px: float
    rms_left_px: float = float("nan")
    rms_right_px: float = float("nan")
    views: tuple[str, ...] = ()
    per_view_px: np.ndarray | None = None
    board: dict = field(default_factory=dict)
    source: str = ""

    def __post_init__(self) -> None:
        size = tuple(int(s) for s in np.asarray(self.image_size).reshape(-1))
        if len(size) != 2 or min(size) <= 0:
            raise ValueError(f"image_size: expected (width, height) > 0, got {self.image_size!r}")
        object.__setattr__(self, "image_size", size)
        object.__setattr__(self, "K_left", _matrix(self.K_left, (3, 3), "left.K"))
        object.__setattr__(self, "K_right", _matrix(self.K_right, (3, 3), "right.K"))
        object.__setattr__(self, "dist_left", _dist(self.dist_left, "left.dist"))
        object.__setattr__(self, "dist_right", _dist(self.dist_right, "right.dist"))
        R = _matrix(self.R, (3, 3), "R")
        if abs(np.linalg.det(R) - 1.0) > 1e-3 or np.abs(R @ R.T - np.eye(3)).max() > 1e-3:
            raise ValueError(f"R: expected a rotation matrix, got {R.tolist()!r}")
        object.__setattr__(self, "R", R)
        T = _matrix(np.asarray(self.T, dtype=np.float64).reshape(-1), (3,), "T")
        if np.linalg.norm(T) <= 0:
            raise ValueError(f"T: expected a non-zero baseline, got {T.tolist()!r}")
        object.__setattr__(self, "T", T)
        rms = float(self.rms_px)
        if not math.isfinite(rms) or rms < 0:
            raise ValueError(f"rms_px: expected a finite number >= 0, got {self.rms_px!r}")
        object.__setattr__(self, "rms_px", rms)
        object.__setattr__(self, "rms_left_px", float(self.rms_left_px))
        object.__setattr__(self, "rms_right_px", float(self.rms_right_px))
        views = tuple(str(v) for v in self.views)
        object.__setattr__(self, "views", views)
        if self.per_view_px is None:
            pv = np.zeros((len(views), 2))
        else:
            pv = np.asarray(self.per_view_px, dtype=np.float64).reshape(-1, 2)
        if len(pv) != len(views):
            raise ValueError(f"per_view_px: expected {len(views)} rows (one per view), got {len(pv)}")
        object.__setattr__(self, "per_view_px", pv)
        object.__setattr__(self, "board", dict(self.board))

    @property
    def baseline_mm(self) -> float:
        """Distance between the two camera centres, mm."""
        return float(np.linalg.norm(self.T))

    @property
    def right_centre_mm(self) -> np.ndarray:
        """(3,) the right camera's centre in the left-camera frame, mm."""
        return -self.R.T @ self.T


# ----------------------------------------------------------------------------------------------------------------
# simulated rig


def _rot(rx_deg: float, ry_deg: float, rz_deg: float) -> np.ndarray:
    rx, ry, rz = np.radians([rx_deg, ry_deg, rz_deg])
    Rx = np.array([[1, 0, 0], [0, math.cos(rx), -math.sin(rx)], [0, math.sin(rx), math.cos(rx)]])
    Ry = np.array([[math.cos(ry), 0, math.sin(ry)], [0, 1, 0], [-math.sin(ry), 0, math.cos(ry)]])
    Rz = np.array([[math.cos(rz), -math.sin(rz), 0], [math.sin(rz), math.cos(rz), 0], [0, 0, 1]])
    return Rz @ Ry @ Rx


def simulated_calibration(
    *,
    width: int = 1280,
    height: int = 720,
    baseline_mm: float = 65.0,
    focal_px: float | None = None,
    seed: int = 0,
    toe_in_deg: float = 1.5,
) -> StereoCalibration:
    """A realistic StereoPi-like rig (two Raspberry Pi cameras): the simulator's and the tests' camera.

    Args:
        width, height: image size, px.
        baseline_mm: camera-centre distance; the right camera sits at +baseline along the left camera's x.
        focal_px: focal length, px; None = 900 px scaled with width / 1280.
        seed: small per-rig perturbations of principal point, focal length, distortion and rotation.
        toe_in_deg: both optical axes converge by this angle (the right camera turns towards the left).
    Returns:
        StereoCalibration with rms_px 0 and source "simulated".
    """
    if width <= 0 or height <= 0:
        raise ValueError(f"image size: expected width, height > 0, got {(width, height)!r}")
    if not baseline_mm > 0:
        raise ValueError(f"baseline_mm: expected > 0, got {baseline_mm!r}")
    f = 900.0 * width / 1280.0 if focal_px is None else float(focal_px)
    if not f > 0:
        raise ValueError(f"focal_px: expected > 0, got {focal_px!r}")
    rng = np.random.default_rng(seed)

    def camera() -> tuple[np.ndarray, np.ndarray]:
        fx = f * (1 + rng.uniform(-0.01, 0.01))
        fy = fx * (1 + rng.uniform(-0.002, 0.002))
        cx = width / 2 + rng.uniform(-0.01, 0.01) * width
        cy = height / 2 + rng.uniform(-0.01, 0.01) * height
        K = np.array([[fx, 0, cx], [0, fy, cy], [0, 0, 1.0]])
        dist = np.array(
            [
                -0.10 + rng.uniform(-0.01, 0.01),
                0.04 + rng.uniform(-0.01, 0.01),
                rng.uniform(-5e-4, 5e-4),
                rng.uniform(-5e-4, 5e-4),
                0.0,
            ]
        )
        return K, dist

    K1, d1 = camera()
    K2, d2 = camera()
    R = _rot(rng.uniform(-0.3, 0.3), toe_in_deg + rng.uniform(-0.2, 0.2), rng.uniform(-0.3, 0.3))
    centre_right = np.array([baseline_mm, 0.0, 0.0])
    T = -R @ centre_right
    return StereoCalibration(
        image_size=(width, height),
        K_left=K1,
        dist_left=d1,
        K_right=K2,
        dist_right=d2,
        R=R,
        T=T,
        rms_px=0.0,
        rms_left_px=0.0,
        rms_right_px=0.0,
        source=f"simulated(seed={seed})",
    )


# ----------------------------------------------------------------------------------------------------------------
# chessboard calibration


def find_image_pairs(folder: str | Path) -> list[tuple[str, Path, Path]]:
    """Image pairs `left<S>.<ext>` / `right<S>.<ext>` in a folder, matched by suffix S, in name order.

    Args:
        folder: directory of images.
    Returns:
        [(suffix, left_path, right_path), ...]; files without a partner are ignored.
    Raises:
        ValueError: no pair found.
    """
    folder = Path(folder)
    if not folder.is_dir():
        raise ValueError(f"{folder}: expected a folder of left*/right* images")
    left: dict[str, Path] = {}
    right: dict[str, Path] = {}
    for path in sorted(folder.iterdir()):
        if path.suffix.lower() not in IMAGE_SUFFIXES or not path.is_file():
            continue
        stem = path.stem.lower()
        if stem.startswith("left"):
            left[path.stem[4:]] = path
        elif stem.startswith("right"):
            right[path.stem[5:]] = path
    suffixes = sorted(set(left) & set(right))
    if not suffixes:
        raise ValueError(
            f"{folder}: expected image pairs named left*/right* with matching suffixes, found none"
        )
    return [(s, left[s], right[s]) for s in suffixes]


def board_points(board: tuple[int, int], square_mm: float) -> np.ndarray:
    """(cols*rows, 3) float32 inner-corner coordinates of a chessboard on z = 0, mm, OpenCV corner order."""
    cols, rows = board
    grid = np.zeros((rows * cols, 3), np.float32)
    grid[:, :2] = np.mgrid[0:cols, 0:rows].T.reshape(-1, 2) * float(square_mm)
    return grid


def find_corners(gray: np.ndarray, board: tuple[int, int]) -> np.ndarray | None:
    """Sub-pixel inner chessboard corners (cols*rows, 1, 2) float32 of a grayscale image, or None."""
    flags = cv2.CALIB_CB_ADAPTIVE_THRESH | cv2.CALIB_CB_NORMALIZE_IMAGE
    found, corners = cv2.findChessboardCorners(gray, tuple(board), flags=flags)
    if not found:
        return None
    criteria = (cv2.TERM_CRITERIA_EPS + cv2.TERM_CRITERIA_MAX_ITER, 30, 0.01)
    return cv2.cornerSubPix(gray, corners, (11, 11), (-1, -1), criteria).reshape(-1, 1, 2)


def parse_board(text: str) -> tuple[int, int]:
    """'9x6' -> (9, 6) inner corners (cols, rows)."""
    m = re.fullmatch(r"\s*(\d+)\s*[xX]\s*(\d+)\s*", str(text))
    if not m or int(m.group(1)) < 2 or int(m.group(2)) < 2:
        raise ValueError(f"board: expected inner corners COLSxROWS like 9x6, got {text!r}")
    return int(m.group(1)), int(m.group(2))


@dataclass(frozen=True)
class CalibrationResult:
    """A folder calibration: the rig plus what happened to each view.

    Attributes:
        calibration: the StereoCalibration.
        skipped: {view: reason} for pairs not used (corners not found, dropped on request).
        initial_rms_px: per-camera RMS of the independent single-camera calibrations, {"left", "right"} px.
    """

    calibration: StereoCalibration
    skipped: dict[str, str]
    initial_rms_px: dict[str, float]


def calibrate_stereo(
    left_corners: Sequence[np.ndarray],
    right_corners: Sequence[np.ndarray],
    *,
    image_size: tuple[int, int],
    board: tuple[int, int],
    square_mm: float,
    views: Sequence[str] | None = None,
    source: str = "",
) -> tuple[StereoCalibration, dict[str, float]]:
    """Stereo calibration from matched chessboard corners.

    Each camera is first calibrated on its own (`cv2.calibrateCamera`, k1 k2 p1 p2 k3), then the pair is refined
    jointly (`cv2.stereoCalibrateExtended` with the single-camera results as the initial guess).

    Args:
        left_corners, right_corners: V arrays of (cols*rows, 1, 2) float32 corners, same view order.
        image_size: (width, height) px.
        board: inner corners (cols, rows).
        square_mm: chessboard square size, mm (sets the unit of T).
        views: V view names.
        source: provenance text.
    Returns:
        (calibration, {"left": rms, "right": rms} of the single-camera calibrations).
    """
    n = len(left_corners)
    if n != len(right_corners):
        raise ValueError(f"corners: expected as many right views as left ({n}), got {len(right_corners)}")
    if n < 3:
        raise ValueError(f"calibration views: expected at least 3 pairs with the board found, got {n}")
    if not square_mm > 0:
        raise ValueError(f"square_mm: expected > 0, got {square_mm!r}")
    views = [str(i) for i in range(n)] if views is None else [str(v) for v in views]
    obj = [board_points(board, square_mm)] * n
    size = (int(image_size[0]), int(image_size[1]))
    rms_l, K1, d1, _, _ = cv2.calibrateCamera(obj, list(left_corners), size, None, None)
    rms_r, K2, d2, _, _ = cv2.calibrateCamera(obj, list(right_corners), size, None, None)
    criteria = (cv2.TERM_CRITERIA_EPS + cv2.TERM_CRITERIA_MAX_ITER, 100, 1e-6)
    rms, K1, d1, K2, d2, R, T, _, _, _, _, per_view = cv2.stereoCalibrateExtended(
        obj,
        list(left_corners),
        list(right_corners),
        K1,
        d1,
        K2,
        d2,
        size,
        None,
        None,
        flags=cv2.CALIB_USE_INTRINSIC_GUESS,
        criteria=criteria,
    )
    per_view = np.asarray(per_view, dtype=np.float64).reshape(n, 2)
    calib = StereoCalibration(
        image_size=size,
        K_left=K1,
        dist_left=d1.ravel(),
        K_right=K2,
        dist_right=d2.ravel(),
        R=R,
        T=T.ravel(),
        rms_px=float(rms),
        rms_left_px=float(np.sqrt(np.mean(per_view[:, 0] ** 2))),
        rms_right_px=float(np.sqrt(np.mean(per_view[:, 1] ** 2))),
        views=tuple(views),
        per_view_px=per_view,
        board={"cols": int(board[0]), "rows": int(board[1]), "square_mm": float(square_mm)},
        source=source,
    )
    return calib, {"left": float(rms_l), "right": float(rms_r)}


def calibrate_folder(
    folder: str | Path,
    *,
    board: tuple[int, int] = (9, 6),
    square_mm: float = 25.0,
    drop_views: Sequence[str] = (),
    progress=None,
) -> CalibrationResult:
    """Chessboard stereo calibration of a folder of `left*`/`right*` image pairs.

    Args:
        folder: the images (any size, all the same).
        board: inner corners (cols, rows).
        square_mm: square size, mm.
        drop_views: suffixes (e.g. "03") or file names of views to leave out (a bad view from `per_view`).
        progress: optional callable(fraction 0..1) while corners are searched.
    Returns:
        CalibrationResult.
    Raises:
        ValueError: no pairs, mismatched image sizes, unknown drop_views, fewer than 3 usable views.
    """
    pairs = find_image_pairs(folder)
    names = {s for s, _, _ in pairs}
    drop: set[str] = set()
    for d in drop_views:
        key = Path(str(d)).stem
        for prefix in ("left", "right"):
            if key.lower().startswith(prefix) and key[len(prefix) :] in names:
                key = key[len(prefix) :]
        if key not in names:
            raise ValueError(f"--drop-views: unknown view {d!r}; views are {sorted(names)}")
        drop.add(key)
    skipped: dict[str, str] = {}
    lefts, rights, views = [], [], []
    size: tuple[int, int] | None = None
    for i, (suffix, lp, rp) in enumerate(pairs):
        if progress is not None:
            progress(i / len(pairs))
        if suffix in drop:
            skipped[suffix] = "dropped"
            continue
        gl = cv2.imread(str(lp), cv2.IMREAD_GRAYSCALE)
        gr = cv2.imread(str(rp), cv2.IMREAD_GRAYSCALE)
        if gl is None or gr is None:
            skipped[suffix] = "unreadable image"
            continue
        for path, g in ((lp, gl), (rp, gr)):
            s = (g.shape[1], g.shape[0])
            if size is None:
                size = s
            elif s != size:
                raise ValueError(f"{path}: expected image size {size[0]}x{size[1]}, got {s[0]}x{s[1]}")
        cl = find_corners(gl, board)
        cr = find_corners(gr, board) if cl is not None else None
        if cl is None or cr is None:
            skipped[suffix] = "board not found in " + ("left" if cl is None else "right")
            continue
        lefts.append(cl)
        rights.append(cr)
        views.append(suffix)
    if progress is not None:
        progress(1.0)
    if size is None or len(views) < 3:
        raise ValueError(
            f"{folder}: expected at least 3 pairs with the {board[0]}x{board[1]} board found, got {len(views)}"
        )
    calib, initial = calibrate_stereo(
        lefts, rights, image_size=size, board=board, square_mm=square_mm, views=views, source=str(folder)
    )
    return CalibrationResult(calibration=calib, skipped=skipped, initial_rms_px=initial)


# ----------------------------------------------------------------------------------------------------------------
# files


def calibration_to_json(calib: StereoCalibration) -> dict:
    """The CALIB.json document of a calibration (plain JSON types)."""
    return {
        "format": FORMAT,
        "version": VERSION,
        "image_size": [int(calib.image_size[0]), int(calib.image_size[1])],
        "left": {
            "K": calib.K_left.tolist(),
            "dist": calib.dist_left.tolist(),
            "rms_px": _num(calib.rms_left_px),
        },
        "right": {
            "K": calib.K_right.tolist(),
            "dist": calib.dist_right.tolist(),
            "rms_px": _num(calib.rms_right_px),
        },
        "R": calib.R.tolist(),
        "T": calib.T.tolist(),
        "rms_px": calib.rms_px,
        "baseline_mm": calib.baseline_mm,
        "per_view": [
            {"view": v, "left_px": float(e[0]), "right_px": float(e[1])}
            for v, e in zip(calib.views, calib.per_view_px, strict=True)
        ],
        "board": calib.board,
        "source": calib.source,
    }


def _num(x: float) -> float | None:
    return None if not math.isfinite(x) else float(x)


def save_calibration(calib: StereoCalibration, path: str | Path) -> None:
    """Write CALIB.json (any suffix but .yml/.yaml/.xml) or an OpenCV FileStorage file (M1 D1 M2 D2 R T ...).

    Args:
        calib: the calibration.
        path: output file.
    """
    path = Path(path)
    if path.suffix.lower() in (".yml", ".yaml", ".xml"):
        fs = cv2.FileStorage(str(path), cv2.FILE_STORAGE_WRITE)
        fs.write("image_width", int(calib.image_size[0]))
        fs.write("image_height", int(calib.image_size[1]))
        fs.write("M1", calib.K_left)
        fs.write("D1", calib.dist_left.reshape(1, -1))
        fs.write("M2", calib.K_right)
        fs.write("D2", calib.dist_right.reshape(1, -1))
        fs.write("R", calib.R)
        fs.write("T", calib.T.reshape(3, 1))
        fs.write("rms", float(calib.rms_px))
        fs.release()
        return
    path.write_text(json.dumps(calibration_to_json(calib), indent=2) + "\n")


def calibration_from_json(doc: dict, *, source: str = "") -> StereoCalibration:
    """A StereoCalibration from a CALIB.json document (dict)."""
    if not isinstance(doc, dict):
        raise ValueError(f"{source or 'calibration'}: expected a JSON object, got {type(doc).__name__}")
    for key in ("image_size", "left", "right", "R", "T"):
        if key not in doc:
            raise ValueError(f"{source or 'calibration'}: missing field {key!r}")
    for cam in ("left", "right"):
        if not isinstance(doc[cam], dict) or "K" not in doc[cam] or "dist" not in doc[cam]:
            raise ValueError(
                f"{source or 'calibration'}: field {cam!r} must hold 'K' and 'dist', got {doc[cam]!r}"
            )
    per_view = doc.get("per_view") or []
    views = tuple(str(p.get("view", i)) for i, p in enumerate(per_view))
    pv = np.array([[p.get("left_px", np.nan), p.get("right_px", np.nan)] for p in per_view], dtype=float)

    def opt(x) -> float:
        return float("nan") if x is None else float(x)

    return StereoCalibration(
        image_size=tuple(doc["image_size"]),
        K_left=doc["left"]["K"],
        dist_left=doc["left"]["dist"],
        K_right=doc["right"]["K"],
        dist_right=doc["right"]["dist"],
        R=doc["R"],
        T=doc["T"],
        rms_px=float(doc.get("rms_px", 0.0) or 0.0),
        rms_left_px=opt(doc["left"].get("rms_px")),
        rms_right_px=opt(doc["right"].get("rms_px")),
        views=views,
        per_view_px=pv.reshape(-1, 2),
        board=doc.get("board") or {},
        source=source or str(doc.get("source", "")),
    )


_ALIASES = {
    "K_left": ("M1", "K1", "cameraMatrix1", "camera_matrix_left", "left_camera_matrix"),
    "dist_left": ("D1", "distCoeffs1", "dist_coeffs_left", "left_distortion_coefficients"),
    "K_right": ("M2", "K2", "cameraMatrix2", "camera_matrix_right", "right_camera_matrix"),
    "dist_right": ("D2", "distCoeffs2", "dist_coeffs_right", "right_distortion_coefficients"),
    "R": ("R",),
    "T": ("T",),
}


def _fs_get(fs: cv2.FileStorage, names: Sequence[str]):
    for name in names:
        node = fs.getNode(name)
        if not node.empty():
            if node.isInt() or node.isReal():
                return node.real()
            mat = node.mat()
            if mat is not None:
                return np.asarray(mat, dtype=np.float64)
    return None


def _open_fs(path: Path) -> cv2.FileStorage:
    try:
        fs = cv2.FileStorage(str(path), cv2.FILE_STORAGE_READ)
    except cv2.error as exc:
        raise ValueError(f"{path}: not a readable OpenCV YAML/XML file ({exc.err.strip()})") from None
    if not fs.isOpened():
        raise ValueError(f"{path}: not a readable OpenCV YAML/XML file")
    return fs


def _image_size_from(fs: cv2.FileStorage):
    w = _fs_get(fs, ("image_width", "imageWidth", "width"))
    h = _fs_get(fs, ("image_height", "imageHeight", "height"))
    if w is not None and h is not None:
        return int(w), int(h)
    size = _fs_get(fs, ("image_size", "imageSize", "size"))
    if size is not None and np.asarray(size).size == 2:
        return tuple(int(v) for v in np.asarray(size).ravel())
    return None


def load_calibration(path: str | Path, *, image_size: tuple[int, int] | None = None) -> StereoCalibration:
    """Read CALIB.json or an OpenCV stereo calibration (.yml/.yaml/.xml).

    OpenCV files: intrinsics M1 D1 M2 D2 (or cameraMatrix1 ...) and extrinsics R T, in the same file or in a
    sibling `extrinsics.yml`/`.xml` (the stereo_calib sample writes the two apart). The image size comes from
    image_width/image_height in the file(s), else from `image_size`.

    Args:
        path: the file.
        image_size: (width, height) px, used when the file does not say.
    Returns:
        StereoCalibration.
    Raises:
        FileNotFoundError: no such file.
        ValueError: the file is not a stereo calibration (names the missing field).
    """
    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"{path}: no such calibration file")
    if path.suffix.lower() not in (".yml", ".yaml", ".xml"):
        try:
            doc = json.loads(path.read_text())
        except (json.JSONDecodeError, UnicodeDecodeError) as exc:
            raise ValueError(f"{path}: not valid JSON ({exc})") from None
        return calibration_from_json(doc, source=str(path))
    fs = _open_fs(path)
    values = {k: _fs_get(fs, names) for k, names in _ALIASES.items()}
    size = _image_size_from(fs)
    rms = _fs_get(fs, ("rms", "rms_px", "avg_reprojection_error"))
    fs.release()
    if values["K_left"] is None and _is_single_camera(path):
        raise ValueError(
            f"{path}: is a single-camera calibration (camera_matrix); expected a stereo file with M1 D1 M2 D2 R T"
        )
    if values["R"] is None or values["T"] is None:
        for name in ("extrinsics.yml", "extrinsics.yaml", "extrinsics.xml"):
            sibling = path.with_name(name)
            if sibling.is_file() and sibling != path:
                efs = _open_fs(sibling)
                values["R"] = values["R"] if values["R"] is not None else _fs_get(efs, ("R",))
                values["T"] = values["T"] if values["T"] is not None else _fs_get(efs, ("T",))
                size = size or _image_size_from(efs)
                efs.release()
                break
    missing = [k for k, v in values.items() if v is None]
    if missing:
        names = [_ALIASES[k][0] for k in missing]
        raise ValueError(
            f"{path}: missing OpenCV node(s) {names} (and no extrinsics file beside it for R, T)"
        )
    size = size or image_size
    if size is None:
        raise ValueError(f"{path}: no image_width/image_height in the file; pass image_size=(width, height)")
    return StereoCalibration(
        image_size=size,
        K_left=values["K_left"],
        dist_left=values["dist_left"],
        K_right=values["K_right"],
        dist_right=values["dist_right"],
        R=values["R"],
        T=np.asarray(values["T"]).ravel(),
        rms_px=float(rms) if rms is not None else 0.0,
        source=str(path),
    )


def _is_single_camera(path: Path) -> bool:
    fs = _open_fs(path)
    single = not fs.getNode("camera_matrix").empty()
    fs.release()
    return single


@dataclass(frozen=True)
class CameraIntrinsics:
    """One camera's calibration (OpenCV's calibration sample output).

    Attributes:
        K: (3, 3) px; dist: (D,); image_size: (width, height) px; rms_px: average reprojection error (NaN if absent);
        per_view_px: (V,) per-view errors, px.
    """

    K: np.ndarray
    dist: np.ndarray
    image_size: tuple[int, int] | None
    rms_px: float = float("nan")
    per_view_px: np.ndarray | None = None


def load_intrinsics(path: str | Path) -> CameraIntrinsics:
    """Read a single-camera OpenCV calibration file (camera_matrix, distortion_coefficients, image_width, ...).

    Raises:
        FileNotFoundError: no such file.
        ValueError: the nodes are missing.
    """
    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"{path}: no such calibration file")
    fs = _open_fs(path)
    K = _fs_get(fs, ("camera_matrix", "cameraMatrix", "K", "M1"))
    dist = _fs_get(fs, ("distortion_coefficients", "distCoeffs", "dist", "D1"))
    size = _image_size_from(fs)
    rms = _fs_get(fs, ("avg_reprojection_error", "rms"))
    pv = _fs_get(fs, ("per_view_reprojection_errors",))
    fs.release()
    if K is None or dist is None:
        raise ValueError(f"{path}: missing OpenCV node 'camera_matrix' or 'distortion_coefficients'")
    return CameraIntrinsics(
        K=_matrix(K, (3, 3), f"{path}: camera_matrix"),
        dist=_dist(dist, f"{path}: distortion_coefficients"),
        image_size=size,
        rms_px=float(rms) if rms is not None else float("nan"),
        per_view_px=None if pv is None else np.asarray(pv, dtype=float).ravel(),
    )


def read_image_list(path: str | Path) -> list[Path]:
    """The `imagelist` of an OpenCV sample list file (e.g. stereo_calib.xml), as paths beside the file."""
    path = Path(path)
    fs = _open_fs(path)
    node = fs.getNode("imagelist")
    if node.empty() or not node.isSeq():
        fs.release()
        raise ValueError(f"{path}: expected an 'imagelist' sequence of file names")
    names = [node.at(i).string() for i in range(node.size())]
    fs.release()
    return [path.parent / n for n in names]
