"""`breastnav phantom` and `breastnav segment`: round trip phantom -> NIfTI -> MODEL.json, summaries, errors."""

from __future__ import annotations

import json
import re

import nibabel as nib
import numpy as np
import pydicom
import pytest
from pydicom.data import get_testdata_file
from pydicom.uid import generate_uid

from app.cli import main
from mri.model import load_model

SMALL = ["--shape", "160", "160", "112", "--spacing-mm", "1.25"]


@pytest.fixture(scope="module")
def phantom_dir(tmp_path_factory):
    out = tmp_path_factory.mktemp("phantom")
    assert main(["phantom", str(out), "--seed", "3", "--lesions", "2", *SMALL]) == 0
    return out


def test_phantom_writes_scan_and_truth(phantom_dir):
    img = nib.load(phantom_dir / "scan.nii.gz")
    assert img.shape == (160, 160, 112)
    np.testing.assert_allclose(img.header.get_zooms(), [1.25] * 3)
    truth = json.loads((phantom_dir / "truth.json").read_text())
    assert truth["seed"] == 3 and len(truth["markers_mm"]) == 9 and len(truth["lesions"]) == 2
    np.testing.assert_allclose(img.affine, truth["affine"])
    assert {"markers_mm", "marker_radii_mm", "lesions", "body", "seed"} <= set(truth)


def test_segment_round_trip(phantom_dir, tmp_path, capsys):
    model_path = tmp_path / "MODEL.json"
    assert main(["segment", str(phantom_dir / "scan.nii.gz"), "--out", str(model_path), "--json"]) == 0
    captured = capsys.readouterr()
    summary = json.loads(captured.out)
    assert "segment: markers: 9 found" in captured.err
    assert "segment: lesion:" in captured.err
    model = load_model(model_path)
    truth = json.loads((phantom_dir / "truth.json").read_text())
    t = np.asarray(truth["markers_mm"])
    d = np.linalg.norm(t[:, None] - model.markers_mm[None], axis=2)
    assert len(model.markers_mm) == 9 and d.min(axis=1).max() <= 0.2
    for les in truth["lesions"]:
        assert min(np.linalg.norm(m.centroid_mm - les["centroid_mm"]) for m in model.lesions) <= 0.5
    assert model.surface is not None and 0 < len(model.surface.faces) <= 50_000
    assert (tmp_path / "MODEL.surface.ply").is_file()
    assert json.loads(model_path.read_text())["surface"] == "MODEL.surface.ply"
    assert model.provenance["source"].endswith("scan.nii.gz")
    assert model.provenance["segmentation"]["marker_diameter_mm"] == [3.0, 15.0]
    np.testing.assert_allclose(summary["markers_mm"], model.markers_mm, atol=1e-3)
    assert len(summary["lesions"]) == 2


def test_verbose_lists_rejected_candidates(phantom_dir, tmp_path, capsys):
    code = main(["segment", str(phantom_dir / "scan.nii.gz"), "--out", str(tmp_path / "m.json"), "-v",
                 "--no-surface", "--marker-diameter-mm", "3", "9"])  # fmt: skip
    assert code == 0
    err = capsys.readouterr().err
    assert "rejected marker candidate" in err and "too large" in err and "> 9 mm" in err
    truth = json.loads((phantom_dir / "truth.json").read_text())
    found = int(re.search(r"markers: (\d+) found", err).group(1))
    diameters = 2 * np.asarray(truth["marker_radii_mm"])
    # the thresholded diameter is within ~0.5 mm of the true one: markers clearly below 9 mm stay
    assert int(np.sum(diameters < 8.5)) <= found <= int(np.sum(diameters < 9.5)) < 10
    assert load_model(tmp_path / "m.json").surface is None


def test_lesion_seeds_repeatable(phantom_dir, tmp_path, capsys):
    truth = json.loads((phantom_dir / "truth.json").read_text())
    args = ["segment", str(phantom_dir / "scan.nii.gz"), "--out", str(tmp_path / "m.json"), "--no-surface"]
    for les in reversed(truth["lesions"]):  # seed order decides the names
        args += ["--lesion-seed-mm", *[f"{v:.2f}" for v in les["centroid_mm"]]]
    assert main(args) == 0
    model = load_model(tmp_path / "m.json")
    assert [les.name for les in model.lesions] == ["lesion-1", "lesion-2"]
    for got, want in zip(model.lesions, reversed(truth["lesions"]), strict=True):
        assert np.linalg.norm(got.centroid_mm - want["centroid_mm"]) <= 0.5


def one_line_error(capsys) -> str:
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) >= 1 and err[-1].startswith("breastnav: error:"), err
    return err[-1]


