"""One image type for every scan: a 3-D intensity array plus its voxel-to-RAS affine.

Loaders: NIfTI (.nii, .nii.gz) via nibabel and a DICOM series (a folder of slices, or one slice file) via
pydicom. DICOM patient coordinates are LPS; they are converted to RAS on load (x -> -x, y -> -y), so every
`Volume.affine` maps voxel indices (i, j, k) to scanner RAS millimetres.

DICOM array layout follows nibabel's convention: i = row index, j = column index, k = slice index ordered
along the slice normal (column cosine x row cosine, so that (i, j, k) is right-handed, as in nibabel), so `data[i, j, k]` is `pixel_array[i, j]` of slice k.

What real files do to a loader, and what this one does about it:
- Clinical scanners write values pydicom finds non-conformant (e.g. UIDs with a leading-zero component,
  "1.2.840.0123.4"); pydicom warns and logs once per value, i.e. hundreds of lines per series. The loader
  collects them and logs ONE warning per kind on the `mri.volume` logger at the end of the load:
  `<folder>: 256 files: UID not conformant (leading zero), ignored (first: IM0001.dcm '1.2.840.0123.4')`.
  Files skipped because they are not DICOM images (README, DICOMDIR) are logged the same way, at INFO. The
  collection swaps the process-wide warning filters while a DICOM load runs (`warnings.catch_warnings`), so
  load from one thread at a time.
- A damaged file is bad input, not a crash: an empty file, a truncated gzip stream, a gzip whose CRC fails, a
  `.nii.gz` that is not gzip (or holds no NIfTI header), a NIfTI whose data block is shorter than its header
  says, a DICOM slice cut short: each is a one-line ValueError naming the file and what is wrong.
"""

from __future__ import annotations

import logging
import math
import re
import struct
import warnings
from collections.abc import Callable, Iterator
from contextlib import contextmanager
from dataclasses import dataclass
from pathlib import Path

import numpy as np

ProgressFn = Callable[[float], None]

log = logging.getLogger(__name__)

# Tolerances for a DICOM series: slice-spacing consistency (mm, and relative), orientation cosines.
_SPACING_ABS_TOL_MM = 0.01
_SPACING_REL_TOL = 0.01
_ORIENTATION_TOL = 1e-4


@dataclass(frozen=True)
class Volume:
    """A scalar 3-D image.

    Attributes:
        data: (I, J, K) float32 intensities (rescaled DICOM values / NIfTI scaled values).
        affine: (4, 4) float64, voxel index (i, j, k, 1) -> scanner RAS mm (T_ras_voxel).
        spacing_mm: (3,) float64 voxel size along i, j, k in mm (column norms of the affine).
        source: where it came from (file or folder path), "" when built in memory.
    """

    data: np.ndarray
    affine: np.ndarray
    spacing_mm: np.ndarray
    source: str = ""

    def __post_init__(self) -> None:
        # C order: NIfTI arrays come Fortran-ordered, which makes labelling and strided sampling ~3x slower
        data = np.ascontiguousarray(self.data, dtype=np.float32)
        if data.ndim != 3 or min(data.shape) < 1:
            raise ValueError(f"volume data must be a non-empty (I, J, K) array, got shape {data.shape}")
        affine = np.asarray(self.affine, dtype=np.float64)
        if affine.shape != (4, 4) or not np.all(np.isfinite(affine)):
            raise ValueError(f"volume affine must be a finite (4, 4) matrix, got shape {affine.shape}")
        if abs(np.linalg.det(affine[:3, :3])) < 1e-12:
            raise ValueError(f"volume affine is singular: {affine[:3, :3].tolist()}")
        spacing = np.asarray(self.spacing_mm, dtype=np.float64)
        if spacing.shape != (3,) or not np.all(spacing > 0):
            raise ValueError(f"volume spacing_mm must be 3 positive numbers, got {self.spacing_mm!r}")
        object.__setattr__(self, "data", data)
        object.__setattr__(self, "affine", affine)
        object.__setattr__(self, "spacing_mm", spacing)

    @classmethod
    def from_array(cls, data: np.ndarray, affine: np.ndarray, *, source: str = "") -> Volume:
        """A Volume whose spacing is read from the affine's column norms."""
        affine = np.asarray(affine, dtype=np.float64)
        return cls(data, affine, np.linalg.norm(affine[:3, :3], axis=0), source)

    @property
    def shape(self) -> tuple[int, int, int]:
        return tuple(int(n) for n in self.data.shape)  # type: ignore[return-value]

    def voxel_to_mm(self, ijk: np.ndarray) -> np.ndarray:
        """(..., 3) voxel indices (fractional allowed) -> (..., 3) RAS mm."""
        ijk = np.asarray(ijk, dtype=np.float64)
        return ijk @ self.affine[:3, :3].T + self.affine[:3, 3]

    def mm_to_voxel(self, points_mm: np.ndarray) -> np.ndarray:
        """(..., 3) RAS mm -> (..., 3) fractional voxel indices."""
        p = np.asarray(points_mm, dtype=np.float64)
        return (p - self.affine[:3, 3]) @ np.linalg.inv(self.affine[:3, :3]).T


