"""One image type for every scan: a 3-D intensity array plus its voxel-to-RAS affine.

Loaders: NIfTI (.nii, .nii.gz) via nibabel and a DICOM series (a folder of slices, or one slice file) via
pydicom. DICOM patient coordinates are LPS; they are converted to RAS on load (x -> -x, y -> -y), so every
`Volume.affine` maps voxel indices (i, j, k) to scanner RAS millimetres.

DICOM array layout follows nibabel's convention: i = row index, j = column index, k = slice index ordered
along the slice normal (column cosine x row cosine, so that (i, j, k) is right-handed, as in nibabel), so `data[i, j, k]` is `pixel_array[i, j]` of slice k.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path

import numpy as np

ProgressFn = Callable[[float], None]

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
        ValueError: unreadable file, unsupported layout, mixed series, missing slices, inconsistent spacing
            (one line naming the file or folder and the offending value).
        FileNotFoundError: `path` does not exist.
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


def _load_nifti(path: Path, progress: ProgressFn | None, frame: int) -> Volume:
    import nibabel as nib

    try:
        img = nib.load(str(path))
    except Exception as exc:  # nibabel raises several types for corrupt headers
        raise ValueError(f"{path}: not a readable NIfTI file ({exc})") from None
    shape = img.shape
    if progress:
        progress(0.1)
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
    if not np.all(np.isfinite(data)):
        data = np.nan_to_num(data, nan=0.0, posinf=0.0, neginf=0.0)
    if progress:
        progress(1.0)
    return Volume.from_array(data, img.affine, source=str(path))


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


def _load_dicom_files(where: Path, files: list[Path], progress: ProgressFn | None) -> Volume:
    import pydicom
    from pydicom.errors import InvalidDicomError

    slices = []
    skipped = []
    for n, f in enumerate(files):
        try:
            ds = pydicom.dcmread(str(f))
        except (InvalidDicomError, EOFError, OSError):
            skipped.append(f.name)
            continue
        except Exception as exc:  # truncated / malformed elements
            raise ValueError(f"{f}: unreadable DICOM file ({exc.__class__.__name__}: {exc})") from None
        if "PixelData" not in ds:
            skipped.append(f.name)  # DICOMDIR, structured reports, ...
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
