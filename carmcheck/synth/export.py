"""Write rendered radiographs as DICOM (with the tags a real C-arm writes), 16-bit PNG / TIFF, and
their truth sidecars; write the whole sample fleet.

This and ``carmcheck.image.load`` (the loader) are the only modules that touch image files. pydicom
and OpenCV are imported inside the functions.

DICOM files are X-Ray Radiofluoroscopic Image Storage, Modality RF, 16 bits allocated / 12 stored.
With ``photometric="MONOCHROME1"`` the stored values are ``4095 - image`` so that a viewer (or
loader) that applies MONOCHROME1's inversion shows exactly ``image``. UIDs are derived from the
acquisition tags and the pixels, so the same image always gives the same file, byte for byte.
"""

from __future__ import annotations

import hashlib
import json
from collections.abc import Callable
from datetime import datetime
from pathlib import Path
from typing import Literal

import numpy as np
from pydantic import BaseModel, ConfigDict, Field

from carmcheck.errors import InputError

__all__ = [
    "AcquisitionTags",
    "TRANSFER_SYNTAXES",
    "write_dicom",
    "write_png",
    "write_tiff",
    "write_image",
    "write_truth",
    "truth_path",
    "write_fleet",
]

BITS_STORED = 12
MAX_LEVEL = (1 << BITS_STORED) - 1
RF_IMAGE_STORAGE = "1.2.840.10008.5.1.4.1.1.12.2"  # X-Ray Radiofluoroscopic Image Storage

#: short names accepted for ``transfer_syntax`` (full UIDs are accepted too)
TRANSFER_SYNTAXES = {
    "explicit": "1.2.840.10008.1.2.1",  # Explicit VR Little Endian
    "deflate": "1.2.840.10008.1.2.1.99",  # Deflated Explicit VR Little Endian
    "rle": "1.2.840.10008.1.2.5",  # RLE Lossless
}

#: keywords ``patient=`` may fill (identifiers a real export carries; tests use them)
PATIENT_KEYWORDS = {
    "PatientName",
    "PatientID",
    "PatientBirthDate",
    "PatientSex",
    "PatientAge",
    "OtherPatientIDs",
    "OtherPatientNames",
    "PatientAddress",
    "PatientComments",
    "IssuerOfPatientID",
    "AccessionNumber",
    "StudyID",
    "ReferringPhysicianName",
    "PerformingPhysicianName",
    "OperatorsName",
    "InstitutionName",
    "InstitutionAddress",
    "StationName",
}


class AcquisitionTags(BaseModel):
    """The device and acquisition facts a C-arm writes into its DICOM header."""

    model_config = ConfigDict(frozen=True, extra="forbid")

    serial: str = Field(min_length=1)
    manufacturer: str = "GE OEC Medical Systems"
    model: str = "OEC 9900 Elite"
    view: Literal["AP", "LAT"]
    pixel_spacing_mm: float = Field(0.21, gt=0)  # ImagerPixelSpacing (at the detector)
    sid_mm: float = Field(gt=0)  # DistanceSourceToDetector
    source_patient_mm: float = Field(gt=0)  # DistanceSourceToPatient (to the isocentre)
    primary_angle_deg: float | None = None  # None: 0 for AP, 90 for LAT
    secondary_angle_deg: float = 0.0
    acquired_at: datetime
    shutter_centre_px: tuple[float, float] | None = None  # (x, y) 0-based; None: no shutter
    shutter_radius_px: float | None = None
    kvp: float | None = 75.0
    tube_current_ma: float | None = 3.0
    series_number: int = 1
    instance_number: int = 1

    def primary_angle(self) -> float:
        if self.primary_angle_deg is not None:
            return float(self.primary_angle_deg)
        return 0.0 if self.view == "AP" else 90.0


def _ds_number(v: float) -> str:
    """A DS value of at most 16 characters."""
    text = f"{v:.6g}"
    return text if len(text) <= 16 else f"{v:.4e}"


def _uid(*parts: object) -> str:
    from pydicom.uid import generate_uid

    return str(generate_uid(entropy_srcs=[str(p) for p in parts]))


def _check_image(image: np.ndarray) -> np.ndarray:
    a = np.asarray(image)
    if a.ndim != 2:
        raise InputError(f"image must be 2-D (rows, columns), got shape {a.shape}")
    if a.dtype != np.uint16:
        if not np.issubdtype(a.dtype, np.integer):
            raise InputError(f"image must hold integers, got {a.dtype}")
        a = a.astype(np.uint16)
    if a.size and int(a.max()) > MAX_LEVEL:
        raise InputError(f"image values exceed {MAX_LEVEL} (12-bit); got max {int(a.max())}")
    return np.ascontiguousarray(a)


