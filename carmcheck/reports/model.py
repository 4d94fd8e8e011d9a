"""The report models: what ``carmcheck report SERIAL`` and ``carmcheck report --all`` show.

One model feeds the text, the JSON and the HTML rendering. No file path of an acquisition is
ever part of a report (a path can carry a patient's name); images are named by view, date and
the first 12 hex digits of their sha256.
"""

from __future__ import annotations

import datetime as dt
from typing import Literal

from pydantic import BaseModel, ConfigDict

from carmcheck.qa.check import CheckResult
from carmcheck.qa.tolerance import ToleranceStudy

__all__ = [
    "Verdict",
    "Overall",
    "BaselineSummary",
    "StudySummary",
    "CheckSummary",
    "Detection",
    "OverlaySource",
    "Status",
    "SerialReport",
    "FleetRow",
    "FleetReport",
]

Verdict = Literal["PASS", "FAIL"]
Overall = Literal["PASS", "FAIL", "STALE"]


class _M(BaseModel):
    model_config = ConfigDict(frozen=True)


class BaselineSummary(_M):
    """The current baseline calibration of one view, with its 1-sigma uncertainties."""

    view: str
    calibration_id: int
    calibrated_at: dt.datetime
    f_px: float
    std_f_px: float | None
    f_mm: float | None
    cx_px: float
    std_cx_px: float | None
    cy_px: float
    std_cy_px: float | None
    k1: float | None = None
    k2: float | None = None
    rms_px: float | None
    n_images: int
    phantom: str
    carmcheck_version: str


class StudySummary(_M):
    """The latest tolerance study: when, and its whole result."""

    tolerance_study_id: int
    created_at: dt.datetime
    result: ToleranceStudy


class CheckSummary(_M):
    """One routine check of the history."""

    check_id: int
    created_at: dt.datetime
    result: CheckResult


class Detection(_M):
    id: str | None
    x: float
    y: float


class OverlaySource(_M):
    """One image of the detection overlays: which image, and whether its pixels were readable."""

    view: str
    origin: str  # "latest check" or "baseline calibration"
    sha256_12: str
    acquired_at: dt.datetime | None
    detections: list[Detection]
    image_shape: tuple[int, int] | None
    image_available: bool
    note: str | None = None


class Status(_M):
    """The verdicts the report shows as current (these decide the exit code)."""

    study: Verdict | None
    last_check: Verdict | None
    last_check_at: dt.datetime | None
    overall: Overall
    why: list[str]


class SerialReport(_M):
    """``carmcheck report SERIAL``."""

    kind: Literal["report"] = "report"
    serial: str
    manufacturer: str | None
    model: str | None
    generated_at: dt.datetime
    max_age_days: float
    carmcheck_version: str
    status: Status
    baseline: dict[str, BaselineSummary]
    study: StudySummary | None
    checks: list[CheckSummary]
    overlays: list[OverlaySource]


class FleetRow(_M):
    serial: str
    manufacturer: str | None
    model: str | None
    last_calibration_at: dt.datetime | None
    bound_focal_px: float | None
    study_verdict: Verdict | None
    tolerance_study_at: dt.datetime | None
    last_check_at: dt.datetime | None
    last_check_verdict: Verdict | None
    last_check_rmse_mm: float | None
    overall: Overall
    why: list[str]


class FleetReport(_M):
    """``carmcheck report --all``: one row per serial."""

    kind: Literal["fleet-report"] = "fleet-report"
    generated_at: dt.datetime
    max_age_days: float
    carmcheck_version: str
    rows: list[FleetRow]

    @property
    def any_fail(self) -> bool:
        return any(r.overall == "FAIL" for r in self.rows)