# ------------------------------------------------------------------------------------------------- loading


def load_volume(path: str | Path, progress: ProgressFn | None = None, *, frame: int = 0) -> Volume:
    """Load a scan: a NIfTI file (.nii / .nii.gz), a DICOM series folder, or a single DICOM slice file.

    Args:
        path: NIfTI file, folder of DICOM slices of ONE series, or one DICOM file.
        progress: optional callback(fraction 0..1), called while slices are read.
        frame: for 4-D NIfTI files, which volume along the 4th axis to take (0-based).
    Returns:
        Volume with data (I, J, K) float32 and affine voxel -> RAS mm.
    Raises:
        ValueError: unreadable, empty or truncated file, unsupported layout, mixed series, missing slices,
            inconsistent spacing (one line naming the file or folder and the offending value).
        FileNotFoundError: `path` does not exist.

    Warnings pydicom raises about the files (non-conformant values) are logged once per kind, with a file
    count, on this module's logger (see the module docstring).
    """
    path = Path(path)
    if not path.exists():
        raise FileNotFoundError(f"{path}: no such file or folder")
    if path.is_dir():
        return _load_dicom_series(path, progress)
    name = path.name.lower()
    if name.endswith(".nii") or name.endswith(".nii.gz"):
        return _load_nifti(path, progress, frame)
    return _load_dicom_files(path, [path], progress)


_NIFTI1_HEADER_BYTES = 348
_NIFTI2_HEADER_BYTES = 540


def _unreadable(path: Path, reason: str) -> ValueError:
    """The one-line error for a file that cannot be read as NIfTI: `<file>: not a readable NIfTI file: <why>`."""
    return ValueError(f"{path}: not a readable NIfTI file: {reason}")


def _nifti_class(head: bytes, path: Path, what: str):
    """nibabel's image class for a single-file NIfTI-1/-2 header at the start of `head`, else ValueError.

    `what` names the bytes for the message ("the file", "the decompressed data")."""
    import nibabel as nib

    for order in "<>":
        size = struct.unpack(order + "i", head[:4])[0] if len(head) >= 4 else 0
        if size == _NIFTI1_HEADER_BYTES and head[344:348] == b"ni1\x00":
            raise _unreadable(path, "the header of a NIfTI pair (.hdr + .img); give a single-file .nii")
        if size == _NIFTI1_HEADER_BYTES and head[344:348] == b"n+1\x00":
            return nib.Nifti1Image
        if size == _NIFTI2_HEADER_BYTES and head[4:8] == b"n+2\x00":
            return nib.Nifti2Image
        if size in (_NIFTI1_HEADER_BYTES, _NIFTI2_HEADER_BYTES) and len(head) < size:
            raise _unreadable(
                path, f"cut short: {what} is {len(head)} bytes, less than a NIfTI header ({size} bytes)"
            )
    raise _unreadable(path, f"{what} does not start with a NIfTI-1 or NIfTI-2 header")


def _gunzip(path: Path, size: int) -> bytes:
    """The whole decompressed content of a .nii.gz, its gzip CRC and length checked (else ValueError)."""
    import gzip
    import zlib

    with open(path, "rb") as f:
        magic = f.read(2)
    if magic != b"\x1f\x8b":
        with open(path, "rb") as f:
            head = f.read(_NIFTI2_HEADER_BYTES)
        try:
            _nifti_class(head, path, "the file")
        except ValueError:
            raise _unreadable(
                path, f"not gzip-compressed, as a .nii.gz must be (the file starts with {head[:8]!r})"
            ) from None
        raise _unreadable(path, "it is an uncompressed NIfTI image named .gz: rename it to .nii")
    try:
        with gzip.open(path, "rb") as f:
            return f.read()  # reading to the end makes gzip check the CRC and length in the trailer
    except EOFError:
        raise _unreadable(
            path,
            f"cut short: the gzip stream ends before its end marker ({size} bytes on disk; "
            "an incomplete copy or download?)",
        ) from None
    except (gzip.BadGzipFile, zlib.error) as exc:  # CRC or length mismatch, invalid deflate data
        raise _unreadable(path, f"corrupt gzip data ({exc})") from None