def write_dicom(
    path: str | Path,
    image: np.ndarray,
    *,
    meta: AcquisitionTags,
    photometric: Literal["MONOCHROME2", "MONOCHROME1"] = "MONOCHROME2",
    patient: dict[str, str] | None = None,
    transfer_syntax: str = "explicit",
) -> Path:
    """Write a 12-bit radiograph as an X-Ray Radiofluoroscopic DICOM file.

    Parameters
    ----------
    path : path
        Output file.
    image : (H, W) uint16 ndarray
        Display values 0..4095, low = dark (as in a MONOCHROME2 display).
    meta : AcquisitionTags
        Device and geometry tags.
    photometric : "MONOCHROME2" or "MONOCHROME1"
        MONOCHROME1 stores ``4095 - image`` (the display inverts it back).
    patient : dict, optional
        Patient / study identification keywords (see ``PATIENT_KEYWORDS``) to fill; by default
        the type-2 patient attributes are present and empty.
    transfer_syntax : "explicit", "deflate", "rle" or a UID
        Explicit VR Little Endian (default), Deflated Explicit VR Little Endian, or RLE Lossless
        (all written and read by plain pydicom).

    Returns
    -------
    Path
    """
    import pydicom
    from pydicom.dataset import Dataset, FileMetaDataset
    from pydicom.uid import UID

    img = _check_image(image)
    if photometric not in ("MONOCHROME2", "MONOCHROME1"):
        raise InputError(f"photometric must be MONOCHROME2 or MONOCHROME1, not {photometric!r}")
    ts_text = TRANSFER_SYNTAXES.get(transfer_syntax, transfer_syntax)
    if ts_text not in TRANSFER_SYNTAXES.values():
        raise InputError(
            f"unsupported transfer syntax {transfer_syntax!r}",
            hint="use one of " + ", ".join(TRANSFER_SYNTAXES),
        )
    ts = UID(ts_text)
    stored = (MAX_LEVEL - img).astype(np.uint16) if photometric == "MONOCHROME1" else img
    H, W = stored.shape
    at = meta.acquired_at
    pixel_hash = hashlib.sha256(stored.tobytes()).hexdigest()
    study_uid = _uid("study", meta.serial, f"{at:%Y%m%d}")
    series_uid = _uid("series", meta.serial, at.isoformat(), meta.view, meta.series_number)
    sop_uid = _uid("sop", meta.serial, at.isoformat(), meta.view, pixel_hash, photometric)

    fm = FileMetaDataset()
    fm.MediaStorageSOPClassUID = RF_IMAGE_STORAGE
    fm.MediaStorageSOPInstanceUID = sop_uid
    fm.TransferSyntaxUID = UID(TRANSFER_SYNTAXES["explicit"])
    fm.ImplementationClassUID = pydicom.uid.PYDICOM_IMPLEMENTATION_UID
    fm.ImplementationVersionName = "CARMCHECK"

    ds = Dataset()
    ds.file_meta = fm
    ds.SpecificCharacterSet = "ISO_IR 100"
    ds.ImageType = ["ORIGINAL", "PRIMARY", "SINGLE PLANE"]
    ds.SOPClassUID = RF_IMAGE_STORAGE
    ds.SOPInstanceUID = sop_uid
    ds.StudyInstanceUID = study_uid
    ds.SeriesInstanceUID = series_uid
    ds.Modality = "RF"
    ds.Manufacturer = meta.manufacturer
    ds.ManufacturerModelName = meta.model
    ds.DeviceSerialNumber = meta.serial
    ds.SoftwareVersions = "carmcheck synthetic"
    ds.ImageComments = "synthetic radiograph (carmcheck render)"
    date, time = f"{at:%Y%m%d}", f"{at:%H%M%S}"
    ds.StudyDate = ds.SeriesDate = ds.AcquisitionDate = ds.ContentDate = date
    ds.StudyTime = ds.SeriesTime = ds.AcquisitionTime = ds.ContentTime = time
    ds.AcquisitionDateTime = f"{at:%Y%m%d%H%M%S}"
    # type-2 identification attributes: present, empty unless asked for
    ds.PatientName = ""
    ds.PatientID = ""
    ds.PatientBirthDate = ""
    ds.PatientSex = ""
    ds.AccessionNumber = ""
    ds.ReferringPhysicianName = ""
    ds.StudyID = ""
    for key, value in (patient or {}).items():
        if key not in PATIENT_KEYWORDS:
            raise InputError(f"patient keyword {key!r} is not one write_dicom fills",
                             hint="use one of " + ", ".join(sorted(PATIENT_KEYWORDS)))
        setattr(ds, key, value)
    ds.SeriesNumber = meta.series_number
    ds.InstanceNumber = meta.instance_number
    ds.BodyPartExamined = "PHANTOM"
    ds.ViewPosition = meta.view  # DICOM defines AP and LL/RL; the view name is what users read
    if meta.kvp is not None:
        ds.KVP = _ds_number(meta.kvp)
    if meta.tube_current_ma is not None:
        ds.XRayTubeCurrent = int(round(meta.tube_current_ma))
    ds.ImagerPixelSpacing = [_ds_number(meta.pixel_spacing_mm)] * 2
    ds.DistanceSourceToDetector = _ds_number(meta.sid_mm)
    ds.DistanceSourceToPatient = _ds_number(meta.source_patient_mm)
    ds.EstimatedRadiographicMagnificationFactor = _ds_number(meta.sid_mm / meta.source_patient_mm)
    ds.PositionerMotion = "STATIC"
    ds.PositionerPrimaryAngle = _ds_number(meta.primary_angle())
    ds.PositionerSecondaryAngle = _ds_number(meta.secondary_angle_deg)
    ds.IntensifierSize = "230"  # 9 inch, mm
    ds.FieldOfViewShape = "ROUND"
    if meta.shutter_centre_px is not None and meta.shutter_radius_px is not None:
        cx, cy = meta.shutter_centre_px
        ds.ShutterShape = "CIRCULAR"
        # DICOM numbers pixels from 1 and gives the centre as (row, column)
        ds.CenterOfCircularShutter = [int(round(cy + 1)), int(round(cx + 1))]
        ds.RadiusOfCircularShutter = int(round(meta.shutter_radius_px))
        ds.FieldOfViewDimensions = [int(round(2 * meta.shutter_radius_px * meta.pixel_spacing_mm))]
    ds.SamplesPerPixel = 1
    ds.PhotometricInterpretation = photometric
    ds.Rows, ds.Columns = H, W
    ds.BitsAllocated = 16
    ds.BitsStored = BITS_STORED
    ds.HighBit = BITS_STORED - 1
    ds.PixelRepresentation = 0
    ds.PixelIntensityRelationship = "LIN"
    ds.WindowCenter = "2048"
    ds.WindowWidth = "4096"
    ds.LossyImageCompression = "00"
    ds.BurnedInAnnotation = "NO"
    ds.PixelData = stored.tobytes()
    ds["PixelData"].VR = "OW"

    p = Path(path)
    p.parent.mkdir(parents=True, exist_ok=True)
    if ts == TRANSFER_SYNTAXES["rle"]:
        ds.compress(ts, stored, generate_instance_uid=False)
    else:
        ds.file_meta.TransferSyntaxUID = ts
    ds.save_as(p, enforce_file_format=True)
    return p


