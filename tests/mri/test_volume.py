"""mri/volume.py on the real files shipped with nibabel and pydicom, and on DICOM series derived from them."""

from __future__ import annotations

import gzip
import logging
import os
import re
import shutil
import subprocess
import sys
import warnings
from pathlib import Path

import nibabel as nib
import numpy as np
import pydicom
import pytest

with warnings.catch_warnings():
    warnings.simplefilter("ignore", UserWarning)  # nibabel.nicom says it is experimental
    from nibabel.nicom import dicomwrappers
from nibabel.testing import data_path as NIB_DATA
from pydicom.data import get_testdata_file
from pydicom.uid import generate_uid

from mri.volume import Volume, load_volume

REPO = Path(__file__).resolve().parents[2]
LPS_TO_RAS = np.diag([-1.0, -1.0, 1.0, 1.0])
MR_SMALL = get_testdata_file("MR_small.dcm")


def nibabel_ras_affine(path: str | Path) -> np.ndarray:
    """nibabel's own (plain, single-slice) DICOM voxel->LPS affine for one slice file, converted to RAS."""
    return LPS_TO_RAS @ dicomwrappers.Wrapper(pydicom.dcmread(str(path))).affine


# ----------------------------------------------------------------------------------------------------- NIfTI


def test_nifti_3d_matches_nibabel():
    path = os.path.join(NIB_DATA, "anatomical.nii")
    vol = load_volume(path)
    img = nib.load(path)
    assert vol.shape == img.shape == (33, 41, 25)
    assert vol.data.dtype == np.float32
    np.testing.assert_allclose(vol.data, img.get_fdata(), rtol=1e-6)
    np.testing.assert_allclose(vol.affine, img.affine)
    np.testing.assert_allclose(vol.spacing_mm, [2, 2, 2])
    assert vol.source == path


def test_nifti_4d_takes_the_requested_frame():
    path = os.path.join(NIB_DATA, "example4d.nii.gz")
    img = nib.load(path)
    v0, v1 = load_volume(path), load_volume(path, frame=1)
    assert v0.shape == (128, 96, 24)
    np.testing.assert_allclose(v0.data, img.get_fdata()[..., 0], rtol=1e-6)
    np.testing.assert_allclose(v1.data, img.get_fdata()[..., 1], rtol=1e-6)
    np.testing.assert_allclose(v0.spacing_mm, [2.0, 2.0, 2.2], atol=1e-5)
    with pytest.raises(ValueError, match=r"example4d\.nii\.gz: frame must be 0\.\.1 .* got 2"):
        load_volume(path, frame=2)


def test_nifti2_and_progress_callback():
    seen = []
    vol = load_volume(os.path.join(NIB_DATA, "example_nifti2.nii.gz"), seen.append)
    assert vol.shape == (32, 20, 12)
    assert seen and seen[-1] == 1.0


def test_corrupt_nifti_is_a_one_line_error(tmp_path):
    bad = tmp_path / "broken.nii.gz"
    bad.write_bytes(b"not gzip at all")
    with pytest.raises(ValueError, match=r"broken\.nii\.gz: not a readable NIfTI file: not gzip-compressed"):
        load_volume(bad)


def test_missing_path_and_unknown_file(tmp_path):
    with pytest.raises(FileNotFoundError, match="nope.nii"):
        load_volume(tmp_path / "nope.nii")
    txt = tmp_path / "notes.txt"
    txt.write_text("hello")
    with pytest.raises(ValueError, match=r"notes\.txt: not a DICOM image file"):
        load_volume(txt)


# ----------------------------------------------------------------------------------------------------- DICOM


def test_single_dicom_slice_matches_nibabel_affine_and_pixels():
    vol = load_volume(MR_SMALL)
    ds = pydicom.dcmread(MR_SMALL)
    assert vol.shape == (64, 64, 1)
    np.testing.assert_array_equal(vol.data[:, :, 0], ds.pixel_array.astype(np.float32))
    np.testing.assert_allclose(vol.affine, nibabel_ras_affine(MR_SMALL), atol=1e-6)
    # LPS -> RAS: the first voxel sits at (-x, -y, z) of ImagePositionPatient
    ipp = np.array([float(v) for v in ds.ImagePositionPatient])
    np.testing.assert_allclose(vol.voxel_to_mm([0, 0, 0]), ipp * [-1, -1, 1], atol=1e-6)


