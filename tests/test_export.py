"""DICOM / PNG / TIFF export: every tag reads back, MONOCHROME1 inverts, bytes are reproducible."""

from __future__ import annotations

import json
from datetime import datetime

import numpy as np
import pytest
from typer.testing import CliRunner

from carmcheck.cli import app
from carmcheck.errors import InputError
from carmcheck.synth.export import (
    RF_IMAGE_STORAGE,
    TRANSFER_SYNTAXES,
    AcquisitionTags,
    truth_path,
    write_dicom,
    write_png,
    write_tiff,
    write_truth,
)
from carmcheck.synth.render import RenderTruth

runner = CliRunner()
AT = datetime(2025, 3, 5, 7, 54, 34)


@pytest.fixture(scope="module")
def image() -> np.ndarray:
    """A 12-bit test image with structure, noise, 0 and 4095 (small: DICOM writing is the subject)."""
    rng = np.random.default_rng(11)
    yy, xx = np.mgrid[:256, :320]
    img = 1500 + 800 * np.sin(xx / 17.0) * np.cos(yy / 23.0) + rng.normal(0, 30, (256, 320))
    img[np.hypot(xx - 159.5, yy - 127.5) > 120] = 24  # outside a circular field
    img[10, 10], img[20, 20] = 0, 4095
    return np.clip(np.rint(img), 0, 4095).astype(np.uint16)


def _meta(view="AP", **kw) -> AcquisitionTags:
    base = dict(serial="E0284", view=view, pixel_spacing_mm=0.21, sid_mm=1000.0,
                source_patient_mm=650.0, acquired_at=AT, shutter_centre_px=(159.5, 127.5),
                shutter_radius_px=120.0)
    base.update(kw)
    return AcquisitionTags(**base)


@pytest.mark.parametrize("syntax", list(TRANSFER_SYNTAXES))
@pytest.mark.parametrize("view", ["AP", "LAT"])
def test_every_tag_reads_back(tmp_path, image, syntax, view):
    import pydicom

    p = write_dicom(tmp_path / "x.dcm", image, meta=_meta(view, secondary_angle_deg=-2.5),
                    transfer_syntax=syntax)
    ds = pydicom.dcmread(p)
    assert ds.file_meta.TransferSyntaxUID == TRANSFER_SYNTAXES[syntax]
    assert ds.SOPClassUID == RF_IMAGE_STORAGE == ds.file_meta.MediaStorageSOPClassUID
    assert ds.SOPClassUID.name == "X-Ray Radiofluoroscopic Image Storage"
    assert ds.SOPInstanceUID == ds.file_meta.MediaStorageSOPInstanceUID
    assert ds.Modality == "RF"
    assert ds.Manufacturer == "GE OEC Medical Systems"
    assert ds.ManufacturerModelName == "OEC 9900 Elite"
    assert ds.DeviceSerialNumber == "E0284"
    assert [float(v) for v in ds.ImagerPixelSpacing] == [0.21, 0.21]
    assert float(ds.DistanceSourceToDetector) == 1000.0
    assert float(ds.DistanceSourceToPatient) == 650.0
    assert float(ds.PositionerPrimaryAngle) == (0.0 if view == "AP" else 90.0)
    assert float(ds.PositionerSecondaryAngle) == -2.5
    assert ds.AcquisitionDateTime == "20250305075434"
    assert ds.StudyDate == ds.ContentDate == ds.AcquisitionDate == "20250305"
    assert ds.ContentTime == "075434"
    assert (ds.BitsAllocated, ds.BitsStored, ds.HighBit, ds.PixelRepresentation) == (16, 12, 11, 0)
    assert ds.SamplesPerPixel == 1
    assert (ds.Rows, ds.Columns) == image.shape
    assert ds.PhotometricInterpretation == "MONOCHROME2"
    assert ds.ShutterShape == "CIRCULAR"
    # DICOM: 1-based (row, column); 127.5 + 1 and 159.5 + 1 round half to even
    assert [int(v) for v in ds.CenterOfCircularShutter] == [128, 160]
    assert int(ds.RadiusOfCircularShutter) == 120
    assert ds.FieldOfViewShape == "ROUND"
    assert ds.ViewPosition == view
    np.testing.assert_array_equal(ds.pixel_array, image)
    # no patient identifiers unless asked for: present (type 2) and empty
    assert ds.PatientName == "" and ds.PatientID == "" and ds.PatientBirthDate == ""