def _imwrite(path: str | Path, image16: np.ndarray, params: list[int] | None = None) -> Path:
    import cv2

    img = _check_image(image16)
    p = Path(path)
    p.parent.mkdir(parents=True, exist_ok=True)
    ok = cv2.imwrite(str(p), img, params or [])
    if not ok:
        raise InputError(f"cannot write image file {p}", hint="check the directory and extension")
    return p


def write_png(path: str | Path, image16: np.ndarray) -> Path:
    """16-bit grayscale PNG holding the 12-bit values unscaled (0..4095), maximum compression."""
    import cv2

    return _imwrite(path, image16, [cv2.IMWRITE_PNG_COMPRESSION, 9])


def write_tiff(path: str | Path, image16: np.ndarray) -> Path:
    """16-bit grayscale TIFF (LZW) holding the 12-bit values unscaled (0..4095)."""
    import cv2

    return _imwrite(path, image16, [cv2.IMWRITE_TIFF_COMPRESSION, 5])


def truth_path(image_path: str | Path) -> Path:
    """``<image>.truth.json`` next to the image (``a/b.dcm`` -> ``a/b.dcm.truth.json``)."""
    p = Path(image_path)
    return p.with_name(p.name + ".truth.json")


def write_truth(path: str | Path, truth: BaseModel) -> Path:
    """Write a truth model (e.g. ``RenderTruth``) as indented JSON."""
    p = Path(path)
    p.parent.mkdir(parents=True, exist_ok=True)
    p.write_text(truth.model_dump_json(indent=1) + "\n", encoding="utf-8")
    return p