def test_siemens_mosaic_is_rejected(tmp_path):
    """nibabel's 0.dcm / 1.dcm are real Siemens MOSAIC slices: tiled images we must not misplace."""
    folder = tmp_path / "mosaic"
    folder.mkdir()
    shutil.copy(os.path.join(NIB_DATA, "0.dcm"), folder / "0.dcm")
    with pytest.raises(ValueError, match=r"0\.dcm: Siemens MOSAIC slice .* not supported"):
        load_volume(folder)


def test_real_two_slice_series_sorted_by_position_not_name(tmp_path):
    """nibabel's 0.dcm / 1.dcm (one real Siemens series, slices 3 mm apart along a tilted normal), with the
    MOSAIC flag removed so that they read as two plain slices."""
    folder = tmp_path / "series"
    folder.mkdir()
    for src, dst in (("1.dcm", "a.dcm"), ("0.dcm", "b.dcm")):  # name order opposite to position order
        ds = pydicom.dcmread(os.path.join(NIB_DATA, src))
        ds.ImageType = [v for v in ds.ImageType if v.upper() != "MOSAIC"]
        ds.save_as(folder / dst)
    (folder / "README").write_text("not dicom: skipped")
    vol = load_volume(folder)
    assert vol.shape == (256, 256, 2)
    # nibabel's slice_indicator (position along its slice normal) decides the order
    indicator = {
        n: dicomwrappers.Wrapper(pydicom.dcmread(folder / n)).slice_indicator for n in ("a.dcm", "b.dcm")
    }
    order = sorted(indicator, key=indicator.get)
    assert order == ["a.dcm", "b.dcm"]  # 1.dcm lies lower along the (inferior-pointing) normal
    first = pydicom.dcmread(folder / order[0])
    np.testing.assert_array_equal(vol.data[:, :, 0], first.pixel_array.astype(np.float32))
    for k, name in enumerate(order):
        ref = nibabel_ras_affine(folder / name)
        for ij in ([0, 0], [255, 0], [0, 255], [100, 37]):
            # the scanner moved the table 3 mm in z while the normal is tilted 0.3 deg: the second slice sits
            # 0.016 mm off the normal line, which one affine cannot represent
            np.testing.assert_allclose(vol.voxel_to_mm([*ij, k]), (ref @ [*ij, 0, 1])[:3], atol=0.02)
    assert vol.spacing_mm[2] == pytest.approx(3.0, abs=1e-3)


def write_series(
    folder: Path, n: int, *, dz: float = 0.8, oblique_deg: float = 20.0, seed: int = 0
) -> list[Path]:
    """Slices derived from pydicom's MR_small.dcm: an oblique stack, shuffled names and instance numbers,
    each slice's pixels offset by 100 * k so its place in the volume is checkable."""
    rng = np.random.default_rng(seed)
    base = pydicom.dcmread(MR_SMALL)
    a = np.radians(oblique_deg)
    row = np.array([np.cos(a), 0.0, np.sin(a)])
    col = np.array([0.0, 1.0, 0.0])
    normal = np.cross(col, row)  # nibabel / breastnav slice order: col x row
    origin = np.array([float(v) for v in base.ImagePositionPatient])
    series_uid = generate_uid()
    folder.mkdir(parents=True, exist_ok=True)
    names = rng.permutation(n)
    paths = []
    for k in range(n):
        ds = pydicom.dcmread(MR_SMALL)
        ds.ImageOrientationPatient = [f"{v:.6f}" for v in (*row, *col)]
        ds.ImagePositionPatient = [f"{v:.4f}" for v in origin + k * dz * normal]
        ds.SeriesInstanceUID = series_uid
        ds.SOPInstanceUID = generate_uid()
        ds.InstanceNumber = int(names[k]) + 1
        px = ds.pixel_array.astype(np.int16) + np.int16(100 * k)
        ds.PixelData = px.tobytes()
        path = folder / f"IM{names[k]:04d}.dcm"
        ds.save_as(path)
        paths.append(path)
    return paths  # in position order


