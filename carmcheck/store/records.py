"""The records the registry hands back: frozen pydantic models, one per table and for history.

``.result`` (and ``criteria``, ``tags``, ``detections``) is the stored JSON as plain data; time
stamps are aware UTC datetimes on both backends.
"""

from __future__ import annotations

from datetime import datetime
from typing import Any

from pydantic import BaseModel, ConfigDict

__all__ = [
    "DeviceRecord",
    "AcquisitionRecord",
    "CalibrationRecord",
    "PromotionRecord",
    "StudyRecord",
    "CheckRecord",
    "CalibrationChange",
    "HistoryCalibration",
    "HistoryPromotion",
    "HistoryStudy",
    "HistoryCheck",
    "History",
]


class _Record(BaseModel):
    model_config = ConfigDict(frozen=True, defer_build=True)  # cheap import; built on use


class DeviceRecord(_Record):
    """One C-arm, keyed by its DeviceSerialNumber."""

    serial: str
    manufacturer: str | None = None
    model: str | None = None
    first_seen: datetime


class AcquisitionRecord(_Record):
    """One ingested image file (identified by the SHA-256 of its bytes)."""

    id: int
    serial: str
    path: str
    sha256: str
    view: str | None = None
    acquired_at: str | None = None
    pixel_spacing_mm: float | None = None
    tags: dict = {}
    detections: Any = None
    created_at: datetime


class CalibrationRecord(_Record):
    """One view's intrinsics from ``carmcheck calibrate``; ``result`` is the stored JSON."""

    id: int
    serial: str
    view: str
    f_px: float
    cx_px: float
    cy_px: float
    k1: float | None = None
    k2: float | None = None
    std_f_px: float | None = None
    std_cx_px: float | None = None
    std_cy_px: float | None = None
    rms_px: float | None = None
    n_images: int
    pixel_spacing_mm: float | None = None
    f_mm: float | None = None
    phantom_name: str
    phantom_sha256: str
    #: the phantom file's text and its format ("json" / "yaml"); None when stored before the
    #: registry kept phantom files (schema version 2 and older)
    phantom_text: str | None = None
    phantom_format: str | None = None
    no_baseline: bool = False
    carmcheck_version: str
    created_at: datetime
    acquisition_ids: list[int] = []
    result: dict = {}


class PromotionRecord(_Record):
    """``carmcheck registry promote``: from ``created_at`` on, ``calibration_id`` is the baseline
    of its serial and view (until a later calibration or promotion)."""

    id: int
    serial: str
    view: str
    calibration_id: int
    previous_calibration_id: int | None = None  # the baseline it replaced
    note: str | None = None
    carmcheck_version: str
    created_at: datetime


class StudyRecord(_Record):
    """One tolerance study (``carmcheck perturb``); ``result`` is the stored JSON."""

    id: int
    serial: str
    verdict: str
    bound_focal_px: float | None = None
    bound_pp_px: float | None = None
    criteria: dict = {}
    carmcheck_version: str
    created_at: datetime
    calibration_ids: list[int] = []
    result: dict = {}


class CheckRecord(_Record):
    """One routine check (``carmcheck check``); ``result`` is the stored JSON."""

    id: int
    serial: str
    verdict: str
    rmse_mm: float | None = None
    reprojection_px: float | None = None
    drift_f_px: float | None = None
    drift_pp_px: float | None = None
    study_id: int | None = None
    carmcheck_version: str
    created_at: datetime
    acquisition_ids: list[int] = []
    calibration_ids: list[int] = []
    result: dict = {}


class CalibrationChange(_Record):
    """Change from the previous calibration of the same serial and view."""

    previous_id: int
    days: float
    delta_f_px: float
    delta_cx_px: float
    delta_cy_px: float
    delta_pp_px: float  # length of the principal point's move


class HistoryCalibration(_Record):
    id: int
    created_at: datetime
    view: str
    f_px: float
    cx_px: float
    cy_px: float
    std_f_px: float | None = None
    std_cx_px: float | None = None
    std_cy_px: float | None = None
    rms_px: float | None = None
    f_mm: float | None = None
    n_images: int
    phantom_name: str
    phantom_sha256: str
    phantom_stored: bool  # the phantom file's content is in the registry
    no_baseline: bool
    is_baseline: bool  # the current baseline of its view
    carmcheck_version: str
    change: CalibrationChange | None = None  # None for the first calibration of a view


class HistoryPromotion(_Record):
    id: int
    created_at: datetime
    view: str
    calibration_id: int
    previous_calibration_id: int | None = None
    note: str | None = None


class HistoryStudy(_Record):
    id: int
    created_at: datetime
    verdict: str
    bound_focal_px: float | None = None
    bound_pp_px: float | None = None


class HistoryCheck(_Record):
    id: int
    created_at: datetime
    verdict: str
    rmse_mm: float | None = None
    reprojection_px: float | None = None
    drift_f_px: float | None = None
    drift_pp_px: float | None = None


class History(_Record):
    """Everything ``carmcheck history`` shows for one serial, oldest first."""

    serial: str
    registry: str
    device: DeviceRecord | None = None
    calibrations: list[HistoryCalibration] = []
    promotions: list[HistoryPromotion] = []
    studies: list[HistoryStudy] = []
    checks: list[HistoryCheck] = []

    @property
    def empty(self) -> bool:
        return not (self.calibrations or self.studies or self.checks)