def write_image(
    path: str | Path,
    image: np.ndarray,
    *,
    fmt: Literal["dicom", "png", "tiff"],
    meta: AcquisitionTags | None = None,
    photometric: Literal["MONOCHROME2", "MONOCHROME1"] = "MONOCHROME2",
    transfer_syntax: str = "explicit",
) -> Path:
    """Write ``image`` as DICOM (needs ``meta``), PNG or TIFF."""
    if fmt == "dicom":
        if meta is None:
            raise InputError("DICOM output needs acquisition tags")
        return write_dicom(path, image, meta=meta, photometric=photometric,
                           transfer_syntax=transfer_syntax)
    if fmt == "png":
        return write_png(path, image)
    if fmt == "tiff":
        return write_tiff(path, image)
    raise InputError(f"unknown image format {fmt!r}", hint="use dicom, png or tiff")


def write_fleet(
    out_dir: str | Path,
    *,
    phantom=None,
    transfer_syntax: str = "rle",
    serials: list[str] | None = None,
    pairs: list[int] | None = None,
    on_image: Callable[[Path], None] | None = None,
) -> list[Path]:
    """Render and write the whole sample fleet (``sample_data/fleet`` layout).

    ``<out_dir>/<serial>/<date>_<pair>_<view>.dcm`` with ``.truth.json`` sidecars, and
    ``<out_dir>/fleet.json`` (the :class:`carmcheck.synth.fleet.FleetSpec`: the true intrinsics).
    ``serials`` / ``pairs`` (1..4) restrict which images are written; every image is the same
    bytes whichever subset is asked for, and ``fleet.json`` always describes the whole fleet.

    Returns
    -------
    list of Path
        The image files written.
    """
    from carmcheck.synth.fleet import NOMINAL_SID_MM, SOURCE_ISO_MM, fleet_spec, render_fleet
    from carmcheck.match.phantom import default_phantom

    ph = phantom or default_phantom()
    full = fleet_spec(ph)
    spec = full
    if serials:
        unknown = sorted(set(serials) - {u.serial for u in spec.units})
        if unknown:
            raise InputError(f"unknown serial(s) {', '.join(unknown)}",
                             hint="the fleet has " + ", ".join(u.serial for u in spec.units))
        spec = spec.model_copy(update={"units": [u for u in spec.units if u.serial in serials]})
    if pairs:
        bad = sorted(set(pairs) - {p.index for u in spec.units for p in u.pairs})
        if bad:
            raise InputError(f"unknown pair number(s) {', '.join(map(str, bad))}",
                             hint="pairs are numbered 1 to 4")
        spec = spec.model_copy(update={"units": [
            u.model_copy(update={"pairs": [p for p in u.pairs if p.index in pairs]})
            for u in spec.units]})
    root = Path(out_dir)
    root.mkdir(parents=True, exist_ok=True)
    written = []
    for item in render_fleet(ph, spec):
        u = item.unit
        meta = AcquisitionTags(
            serial=u.serial,
            manufacturer=u.manufacturer,
            model=u.model,
            view=item.view,
            pixel_spacing_mm=spec.pixel_spacing_mm,
            sid_mm=NOMINAL_SID_MM,  # what the unit writes: the nominal value, not its truth
            source_patient_mm=SOURCE_ISO_MM,
            acquired_at=item.acquired_at,
            shutter_centre_px=u.field_centre_px,
            shutter_radius_px=u.field_radius_px,
            series_number=item.pair,
            instance_number=1 if item.view == "AP" else 2,
        )
        path = root / u.serial / f"{item.filename_stem}.dcm"
        write_dicom(path, item.rendered.image, meta=meta, photometric=u.photometric,
                    transfer_syntax=transfer_syntax)
        write_truth(truth_path(path), item.rendered.truth)
        written.append(path)
        if on_image is not None:
            on_image(path)
    (root / "fleet.json").write_text(full.model_dump_json(indent=1) + "\n", encoding="utf-8")
    return written