def _load_nifti(path: Path, progress: ProgressFn | None, frame: int) -> Volume:
    import nibabel as nib

    size = path.stat().st_size
    if size == 0:
        raise _unreadable(path, "empty file (0 bytes)")
    compressed = path.name.lower().endswith(".gz")
    if compressed:
        content = _gunzip(path, size)
        what, have = "the decompressed data", len(content)
        klass = _nifti_class(content[:_NIFTI2_HEADER_BYTES], path, what)
    else:
        with open(path, "rb") as f:
            head = f.read(_NIFTI2_HEADER_BYTES)
        what, have = "the file", size
        klass = _nifti_class(head, path, what)
    try:
        img = klass.from_bytes(content) if compressed else nib.load(str(path))
    except Exception as exc:  # nibabel raises several types for corrupt headers
        raise _unreadable(path, " ".join(str(exc).split())) from None
    shape = img.shape
    # The data block as the header places it (the proxy's offset: img.header is a copy with vox_offset reset).
    proxy = img.dataobj
    dtype = np.dtype(getattr(proxy, "dtype", img.get_data_dtype()))
    need = int(getattr(proxy, "offset", 0)) + int(np.prod(shape, dtype=np.int64)) * dtype.itemsize
    if have < need:
        raise _unreadable(
            path,
            f"cut short: the header's {'x'.join(str(n) for n in shape)} {dtype} image "
            f"needs {need} bytes, {what} has {have} ({need - have} missing)",
        )
    if progress:
        progress(0.1)
    try:
        if len(shape) == 3:
            data = np.asarray(img.dataobj, dtype=np.float32)
        elif len(shape) == 4:
            if not 0 <= frame < shape[3]:
                raise ValueError(
                    f"{path}: frame must be 0..{shape[3] - 1} for a 4-D image of shape {shape}, got {frame}"
                )
            data = np.asarray(img.dataobj[..., frame], dtype=np.float32)
        elif len(shape) > 4 and all(n == 1 for n in shape[3:]):
            data = np.asarray(img.dataobj, dtype=np.float32).reshape(shape[:3])
        else:
            raise ValueError(f"{path}: expected a 3-D (or 4-D) image, got shape {shape}")
    except (OSError, EOFError) as exc:  # the size check leaves none of these; name the file anyway
        text = " ".join(str(exc).split())
        raise _unreadable(path, f"cannot read the image data ({exc.__class__.__name__}: {text})") from None
    if not np.all(np.isfinite(data)):
        data = np.nan_to_num(data, nan=0.0, posinf=0.0, neginf=0.0)
    if progress:
        progress(1.0)
    try:
        return Volume.from_array(data, img.affine, source=str(path))
    except ValueError as exc:  # e.g. zero voxel sizes: a singular affine
        raise ValueError(f"{path}: {exc}") from None


def _load_dicom_series(folder: Path, progress: ProgressFn | None) -> Volume:
    files = sorted(p for p in folder.iterdir() if p.is_file() and not p.name.startswith("."))
    if not files:
        subdirs = [p.name for p in folder.iterdir() if p.is_dir()]
        hint = f" (subfolders are not searched: give one of {subdirs[:3]})" if subdirs else ""
        raise ValueError(f"{folder}: folder is empty, expected DICOM slices of one series{hint}")
    return _load_dicom_files(folder, files, progress)


def _float_list(ds, keyword: str, n: int, path: Path) -> list[float]:
    value = ds.get(keyword)
    if value is None:
        raise ValueError(f"{path}: DICOM slice has no {keyword}, cannot place it in space")
    try:
        values = [float(v) for v in (value if n > 1 else [value])]
    except (TypeError, ValueError):
        raise ValueError(f"{path}: {keyword} must be {n} numbers, got {value!r}") from None
    if len(values) != n or not all(math.isfinite(v) for v in values):
        raise ValueError(f"{path}: {keyword} must be {n} finite numbers, got {value!r}")
    return values


