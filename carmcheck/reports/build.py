"""Assemble report models from registry records: pick the latest, name the verdicts; no numerics.

Current status of a serial (what decides ``report``'s exit code)
----------------------------------------------------------------
- **FAIL** when the latest tolerance study's verdict is FAIL or the latest check's verdict is
  FAIL. Older checks are history: a FAIL that a later check superseded does not make the
  report fail.
- **STALE** otherwise, when the serial lacks a baseline, a tolerance study or a check, when the
  latest check is older than ``max_age_days``, or when the latest study or check predates the
  current baseline (it judged another calibration).
- **PASS** otherwise.
"""

from __future__ import annotations

import datetime as dt
from collections.abc import Sequence
from typing import Any

from carmcheck.qa.check import CheckResult
from carmcheck.reports.model import (
    BaselineSummary,
    CheckSummary,
    FleetReport,
    FleetRow,
    OverlaySource,
    SerialReport,
    Status,
    StudySummary,
)
from carmcheck.qa.tolerance import ToleranceStudy

__all__ = ["baseline_summary", "status_of", "serial_report", "fleet_row", "fleet_report"]


def _utc(t: dt.datetime) -> dt.datetime:
    return t if t.tzinfo else t.replace(tzinfo=dt.timezone.utc)


def baseline_summary(rec: Any) -> BaselineSummary:
    """From a :class:`carmcheck.store.registry.CalibrationRecord`."""
    return BaselineSummary(
        view=rec.view,
        calibration_id=rec.id,
        calibrated_at=_utc(rec.created_at),
        f_px=rec.f_px,
        std_f_px=rec.std_f_px,
        f_mm=rec.f_mm,
        cx_px=rec.cx_px,
        std_cx_px=rec.std_cx_px,
        cy_px=rec.cy_px,
        std_cy_px=rec.std_cy_px,
        k1=rec.k1,
        k2=rec.k2,
        rms_px=rec.rms_px,
        n_images=rec.n_images,
        phantom=rec.phantom_name,
        carmcheck_version=rec.carmcheck_version,
    )


def status_of(
    *,
    baseline: dict[str, BaselineSummary],
    study: StudySummary | None,
    last_check: CheckSummary | None,
    now: dt.datetime,
    max_age_days: float,
) -> Status:
    """The rules of the module docstring."""
    fail: list[str] = []
    stale: list[str] = []
    base_at = max((b.calibrated_at for b in baseline.values()), default=None)
    if len(baseline) < 2:
        missing = [v for v in ("AP", "LAT") if v not in baseline]
        stale.append(f"no baseline calibration of {' and '.join(missing)}")
    if study is None:
        stale.append("no tolerance study")
    else:
        if study.result.verdict == "FAIL":
            bound = study.result.bound_focal_px
            fail.append(
                f"tolerance study {study.created_at.date().isoformat()} FAILed"
                + (f" (bound ±{bound:g} px)" if bound is not None else " (no bound)")
            )
        if base_at is not None and study.created_at < base_at:
            stale.append("the latest tolerance study predates the current baseline")
    if last_check is None:
        stale.append("no check")
    else:
        if last_check.result.verdict == "FAIL":
            fail.append(
                f"latest check {last_check.created_at.date().isoformat()} FAILed: "
                + "; ".join(last_check.result.reasons[:3])
            )
        age = (now - last_check.created_at).total_seconds() / 86400.0
        if age > max_age_days:
            stale.append(f"latest check is {age:.0f} days old (limit {max_age_days:g})")
        if base_at is not None and last_check.created_at < base_at:
            stale.append("the latest check predates the current baseline")
    overall = "FAIL" if fail else "STALE" if stale else "PASS"
    return Status(
        study=study.result.verdict if study else None,
        last_check=last_check.result.verdict if last_check else None,
        last_check_at=last_check.created_at if last_check else None,
        overall=overall,
        why=fail + stale,
    )


def _parse(model: Any, rec: Any, what: str) -> Any:
    from pydantic import ValidationError

    from carmcheck.errors import RegistryError

    try:
        return model.model_validate(rec.result)
    except ValidationError as exc:
        raise RegistryError(
            f"{what} {rec.id} of {rec.serial} (stored by carmcheck "
            f"{getattr(rec, 'carmcheck_version', '?')}) is in a form this carmcheck cannot read: "
            f"{exc.errors()[0]['msg']}",
            hint="report it with a newer carmcheck, or rerun the study / check",
        ) from exc


def _study(rec: Any) -> StudySummary | None:
    if rec is None:
        return None
    return StudySummary(
        tolerance_study_id=rec.id,
        created_at=_utc(rec.created_at),
        result=_parse(ToleranceStudy, rec, "tolerance study"),
    )


def _checks(recs: Sequence[Any]) -> list[CheckSummary]:
    return [
        CheckSummary(
            check_id=r.id, created_at=_utc(r.created_at), result=_parse(CheckResult, r, "check")
        )
        for r in recs
    ]


def serial_report(
    serial: str,
    *,
    device: Any,
    baselines: dict[str, Any],
    study: Any,
    checks: Sequence[Any],
    overlays: Sequence[OverlaySource],
    now: dt.datetime,
    max_age_days: float,
    version: str,
) -> SerialReport:
    """Assemble ``report SERIAL`` from registry records (device, baselines, latest study, checks)."""
    base = {v: baseline_summary(r) for v, r in sorted(baselines.items())}
    st = _study(study)
    ch = _checks(checks)
    return SerialReport(
        serial=serial,
        manufacturer=getattr(device, "manufacturer", None),
        model=getattr(device, "model", None),
        generated_at=_utc(now),
        max_age_days=max_age_days,
        carmcheck_version=version,
        status=status_of(
            baseline=base, study=st, last_check=ch[-1] if ch else None, now=_utc(now),
            max_age_days=max_age_days,
        ),
        baseline=base,
        study=st,
        checks=ch,
        overlays=list(overlays),
    )


def fleet_row(
    serial: str, *, device: Any, baselines: dict[str, Any], study: Any, checks: Sequence[Any],
    now: dt.datetime, max_age_days: float,
) -> FleetRow:
    """One row of ``report --all``."""
    base = {v: baseline_summary(r) for v, r in baselines.items()}
    st = _study(study)
    ch = _checks(checks[-1:])
    last = ch[-1] if ch else None
    status = status_of(baseline=base, study=st, last_check=last, now=_utc(now),
                       max_age_days=max_age_days)
    return FleetRow(
        serial=serial,
        manufacturer=getattr(device, "manufacturer", None),
        model=getattr(device, "model", None),
        last_calibration_at=max((b.calibrated_at for b in base.values()), default=None),
        bound_focal_px=st.result.bound_focal_px if st else None,
        study_verdict=st.result.verdict if st else None,
        tolerance_study_at=st.created_at if st else None,
        last_check_at=last.created_at if last else None,
        last_check_verdict=last.result.verdict if last else None,
        last_check_rmse_mm=last.result.rmse_mm if last else None,
        overall=status.overall,
        why=status.why,
    )


def fleet_report(rows: Sequence[FleetRow], *, now: dt.datetime, max_age_days: float,
                 version: str) -> FleetReport:
    return FleetReport(generated_at=_utc(now), max_age_days=max_age_days,
                       carmcheck_version=version, rows=sorted(rows, key=lambda r: r.serial))
