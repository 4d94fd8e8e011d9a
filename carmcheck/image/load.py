"""Load DICOM / PNG / TIFF / BMP radiographs into pixels plus non-identifying metadata.

Pixel values
------------
``LoadedImage.pixels`` is a ``(H, W) float32`` array in **MONOCHROME2 display order: a larger value
is shown brighter**. For DICOM the Modality LUT (or Rescale Slope/Intercept) is applied first and a
MONOCHROME1 image is then mirrored, ``v -> lo + hi - v`` (``lo..hi`` = the range its stored bits allow
after the Modality LUT), so that it too reads "larger = brighter". For a fluoroscopy image displayed
the usual way (metal dark, air bright) larger therefore means more X-ray reached the detector; an
image stored with the opposite display convention comes out with bright metal, which is what
``detect``'s polarity (``dark`` / ``bright`` / ``auto``) is for. VOI LUTs and window settings are
display transforms that can clip, and are **not** applied.

Metadata
--------
Only device and acquisition tags are read (``pydicom.dcmread(..., specific_tags=...)``): patient and
study identification tags are never read into memory, let alone into :class:`ImageMeta`. Tags that a
real C-arm export often lacks (ImagerPixelSpacing, DistanceSourceToDetector, positioner angles) are
``None``; commands that need one ask for it by option name. ``PixelSpacing`` (at the patient) is
**never** used as the detector pixel pitch: when only it is present, ``pixel_spacing_mm`` stays empty
and :attr:`ImageMeta.notes` says so.
"""

from __future__ import annotations

import hashlib
import io
import math
import re
import unicodedata
import warnings
from datetime import datetime
from pathlib import Path
from typing import Literal

import numpy as np
from pydantic import BaseModel, ConfigDict, Field

from carmcheck.errors import InputError, NotAnImageError

__all__ = [
    "ImageMeta",
    "LoadedImage",
    "Shutter",
    "load_image",
    "approximate_K",
    "view_from_angles",
    "DEFAULT_F_PX",
    "DEFAULT_PIXEL_SPACING_MM",
    "DEFAULT_SID_MM",
    "MIN_IMAGE_SIDE_PX",
    "IMAGE_SUFFIXES",
    "NotAnImageError",
]

#: 9-inch GE OEC 9900 Elite, 1024 x 1024 at 0.21 mm/px (seed paper's baseline AP focal length)
DEFAULT_F_PX = 4800.0
DEFAULT_PIXEL_SPACING_MM = 0.21
DEFAULT_SID_MM = DEFAULT_F_PX * DEFAULT_PIXEL_SPACING_MM  # 1008 mm
_DEFAULT_SIDE_PX = 1024
#: the names image files carry (a file with another name and no image signature is no image)
IMAGE_SUFFIXES = {".dcm", ".dicom", ".dic", ".ima", ".png", ".tif", ".tiff", ".bmp"}
#: a smaller image cannot hold a BB phantom
MIN_IMAGE_SIDE_PX = 64
#: a larger frame is no radiograph; refusing it before decoding keeps a small file that claims
#: 65535 x 65535 pixels from allocating gigabytes (compressed DICOM, PNG)
MAX_IMAGE_PIXELS = 8192 * 8192
#: a positioner angle within this many degrees of 0/180 (AP) or +-90 (LAT) implies the view
VIEW_TOLERANCE_DEG = 20.0

_DICOM_TAGS = [
    # pixel module (needed to decode)
    "SamplesPerPixel", "PhotometricInterpretation", "PlanarConfiguration", "NumberOfFrames",
    "Rows", "Columns", "BitsAllocated", "BitsStored", "HighBit", "PixelRepresentation",
    "PixelData", "FloatPixelData", "DoubleFloatPixelData", "ExtendedOffsetTable",
    "ExtendedOffsetTableLengths",
    "RedPaletteColorLookupTableDescriptor", "GreenPaletteColorLookupTableDescriptor",
    "BluePaletteColorLookupTableDescriptor", "RedPaletteColorLookupTableData",
    "GreenPaletteColorLookupTableData", "BluePaletteColorLookupTableData",
    "SegmentedRedPaletteColorLookupTableData", "SegmentedGreenPaletteColorLookupTableData",
    "SegmentedBluePaletteColorLookupTableData",
    # modality LUT
    "RescaleSlope", "RescaleIntercept", "RescaleType", "ModalityLUTSequence",
    # device and acquisition
    "Modality", "Manufacturer", "ManufacturerModelName", "DeviceSerialNumber",
    "ImagerPixelSpacing", "PixelSpacing", "DistanceSourceToDetector", "DistanceSourceToPatient",
    "PositionerPrimaryAngle", "PositionerSecondaryAngle",
    "AcquisitionDateTime", "AcquisitionDate", "AcquisitionTime",
    "ShutterShape", "CenterOfCircularShutter", "RadiusOfCircularShutter",
    "ShutterLeftVerticalEdge", "ShutterRightVerticalEdge", "ShutterUpperHorizontalEdge",
    "ShutterLowerHorizontalEdge", "VerticesOfThePolygonalShutter", "FieldOfViewShape",
]