def test_bad_inputs_exit_2_with_one_line(phantom_dir, tmp_path, capsys):
    scan = str(phantom_dir / "scan.nii.gz")
    out = str(tmp_path / "m.json")
    # argparse type errors exit via SystemExit(2)
    with pytest.raises(SystemExit) as exc:
        main(["segment", str(tmp_path / "missing.nii.gz"), "--out", out])
    assert exc.value.code == 2
    assert "missing.nii.gz" in one_line_error(capsys)

    junk = tmp_path / "junk.nii.gz"
    junk.write_bytes(b"garbage")
    assert main(["segment", str(junk), "--out", out]) == 2
    line = one_line_error(capsys)
    assert "junk.nii.gz: not a readable NIfTI file" in line

    assert main(["segment", scan, "--out", out, "--lesion-seed-mm", "0", "-999", "0"]) == 2
    assert "lesion seed [0.0, -999.0, 0.0] mm: outside the volume" in one_line_error(capsys)

    assert main(["segment", scan, "--out", out, "--marker-diameter-mm", "9", "4"]) == 2
    assert "marker_diameter_mm: expected (min, max)" in one_line_error(capsys)

    with pytest.raises(SystemExit) as exc:
        main(["segment", scan, "--out", out, "--marker-threshold", "abc"])
    assert exc.value.code == 2
    assert "--marker-threshold" in one_line_error(capsys)

    assert main(["phantom", str(tmp_path / "p"), "--markers", "20"]) == 2
    assert "n_markers: expected 3..12, got 20" in one_line_error(capsys)


def write_dicom_series(volume, folder) -> None:
    """Write a RAS volume (axis-aligned affine) as DICOM slices in LPS, headers derived from MR_small.dcm."""
    src = get_testdata_file("MR_small.dcm")
    uid = generate_uid()
    folder.mkdir()
    sp = volume.spacing_mm
    origin = volume.affine[:3, 3]
    data = np.round(volume.data).astype(np.int16)
    for k in range(volume.shape[2]):
        ds = pydicom.dcmread(src)
        ds.SeriesInstanceUID, ds.SOPInstanceUID = uid, generate_uid()
        # i (rows) runs along RAS +x = LPS -x; j (columns) along RAS +y = LPS -y; k along +z
        ds.ImageOrientationPatient = [0, -1, 0, -1, 0, 0]
        ras = origin + np.array([0.0, 0.0, k * sp[2]])
        ds.ImagePositionPatient = [f"{v:.4f}" for v in ras * [-1, -1, 1]]
        ds.PixelSpacing = [f"{sp[0]:.4f}", f"{sp[1]:.4f}"]
        ds.SliceThickness = f"{sp[2]:.4f}"
        ds.Rows, ds.Columns = volume.shape[0], volume.shape[1]
        ds.PixelRepresentation = 1
        ds.PixelData = np.ascontiguousarray(data[:, :, k]).tobytes()
        ds.InstanceNumber = volume.shape[2] - k
        ds.save_as(folder / f"IMG{(k * 37) % volume.shape[2]:04d}")  # name order is not position order


def test_segment_reads_a_dicom_series_folder(tmp_path, capsys):
    """The phantom exported as a DICOM series (LPS) segments to the same RAS markers as its truth."""
    from mri.phantom import make_phantom

    volume, truth = make_phantom(6, shape=(128, 128, 96), spacing_mm=1.5)
    write_dicom_series(volume, tmp_path / "dicom")
    assert main(["segment", str(tmp_path / "dicom"), "--out", str(tmp_path / "m.json")]) == 0
    err = capsys.readouterr().err
    assert "(128, 128, 96) voxels of [1.5, 1.5, 1.5] mm" in err
    model = load_model(tmp_path / "m.json")
    t = np.asarray(truth["markers_mm"])
    d = np.linalg.norm(t[:, None] - model.markers_mm[None], axis=2)
    assert len(model.markers_mm) == len(t) and d.min(axis=1).max() <= 0.2
    assert np.linalg.norm(model.lesions[0].centroid_mm - truth["lesions"][0]["centroid_mm"]) <= 0.5


def test_no_markers_is_an_error_not_an_empty_model(tmp_path, capsys):
    """pydicom's MR_small.dcm (a head slice) has no skin markers: exit 2, no MODEL.json written."""
    out = tmp_path / "m.json"
    assert main(["segment", get_testdata_file("MR_small.dcm"), "--out", str(out)]) == 2
    line = one_line_error(capsys)
    assert "MR_small.dcm: no skin markers found" in line and "--marker-threshold" in line
    assert not out.exists()