def test_monochrome1_stores_the_inverse_and_inverts_back(tmp_path, image):
    import pydicom

    p1 = write_dicom(tmp_path / "m1.dcm", image, meta=_meta(), photometric="MONOCHROME1",
                     transfer_syntax="rle")
    ds = pydicom.dcmread(p1)
    assert ds.PhotometricInterpretation == "MONOCHROME1"
    stored = ds.pixel_array.astype(int)
    np.testing.assert_array_equal(stored, 4095 - image.astype(int))
    # what a viewer displays: MONOCHROME1 mirrored over the range of BitsStored
    np.testing.assert_array_equal((1 << ds.BitsStored) - 1 - stored, image)
    # and carmcheck's own loader gives the same display pixels for both photometrics
    from carmcheck.image.load import load_image

    p2 = write_dicom(tmp_path / "m2.dcm", image, meta=_meta())
    a, b = load_image(p1), load_image(p2)
    np.testing.assert_array_equal(a.pixels, b.pixels)
    np.testing.assert_array_equal(b.pixels, image.astype(np.float32))
    assert a.meta.serial == "E0284" and a.meta.view == "AP" and a.meta.pixel_spacing_mm == 0.21
    assert a.meta.shutter is not None and a.meta.shutter.kind == "circular"


def test_patient_fields_only_when_asked(tmp_path, image):
    import pydicom

    p = write_dicom(tmp_path / "p.dcm", image, meta=_meta(),
                    patient={"PatientName": "DOE^JANE", "PatientID": "MRN123456",
                             "PatientBirthDate": "19700101", "InstitutionName": "St Elsewhere"})
    ds = pydicom.dcmread(p)
    assert str(ds.PatientName) == "DOE^JANE"
    assert ds.PatientID == "MRN123456" and ds.PatientBirthDate == "19700101"
    assert ds.InstitutionName == "St Elsewhere"
    with pytest.raises(InputError, match="patient keyword 'Rows' is not one write_dicom fills"):
        write_dicom(tmp_path / "q.dcm", image, meta=_meta(), patient={"Rows": "1"})


def test_same_image_same_bytes_and_distinct_uids(tmp_path, image):
    import pydicom

    for syntax in TRANSFER_SYNTAXES:
        a = write_dicom(tmp_path / f"a_{syntax}.dcm", image, meta=_meta(), transfer_syntax=syntax)
        b = write_dicom(tmp_path / f"b_{syntax}.dcm", image, meta=_meta(), transfer_syntax=syntax)
        assert a.read_bytes() == b.read_bytes()
    lat = write_dicom(tmp_path / "lat.dcm", image, meta=_meta("LAT"))
    ap = pydicom.dcmread(tmp_path / "a_explicit.dcm")
    ds = pydicom.dcmread(lat)
    assert ds.SOPInstanceUID != ap.SOPInstanceUID and ds.SeriesInstanceUID != ap.SeriesInstanceUID
    assert ds.StudyInstanceUID == ap.StudyInstanceUID  # same unit, same day: one study


def test_bad_images_and_options(tmp_path, image):
    with pytest.raises(InputError, match="exceed 4095"):
        write_dicom(tmp_path / "x.dcm", image.astype(np.int32) * 2, meta=_meta())
    with pytest.raises(InputError, match="2-D"):
        write_png(tmp_path / "x.png", np.zeros((4, 4, 3), np.uint16))
    with pytest.raises(InputError, match="unsupported transfer syntax"):
        write_dicom(tmp_path / "x.dcm", image, meta=_meta(), transfer_syntax="jpeg")