#: the SOP class of a DICOMDIR
_MEDIA_DIRECTORY = "1.2.840.10008.1.3.10"

# transfer syntax UID -> what to install when its decoder is missing
_DECODER_PACKAGES = {
    "1.2.840.10008.1.2.4.50": "pylibjpeg pylibjpeg-libjpeg (or pillow, or python-gdcm)",
    "1.2.840.10008.1.2.4.51": "pylibjpeg pylibjpeg-libjpeg (or python-gdcm)",
    "1.2.840.10008.1.2.4.57": "pylibjpeg pylibjpeg-libjpeg (or python-gdcm)",
    "1.2.840.10008.1.2.4.70": "pylibjpeg pylibjpeg-libjpeg (or python-gdcm)",
    "1.2.840.10008.1.2.4.80": "pyjpegls (or pylibjpeg pylibjpeg-libjpeg, or python-gdcm)",
    "1.2.840.10008.1.2.4.81": "pyjpegls (or pylibjpeg pylibjpeg-libjpeg, or python-gdcm)",
    "1.2.840.10008.1.2.4.90": "pylibjpeg pylibjpeg-openjpeg (or pillow, or python-gdcm)",
    "1.2.840.10008.1.2.4.91": "pylibjpeg pylibjpeg-openjpeg (or pillow, or python-gdcm)",
    "1.2.840.10008.1.2.4.201": "pylibjpeg pylibjpeg-openjpeg",
    "1.2.840.10008.1.2.4.202": "pylibjpeg pylibjpeg-openjpeg",
    "1.2.840.10008.1.2.4.203": "pylibjpeg pylibjpeg-openjpeg",
}


class Shutter(BaseModel):
    """The collimator / display shutter recorded in a DICOM header, in image pixels.

    DICOM gives shutter positions 1-based as (row, column); here they are converted to carmcheck's
    ``(x, y)`` with ``(0, 0)`` the centre of the top-left pixel.
    """

    model_config = ConfigDict(frozen=True)

    kind: Literal["circular", "rectangular", "polygonal"]
    centre_xy: tuple[float, float] | None = None
    radius_px: float | None = None
    #: rectangle corners or polygon vertices, (x, y) each
    vertices_xy: list[tuple[float, float]] | None = None


class ImageMeta(BaseModel):
    """Non-identifying facts about an image file (no patient or study identifiers, ever)."""

    model_config = ConfigDict(frozen=True)

    path: str
    sha256: str = Field(description="hash of the file's bytes")
    format: Literal["dicom", "png", "tiff", "bmp"]
    shape: tuple[int, int] = Field(description="(rows, cols) of the loaded frame")
    bits: int = Field(description="bits per sample as stored (BitsStored for DICOM)")
    photometric: str = Field(description="DICOM PhotometricInterpretation, or the source colour type")
    frames: int = 1
    frame: int = 0
    modality: str | None = None
    serial: str | None = None
    manufacturer: str | None = None
    model: str | None = None
    pixel_spacing_mm: float | None = Field(
        None, description="detector pixel pitch from ImagerPixelSpacing only (square pixels)"
    )
    sid_mm: float | None = Field(None, description="DistanceSourceToDetector")
    source_patient_mm: float | None = Field(None, description="DistanceSourceToPatient")
    primary_angle_deg: float | None = None
    secondary_angle_deg: float | None = None
    view: Literal["AP", "LAT"] | None = None
    acquired_at: datetime | None = None
    shutter: Shutter | None = None
    notes: list[str] = Field(default_factory=list)