def test_derived_oblique_series_sorted_and_affine_agrees_with_nibabel(tmp_path):
    paths = write_series(tmp_path / "s", 7)
    vol = load_volume(tmp_path / "s")
    assert vol.shape == (64, 64, 7)
    base = pydicom.dcmread(MR_SMALL).pixel_array.astype(np.float32)
    for k, path in enumerate(paths):
        np.testing.assert_array_equal(vol.data[:, :, k], base + 100 * k)
        ref = nibabel_ras_affine(path)
        for ij in ([0, 0], [63, 0], [0, 63], [17, 40]):
            np.testing.assert_allclose(vol.voxel_to_mm([*ij, k]), (ref @ [*ij, 0, 1])[:3], atol=1e-3)
    np.testing.assert_allclose(vol.spacing_mm, [0.3125, 0.3125, 0.8], atol=1e-4)
    assert np.linalg.det(vol.affine[:3, :3]) > 0  # (i, j, k) right-handed; LPS -> RAS is a rotation (det +1)
    np.testing.assert_allclose(vol.mm_to_voxel(vol.voxel_to_mm([[3, 4, 5]])), [[3, 4, 5]], atol=1e-9)


def test_progress_reaches_one_on_a_series(tmp_path):
    write_series(tmp_path / "s", 3)
    seen = []
    load_volume(tmp_path / "s", seen.append)
    assert seen == sorted(seen) and seen[-1] == pytest.approx(1.0)


def test_missing_slice_is_named(tmp_path):
    paths = write_series(tmp_path / "s", 6)
    paths[3].unlink()
    with pytest.raises(
        ValueError,
        match=rf"1 missing slice\(s\): gap of 1\.600 mm .* between {paths[2].name} and {paths[4].name}",
    ):
        load_volume(tmp_path / "s")


def test_inconsistent_spacing_is_named(tmp_path):
    paths = write_series(tmp_path / "s", 5)
    ds = pydicom.dcmread(paths[4])
    ipp = np.array([float(v) for v in ds.ImagePositionPatient])
    ds.ImagePositionPatient = [
        f"{v:.4f}" for v in ipp + 0.4 * np.cross([0, 1, 0], [np.cos(0.349), 0, np.sin(0.349)])
    ]
    ds.save_as(paths[4])
    with pytest.raises(ValueError, match=r"inconsistent slice spacing, expected 0\.800 mm, got 1\.200 mm"):
        load_volume(tmp_path / "s")


def test_mixed_series_rejected(tmp_path):
    write_series(tmp_path / "s", 4, seed=1)
    other = write_series(tmp_path / "t", 2, seed=2)
    for p in other:
        shutil.copy(p, tmp_path / "s" / f"other_{p.name}")
    with pytest.raises(
        ValueError, match=r"mixed DICOM series, expected one SeriesInstanceUID, got 2: .*\(4 files.*\(2 files"
    ):
        load_volume(tmp_path / "s")


def test_duplicate_slice_position_rejected(tmp_path):
    paths = write_series(tmp_path / "s", 4)
    ds = pydicom.dcmread(paths[1])
    ds.SOPInstanceUID = generate_uid()
    ds.save_as(tmp_path / "s" / "copy.dcm")
    with pytest.raises(ValueError, match="two slices at the same position"):
        load_volume(tmp_path / "s")


def test_orientation_mismatch_rejected(tmp_path):
    paths = write_series(tmp_path / "s", 3)
    ds = pydicom.dcmread(paths[2])
    ds.ImageOrientationPatient = ["1", "0", "0", "0", "1", "0"]
    ds.save_as(paths[2])
    with pytest.raises(ValueError, match=rf"{paths[2].name}: ImageOrientationPatient .* differs"):
        load_volume(tmp_path / "s")


def test_slice_without_position_rejected(tmp_path):
    paths = write_series(tmp_path / "s", 3)
    ds = pydicom.dcmread(paths[0])
    del ds.ImagePositionPatient
    ds.save_as(paths[0])
    with pytest.raises(ValueError, match=rf"{paths[0].name}: DICOM slice has no ImagePositionPatient"):
        load_volume(tmp_path / "s")