@pytest.mark.parametrize("writer,suffix", [(write_png, ".png"), (write_tiff, ".tif")])
def test_png_tiff_round_trip_16_bit(tmp_path, image, writer, suffix):
    import cv2

    p = writer(tmp_path / f"x{suffix}", image)
    back = cv2.imread(str(p), cv2.IMREAD_UNCHANGED)
    assert back.dtype == np.uint16
    np.testing.assert_array_equal(back, image)


def test_truth_sidecar_path_and_content(tmp_path):
    from carmcheck.synth.fleet import view_pose
    from carmcheck.geometry.projection import intrinsics
    from carmcheck.match.phantom import default_phantom
    from carmcheck.synth.render import RenderSettings, render

    R, t = view_pose("AP")
    r = render(default_phantom(), intrinsics(4800, 63.5, 63.5), R, t, shape=(128, 128),
               settings=RenderSettings(field_radius_px=60), rng=np.random.default_rng(0))
    assert truth_path(tmp_path / "a.dcm") == tmp_path / "a.dcm.truth.json"
    p = write_truth(truth_path(tmp_path / "a.dcm"), r.truth)
    assert RenderTruth.model_validate_json(p.read_text()) == r.truth
    # only a few BBs fit a 128 px image: the truth says which
    assert 0 < sum(b.inside_field for b in r.truth.bbs) < len(r.truth.bbs)


# --- the render command -------------------------------------------------------------------------


@pytest.mark.parametrize("fmt,suffix", [("dicom", ".dcm"), ("png", ".png"), ("tiff", ".tif")])
def test_render_cli_writes_image_and_truth(tmp_path, fmt, suffix):
    out = tmp_path / f"lat{suffix}"
    res = runner.invoke(app, ["render", "--view", "LAT", "--tilt-deg", "2", "0", "1", "--shift-mm",
                              "3", "0", "-2", "--distractors", "1", "--format", fmt, "--serial",
                              "E1272", "--width", "512", "--height", "512", "--field-radius-px",
                              "250", "--out", str(out), "--json"])
    assert res.exit_code == 0, res.stderr
    summary = json.loads(res.stdout)
    assert summary["image"] == str(out) and summary["view"] == "LAT"
    truth = RenderTruth.model_validate_json(truth_path(out).read_text())
    assert truth.view == "LAT" and truth.serial == "E1272" and truth.shape == (512, 512)
    assert summary["bbs_inside_field"] == sum(b.inside_field for b in truth.bbs)
    if fmt == "dicom":
        import pydicom

        ds = pydicom.dcmread(out)
        assert float(ds.PositionerPrimaryAngle) == 90.0 and ds.DeviceSerialNumber == "E1272"
        assert float(ds.DistanceSourceToDetector) == pytest.approx(4850 * 0.21)


@pytest.mark.parametrize(
    "args,message",
    [
        (["--dose", "0"], "Invalid value for '--dose': must be > 0 photons per pixel"),
        (["--distractors", "60"], "Invalid value for '--distractors': valid range is 0..50"),
        (["--distortion-k1", "11"], "Invalid value for '--distortion-k1': valid range is -10..10"),
        (["--f-px", "-5"], "Invalid value for '--f-px': must be > 0 px"),
        (["--format", "png", "--photometric", "MONOCHROME1"],
         "Invalid value for '--photometric': MONOCHROME1 applies to DICOM output only"),
    ],
)
def test_render_cli_usage_errors(tmp_path, args, message):
    res = runner.invoke(app, ["render", *args, "--out", str(tmp_path / "x.dcm")])
    assert res.exit_code == 2
    assert res.stderr == f"carmcheck render: usage error: {message} (see 'carmcheck render --help')\n"
    assert not (tmp_path / "x.dcm").exists()


def test_render_cli_bad_phantom_is_exit_3(tmp_path):
    bad = tmp_path / "bad.json"
    bad.write_text('{"name": "x", "bbs": []}')
    res = runner.invoke(app, ["render", "--phantom", str(bad), "--out", str(tmp_path / "x.dcm")])
    assert res.exit_code == 3
    assert res.stderr == (f"carmcheck: error: phantom file {bad}: field 'bbs': has 0 BBs; at least 6 "
                          "are needed; fix the file (docs/phantom.md)\n")