class LoadedImage(BaseModel):
    """Pixels (MONOCHROME2 display order, see the module docstring) plus :class:`ImageMeta`."""

    model_config = ConfigDict(arbitrary_types_allowed=True, frozen=True)

    pixels: np.ndarray
    meta: ImageMeta


# ---------------------------------------------------------------------------------------------
# pure helpers


def view_from_angles(
    primary_deg: float | None, secondary_deg: float | None = None
) -> Literal["AP", "LAT"] | None:
    """The view implied by the positioner angles, or None.

    AP when the primary angle is within 20 deg of 0 or 180 deg, LAT within 20 deg of +-90 deg; None
    when it is missing, in between, or the secondary (cranio-caudal) angle exceeds 20 deg.
    """
    if primary_deg is None or not math.isfinite(primary_deg):
        return None
    if secondary_deg is not None and math.isfinite(secondary_deg):
        if abs(secondary_deg) > VIEW_TOLERANCE_DEG:
            return None
    a = abs(((primary_deg + 180.0) % 360.0) - 180.0)  # 0..180
    if a <= VIEW_TOLERANCE_DEG or a >= 180.0 - VIEW_TOLERANCE_DEG:
        return "AP"
    if abs(a - 90.0) <= VIEW_TOLERANCE_DEG:
        return "LAT"
    return None


def approximate_K(
    meta: ImageMeta | None,
    shape: tuple[int, int] | None = None,
    *,
    pixel_spacing_mm: float | None = None,
    sid_mm: float | None = None,
) -> np.ndarray:
    """A rough intrinsic matrix for pose hypotheses (matching, calibration start), (3, 3) ndarray.

    ``f = SID / pixel pitch`` and the principal point at the image centre ``((W-1)/2, (H-1)/2)``.
    Explicit arguments win over the header. A missing SID defaults to 1008 mm (the seed paper's
    9-inch OEC: 4800 px at 0.21 mm/px); a missing pixel pitch defaults to 0.21 mm scaled to the
    image size (the image is assumed to span the 215 mm of a 1024-pixel 9-inch detector), so a
    1024 x 1024 image without tags gets f = 4800 px.

    Parameters
    ----------
    meta : ImageMeta or None
        Header facts (may be None when only ``shape`` is known).
    shape : (rows, cols), optional
        Defaults to ``meta.shape``.
    pixel_spacing_mm, sid_mm : float, optional
        Overrides (e.g. the ``--pixel-spacing`` option).
    """
    if shape is None:
        if meta is None:
            raise ValueError("approximate_K needs meta or shape")
        shape = meta.shape
    rows, cols = int(shape[0]), int(shape[1])
    spacing = pixel_spacing_mm if pixel_spacing_mm is not None else (meta.pixel_spacing_mm if meta else None)
    sid = sid_mm if sid_mm is not None else (meta.sid_mm if meta else None)
    if spacing is None:
        spacing = DEFAULT_PIXEL_SPACING_MM * _DEFAULT_SIDE_PX / max(rows, cols)
    if sid is None:
        sid = DEFAULT_SID_MM
    f = float(sid) / float(spacing)
    return np.array([[f, 0.0, (cols - 1) / 2.0], [0.0, f, (rows - 1) / 2.0], [0.0, 0.0, 1.0]])


# ---------------------------------------------------------------------------------------------
# loading


def _sniff(raw: bytes) -> str | None:
    if len(raw) >= 132 and raw[128:132] == b"DICM":
        return "dicom"
    if raw.startswith(b"\x89PNG\r\n\x1a\n"):
        return "png"
    if raw[:4] in (b"II*\x00", b"MM\x00*", b"II+\x00", b"MM\x00+"):
        return "tiff"
    if raw[:2] == b"BM":
        return "bmp"
    # a DICOM dataset written without the 128-byte preamble starts with an (0002,xxxx) or
    # (0008,xxxx) little-endian tag
    if len(raw) >= 8 and raw[1] == 0 and raw[0] in (0x02, 0x08) and raw[3] == 0:
        return "dicom-nopreamble"
    return None