def test_empty_and_non_dicom_folders(tmp_path):
    (tmp_path / "empty").mkdir()
    with pytest.raises(ValueError, match="empty: folder is empty"):
        load_volume(tmp_path / "empty")
    (tmp_path / "nested" / "series1").mkdir(parents=True)
    with pytest.raises(
        ValueError,
        match=r"nested: folder is empty, .* \(subfolders are not searched: give one of \['series1'\]",
    ):
        load_volume(tmp_path / "nested")
    (tmp_path / "junk").mkdir()
    (tmp_path / "junk" / "a.txt").write_text("x")
    with pytest.raises(ValueError, match=r"junk: no DICOM image files found \(looked at 1 files\)"):
        load_volume(tmp_path / "junk")


def test_volume_validates_its_fields():
    with pytest.raises(ValueError, match=r"\(I, J, K\) array, got shape \(4, 4\)"):
        Volume(np.zeros((4, 4)), np.eye(4), np.ones(3))
    with pytest.raises(ValueError, match="singular"):
        Volume(np.zeros((2, 2, 2)), np.zeros((4, 4)), np.ones(3))
    with pytest.raises(ValueError, match="spacing_mm must be 3 positive"):
        Volume(np.zeros((2, 2, 2)), np.eye(4), [1, 0, 1])


# ------------------------------------------------------------------------- what real files do to a loader


def write_3t_series(folder: Path, n: int) -> None:
    """A series as a clinical 3T scanner writes it: every UID has a leading-zero component ("0123"), which
    pydicom calls non-conformant (and warns about twice per value: a warning and a log record)."""
    folder.mkdir(parents=True)
    base = pydicom.dcmread(MR_SMALL)
    z0 = float(base.ImagePositionPatient[2])
    for k in range(n):
        ds = pydicom.dcmread(MR_SMALL)
        ds.SeriesInstanceUID = "1.2.840.0123.4"
        ds.SOPInstanceUID = f"1.2.840.0123.4.{k + 1}"
        ds.ImagePositionPatient = [base.ImagePositionPatient[0], base.ImagePositionPatient[1], z0 + k]
        ds.save_as(folder / f"IM{k:04d}.dcm", enforce_file_format=True)


def test_non_conformant_uids_are_one_summary_line_per_load(tmp_path, caplog, capfd):
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")  # writing the files warns too; only the load is under test
        write_3t_series(tmp_path / "s", 12)
    (tmp_path / "s" / "README").write_text("not DICOM")
    caplog.clear()  # pydicom logged while the files were written
    with warnings.catch_warnings(record=True) as leaked:
        warnings.simplefilter("always")
        with caplog.at_level(logging.INFO):
            vol = load_volume(tmp_path / "s")
    assert vol.shape == (64, 64, 12)
    assert [str(w.message) for w in leaked] == []  # no warning escapes the load
    assert capfd.readouterr().err == ""
    lines = [r.getMessage() for r in caplog.records]
    assert not [m for m in lines if "Invalid value" in m], lines  # pydicom's own records are not passed on
    uid_lines = [r for r in caplog.records if "UID" in r.getMessage()]
    assert len(uid_lines) == 1, lines
    assert uid_lines[0].levelno == logging.WARNING and uid_lines[0].name == "mri.volume"
    assert re.fullmatch(
        r".*s: 12 files: UID not conformant \(leading zero\), ignored \(first: IM0000\.dcm '1\.2\.840\.0123\.4'\)",
        uid_lines[0].getMessage(),
    ), uid_lines[0].getMessage()
    skipped = [m for m in lines if "skipped" in m]
    assert skipped == [f"{tmp_path / 's'}: 1 file: not DICOM, skipped (first: README)"], lines


def test_cli_log_of_a_3t_series_has_one_warning_line(tmp_path):
    """Through `breastnav segment`, whose logging is set up as for a user: one line for the whole series."""
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        write_3t_series(tmp_path / "s", 8)
    proc = subprocess.run(
        [sys.executable, "-m", "app", "segment", str(tmp_path / "s"), "--out", str(tmp_path / "m.json")],
        capture_output=True,
        text=True,
        timeout=120,
        cwd=REPO,
    )
    uid = [line for line in proc.stderr.splitlines() if "UID" in line]
    assert len(uid) == 1 and "8 files: UID not conformant (leading zero), ignored" in uid[0], proc.stderr
    assert "Invalid value for VR" not in proc.stderr and "UserWarning" not in proc.stderr, proc.stderr


