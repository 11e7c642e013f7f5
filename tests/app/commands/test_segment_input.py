"""`breastnav segment` on damaged scans: one line `breastnav: error: <file>: ...`, exit 2, no traceback.

Each case is a file a user really ends up with (an interrupted copy or download, a wrong extension, an empty
placeholder); the CLI runs as a subprocess with stderr a pipe, as in a script or CI.
"""

from __future__ import annotations

import gzip
import subprocess
import sys
from pathlib import Path

import nibabel as nib
import numpy as np
import pytest
from pydicom.data import get_testdata_file

REPO = Path(__file__).resolve().parents[3]


def _nifti(tmp_path: Path) -> tuple[bytes, bytes]:
    img = nib.Nifti1Image(np.zeros((40, 30, 20), dtype=np.int16), np.eye(4))
    nib.save(img, tmp_path / "ok.nii")
    nib.save(img, tmp_path / "ok.nii.gz")
    return (tmp_path / "ok.nii").read_bytes(), (tmp_path / "ok.nii.gz").read_bytes()


CASES = {
    # name: (bytes from (raw .nii, .nii.gz, a DICOM slice), expected message after "<file>: ")
    "truncated.nii.gz": (
        lambda raw, gz, dcm: gz[: len(gz) // 2],
        "not a readable NIfTI file: cut short: the gzip stream ends before its end marker",
    ),
    "truncated.nii": (
        lambda raw, gz, dcm: raw[: len(raw) // 2],
        "not a readable NIfTI file: cut short: the header's 40x30x20 int16 image needs 48352 bytes, "
        "the file has 24176 (24176 missing)",
    ),
    "garbage.nii.gz": (
        lambda raw, gz, dcm: b"<html>404 not found</html>",
        "not a readable NIfTI file: not gzip-compressed",
    ),
    "empty.nii.gz": (lambda raw, gz, dcm: b"", "not a readable NIfTI file: empty file (0 bytes)"),
    "text.nii.gz": (
        lambda raw, gz, dcm: gzip.compress(b"hello\n" * 100),
        "not a readable NIfTI file: the decompressed data does not start with a NIfTI-1 or NIfTI-2 header",
    ),
    "short_data.nii.gz": (
        lambda raw, gz, dcm: gzip.compress(raw[:-100]),
        "not a readable NIfTI file: cut short: the header's 40x30x20 int16 image needs 48352 bytes, "
        "the decompressed data has 48252 (100 missing)",
    ),
    "slice.dcm": (lambda raw, gz, dcm: dcm[:5000], "cannot decode pixel data"),
    "empty.dcm": (lambda raw, gz, dcm: b"", "empty file (0 bytes)"),
}


@pytest.mark.parametrize("name", sorted(CASES))
def test_damaged_scan_is_one_error_line_exit_2(tmp_path, name):
    raw, gz = _nifti(tmp_path)
    dcm = Path(get_testdata_file("MR_small.dcm")).read_bytes()
    make, expected = CASES[name]
    bad = tmp_path / name
    bad.write_bytes(make(raw, gz, dcm))
    proc = subprocess.run(
        [sys.executable, "-m", "app", "segment", str(bad), "--out", str(tmp_path / "m.json")],
        capture_output=True,
        text=True,
        timeout=120,
        cwd=REPO,
    )
    assert proc.returncode == 2, proc.stderr
    lines = proc.stderr.splitlines()
    assert len(lines) == 1 and lines[0].startswith(f"breastnav: error: {bad}: {expected}"), proc.stderr
    assert "\r" not in proc.stderr and "Traceback" not in proc.stderr, repr(proc.stderr)
    assert proc.stdout == ""