def load_image(path: str | Path, *, frame: int | None = None) -> LoadedImage:
    """Load one frame of a DICOM, PNG, TIFF or BMP file.

    Parameters
    ----------
    path : str or Path
    frame : int, optional
        0-based frame of a multi-frame file; the first frame when omitted.

    Returns
    -------
    LoadedImage
        ``pixels`` : (H, W) float32 ndarray, MONOCHROME2 display order; ``meta`` : ImageMeta.

    Raises
    ------
    InputError
        Missing or unreadable file, not an image, corrupt or truncated, no pixel data, compressed
        with no decoder installed (names the package), frame out of range, or smaller than
        64 x 64 pixels. Blank and saturated images load; ``detect_bbs`` rejects them.
    """
    p = Path(path)
    if frame is not None and frame < 0:
        raise InputError(f"frame {frame} is negative", hint="pass --frame 0 or more")
    try:
        raw = p.read_bytes()
    except IsADirectoryError as exc:
        raise InputError(f"{p} is a directory, not an image file", hint="pass an image file") from exc
    except FileNotFoundError as exc:
        raise InputError(f"image file {p} does not exist", hint="check the path") from exc
    except OSError as exc:
        raise InputError(f"cannot read image file {p}: {exc.strerror or exc}", hint="check the path and permissions") from exc
    digest = hashlib.sha256(raw).hexdigest()
    kind = _sniff(raw)
    if kind is None:
        if p.suffix.lower() in {".dcm", ".dicom"}:
            raise InputError(
                f"{p} is named like a DICOM file but is not DICOM (no 'DICM' marker)",
                hint="export the image again as DICOM, PNG or TIFF",
            )
        # a file named like an image is a damaged image; anything else is no image at all
        error = InputError if p.suffix.lower() in IMAGE_SUFFIXES else NotAnImageError
        raise error(
            f"{p} is not an image carmcheck can read",
            hint="pass a DICOM, PNG, TIFF or BMP file",
        )
    if kind.startswith("dicom"):
        # pydicom warns on stderr about header quirks (an unknown character set, a malformed value):
        # counted into the notes instead, never echoed (its messages may quote header values)
        with warnings.catch_warnings(record=True) as caught:
            warnings.simplefilter("always")
            pixels, meta = _load_dicom(raw, p, digest, frame, force=kind == "dicom-nopreamble")
        ours = [w for w in caught if "pydicom" not in (w.filename or "")]
        for w in ours:
            warnings.warn_explicit(w.message, w.category, w.filename, w.lineno)
        if len(caught) > len(ours):
            meta = meta.model_copy(update={"notes": [*meta.notes, (
                f"pydicom reported {len(caught) - len(ours)} problem(s) decoding the header "
                "(e.g. an unknown character set); its text tags may be wrong")]})
    else:
        pixels, meta = _load_raster(raw, p, digest, kind, frame)
    rows, cols = pixels.shape
    if min(rows, cols) < MIN_IMAGE_SIDE_PX:
        raise InputError(
            f"{p} is only {cols} x {rows} pixels",
            hint=f"carmcheck needs at least {MIN_IMAGE_SIDE_PX} x {MIN_IMAGE_SIDE_PX}; pass the full-resolution image",
        )
    if not np.all(np.isfinite(pixels)):
        raise InputError(f"{p} has NaN or infinite pixel values", hint="export the image again")
    return LoadedImage(pixels=pixels, meta=meta)


def _check_size(p: Path, rows: int, cols: int) -> None:
    if rows * cols > MAX_IMAGE_PIXELS:
        raise InputError(
            f"{p} announces {cols} x {rows} pixels, more than carmcheck reads (8192 x 8192)",
            hint="export the image at the detector's own size",
        )


def _tiff_sizes(raw: bytes, *, max_pages: int = 4096) -> list[tuple[int, int]]:
    """(rows, cols) of each page a TIFF's image file directories announce (a damaged chain ends
    the list: the decoder then reports the damage)."""
    if len(raw) < 8 or raw[:2] not in (b"II", b"MM"):
        return []
    bo = "little" if raw[:2] == b"II" else "big"
    u = lambda a, n: int.from_bytes(raw[a:a + n], bo)  # noqa: E731
    if u(2, 2) != 42:  # (BigTIFF, 43, is left to the decoder and its own pixel cap)
        return []
    out, off, seen = [], u(4, 4), set()
    while off and off + 2 <= len(raw) and off not in seen and len(out) < max_pages:
        seen.add(off)
        n = u(off, 2)
        dims = {}
        for e in range(off + 2, min(off + 2 + 12 * n, len(raw) - 11), 12):
            tag, typ = u(e, 2), u(e + 2, 2)
            if tag in (256, 257):  # ImageWidth, ImageLength: SHORT or LONG
                dims[tag] = u(e + 8, 2) if typ == 3 else u(e + 8, 4)
        out.append((dims.get(257, 0), dims.get(256, 0)))
        end = off + 2 + 12 * n
        off = u(end, 4) if end + 4 <= len(raw) else 0
    return out


