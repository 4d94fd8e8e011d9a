"""Glue between registry records and the pure inputs of perturb, check, report and the node.

Registry records (:mod:`carmcheck.store.registry`) become :class:`carmcheck.qa.check.BaselineView`,
:class:`carmcheck.qa.check.ViewObservation` and :class:`carmcheck.qa.check.StudyBound`; the phantom
of a baseline is verified. The registry is passed in (a :class:`carmcheck.store.registry.Registry`,
or anything with its public reading methods): this module imports no store.
"""

from __future__ import annotations

import datetime as dt
from pathlib import Path
from typing import Any

from carmcheck.qa.check import VIEWS, BaselineView, StudyBound, ViewObservation
from carmcheck.errors import AnalysisError, InputError, RegistryError

__all__ = [
    "parse_time",
    "baseline_views",
    "require_baselines",
    "observation_from_record",
    "observation_from_acquisition",
    "study_bound",
    "load_phantom_for",
    "known_serials_hint",
]


def parse_time(text: str | None) -> dt.datetime | None:
    """ISO text from the registry to a datetime (None stays None)."""
    if not text:
        return None
    try:
        return dt.datetime.fromisoformat(str(text))
    except ValueError:
        return None


def baseline_views(recs: dict[str, Any]) -> dict[str, BaselineView]:
    """``{"AP": BaselineView, "LAT": BaselineView}`` from the serial's baseline records."""
    out = {}
    for v, r in recs.items():
        k = (r.k1 or 0.0, r.k2 or 0.0) if (r.k1 or r.k2) else None
        out[v] = BaselineView(
            f_px=r.f_px, cx_px=r.cx_px, cy_px=r.cy_px, dist_k=k,
            pixel_spacing_mm=r.pixel_spacing_mm, calibrated_at=r.created_at,
        )
    return out


def known_serials_hint(reg: Any) -> str:
    serials = [d.serial for d in reg.devices()]
    if not serials:
        return f"the registry {reg.path} holds no device yet; run carmcheck calibrate first"
    shown = ", ".join(serials[:8]) + (" ..." if len(serials) > 8 else "")
    return f"serials in the registry {reg.path}: {shown}"


def require_baselines(reg: Any, serial: str) -> dict[str, Any]:
    """The serial's AP and LAT baseline records, or :class:`AnalysisError` naming what is missing."""
    recs = reg.baselines(serial)
    missing = [v for v in VIEWS if v not in recs]
    if missing:
        if reg.device(serial) is None:
            raise InputError(f"serial {serial} is not in the registry", hint=known_serials_hint(reg))
        raise AnalysisError(
            f"serial {serial} has no baseline calibration of {' and '.join(missing)}",
            hint=f"run carmcheck calibrate --serial {serial} with AP and LAT images",
        )
    return recs


def load_phantom_for(phantom_file: Path | None, baselines: dict[str, Any]):
    """The phantom to use (``--phantom`` or the bundled one), checked against the baseline's."""
    from carmcheck.match.phantom import default_phantom, load_phantom

    phantom = load_phantom(phantom_file) if phantom_file is not None else default_phantom()
    sha = phantom.sha256()
    for v, rec in baselines.items():
        if rec.phantom_sha256 and rec.phantom_sha256 != sha:
            raise InputError(
                f"the {v} baseline was calibrated with phantom {rec.phantom_name!r} "
                f"(sha256 {rec.phantom_sha256[:12]}...), not with {phantom.name!r} "
                f"(sha256 {sha[:12]}...)",
                hint="pass the phantom of the baseline with --phantom FILE",
            )
    return phantom


def observation_from_record(rec: Any) -> ViewObservation:
    """A stored acquisition's matched detections (as written by ``calibrate``/``check``)."""
    det = rec.detections or {}
    matched = det.get("matched") if isinstance(det, dict) else None
    if not matched:
        raise AnalysisError(
            f"stored acquisition {rec.id} ({rec.view}, sha256 {rec.sha256[:12]}...) has no "
            "matched detections",
            hint="recalibrate the serial with carmcheck calibrate",
        )
    if rec.view not in VIEWS:
        raise AnalysisError(f"stored acquisition {rec.id} has no view (AP/LAT)")
    shape = (rec.tags or {}).get("shape")
    return ViewObservation(
        view=rec.view,
        ids=[m["id"] for m in matched],
        points_px=[(float(m["x_px"]), float(m["y_px"])) for m in matched],
        sha256=rec.sha256,
        acquired_at=parse_time(rec.acquired_at),
        pixel_spacing_mm=rec.pixel_spacing_mm,
        image_shape=tuple(shape) if shape else None,
    )


def observation_from_acquisition(acq: Any, view: str) -> ViewObservation:
    """A freshly ingested :class:`carmcheck.qa.ingest.Acquisition` (after ``require_matched``)."""
    return ViewObservation(
        view=view,
        ids=acq.ids,
        points_px=[tuple(p) for p in acq.points_px().tolist()],
        sha256=acq.sha256,
        acquired_at=acq.meta.acquired_at,
        pixel_spacing_mm=acq.pixel_spacing_mm,
        image_shape=tuple(acq.meta.shape),
    )


def study_bound(rec: Any) -> StudyBound:
    """What the latest study record vouches for (see :mod:`carmcheck.qa.check`)."""
    result = rec.result or {}
    pp_levels = (result.get("params") or {}).get("pp_levels") or []
    max_pp = rec.bound_pp_px if rec.bound_pp_px is not None else (max(pp_levels) if pp_levels else None)
    if max_pp is None:
        raise RegistryError(
            f"tolerance study {rec.id} of {rec.serial} records no principal-point level",
            hint=f"run carmcheck perturb --serial {rec.serial} again",
        )
    verdict = rec.verdict if rec.verdict in ("PASS", "FAIL") else "FAIL"
    return StudyBound(
        bound_focal_px=rec.bound_focal_px, max_pp_px=float(max_pp), verdict=verdict,
        tolerance_study_at=rec.created_at, tolerance_study_id=rec.id,
    )