BAD_NIFTI = {
    "truncated.nii.gz": (
        lambda raw, gz: gz[: len(gz) // 2],
        r"cut short: the gzip stream ends before its end",
    ),
    "truncated.nii": (
        lambda raw, gz: raw[: len(raw) // 2],
        r"cut short: the header's 40x30x20 int16 image needs",
    ),
    "header_only.nii": (
        lambda raw, gz: raw[:200],
        r"cut short: the file is 200 bytes, less than a NIfTI header",
    ),
    "garbage.nii.gz": (lambda raw, gz: b"not gzip at all", r"not gzip-compressed, as a \.nii\.gz must be"),
    "garbage.nii": (
        lambda raw, gz: b"not NIfTI " * 100,
        r"the file does not start with a NIfTI-1 or NIfTI-2 header",
    ),
    "empty.nii.gz": (lambda raw, gz: b"", r"empty file \(0 bytes\)"),
    "empty.nii": (lambda raw, gz: b"", r"empty file \(0 bytes\)"),
    "text.nii.gz": (
        lambda raw, gz: gzip.compress(b"hello " * 100),
        r"the decompressed data does not start with a NIfTI-1",
    ),
    "short_data.nii.gz": (
        lambda raw, gz: gzip.compress(raw[:-1000]),
        r"cut short: .* needs 48352 bytes, the decompressed data has 47352 \(1000 missing\)",
    ),
    "bad_crc.nii.gz": (lambda raw, gz: gz[:-8] + bytes(8), r"corrupt gzip data \(CRC check failed"),
    "plain.nii.gz": (
        lambda raw, gz: raw,
        r"it is an uncompressed NIfTI image named \.gz: rename it to \.nii",
    ),
}


def _nifti_bytes(tmp_path: Path) -> tuple[bytes, bytes]:
    img = nib.Nifti1Image(np.arange(40 * 30 * 20, dtype=np.int16).reshape(40, 30, 20), np.eye(4))
    nib.save(img, tmp_path / "ok.nii")
    nib.save(img, tmp_path / "ok.nii.gz")
    return (tmp_path / "ok.nii").read_bytes(), (tmp_path / "ok.nii.gz").read_bytes()


@pytest.mark.parametrize("name", sorted(BAD_NIFTI))
def test_damaged_nifti_is_a_one_line_value_error_naming_the_file(tmp_path, name):
    raw, gz = _nifti_bytes(tmp_path)
    make, pattern = BAD_NIFTI[name]
    bad = tmp_path / name
    bad.write_bytes(make(raw, gz))
    with pytest.raises(
        ValueError, match=re.escape(str(bad)) + ": not a readable NIfTI file: " + pattern
    ) as info:
        load_volume(bad)
    assert "\n" not in str(info.value)
    assert load_volume(tmp_path / "ok.nii.gz").shape == (40, 30, 20)  # the intact file still loads


BAD_DICOM = {
    "empty": (lambda raw: b"", r"empty file \(0 bytes\)"),
    "header_cut": (
        lambda raw: raw[:1000],
        r"DICOM image file without pixel data: cut short\? \(1000 bytes\)",
    ),
    "pixels_cut": (lambda raw: raw[:5000], r"cannot decode pixel data \(ValueError: The number of bytes"),
}


@pytest.mark.parametrize("name", sorted(BAD_DICOM))
def test_damaged_dicom_slice_in_a_series_is_named(tmp_path, name):
    """A slice cut short (an interrupted copy) is an error, not a silently thinner volume."""
    bad = write_series(tmp_path / "s", 4)[1]
    make, pattern = BAD_DICOM[name]
    bad.write_bytes(make(bad.read_bytes()))
    with pytest.raises(ValueError, match=re.escape(str(bad)) + ": " + pattern):
        load_volume(tmp_path / "s")
    with pytest.raises(ValueError, match=re.escape(str(bad)) + ": " + pattern):
        load_volume(bad)