# pydicom's value-validation messages, and the VR names a user reads in the summary line.
_INVALID_VALUE = re.compile(r"Invalid value for VR (\w\w): (.*?)\.? Please see", re.S)
_TOO_LONG = re.compile(
    r"The value length \((\d+)\) exceeds the maximum length of (\d+) allowed for VR (\w\w)"
)
_VR_NAMES = {
    "UI": "UID",
    "DS": "decimal string",
    "IS": "integer string",
    "DA": "date",
    "TM": "time",
    "DT": "date-time",
    "PN": "person name",
    "CS": "code string",
    "AS": "age string",
}


def _warning_kind(message: str) -> tuple[str, str]:
    """(kind, detail) of one warning: files with the same kind are counted on one line; detail is an example."""
    text = " ".join(message.split())
    m = _INVALID_VALUE.search(text)
    if m:
        vr, value = m.group(1), m.group(2)
        name = _VR_NAMES.get(vr, f"VR {vr} value")
        why = ""
        if vr == "UI":
            parts = value.strip("'\"").split(".")
            if any(len(c) > 1 and c.startswith("0") for c in parts):
                why = " (leading zero)"
            elif any(not c.isdigit() for c in parts):
                why = " (not digits and dots)"
        return f"{name} not conformant{why}, ignored", value
    m = _TOO_LONG.search(text)
    if m:
        name = _VR_NAMES.get(m.group(3), f"VR {m.group(3)} value")
        return f"{name} longer than the {m.group(2)} characters allowed, ignored", f"{m.group(1)} characters"
    # anything else: group by the message with its quoted values and numbers blanked out
    kind = re.sub(r"\d+", "N", re.sub(r"'[^']*'", "'...'", text))
    return f"pydicom warning: {kind[:160]}", text[:160]


class _LoadNotes:
    """What a DICOM load noticed but did not fail on, counted by kind and by file, logged once at the end.

    pydicom sends each non-conformant value both to `warnings.warn` and to the "pydicom" logger; both are
    caught here (the logger's records are dropped by a filter), attributed to the file being read (`at`), and
    de-duplicated per file."""

    def __init__(self, caught: list) -> None:
        self.caught = caught
        self.current = ""
        self.kinds: dict[str, tuple[int, set[str], str]] = {}  # kind -> (log level, files, first example)

    def at(self, name: str) -> None:
        """Warnings from now on belong to file `name`."""
        self.drain()
        self.current = name

    def drain(self) -> None:
        for w in self.caught:
            kind, detail = _warning_kind(str(w.message))
            self.add(kind, detail)
        self.caught.clear()

    def add(self, kind: str, detail: str = "", level: int = logging.WARNING) -> None:
        _, files, example = self.kinds.setdefault(kind, (level, set(), f"{self.current} {detail}".strip()))
        files.add(self.current)

    def filter(self, record: logging.LogRecord) -> bool:  # a logging filter on the "pydicom" logger
        if record.levelno < logging.WARNING:
            return True
        self.add(*_warning_kind(record.getMessage()))
        return False

    def emit(self, where: Path) -> None:
        self.drain()
        for kind, (level, files, example) in self.kinds.items():
            n = len(files)
            log.log(level, "%s: %d file%s: %s (first: %s)", where, n, "" if n == 1 else "s", kind, example)


@contextmanager
def _collecting_dicom_warnings(where: Path) -> Iterator[_LoadNotes]:
    pydicom_log = logging.getLogger("pydicom")
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        notes = _LoadNotes(caught)
        pydicom_log.addFilter(notes.filter)
        try:
            yield notes
        finally:
            pydicom_log.removeFilter(notes.filter)
            notes.drain()
    notes.emit(where)  # also when the load fails: the summary comes before the error


def _is_image_storage(ds) -> bool:
    """True if the file meta says the file holds an image (MR Image Storage, ...), not a DICOMDIR or report."""
    uid = getattr(getattr(ds, "file_meta", None), "MediaStorageSOPClassUID", None)
    return uid is not None and str(getattr(uid, "name", uid)).endswith("Image Storage")


def _load_dicom_files(where: Path, files: list[Path], progress: ProgressFn | None) -> Volume:
    with _collecting_dicom_warnings(where) as notes:
        return _read_dicom_files(where, files, progress, notes)


