"""Tolerance studies (``carmcheck perturb``) and routine checks (``carmcheck check``)."""

from __future__ import annotations

import json
from collections.abc import Iterable
from datetime import datetime
from typing import Any

import sqlalchemy as sa
from pydantic import BaseModel

from carmcheck.store.records import CheckRecord, StudyRecord
from carmcheck.store.schema import calibrations as cal_t
from carmcheck.store.schema import check_acquisitions as chk_acq_t
from carmcheck.store.schema import check_calibrations as chk_cal_t
from carmcheck.store.schema import checks as chk_t
from carmcheck.store.schema import studies as stu_t
from carmcheck.store.schema import study_calibrations as stu_cal_t
from carmcheck.store.values import carmcheck_version, check_serial, dump, opt_float


class ResultsAPI:
    """Studies and checks (mixed into :class:`~carmcheck.store.registry.Registry`)."""

    # ---- tolerance studies -----------------------------------------------------------------

    def add_study(
        self,
        serial: str,
        result: BaseModel | dict,
        *,
        verdict: str,
        bound_focal_px: float | None,
        criteria: BaseModel | dict,
        bound_pp_px: float | None = None,
        calibration_ids: Iterable[int] = (),
        created_at: datetime | None = None,
    ) -> int:
        """Store a tolerance study (``carmcheck perturb``).

        Parameters
        ----------
        verdict : str
            E.g. "PASS" / "FAIL".
        bound_focal_px : float or None
            The largest focal-length error (px) that still meets the criteria.
        criteria : dict or BaseModel
            The acceptance criteria used (stored as JSON).
        bound_pp_px : float, optional
            The same for the principal point.
        calibration_ids : iterable of int
            The baseline calibrations the study started from.

        Returns
        -------
        int
            The study id.
        """
        serial = check_serial(serial)
        cal_ids = sorted({int(c) for c in calibration_ids})
        payload = dump(result, "result")
        crit = dump(criteria, "criteria")
        with self._writing():
            self._require_ids(cal_t, cal_ids, "calibration")  # every check before the first write
            self._ensure_device(serial)
            res = self._x(stu_t.insert().values(
                serial=serial, verdict=str(verdict), bound_focal_px=opt_float(bound_focal_px),
                bound_pp_px=opt_float(bound_pp_px), criteria=crit,
                carmcheck_version=carmcheck_version(), created_at=self._stamp(created_at),
                result=payload,
            ))
            study_id = int(res.inserted_primary_key[0])
            self._insert_links(stu_cal_t, "study_id", study_id, "calibration_id", cal_ids)
        return study_id

    def study(self, study_id: int) -> StudyRecord | None:
        """One study by id, or None."""
        return next(iter(self._studies(stu_t.c.id == study_id)), None)

    def studies(self, serial: str) -> list[StudyRecord]:
        """A serial's tolerance studies, oldest first."""
        return self._studies(stu_t.c.serial == check_serial(serial))

    def latest_study(self, serial: str) -> StudyRecord | None:
        """The serial's most recent tolerance study, or None."""
        found = self._studies(stu_t.c.serial == check_serial(serial), latest=True)
        return found[0] if found else None

    def _studies(self, where: Any, *, latest: bool = False) -> list[StudyRecord]:
        if not self._has("studies"):
            return []
        order = ((stu_t.c.created_at.desc(), stu_t.c.id.desc()) if latest
                 else (stu_t.c.created_at, stu_t.c.id))
        stmt = sa.select(stu_t).where(where).order_by(*order)
        with self._reading():
            rows = self._q(stmt.limit(1) if latest else stmt)
            cals = self._links(stu_cal_t, "study_id", "calibration_id", [r["id"] for r in rows])
        out = []
        for row in rows:
            data = dict(row)
            data["result"] = json.loads(data["result"])
            data["criteria"] = json.loads(data["criteria"])
            data["calibration_ids"] = cals[int(data["id"])]
            out.append(StudyRecord(**data))
        return out

    # ---- checks ----------------------------------------------------------------------------

    def add_check(
        self,
        serial: str,
        result: BaseModel | dict,
        *,
        verdict: str,
        rmse_mm: float | None,
        acquisition_ids: Iterable[int] = (),
        calibration_ids: Iterable[int] = (),
        study_id: int | None = None,
        reprojection_px: float | None = None,
        drift_f_px: float | None = None,
        drift_pp_px: float | None = None,
        created_at: datetime | None = None,
    ) -> int:
        """Store a routine check (``carmcheck check``).

        Parameters
        ----------
        verdict : str
            E.g. "PASS" / "FAIL".
        rmse_mm : float or None
            The check's 3D reconstruction RMSE.
        acquisition_ids : iterable of int
            The images checked (each must belong to ``serial``).
        calibration_ids : iterable of int
            The baseline calibrations compared against.
        study_id : int, optional
            The tolerance study whose bounds judged the check.
        reprojection_px, drift_f_px, drift_pp_px : float, optional
            Largest reprojection error, and the largest change of f and of the principal point
            from the baseline over the views (per-view figures belong in ``result``).

        Returns
        -------
        int
            The check id.
        """
        serial = check_serial(serial)
        acq_ids = sorted({int(a) for a in acquisition_ids})
        cal_ids = sorted({int(c) for c in calibration_ids})
        payload = dump(result, "result")
        with self._writing():
            self._check_acquisitions(serial, acq_ids)  # every check before the first write
            self._require_ids(cal_t, cal_ids, "calibration")
            self._require_ids(stu_t, [] if study_id is None else [int(study_id)], "study")
            self._ensure_device(serial)
            res = self._x(chk_t.insert().values(
                serial=serial, verdict=str(verdict), rmse_mm=opt_float(rmse_mm),
                reprojection_px=opt_float(reprojection_px), drift_f_px=opt_float(drift_f_px),
                drift_pp_px=opt_float(drift_pp_px), study_id=study_id,
                carmcheck_version=carmcheck_version(), created_at=self._stamp(created_at),
                result=payload,
            ))
            check_id = int(res.inserted_primary_key[0])
            self._insert_links(chk_acq_t, "check_id", check_id, "acquisition_id", acq_ids)
            self._insert_links(chk_cal_t, "check_id", check_id, "calibration_id", cal_ids)
        return check_id

    def check(self, check_id: int) -> CheckRecord | None:
        """One check by id, or None."""
        return next(iter(self._checks(chk_t.c.id == check_id)), None)

    def checks(self, serial: str) -> list[CheckRecord]:
        """A serial's checks, oldest first."""
        return self._checks(chk_t.c.serial == check_serial(serial))

    def _checks(self, where: Any) -> list[CheckRecord]:
        if not self._has("checks"):
            return []
        with self._reading():
            rows = self._q(sa.select(chk_t).where(where).order_by(chk_t.c.created_at, chk_t.c.id))
            ids = [r["id"] for r in rows]
            acqs = self._links(chk_acq_t, "check_id", "acquisition_id", ids)
            cals = self._links(chk_cal_t, "check_id", "calibration_id", ids)
        out = []
        for row in rows:
            data = dict(row)
            data["result"] = json.loads(data["result"])
            data["acquisition_ids"] = acqs[int(data["id"])]
            data["calibration_ids"] = cals[int(data["id"])]
            out.append(CheckRecord(**data))
        return out
