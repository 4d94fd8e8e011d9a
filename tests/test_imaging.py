"""Image loading: DICOM tags and pixel transforms, raster formats, errors, and fuzzing."""

from __future__ import annotations

import io
from datetime import datetime
from pathlib import Path

import cv2
import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st
from pydicom.dataset import Dataset, FileMetaDataset
from pydicom.encaps import encapsulate
from pydicom.uid import ExplicitVRLittleEndian, HTJ2KLossless, generate_uid

from carmcheck.errors import InputError
from carmcheck.image.load import (
    DEFAULT_F_PX,
    ImageMeta,
    LoadedImage,
    approximate_K,
    load_image,
    view_from_angles,
)

PATIENT = {"PatientName": "Doe^Jane", "PatientID": "MRN-123456", "PatientBirthDate": "19700101"}


def make_dicom(path: Path, arr: np.ndarray, *, photometric="MONOCHROME2", ts=ExplicitVRLittleEndian,
               bits_stored=12, pixel_data: bytes | None = None, **tags) -> Path:
    """Write a small XRF DICOM with patient tags (which must never come out)."""
    fm = FileMetaDataset()
    fm.TransferSyntaxUID = ts
    fm.MediaStorageSOPClassUID = "1.2.840.10008.5.1.4.1.1.12.2"
    fm.MediaStorageSOPInstanceUID = generate_uid()
    ds = Dataset()
    ds.file_meta = fm
    for k, v in PATIENT.items():
        setattr(ds, k, v)
    ds.Modality = "RF"
    ds.Rows, ds.Columns = arr.shape[-2:]
    ds.SamplesPerPixel = 1
    ds.PhotometricInterpretation = photometric
    ds.BitsAllocated = 16
    ds.BitsStored = bits_stored
    ds.HighBit = bits_stored - 1
    ds.PixelRepresentation = 0
    if arr.ndim == 3:
        ds.NumberOfFrames = arr.shape[0]
    for k, v in tags.items():
        setattr(ds, k, v)
    if pixel_data is not None:
        ds.PixelData = pixel_data
        ds["PixelData"].VR = "OB"
    else:
        ds.PixelData = arr.astype(np.uint16).tobytes()
    ds.save_as(path, enforce_file_format=True)
    return path


@pytest.fixture
def ramp() -> np.ndarray:
    return (np.arange(96 * 80).reshape(80, 96) % 4000).astype(np.uint16)


# --- DICOM ------------------------------------------------------------------------------------


def test_dicom_tags_and_modality_lut(tmp_path, ramp):
    p = make_dicom(
        tmp_path / "a.dcm", ramp, RescaleSlope=2, RescaleIntercept=-10, ImagerPixelSpacing=[0.21, 0.21],
        PixelSpacing=[0.14, 0.14], DistanceSourceToDetector=1008, DistanceSourceToPatient=650,
        PositionerPrimaryAngle=88.0, PositionerSecondaryAngle=3.0, DeviceSerialNumber="E0284",
        Manufacturer="GE OEC", ManufacturerModelName="9900 Elite", AcquisitionDate="20250102",
        AcquisitionTime="101112.5", ShutterShape="CIRCULAR", CenterOfCircularShutter=[41, 49],
        RadiusOfCircularShutter=38,
    )
    im = load_image(p)
    assert isinstance(im, LoadedImage)
    assert im.pixels.dtype == np.float32 and im.pixels.shape == (80, 96)
    np.testing.assert_array_equal(im.pixels, ramp.astype(np.float32) * 2 - 10)
    m = im.meta
    assert (m.format, m.shape, m.bits, m.photometric, m.frames) == ("dicom", (80, 96), 12, "MONOCHROME2", 1)
    assert m.pixel_spacing_mm == pytest.approx(0.21)  # ImagerPixelSpacing, not PixelSpacing
    assert (m.sid_mm, m.source_patient_mm, m.serial, m.view) == (1008.0, 650.0, "E0284", "LAT")
    assert (m.manufacturer, m.model, m.modality) == ("GE OEC", "9900 Elite", "RF")
    assert m.acquired_at == datetime(2025, 1, 2, 10, 11, 12, 500000)
    assert m.shutter is not None and m.shutter.kind == "circular"
    assert m.shutter.centre_xy == (48.0, 40.0) and m.shutter.radius_px == 38.0  # 1-based (row, col)
    import hashlib

    assert m.sha256 == hashlib.sha256(p.read_bytes()).hexdigest()


