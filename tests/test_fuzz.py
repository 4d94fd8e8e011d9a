"""Issue 8 item 4: random-but-plausible inputs give a result or a clean InputError, never another
exception, a hang or a memory blow-up.

Already covered elsewhere and not repeated here: random bytes and randomly damaged valid files into
the image loader (tests/test_imaging.py), random text and random structured phantoms into
``parse_phantom`` (tests/test_phantom.py). This file adds

- structured DICOM datasets: random Rows/Columns/frames (NumberOfFrames matching or not),
  BitsAllocated/BitsStored/HighBit/PixelRepresentation/SamplesPerPixel, odd and unknown
  PhotometricInterpretation, pixel data too short, too long or odd-sized, compressed transfer
  syntaxes with garbage fragments, and random header elements with random VRs and raw bytes
  (spacing, angles, SID, shutter, dates, rescale, serial);
- decompression bombs (a small file announcing 65535 x 65535 pixels, DICOM and PNG);
- the phantom *file* loader on random bytes, YAML alias bombs, deep nesting and unsafe tags;
- the same generators through the real CLI (``carmcheck detect``): exit 0 or 3, one stderr line.

Every example runs under a wall-clock alarm (``_ALARM_S``) so a hang fails instead of stalling.
"""

from __future__ import annotations

import contextlib
import io
import signal
import sys
import warnings
import zlib
from pathlib import Path

import numpy as np
import pytest
from hypothesis import HealthCheck, example, given, reject, settings
from hypothesis import strategies as st

sys.path.insert(0, str(Path(__file__).parent))
import bad_inputs as bi  # noqa: E402

from carmcheck.errors import InputError  # noqa: E402

_ALARM_S = 20
_FUZZ = settings(max_examples=40, deadline=None, derandomize=True,
                 suppress_health_check=[HealthCheck.function_scoped_fixture, HealthCheck.too_slow])


@contextlib.contextmanager
def alarm(seconds: int = _ALARM_S):
    def boom(*_):
        raise TimeoutError(f"no answer within {seconds} s")

    old = signal.signal(signal.SIGALRM, boom)
    signal.alarm(seconds)
    try:
        yield
    finally:
        signal.alarm(0)
        signal.signal(signal.SIGALRM, old)


def _load_or_input_error(path: Path):
    from carmcheck.image.load import LoadedImage, load_image

    with alarm(), warnings.catch_warnings():
        warnings.simplefilter("ignore")
        try:
            out = load_image(path)
        except InputError as exc:
            text = str(exc)
            assert "\n" not in text and text.strip(), repr(text)
            return exc
    assert isinstance(out, LoadedImage)
    assert out.pixels.ndim == 2 and out.pixels.dtype == np.float32
    assert np.isfinite(out.pixels).all()
    assert min(out.pixels.shape) >= 64
    return out


# ---- structured DICOM -----------------------------------------------------------------------

_TS = {
    "explicit": "1.2.840.10008.1.2.1",
    "implicit": "1.2.840.10008.1.2",
    "bigendian": "1.2.840.10008.1.2.2",
    "deflate": "1.2.840.10008.1.2.1.99",
    "rle": "1.2.840.10008.1.2.5",
    "jpeg": "1.2.840.10008.1.2.4.50",
    "jpeg2000": "1.2.840.10008.1.2.4.90",
    "jpegls": "1.2.840.10008.1.2.4.80",
}
_COMPRESSED = {"rle", "jpeg", "jpeg2000", "jpegls"}
_PHOTOMETRIC = ["MONOCHROME2", "MONOCHROME1", "RGB", "YBR_FULL", "YBR_FULL_422", "PALETTE COLOR",
                "BANANA", ""]