def _frame_index(frame: int | None, frames: int, p: Path) -> int:
    idx = 0 if frame is None else frame
    if idx >= frames:
        raise InputError(
            f"{p} has {frames} frame{'s' if frames != 1 else ''}; frame {idx} does not exist",
            hint=f"pass --frame between 0 and {frames - 1}",
        )
    return idx


def _to_grey(arr: np.ndarray, order: str) -> np.ndarray:
    """(H, W, C) colour to (H, W) float32 luminance (ITU-R 601); equal channels are kept exactly."""
    a = arr.astype(np.float32)
    if a.shape[2] == 4:
        a = a[..., :3]
    if a.shape[2] == 1:
        return a[..., 0]
    if a.shape[2] == 2:  # grey + alpha
        return a[..., 0]
    if np.array_equal(a[..., 0], a[..., 1]) and np.array_equal(a[..., 0], a[..., 2]):
        return a[..., 0].copy()
    w = (0.114, 0.587, 0.299) if order == "bgr" else (0.299, 0.587, 0.114)
    return (w[0] * a[..., 0] + w[1] * a[..., 1] + w[2] * a[..., 2]).astype(np.float32)


def _load_raster(raw: bytes, p: Path, digest: str, kind: str, frame: int | None):
    import cv2

    # a few kilobytes can announce gigapixels: the size is read from the header and refused first
    if kind == "png" and len(raw) >= 24:
        _check_size(p, int.from_bytes(raw[20:24], "big"), int.from_bytes(raw[16:20], "big"))
    elif kind == "bmp" and len(raw) >= 26:
        _check_size(p, abs(int.from_bytes(raw[22:26], "little", signed=True)),
                    abs(int.from_bytes(raw[18:22], "little", signed=True)))
    elif kind == "tiff":
        for rows, cols in _tiff_sizes(raw):
            _check_size(p, rows, cols)
    buf = np.frombuffer(raw, dtype=np.uint8)
    frames = 1
    img = None
    # OpenCV's decoders log to stderr on a damaged file; the one-line InputError below says it
    level = cv2.utils.logging.getLogLevel()
    cv2.utils.logging.setLogLevel(cv2.utils.logging.LOG_LEVEL_SILENT)
    try:
        if kind == "tiff":
            ok, pages = cv2.imdecodemulti(buf, cv2.IMREAD_UNCHANGED)
            if ok and pages:
                frames = len(pages)
                img = pages[_frame_index(frame, frames, p)]
        else:
            _frame_index(frame, 1, p)
            img = cv2.imdecode(buf, cv2.IMREAD_UNCHANGED)
    except cv2.error:
        img = None
    finally:
        cv2.utils.logging.setLogLevel(level)
    if img is None or img.size == 0:
        raise InputError(
            f"{p} looks like a {kind.upper()} file but cannot be decoded (corrupt or truncated)",
            hint="export the image again",
        )
    bits = int(img.dtype.itemsize * 8)
    if img.ndim == 2:
        photometric = "MONOCHROME2"
        pixels = img.astype(np.float32)
    else:
        photometric = {2: "grey+alpha", 3: "colour (converted to grey)", 4: "colour+alpha (converted to grey)"}.get(
            img.shape[2], "colour"
        )
        pixels = _to_grey(img, "bgr")
    meta = ImageMeta(
        path=str(p), sha256=digest, format=kind, shape=pixels.shape, bits=bits,  # type: ignore[arg-type]
        photometric=photometric, frames=frames, frame=0 if frame is None else frame,
        notes=[f"{kind.upper()} files carry no pixel spacing, SID or view: pass them as options"],
    )
    return np.ascontiguousarray(pixels, dtype=np.float32), meta