def test_no_patient_identifier_reaches_the_model(tmp_path, ramp):
    im = load_image(make_dicom(tmp_path / "a.dcm", ramp, DeviceSerialNumber="E1"))
    text = im.meta.model_dump_json()
    for v in PATIENT.values():
        assert v not in text
    assert not any("patient" in k.lower() for k in ImageMeta.model_fields if k != "source_patient_mm")


def test_pixel_spacing_alone_is_never_used(tmp_path, ramp):
    im = load_image(make_dicom(tmp_path / "a.dcm", ramp, PixelSpacing=[0.14, 0.14]))
    assert im.meta.pixel_spacing_mm is None
    assert any("only PixelSpacing" in n and "--pixel-spacing" in n for n in im.meta.notes)


def test_missing_tags_are_empty_with_notes(tmp_path, ramp):
    m = load_image(make_dicom(tmp_path / "a.dcm", ramp)).meta
    assert (m.pixel_spacing_mm, m.sid_mm, m.primary_angle_deg, m.view, m.acquired_at, m.shutter) == (
        None, None, None, None, None, None)
    assert any("--view" in n for n in m.notes) and any("--pixel-spacing" in n for n in m.notes)


def test_a_serial_with_control_characters_is_left_empty_never_echoed(tmp_path, ramp):
    # an escape sequence in a tag would act on the terminal that prints it
    m = load_image(make_dicom(tmp_path / "a.dcm", ramp, DeviceSerialNumber="E02\x1b[2J84",
                              Manufacturer="GE\x07")).meta
    assert m.serial is None and m.manufacturer is None
    assert "DeviceSerialNumber holds control characters; left empty (pass --serial if a command needs it)" in m.notes
    assert "Manufacturer holds control characters; left empty" in m.notes
    assert not any("\x1b" in n or "\x07" in n for n in m.notes)
    # pydicom's own warning about the escape is a note, not a stderr line
    assert any(n.startswith("pydicom reported 1 problem(s) decoding the header") for n in m.notes)
    # DICOM's own padding is not a control character
    m = load_image(make_dicom(tmp_path / "b.dcm", ramp, DeviceSerialNumber="E0284\x00")).meta
    assert m.serial == "E0284"


def test_monochrome1_is_mirrored_to_display_order(tmp_path, ramp):
    im = load_image(make_dicom(tmp_path / "m1.dcm", ramp, photometric="MONOCHROME1"))
    np.testing.assert_array_equal(im.pixels, 4095.0 - ramp.astype(np.float32))
    assert im.meta.photometric == "MONOCHROME1"


def test_multiframe_first_frame_unless_asked(tmp_path, ramp):
    frames = np.stack([ramp, ramp + 1, ramp + 2])
    p = make_dicom(tmp_path / "mf.dcm", frames)
    np.testing.assert_array_equal(load_image(p).pixels, ramp)
    im2 = load_image(p, frame=2)
    np.testing.assert_array_equal(im2.pixels, ramp + 2)
    assert (im2.meta.frames, im2.meta.frame) == (3, 2)
    with pytest.raises(InputError) as e:
        load_image(p, frame=3)
    assert str(e.value) == f"{p} has 3 frames; frame 3 does not exist; pass --frame between 0 and 2"


@pytest.mark.parametrize(
    "primary, secondary, view",
    [(0, 0, "AP"), (180, 0, "AP"), (-175, 0, "AP"), (19, 0, "AP"), (90, 0, "LAT"), (-90, 5, "LAT"),
     (270, 0, "LAT"), (45, 0, None), (0, 30, None), (None, None, None)],
)
def test_view_from_angles(primary, secondary, view):
    assert view_from_angles(primary, secondary) == view


# --- raster formats ---------------------------------------------------------------------------