# (keyword, VR, strategy of raw value bytes)
_junk_text = st.one_of(
    st.sampled_from([b"", b"abc", b"nan", b"-1", b"1e400", b"0", b"0.2\\0.2", b"0.2\\0.3",
                     b"0.2\\0.2\\0.2", b"\\", b"20261399", b"20260105", b"CIRCULAR",
                     b"RECTANGULAR\\POLYGONAL", b"\xff\xfe\x00", b"512\\512"]),
    st.binary(max_size=12),
)
_EXTRA = st.lists(
    st.tuples(
        st.sampled_from([
            ("ImagerPixelSpacing", "DS"), ("PixelSpacing", "DS"),
            ("DistanceSourceToDetector", "DS"), ("DistanceSourceToPatient", "DS"),
            ("PositionerPrimaryAngle", "DS"), ("PositionerSecondaryAngle", "DS"),
            ("RescaleSlope", "DS"), ("RescaleIntercept", "DS"), ("AcquisitionDateTime", "DT"),
            ("AcquisitionDate", "DA"), ("AcquisitionTime", "TM"), ("ShutterShape", "CS"),
            ("CenterOfCircularShutter", "IS"), ("RadiusOfCircularShutter", "IS"),
            ("VerticesOfThePolygonalShutter", "IS"), ("ShutterLeftVerticalEdge", "IS"),
            ("DeviceSerialNumber", "LO"), ("Manufacturer", "LO"), ("NumberOfFrames", "IS"),
            ("PlanarConfiguration", "US"), ("PatientName", "PN"), ("Modality", "CS"),
        ]),
        _junk_text,
    ),
    max_size=5,
)