def _read_dicom_files(
    where: Path, files: list[Path], progress: ProgressFn | None, notes: _LoadNotes
) -> Volume:
    import pydicom
    from pydicom.errors import InvalidDicomError

    in_series = "" if where.is_file() else " (in a DICOM series folder: remove it or export the series again)"
    slices = []
    for n, f in enumerate(files):
        notes.at(f.name)
        try:
            size = f.stat().st_size
            ds = None if size == 0 else pydicom.dcmread(str(f))
        except InvalidDicomError:  # no DICM prefix: a README, a thumbnail, ...
            notes.add("not DICOM, skipped", level=logging.INFO)
            continue
        except EOFError:
            raise ValueError(f"{f}: DICOM file cut short ({size} bytes){in_series}") from None
        except OSError as exc:
            raise ValueError(f"{f}: cannot read ({exc.strerror or exc})") from None
        except Exception as exc:  # truncated / malformed elements
            text = " ".join(str(exc).split())
            raise ValueError(
                f"{f}: unreadable DICOM file ({exc.__class__.__name__}: {text}){in_series}"
            ) from None
        if ds is None:
            raise ValueError(f"{f}: empty file (0 bytes){in_series}")
        if "PixelData" not in ds:
            if len(ds) == 0 or _is_image_storage(ds) or "Rows" in ds:
                raise ValueError(
                    f"{f}: DICOM image file without pixel data: cut short? ({size} bytes){in_series}"
                )
            notes.add("DICOM without an image (DICOMDIR, report, ...), skipped", level=logging.INFO)
            continue
        slices.append((f, ds))
        if progress:
            progress(0.5 * (n + 1) / len(files))
    if not slices:
        if where.is_file():
            raise ValueError(f"{where}: not a DICOM image file (no pixel data) and not .nii/.nii.gz")
        raise ValueError(f"{where}: no DICOM image files found (looked at {len(files)} files)")

    uids = {}
    for f, ds in slices:
        notes.at(f.name)
        uids.setdefault(str(ds.get("SeriesInstanceUID", "")), []).append(f.name)
    if len(uids) > 1:
        parts = ", ".join(
            f"{uid or '<none>'} ({len(names)} files, e.g. {names[0]})" for uid, names in uids.items()
        )
        raise ValueError(
            f"{where}: mixed DICOM series, expected one SeriesInstanceUID, got {len(uids)}: {parts}"
        )

    geometry = []
    for f, ds in slices:
        notes.at(f.name)
        image_type = [str(v).upper() for v in (ds.get("ImageType") or [])]
        if "MOSAIC" in image_type:
            raise ValueError(
                f"{f}: Siemens MOSAIC slice (several slices tiled in one image) is not supported"
            )
        frames = int(ds.get("NumberOfFrames", 1) or 1)
        if frames > 1:
            raise ValueError(
                f"{f}: multi-frame DICOM ({frames} frames) is not supported, export single slices"
            )
        iop = np.array(_float_list(ds, "ImageOrientationPatient", 6, f))
        ipp = np.array(_float_list(ds, "ImagePositionPatient", 3, f))
        ps = _float_list(ds, "PixelSpacing", 2, f)
        if min(ps) <= 0:
            raise ValueError(f"{f}: PixelSpacing must be positive, got {ps}")
        geometry.append((f, ds, iop, ipp, ps, (int(ds.Rows), int(ds.Columns))))

    f0, ds0, iop0, _, ps0, shape0 = geometry[0]
    for f, _, iop, _, ps, shape in geometry[1:]:
        if np.max(np.abs(iop - iop0)) > _ORIENTATION_TOL:
            raise ValueError(
                f"{f}: ImageOrientationPatient {iop.tolist()} differs from {f0.name}'s {iop0.tolist()}"
            )
        if shape != shape0:
            raise ValueError(f"{f}: image size {shape} (rows, cols) differs from {f0.name}'s {shape0}")
        if not np.allclose(ps, ps0, atol=1e-4):
            raise ValueError(f"{f}: PixelSpacing {ps} differs from {f0.name}'s {ps0}")

    row_cos, col_cos = iop0[:3], iop0[3:]  # direction of increasing column index, of increasing row index
    if (
        abs(np.linalg.norm(row_cos) - 1) > 1e-3
        or abs(np.linalg.norm(col_cos) - 1) > 1e-3
        or abs(row_cos @ col_cos) > 1e-3
    ):
        raise ValueError(f"{f0}: ImageOrientationPatient is not two orthonormal vectors, got {iop0.tolist()}")
    # i = row index (moves along col_cos), j = column index (moves along row_cos); k along col_cos x row_cos
    # makes (i, j, k) a right-handed frame, as nibabel's DICOM wrappers do.
    normal = np.cross(col_cos, row_cos)
    normal /= np.linalg.norm(normal)
    pos = np.array([g[3] @ normal for g in geometry])
    order = np.argsort(pos, kind="stable")
    geometry = [geometry[i] for i in order]
    pos = pos[order]

    if len(geometry) > 1:
        gaps = np.diff(pos)
        dup = np.flatnonzero(gaps < _SPACING_ABS_TOL_MM)
        if dup.size:
            a, b = geometry[dup[0]][0].name, geometry[dup[0] + 1][0].name
            raise ValueError(
                f"{where}: two slices at the same position {pos[dup[0]]:.3f} mm along the normal: {a}, {b}"
            )
        step = float(np.min(gaps))
        tol = max(_SPACING_ABS_TOL_MM, _SPACING_REL_TOL * step)
        ratio = gaps / step
        missing = np.flatnonzero((np.abs(ratio - np.round(ratio)) * step < tol) & (np.round(ratio) >= 2))
        if missing.size:
            k = missing[0]
            n_missing = int(round(ratio[k])) - 1
            raise ValueError(
                f"{where}: {int(sum(np.round(ratio[missing]) - 1))} missing slice(s): gap of {gaps[k]:.3f} mm "
                f"({n_missing} x {step:.3f} mm missing) between {geometry[k][0].name} and {geometry[k + 1][0].name}"
            )
        bad = np.flatnonzero(np.abs(gaps - step) > tol)
        if bad.size:
            k = bad[0]
            raise ValueError(
                f"{where}: inconsistent slice spacing, expected {step:.3f} mm, got {gaps[k]:.3f} mm between "
                f"{geometry[k][0].name} and {geometry[k + 1][0].name}"
            )
        dz = float(np.mean(gaps))
        # The slices must stack along the normal: positions off the normal line mean a sheared or mixed stack.
        ipps = np.array([g[3] for g in geometry])
        expected = ipps[0] + np.outer(pos - pos[0], normal)
        off = np.max(np.linalg.norm(ipps - expected, axis=1))
        if off > max(0.05, 0.1 * dz):
            raise ValueError(
                f"{where}: slice positions are not stacked along the slice normal (off by {off:.3f} mm)"
            )
    else:
        ds = geometry[0][1]
        dz = 1.0
        for key in ("SpacingBetweenSlices", "SliceThickness"):
            try:
                value = float(ds.get(key) or 0.0)
            except (TypeError, ValueError):
                value = 0.0
            if value > 0:
                dz = value
                break

    data = np.empty((shape0[0], shape0[1], len(geometry)), dtype=np.float32)
    for k, (f, ds, *_rest) in enumerate(geometry):
        notes.at(f.name)
        try:
            pixels = ds.pixel_array
        except Exception as exc:  # missing decoder for compressed transfer syntaxes, truncated pixel data
            raise ValueError(f"{f}: cannot decode pixel data ({exc.__class__.__name__}: {exc})") from None
        if pixels.shape != shape0:
            raise ValueError(
                f"{f}: pixel data shape {pixels.shape}, expected {shape0} (colour or multi-frame?)"
            )
        slope = float(ds.get("RescaleSlope", 1.0) or 1.0)
        intercept = float(ds.get("RescaleIntercept", 0.0) or 0.0)
        data[:, :, k] = pixels.astype(np.float32) * slope + intercept
        if progress:
            progress(0.5 + 0.5 * (k + 1) / len(geometry))

    T_lps_voxel = np.eye(4)
    T_lps_voxel[:3, 0] = col_cos * ps0[0]  # i = row index: moving down one row
    T_lps_voxel[:3, 1] = row_cos * ps0[1]  # j = column index
    T_lps_voxel[:3, 2] = normal * dz
    T_lps_voxel[:3, 3] = geometry[0][3]
    T_ras_voxel = np.diag([-1.0, -1.0, 1.0, 1.0]) @ T_lps_voxel
    return Volume(data, T_ras_voxel, np.array([ps0[0], ps0[1], dz]), str(where))
