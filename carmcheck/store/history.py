"""A serial's record over time, as ``carmcheck history`` shows it."""

from __future__ import annotations

import math

from carmcheck.store.records import (
    CalibrationChange,
    CalibrationRecord,
    History,
    HistoryCalibration,
    HistoryCheck,
    HistoryPromotion,
    HistoryStudy,
)
from carmcheck.store.values import check_serial


class HistoryAPI:
    """(mixed into :class:`~carmcheck.store.registry.Registry`)"""

    def history(self, serial: str) -> History:
        """A serial's calibrations, promotions, studies and checks, oldest first, with each
        calibration's change from the previous one of the same view."""
        serial = check_serial(serial)
        with self._reading():
            cals = self.calibrations(serial)
            current = {v: b.id for v, b in self.baselines(serial).items()}
            promotions = self.promotions(serial)
            studies = self.studies(serial)
            checks = self.checks(serial)
            device = self.device(serial)
        previous: dict[str, CalibrationRecord] = {}
        hist_cals = []
        for c in cals:
            prev = previous.get(c.view)
            change = None
            if prev is not None:
                dcx, dcy = c.cx_px - prev.cx_px, c.cy_px - prev.cy_px
                change = CalibrationChange(
                    previous_id=prev.id,
                    days=(c.created_at - prev.created_at).total_seconds() / 86400.0,
                    delta_f_px=c.f_px - prev.f_px,
                    delta_cx_px=dcx,
                    delta_cy_px=dcy,
                    delta_pp_px=math.hypot(dcx, dcy),
                )
            previous[c.view] = c
            hist_cals.append(
                HistoryCalibration(
                    id=c.id, created_at=c.created_at, view=c.view, f_px=c.f_px, cx_px=c.cx_px,
                    cy_px=c.cy_px, std_f_px=c.std_f_px, std_cx_px=c.std_cx_px,
                    std_cy_px=c.std_cy_px, rms_px=c.rms_px, f_mm=c.f_mm, n_images=c.n_images,
                    phantom_name=c.phantom_name, phantom_sha256=c.phantom_sha256,
                    phantom_stored=c.phantom_text is not None, no_baseline=c.no_baseline,
                    is_baseline=current.get(c.view) == c.id,
                    carmcheck_version=c.carmcheck_version, change=change,
                )
            )
        return History(
            serial=serial, registry=str(self.path), device=device, calibrations=hist_cals,
            promotions=[
                HistoryPromotion(
                    id=p.id, created_at=p.created_at, view=p.view,
                    calibration_id=p.calibration_id,
                    previous_calibration_id=p.previous_calibration_id, note=p.note,
                )
                for p in promotions
            ],
            studies=[
                HistoryStudy(
                    id=s.id, created_at=s.created_at, verdict=s.verdict,
                    bound_focal_px=s.bound_focal_px, bound_pp_px=s.bound_pp_px,
                )
                for s in studies
            ],
            checks=[
                HistoryCheck(
                    id=k.id, created_at=k.created_at, verdict=k.verdict, rmse_mm=k.rmse_mm,
                    reprojection_px=k.reprojection_px, drift_f_px=k.drift_f_px,
                    drift_pp_px=k.drift_pp_px,
                )
                for k in checks
            ],
        )