def _num(ds, name: str) -> float | None:
    v = ds.get(name)
    if v is None or v == "":
        return None
    try:
        f = float(v)
    except (TypeError, ValueError):
        return None
    return f if math.isfinite(f) else None


def _text(ds, name: str, notes: list[str] | None = None) -> str | None:
    """A string tag, its padding (spaces, NULs) stripped; None when empty, or when it holds
    control characters (a terminal would act on them: an escape sequence in a serial number
    could rewrite what a report shows), which ``notes`` then says."""
    v = ds.get(name)
    if v is None:
        return None
    s = str(v).strip(" \x00\t\r\n")
    if any(unicodedata.category(ch)[0] == "C" for ch in s):
        if notes is not None:
            notes.append(f"{name} holds control characters; left empty"
                         + (" (pass --serial if a command needs it)" if name == "DeviceSerialNumber" else ""))
        return None
    return s or None


def _parse_dicom_datetime(dt: str | None, date: str | None = None, time: str | None = None) -> datetime | None:
    """DICOM DT (YYYYMMDDHHMMSS.FFFFFF&ZZXX, trailing parts optional) or DA + TM; None if unusable."""
    text = (dt or "").strip()
    if not text and date:
        text = date.strip() + (time or "").strip().replace(":", "")
    if not text:
        return None
    m = re.fullmatch(r"(\d{4})(\d{2})?(\d{2})?(\d{2})?(\d{2})?(\d{2})?(?:\.(\d{1,6}))?([+-]\d{4})?", text)
    if not m:
        return None
    y, mo, d, h, mi, s, frac, tz = m.groups()
    try:
        stamp = datetime(
            int(y), int(mo or 1), int(d or 1), int(h or 0), int(mi or 0), int(s or 0),
            int((frac or "0").ljust(6, "0")),
        )
    except ValueError:
        return None
    if tz:
        from datetime import timedelta, timezone

        sign = 1 if tz[0] == "+" else -1
        stamp = stamp.replace(tzinfo=timezone(sign * timedelta(hours=int(tz[1:3]), minutes=int(tz[3:5]))))
    return stamp


def _shutter(ds, notes: list[str]) -> Shutter | None:
    shape = ds.get("ShutterShape")
    if not shape:
        return None
    shapes = [str(s).upper() for s in (shape if isinstance(shape, (list, tuple)) or hasattr(shape, "__iter__") and not isinstance(shape, str) else [shape])]
    try:
        if "CIRCULAR" in shapes and ds.get("CenterOfCircularShutter") is not None:
            r, c = (float(v) for v in ds.CenterOfCircularShutter)
            return Shutter(kind="circular", centre_xy=(c - 1.0, r - 1.0), radius_px=float(ds.RadiusOfCircularShutter))
        if "RECTANGULAR" in shapes and ds.get("ShutterLeftVerticalEdge") is not None:
            x0, x1 = float(ds.ShutterLeftVerticalEdge) - 1, float(ds.ShutterRightVerticalEdge) - 1
            y0, y1 = float(ds.ShutterUpperHorizontalEdge) - 1, float(ds.ShutterLowerHorizontalEdge) - 1
            return Shutter(kind="rectangular", vertices_xy=[(x0, y0), (x1, y0), (x1, y1), (x0, y1)])
        if "POLYGONAL" in shapes and ds.get("VerticesOfThePolygonalShutter") is not None:
            v = [float(a) for a in ds.VerticesOfThePolygonalShutter]
            return Shutter(kind="polygonal", vertices_xy=[(v[i + 1] - 1, v[i] - 1) for i in range(0, len(v) - 1, 2)])
    except (AttributeError, TypeError, ValueError):
        notes.append("the shutter tags are incomplete or malformed and were ignored")
    return None


def _corrupt(p: Path, detail: str) -> InputError:
    return InputError(f"DICOM file {p} is corrupt or truncated ({detail})", hint="export or copy the file again")


