"""Calibrations, the baseline of each serial and view, and baseline promotions.

**Baseline.** Two kinds of event make a calibration the baseline of its serial and view: being
stored without ``--no-baseline`` (at its ``created_at``), and a promotion
(``carmcheck registry promote``, at the promotion's ``created_at``). The baseline is the
calibration of the latest event (by time; at equal times a promotion after a calibration, then by
id). A promotion is a row of its own: no calibration is ever changed, so the record shows which
calibration was the baseline at any moment.
"""

from __future__ import annotations

import json
from collections.abc import Iterable
from datetime import datetime
from typing import Any

import sqlalchemy as sa
from pydantic import BaseModel

from carmcheck.errors import RegistryError
from carmcheck.store.records import CalibrationRecord, PromotionRecord
from carmcheck.store.schema import baseline_promotions as pro_t
from carmcheck.store.schema import calibration_acquisitions as cal_acq_t
from carmcheck.store.schema import calibrations as cal_t
from carmcheck.store.values import (
    VIEWS,
    as_dict,
    carmcheck_version,
    check_serial,
    check_view,
    dump,
    opt_float,
)

PHANTOM_FORMATS = ("json", "yaml")


class CalibrationsAPI:
    """Calibrations and baselines (mixed into :class:`~carmcheck.store.registry.Registry`)."""

    def add_calibration(
        self,
        serial: str,
        view: str,
        result: BaseModel | dict,
        *,
        acquisition_ids: Iterable[int],
        phantom_name: str,
        phantom_sha256: str,
        phantom_text: str | None = None,
        phantom_format: str | None = None,
        no_baseline: bool = False,
        f_px: float | None = None,
        cx_px: float | None = None,
        cy_px: float | None = None,
        k1: float | None = None,
        k2: float | None = None,
        std_f_px: float | None = None,
        std_cx_px: float | None = None,
        std_cy_px: float | None = None,
        rms_px: float | None = None,
        n_images: int | None = None,
        pixel_spacing_mm: float | None = None,
        f_mm: float | None = None,
        created_at: datetime | None = None,
    ) -> int:
        """Store one view's calibration with links to the acquisitions it used.

        Key columns not passed are read from ``result`` when it follows the per-view JSON
        contract of ``carmcheck calibrate`` (``f_px``, ``cx_px``, ``cy_px``, ``f_mm``,
        ``std: {f_px, cx_px, cy_px}``, ``rms_px``, ``images``, and ``k1`` / ``k2`` or
        ``distortion: {k1, k2}``); ``n_images`` defaults to the number of acquisitions.

        Parameters
        ----------
        serial : str
        view : {"AP", "LAT"}
        result : BaseModel or dict
            Stored whole as JSON (the model's ``model_dump_json()``).
        acquisition_ids : iterable of int
            At least one; each must belong to ``serial``.
        phantom_name, phantom_sha256 : str
            The phantom definition used.
        phantom_text, phantom_format : str, optional
            The phantom file's text and its format ("json" or "yaml"): stored so that later
            commands use the very phantom of the baseline.
        no_baseline : bool
            ``carmcheck calibrate --no-baseline``: keep the record but do not make it the
            baseline.

        Returns
        -------
        int
            The calibration id.
        """
        serial = check_serial(serial)
        view = check_view(view)
        acq_ids = sorted({int(a) for a in acquisition_ids})
        if not acq_ids:
            raise ValueError("a calibration needs at least one acquisition id")
        if (phantom_text is None) != (phantom_format is None):
            raise ValueError("phantom_text and phantom_format go together")
        if phantom_format is not None and phantom_format not in PHANTOM_FORMATS:
            raise ValueError(f"phantom_format must be 'json' or 'yaml', not {phantom_format!r}")
        res = as_dict(result)
        std = res.get("std") if isinstance(res.get("std"), dict) else {}
        dist = res.get("distortion") if isinstance(res.get("distortion"), dict) else {}

        def pick(given: Any, *candidates: Any) -> Any:
            if given is not None:
                return given
            return next((c for c in candidates if c is not None), None)

        values = {
            "f_px": opt_float(pick(f_px, res.get("f_px"))),
            "cx_px": opt_float(pick(cx_px, res.get("cx_px"))),
            "cy_px": opt_float(pick(cy_px, res.get("cy_px"))),
        }
        for key, value in values.items():
            if value is None:
                raise ValueError(f"calibration needs a finite {key} (argument or result[{key!r}])")
        n = pick(n_images, res.get("images") if isinstance(res.get("images"), int) else None,
                 res.get("n_images"))
        payload = dump(result, "result")
        with self._writing():
            self._check_acquisitions(serial, acq_ids)  # every check before the first write
            self._ensure_device(serial)
            res_ins = self._x(cal_t.insert().values(
                serial=serial, view=view, **values,
                k1=opt_float(pick(k1, res.get("k1"), dist.get("k1"))),
                k2=opt_float(pick(k2, res.get("k2"), dist.get("k2"))),
                std_f_px=opt_float(pick(std_f_px, std.get("f_px"), res.get("std_f_px"))),
                std_cx_px=opt_float(pick(std_cx_px, std.get("cx_px"), res.get("std_cx_px"))),
                std_cy_px=opt_float(pick(std_cy_px, std.get("cy_px"), res.get("std_cy_px"))),
                rms_px=opt_float(pick(rms_px, res.get("rms_px"))),
                n_images=int(n if n is not None else len(acq_ids)),
                pixel_spacing_mm=opt_float(pick(pixel_spacing_mm, res.get("pixel_spacing_mm"))),
                f_mm=opt_float(pick(f_mm, res.get("f_mm"))),
                phantom_name=str(phantom_name), phantom_sha256=str(phantom_sha256),
                phantom_text=phantom_text, phantom_format=phantom_format,
                no_baseline=bool(no_baseline), carmcheck_version=carmcheck_version(),
                created_at=self._stamp(created_at), result=payload,
            ))
            cal_id = int(res_ins.inserted_primary_key[0])
            self._insert_links(cal_acq_t, "calibration_id", cal_id, "acquisition_id", acq_ids)
        return cal_id

    def calibration(self, calibration_id: int) -> CalibrationRecord | None:
        """One calibration by id, or None."""
        found = self._calibrations(self._select_calibrations().where(cal_t.c.id == calibration_id))
        return found[0] if found else None

    def calibrations(self, serial: str, *, view: str | None = None) -> list[CalibrationRecord]:
        """A serial's calibrations (optionally of one view), oldest first."""
        stmt = self._select_calibrations().where(cal_t.c.serial == check_serial(serial))
        if view is not None:
            stmt = stmt.where(cal_t.c.view == check_view(view))
        return self._calibrations(stmt.order_by(cal_t.c.created_at, cal_t.c.id))

    def latest_calibration(self) -> CalibrationRecord | None:
        """The most recently stored calibration of any serial, or None."""
        found = self._calibrations(self._select_calibrations()
                                   .order_by(cal_t.c.created_at.desc(), cal_t.c.id.desc()).limit(1))
        return found[0] if found else None

    def baseline(self, serial: str, view: str) -> CalibrationRecord | None:
        """The current baseline of serial/view (see the module docstring), or None."""
        serial, view = check_serial(serial), check_view(view)
        events = sa.select(
            cal_t.c.id.label("calibration_id"), cal_t.c.created_at.label("at"),
            sa.literal(0).label("kind"), cal_t.c.id.label("seq"),
        ).where(cal_t.c.serial == serial, cal_t.c.view == view, sa.not_(cal_t.c.no_baseline))
        if self._has("baseline_promotions"):
            events = sa.union_all(events, sa.select(
                pro_t.c.calibration_id, pro_t.c.created_at, sa.literal(1), pro_t.c.id,
            ).where(pro_t.c.serial == serial, pro_t.c.view == view))
        ev = events.subquery()
        stmt = (self._select_calibrations().join(ev, cal_t.c.id == ev.c.calibration_id)
                .order_by(ev.c.at.desc(), ev.c.kind.desc(), ev.c.seq.desc()).limit(1))
        found = self._calibrations(stmt)
        return found[0] if found else None

    def baselines(self, serial: str) -> dict[str, CalibrationRecord]:
        """The current baseline of each view that has one: ``{"AP": ..., "LAT": ...}``."""
        out = {}
        with self._reading():
            for view in VIEWS:
                rec = self.baseline(serial, view)
                if rec is not None:
                    out[view] = rec
        return out

    def promote(self, calibration_id: int, *, note: str | None = None) -> PromotionRecord | None:
        """Make a calibration (e.g. one stored with ``no_baseline``) the baseline of its view.

        Records a promotion; changes no calibration. Returns the promotion, or None when the
        calibration already is the baseline (nothing recorded).

        Raises
        ------
        RegistryError
            No calibration has this id.
        """
        with self._writing():
            cal = self.calibration(calibration_id)
            if cal is None:
                raise RegistryError(
                    f"calibration {calibration_id} is not in registry {self.location.display}",
                    hint="'carmcheck history SERIAL' lists the calibration ids",
                )
            current = self.baseline(cal.serial, cal.view)
            if current is not None and current.id == cal.id:
                return None
            res = self._x(pro_t.insert().values(
                serial=cal.serial, view=cal.view, calibration_id=cal.id,
                previous_calibration_id=current.id if current is not None else None,
                note=note.strip() if note and note.strip() else None,
                carmcheck_version=carmcheck_version(), created_at=self._stamp(),
            ))
            pid = int(res.inserted_primary_key[0])
            rows = self._q(sa.select(pro_t).where(pro_t.c.id == pid))
        return PromotionRecord(**rows[0])

    def promotions(self, serial: str) -> list[PromotionRecord]:
        """A serial's baseline promotions, oldest first."""
        if not self._has("baseline_promotions"):
            return []
        rows = self._q(sa.select(pro_t).where(pro_t.c.serial == check_serial(serial))
                       .order_by(pro_t.c.created_at, pro_t.c.id))
        return [PromotionRecord(**r) for r in rows]

    def _select_calibrations(self) -> Any:
        return sa.select(*self._columns(cal_t))

    def _calibrations(self, stmt: Any) -> list[CalibrationRecord]:
        with self._reading():
            rows = self._q(stmt)
            links = self._links(cal_acq_t, "calibration_id", "acquisition_id",
                                [r["id"] for r in rows])
        out = []
        for row in rows:
            data = dict(row)
            data["result"] = json.loads(data["result"])
            data["acquisition_ids"] = links[int(data["id"])]
            out.append(CalibrationRecord(**data))
        return out