def test_png_8_and_16_bit_and_colour(tmp_path, ramp):
    cv2.imwrite(str(tmp_path / "a16.png"), ramp)
    im = load_image(tmp_path / "a16.png")
    np.testing.assert_array_equal(im.pixels, ramp)
    assert (im.meta.format, im.meta.bits, im.meta.pixel_spacing_mm) == ("png", 16, None)
    a8 = (ramp % 256).astype(np.uint8)
    cv2.imwrite(str(tmp_path / "a8.png"), a8)
    assert load_image(tmp_path / "a8.png").meta.bits == 8
    # grey stored as colour comes back exactly; true colour is converted to luminance
    cv2.imwrite(str(tmp_path / "c.png"), np.dstack([a8, a8, a8]))
    np.testing.assert_array_equal(load_image(tmp_path / "c.png").pixels, a8)
    bgr = np.dstack([np.full_like(a8, 10), np.full_like(a8, 20), np.full_like(a8, 30)])
    cv2.imwrite(str(tmp_path / "rgb.png"), bgr)
    assert load_image(tmp_path / "rgb.png").pixels[0, 0] == pytest.approx(0.114 * 10 + 0.587 * 20 + 0.299 * 30, abs=1e-4)


def test_palette_png(tmp_path):
    PIL = pytest.importorskip("PIL.Image")
    a = (np.arange(80 * 80).reshape(80, 80) % 200).astype(np.uint8)
    img = PIL.fromarray(a, mode="L").convert("P")
    img.save(tmp_path / "p.png")
    im = load_image(tmp_path / "p.png")
    assert im.pixels.shape == (80, 80)
    np.testing.assert_allclose(im.pixels, a, atol=1.0)


def test_tiff_pages_and_bmp(tmp_path, ramp):
    ok, buf = cv2.imencodemulti(".tiff", [ramp, ramp + 7])
    assert ok
    (tmp_path / "m.tif").write_bytes(buf.tobytes())
    assert load_image(tmp_path / "m.tif").meta.frames == 2
    np.testing.assert_array_equal(load_image(tmp_path / "m.tif", frame=1).pixels, ramp + 7)
    cv2.imwrite(str(tmp_path / "a.bmp"), (ramp % 256).astype(np.uint8))
    assert load_image(tmp_path / "a.bmp").meta.format == "bmp"


# --- errors: one line, exact ------------------------------------------------------------------


def _err(path, **kw) -> str:
    with pytest.raises(InputError) as e:
        load_image(path, **kw)
    s = str(e.value)
    assert "\n" not in s
    return s


def test_error_messages(tmp_path, ramp):
    assert _err(tmp_path / "nope.png") == f"image file {tmp_path / 'nope.png'} does not exist; check the path"
    assert _err(tmp_path) == f"{tmp_path} is a directory, not an image file; pass an image file"
    (tmp_path / "notes.txt").write_text("hello, not an image\n")
    assert _err(tmp_path / "notes.txt") == (
        f"{tmp_path / 'notes.txt'} is not an image carmcheck can read; pass a DICOM, PNG, TIFF or BMP file")
    (tmp_path / "fake.dcm").write_bytes(b"\x00" * 50 + b"hello")
    assert _err(tmp_path / "fake.dcm") == (
        f"{tmp_path / 'fake.dcm'} is named like a DICOM file but is not DICOM (no 'DICM' marker); "
        "export the image again as DICOM, PNG or TIFF")
    cv2.imwrite(str(tmp_path / "one.png"), np.zeros((1, 1), np.uint8))
    assert _err(tmp_path / "one.png") == (
        f"{tmp_path / 'one.png'} is only 1 x 1 pixels; carmcheck needs at least 64 x 64; "
        "pass the full-resolution image")
    good = make_dicom(tmp_path / "good.dcm", ramp).read_bytes()
    (tmp_path / "trunc.dcm").write_bytes(good[: len(good) - 4000])
    assert _err(tmp_path / "trunc.dcm") == (
        f"DICOM file {tmp_path / 'trunc.dcm'} is corrupt or truncated (pixel data has 11360 of the "
        "15360 bytes the header announces); export or copy the file again")
    png = (tmp_path / "one.png").read_bytes()
    cv2.imwrite(str(tmp_path / "big.png"), ramp)
    (tmp_path / "cut.png").write_bytes((tmp_path / "big.png").read_bytes()[:200])
    assert png and _err(tmp_path / "cut.png") == (
        f"{tmp_path / 'cut.png'} looks like a PNG file but cannot be decoded (corrupt or truncated); "
        "export the image again")


def test_dicom_without_pixel_data(tmp_path):
    fm = FileMetaDataset()
    fm.TransferSyntaxUID = ExplicitVRLittleEndian
    fm.MediaStorageSOPClassUID = "1.2.840.10008.5.1.4.1.1.88.11"
    fm.MediaStorageSOPInstanceUID = generate_uid()
    ds = Dataset()
    ds.file_meta = fm
    ds.Modality = "SR"
    p = tmp_path / "sr.dcm"
    ds.save_as(p, enforce_file_format=True)
    assert _err(p) == (
        f"DICOM file {p} has no pixel data (it may be a report, a structured document or a "
        "header-only export); export the image itself")