@st.composite
def dicom_files(draw) -> bytes:
    """Bytes of a plausible but possibly inconsistent DICOM image file."""
    from pydicom.dataelem import RawDataElement
    from pydicom.dataset import Dataset, FileMetaDataset
    from pydicom.encaps import encapsulate
    from pydicom.tag import Tag

    rows = draw(st.sampled_from([0, 1, 63, 64, 65, 96, 128]))
    cols = draw(st.sampled_from([1, 64, 70, 128]))
    frames = draw(st.sampled_from([None, 0, 1, 2, 3]))
    stored_frames = draw(st.sampled_from([1, 2])) if frames is None else draw(
        st.sampled_from([max(frames, 1), 1, 2]))
    alloc = draw(st.sampled_from([1, 8, 16, 16, 16, 32, 12, 24, 0]))
    bits = draw(st.sampled_from([alloc, 12, 8, 1, 17, 0])) if alloc else 8
    spp = draw(st.sampled_from([1, 1, 1, 3, 4, 0]))
    ts = draw(st.sampled_from(list(_TS)))
    nbytes = max(alloc, 8) // 8
    size = rows * cols * stored_frames * max(spp, 1) * nbytes
    mode = draw(st.sampled_from(["exact", "exact", "short", "long", "odd", "empty"]))
    size = {"exact": size, "short": size // 2, "long": size + 64, "odd": size + 1,
            "empty": 0}[mode]
    rng = np.random.default_rng(draw(st.integers(0, 2**16)))
    pixels = rng.integers(0, 256, size=size, dtype=np.uint8).tobytes()

    fm = FileMetaDataset()
    fm.MediaStorageSOPClassUID = "1.2.840.10008.5.1.4.1.1.12.2"
    fm.MediaStorageSOPInstanceUID = "1.2.3.4.5"
    fm.TransferSyntaxUID = _TS[ts]
    ds = Dataset()
    ds.file_meta = fm
    ds.SOPClassUID = fm.MediaStorageSOPClassUID
    ds.SOPInstanceUID = fm.MediaStorageSOPInstanceUID
    ds.Modality = "RF"
    ds.Rows, ds.Columns = rows, cols
    ds.BitsAllocated = alloc
    ds.BitsStored = bits
    ds.HighBit = max(bits - 1, 0)
    ds.PixelRepresentation = draw(st.sampled_from([0, 1]))
    ds.SamplesPerPixel = spp
    ds.PhotometricInterpretation = draw(st.sampled_from(_PHOTOMETRIC))
    if spp > 1:
        ds.PlanarConfiguration = draw(st.sampled_from([0, 1]))
    if frames is not None:
        ds.NumberOfFrames = frames
    if ts in _COMPRESSED:
        ds.PixelData = encapsulate([pixels[: max(1, len(pixels) // 3)] or b"\x00\x00"]
                                   * stored_frames)
        ds["PixelData"].VR = "OB"
    elif pixels or mode != "empty":
        ds.PixelData = pixels
        ds["PixelData"].VR = "OB" if alloc <= 8 else "OW"
    for (kw, vr), value in draw(_EXTRA):
        t = Tag(kw)
        b = value + (b" " if len(value) % 2 else b"")
        ds._dict[t] = RawDataElement(t, vr, len(b), b, 0, ts == "implicit", ts != "bigendian")
    buf = io.BytesIO()
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        try:
            ds.save_as(buf, enforce_file_format=True)
        except Exception:  # noqa: BLE001 - a dataset pydicom cannot write is no test case
            reject()
    return buf.getvalue()


@_FUZZ
@given(data=dicom_files())
def test_structured_dicom_gives_an_image_or_an_input_error(tmp_path, data):
    p = tmp_path / "f.dcm"
    p.write_bytes(data)
    _load_or_input_error(p)


def test_a_compressed_dicom_announcing_65535_squared_pixels_is_refused_before_decoding(tmp_path):
    import pydicom
    from pydicom.uid import RLELossless

    ds = pydicom.dcmread(bi.small_dicom(tmp_path / "s.dcm"))
    ds.compress(RLELossless, generate_instance_uid=False)
    ds.Rows = ds.Columns = 65535
    ds.NumberOfFrames = 1000
    p = tmp_path / "bomb.dcm"
    ds.save_as(p, enforce_file_format=True)
    out = _load_or_input_error(p)
    assert isinstance(out, InputError)
    assert "announces 65535 x 65535 pixels" in str(out)


def test_a_png_bomb_is_refused_before_decoding(tmp_path):
    import struct

    def chunk(kind: bytes, data: bytes) -> bytes:
        return (struct.pack(">I", len(data)) + kind + data
                + struct.pack(">I", zlib.crc32(kind + data) & 0xFFFFFFFF))

    w = h = 60000  # 3.6 G pixels of zeros in a few kilobytes
    row = b"\x00" * (w + 1)
    comp = zlib.compressobj(9)
    body = b"".join(comp.compress(row) for _ in range(64)) + comp.flush()  # a valid start
    p = tmp_path / "bomb.png"
    p.write_bytes(b"\x89PNG\r\n\x1a\n" + chunk(b"IHDR", struct.pack(">IIBBBBB", w, h, 8, 0, 0, 0, 0))
                  + chunk(b"IDAT", body) + chunk(b"IEND", b""))
    out = _load_or_input_error(p)
    assert isinstance(out, InputError)
    assert "announces 60000 x 60000 pixels" in str(out)


@pytest.mark.parametrize("big_endian,pages", [(False, 1), (True, 1), (False, 3)])
def test_a_tiff_bomb_is_refused_before_decoding(tmp_path, big_endian, pages):
    import struct

    data = bytearray(bi.tiff_header(512, 512, big_endian=big_endian, pages=pages))
    if pages > 1:  # the last page is the bomb
        data = bytearray(bi.tiff_header(512, 512, big_endian=big_endian, pages=pages - 1)[:-64])
        data[-4:] = struct.pack(">I" if big_endian else "<I", len(data))
        data += bi.tiff_header(40000, 30000, big_endian=big_endian)[8:]
    else:
        data = bytearray(bi.tiff_header(40000, 30000, big_endian=big_endian))
    p = tmp_path / "bomb.tif"
    p.write_bytes(bytes(data))
    out = _load_or_input_error(p)
    assert isinstance(out, InputError)
    assert "announces 40000 x 30000 pixels" in str(out)


def test_a_bmp_bomb_is_refused_before_decoding(tmp_path):
    import struct

    p = tmp_path / "bomb.bmp"
    p.write_bytes(b"BM" + struct.pack("<IHHI", 54, 0, 0, 54)
                  + struct.pack("<IiiHHIIiiII", 40, 50000, -50000, 1, 8, 0, 0, 0, 0, 0, 0) + b"\x00" * 16)
    out = _load_or_input_error(p)
    assert isinstance(out, InputError)
    assert "announces 50000 x 50000 pixels" in str(out)


def test_a_damaged_tiff_is_one_error_and_no_decoder_log(tmp_path, capfd):
    from carmcheck.image.load import load_image

    p = tmp_path / "cut.tif"
    p.write_bytes(bi.tiff_header(600, 600))  # strips announced, none there
    with pytest.raises(InputError, match="cannot be decoded"):
        load_image(p)
    assert capfd.readouterr().err == ""


# ---- phantom files --------------------------------------------------------------------------


def _phantom_or_input_error(path: Path) -> None:
    from carmcheck.match.phantom import Phantom, load_phantom

    with alarm(), warnings.catch_warnings():
        warnings.simplefilter("ignore")
        try:
            out = load_phantom(path)
        except InputError as exc:
            assert "\n" not in str(exc)
            return
    assert isinstance(out, Phantom)


@settings(max_examples=60, deadline=None, derandomize=True,
          suppress_health_check=[HealthCheck.function_scoped_fixture])
@given(data=st.binary(max_size=400), suffix=st.sampled_from([".json", ".yaml", ".yml", ".txt"]))
@example(data=b"\xef\xbb\xbf{}", suffix=".json")  # a UTF-8 byte-order mark
@example(data=b"!!python/object/apply:os.system ['true']", suffix=".yaml")
@example(data=b"name: x\nbbs: !!binary aGVsbG8=\n", suffix=".yaml")
@example(data=b"[" * 100_000, suffix=".json")
@example(data=b"name: x\nbbs: " + b"[" * 5000 + b"]" * 5000, suffix=".yaml")
@example(data=b"name: .nan\nbbs: []\n", suffix=".yaml")
def test_phantom_file_loader_on_random_bytes(tmp_path, data, suffix):
    p = tmp_path / f"p{suffix}"
    p.write_bytes(data)
    _phantom_or_input_error(p)


def _alias_bomb(target: str) -> str:
    """A YAML document whose ``target`` expands through nine alias levels to 10^9 entries."""
    bb = "{id: x, xyz_mm: [0, 0, 0], diameter_mm: 2}"
    text = f"a: &a [{bb}, {bb}, {bb}, {bb}, {bb}, {bb}, {bb}, {bb}, {bb}, {bb}]\n"
    prev = "a"
    for k in "bcdefghij":
        text += f"{k}: &{k} [" + ", ".join([f"*{prev}"] * 10) + "]\n"
        prev = k
    return text + target.replace("BOMB", f"*{prev}")


@pytest.mark.parametrize("target", [
    "name: bomb\nbbs: BOMB\n",
    "name: BOMB\nbbs: []\n",
    "name: bomb\ndescription: BOMB\nbbs: []\n",
    "name: bomb\nbbs: [{id: BOMB, xyz_mm: [0, 0, 0], diameter_mm: 2}]\n",
    "name: bomb\nbbs: [{id: a, xyz_mm: BOMB, diameter_mm: 2}]\n",
    "name: bomb\nbody: BOMB\nbbs: []\n",
])
def test_yaml_alias_bombs_are_refused_quickly(tmp_path, target):
    p = tmp_path / "bomb.yaml"
    p.write_text(_alias_bomb(target))
    with pytest.raises(InputError):
        with alarm(10):
            from carmcheck.match.phantom import load_phantom

            load_phantom(p)


# ---- the same through the CLI ---------------------------------------------------------------


@settings(max_examples=12, deadline=None, derandomize=True,
          suppress_health_check=[HealthCheck.function_scoped_fixture, HealthCheck.too_slow])
@given(data=dicom_files())
def test_cli_detect_on_structured_dicom_is_exit_0_or_one_line_exit_3(tmp_path, data):
    from typer.testing import CliRunner

    from carmcheck.cli import app

    p = tmp_path / "f.dcm"
    p.write_bytes(data)
    with alarm(60), warnings.catch_warnings():
        warnings.simplefilter("ignore")
        res = CliRunner().invoke(app, ["detect", "--json", str(p)])
    assert res.exit_code in (0, 3), res.stderr
    assert "Traceback" not in res.stderr and "internal error" not in res.stderr, res.stderr
    if res.exit_code == 3:
        assert res.stdout == ""
        assert res.stderr.count("\n") == 1 and res.stderr.startswith("carmcheck: error: ")