def _load_dicom(raw: bytes, p: Path, digest: str, frame: int | None, *, force: bool):
    import pydicom
    from pydicom.errors import InvalidDicomError

    try:
        ds = pydicom.dcmread(io.BytesIO(raw), force=force, specific_tags=_DICOM_TAGS)
    except InvalidDicomError as exc:
        raise InputError(f"{p} is not a readable DICOM file", hint="export the image again as DICOM, PNG or TIFF") from exc
    except Exception as exc:  # noqa: BLE001 - pydicom raises many types on broken files
        raise _corrupt(p, f"{type(exc).__name__}: {str(exc).splitlines()[0] if str(exc) else 'unreadable header'}"[:160]) from exc
    try:
        return _decode_dicom(ds, raw, p, digest, frame)
    except InputError:
        raise
    except Exception as exc:  # noqa: BLE001 - broken headers surface as many error types
        first = str(exc).splitlines()[0] if str(exc) else type(exc).__name__
        raise _corrupt(p, f"{type(exc).__name__}: {first}"[:160]) from exc


def _decode_dicom(ds, raw: bytes, p: Path, digest: str, frame: int | None):
    from pydicom.pixels import apply_color_lut, apply_modality_lut, pixel_array

    sop_class = str(getattr(getattr(ds, "file_meta", None), "MediaStorageSOPClassUID", "") or "")
    if sop_class == _MEDIA_DIRECTORY:
        raise NotAnImageError(f"{p} is a DICOMDIR (the index of a DICOM medium), not an image",
                              hint="pass the image files it lists")
    if not any(k in ds for k in ("PixelData", "FloatPixelData", "DoubleFloatPixelData")):
        # a cut or damaged file also loses its pixel data: say so rather than "no pixel data"
        if len(ds) == 0:
            raise _corrupt(p, "nothing follows the file meta header")
        for tag in ds.keys():
            el = ds.get_item(tag)
            want = getattr(el, "length", None)
            if want not in (None, 0xFFFFFFFF) and el.value is not None and len(el.value) < want:
                raise _corrupt(p, f"element {el.tag} announces {want} bytes, the file holds {len(el.value)}")
        raise NotAnImageError(
            f"DICOM file {p} has no pixel data (it may be a report, a structured document or a header-only export)",
            hint="export the image itself",
        )
    for name in ("Rows", "Columns", "BitsAllocated"):
        if ds.get(name) in (None, ""):
            raise _corrupt(p, f"the header lacks {name}")
    ts = getattr(getattr(ds, "file_meta", None), "TransferSyntaxUID", None)
    if ts is None:
        from pydicom.uid import ImplicitVRLittleEndian

        ds.file_meta = getattr(ds, "file_meta", None) or pydicom_file_meta()
        ds.file_meta.TransferSyntaxUID = ImplicitVRLittleEndian
        ts = ImplicitVRLittleEndian
    if ts.is_compressed:
        from pydicom.pixels import get_decoder

        try:
            decoder = get_decoder(ts)
        except NotImplementedError:
            decoder = None
        if decoder is None or not decoder.is_available:
            pkgs = _DECODER_PACKAGES.get(str(ts), "pylibjpeg with its plugins, or python-gdcm")
            raise InputError(
                f"DICOM file {p} is compressed as {ts.name} and no decoder for it is installed",
                hint=f"install one: pip install {pkgs}",
            )
    frames = int(ds.get("NumberOfFrames") or 1)
    if frames < 1:
        frames = 1
    if not ts.is_compressed and "PixelData" in ds:
        spp = int(ds.get("SamplesPerPixel") or 1)
        alloc = int(ds.BitsAllocated)
        expected = (int(ds.Rows) * int(ds.Columns) * frames * spp * alloc + 7) // 8
        have = len(ds.PixelData or b"")
        if have < expected:
            raise _corrupt(p, f"pixel data has {have} of the {expected} bytes the header announces")
    _check_size(p, int(ds.Rows), int(ds.Columns))
    idx = _frame_index(frame, frames, p)
    try:
        arr = pixel_array(ds, index=idx if frames > 1 else None)
    except (ValueError, EOFError, IndexError) as exc:
        first = str(exc).splitlines()[0] if str(exc) else type(exc).__name__
        raise _corrupt(p, first[:160]) from exc
    except RuntimeError as exc:
        # pydicom lists each plugin's failure on the following lines: keep the first, unpunctuated
        first = (str(exc).splitlines()[0] if str(exc) else type(exc).__name__).rstrip(": ")
        if "plugin" in first.lower() or "decod" in first.lower():
            pkgs = _DECODER_PACKAGES.get(str(ts), "pylibjpeg with its plugins, or python-gdcm")
            raise InputError(
                f"DICOM file {p} ({ts.name}) could not be decoded: {first[:120]}",
                hint=f"the file may be corrupt; or install another decoder: pip install {pkgs}",
            ) from exc
        raise _corrupt(p, first[:160]) from exc
    photometric = str(ds.get("PhotometricInterpretation") or "MONOCHROME2").strip().upper()
    bits = int(ds.get("BitsStored") or ds.BitsAllocated)
    notes: list[str] = []
    if photometric == "PALETTE COLOR":
        arr = apply_color_lut(arr, ds)
        pixels = _to_grey(arr, "rgb")
        notes.append("PALETTE COLOR image converted to grey")
    elif arr.ndim == 3:  # RGB (pydicom already converted YBR to RGB)
        pixels = _to_grey(arr, "rgb")
        notes.append(f"{photometric} image converted to grey")
    else:
        is_int = np.issubdtype(arr.dtype, np.integer)
        pixels = np.asarray(apply_modality_lut(arr, ds), dtype=np.float64)
        if photometric == "MONOCHROME1":
            if is_int:
                signed = int(ds.get("PixelRepresentation") or 0) == 1
                lo_s = -(2 ** (bits - 1)) if signed else 0
                hi_s = 2 ** (bits - 1) - 1 if signed else 2**bits - 1
                ends = np.asarray(apply_modality_lut(np.array([lo_s, hi_s], dtype=np.int64), ds), dtype=np.float64)
                lo, hi = float(ends.min()), float(ends.max())
            else:
                lo, hi = float(pixels.min()), float(pixels.max())
            pixels = (lo + hi) - pixels
            notes.append("MONOCHROME1 image mirrored to MONOCHROME2 display order")
        pixels = pixels.astype(np.float32)
    if pixels.ndim != 2:
        raise _corrupt(p, f"decoded pixel array has shape {pixels.shape}")

    spacing = None
    ips = ds.get("ImagerPixelSpacing")
    if ips is not None and len(ips) == 2:
        try:
            r_mm, c_mm = float(ips[0]), float(ips[1])
        except (TypeError, ValueError):
            r_mm = c_mm = float("nan")
        if math.isfinite(r_mm) and math.isfinite(c_mm) and r_mm > 0 and c_mm > 0:
            if abs(r_mm - c_mm) <= 0.005 * max(r_mm, c_mm):
                spacing = 0.5 * (r_mm + c_mm)
            else:
                notes.append(
                    f"ImagerPixelSpacing {r_mm} x {c_mm} mm is not square; pixel spacing left empty (pass --pixel-spacing)"
                )
    elif ds.get("PixelSpacing") is not None:
        notes.append(
            "only PixelSpacing (at the patient) is present, not ImagerPixelSpacing (at the detector); "
            "pixel spacing left empty: pass --pixel-spacing"
        )
    else:
        notes.append("no ImagerPixelSpacing: pass --pixel-spacing if a command needs it")
    sid = _num(ds, "DistanceSourceToDetector")
    if sid is None:
        notes.append("no DistanceSourceToDetector (SID)")
    prim = _num(ds, "PositionerPrimaryAngle")
    sec = _num(ds, "PositionerSecondaryAngle")
    if prim is None:
        notes.append("no positioner angles: pass --view if a command needs it")
    acquired = _parse_dicom_datetime(
        _text(ds, "AcquisitionDateTime"), _text(ds, "AcquisitionDate"), _text(ds, "AcquisitionTime")
    )
    meta = ImageMeta(
        path=str(p), sha256=digest, format="dicom", shape=pixels.shape, bits=bits,  # type: ignore[arg-type]
        photometric=photometric, frames=frames, frame=idx, modality=_text(ds, "Modality", notes),
        serial=_text(ds, "DeviceSerialNumber", notes), manufacturer=_text(ds, "Manufacturer", notes),
        model=_text(ds, "ManufacturerModelName", notes), pixel_spacing_mm=spacing, sid_mm=sid,
        source_patient_mm=_num(ds, "DistanceSourceToPatient"), primary_angle_deg=prim,
        secondary_angle_deg=sec, view=view_from_angles(prim, sec), acquired_at=acquired,
        shutter=_shutter(ds, notes), notes=notes,
    )
    return np.ascontiguousarray(pixels), meta


def pydicom_file_meta():
    from pydicom.dataset import FileMetaDataset

    return FileMetaDataset()