@pytest.mark.parametrize(
    "ts, pkgs",
    # JPEG and JPEG-LS decode with pylibjpeg-libjpeg (a dependency); HTJ2K's plugin is optional
    [(HTJ2KLossless, "pylibjpeg pylibjpeg-openjpeg")],
)
def test_compressed_without_decoder_names_the_package(tmp_path, ramp, ts, pkgs):
    from pydicom.pixels import get_decoder

    if get_decoder(ts).is_available:
        pytest.skip(f"a decoder for {ts.name} is installed here")
    p = make_dicom(tmp_path / "c.dcm", ramp, ts=ts, pixel_data=encapsulate([b"\xff\xd8" + b"\0" * 64]))
    assert _err(p) == (
        f"DICOM file {p} is compressed as {ts.name} and no decoder for it is installed; "
        f"install one: pip install {pkgs}")


# --- approximate K -----------------------------------------------------------------------------


def _meta(**kw) -> ImageMeta:
    base = dict(path="x", sha256="0" * 64, format="dicom", shape=(1024, 1024), bits=12, photometric="MONOCHROME2")
    base.update(kw)
    return ImageMeta(**base)


def test_approximate_K():
    K = approximate_K(_meta())
    np.testing.assert_allclose(K, [[DEFAULT_F_PX, 0, 511.5], [0, DEFAULT_F_PX, 511.5], [0, 0, 1]])
    assert approximate_K(_meta(sid_mm=1000.0, pixel_spacing_mm=0.2))[0, 0] == pytest.approx(5000.0)
    assert approximate_K(_meta(sid_mm=1000.0, pixel_spacing_mm=0.2), pixel_spacing_mm=0.25)[0, 0] == pytest.approx(4000.0)
    # an untagged half-size export spans the same detector: half the focal length in pixels
    K512 = approximate_K(_meta(shape=(512, 640)))
    assert K512[0, 0] == pytest.approx(DEFAULT_F_PX * 640 / 1024)
    assert (K512[0, 2], K512[1, 2]) == (319.5, 255.5)
    assert np.array_equal(approximate_K(None, (100, 200)), approximate_K(_meta(shape=(100, 200))))


# --- fuzzing: only a LoadedImage or an InputError may come out ----------------------------------


def _outcome(path: Path) -> None:
    try:
        out = load_image(path)
    except InputError as exc:
        assert "\n" not in str(exc)
        return
    assert isinstance(out, LoadedImage) and out.pixels.ndim == 2


@settings(max_examples=60, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture])
@given(data=st.binary(min_size=0, max_size=3000), suffix=st.sampled_from([".dcm", ".png", ".tif", ""]))
def test_random_bytes_give_an_image_or_an_input_error(tmp_path, data, suffix):
    p = tmp_path / f"f{suffix}"
    p.write_bytes(data)
    _outcome(p)


_SEEDS: dict[str, bytes] = {}


def _seed_files(tmp: Path) -> dict[str, bytes]:
    if not _SEEDS:
        a = (np.arange(64 * 64).reshape(64, 64) % 4096).astype(np.uint16)
        _SEEDS["dcm"] = make_dicom(tmp / "s.dcm", a, ImagerPixelSpacing=[0.2, 0.2]).read_bytes()
        _SEEDS["png"] = cv2.imencode(".png", a)[1].tobytes()
        _SEEDS["tif"] = cv2.imencode(".tiff", a)[1].tobytes()
    return _SEEDS


@settings(max_examples=80, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture])
@given(kind=st.sampled_from(["dcm", "png", "tif"]), cut=st.floats(0, 1),
       flips=st.lists(st.tuples(st.floats(0, 1), st.integers(0, 255)), max_size=8))
def test_damaged_valid_files_give_an_image_or_an_input_error(tmp_path, kind, cut, flips):
    raw = bytearray(_seed_files(tmp_path)[kind])
    for pos, val in flips:
        raw[int(pos * (len(raw) - 1))] = val
    raw = raw[: max(1, int(len(raw) * (0.5 + 0.5 * cut)))]
    p = tmp_path / f"d.{kind}"
    p.write_bytes(bytes(raw))
    _outcome(p)
