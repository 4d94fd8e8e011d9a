"""Glue between registry records and the pure inputs of perturb, check, report and the node.

Registry records (:mod:`carmcheck.store.registry`) become :class:`carmcheck.qa.check.BaselineView`,
:class:`carmcheck.qa.check.ViewObservation` and :class:`carmcheck.qa.check.StudyBound`. The phantom
goes with the baseline: ``calibrate`` stores the phantom file's text with each calibration
(:func:`phantom_file_text`), and perturb, check and the node parse it back with
:func:`carmcheck.match.phantom.parse_phantom` (:func:`load_phantom_for`) unless ``--phantom`` is
given, which must then be the same phantom. The registry is passed in (a :class:`carmcheck.store.registry.Registry`,
or anything with its public reading methods): this module imports no store.
"""

from __future__ import annotations

import contextlib
import datetime as dt
import warnings
from collections.abc import Iterator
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
    "phantom_file_text",
    "stored_phantom",
    "load_phantom_for",
    "ingest_phantom",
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


def phantom_file_text(phantom_file: Path | None, phantom: Any) -> tuple[str, str]:
    """``(text, fmt)`` of the file ``phantom`` was loaded from (``--phantom``, or the bundled
    one): what ``calibrate`` stores with each calibration, ``fmt`` "json" or "yaml".

    Raises
    ------
    InputError
        The file cannot be read, or no longer holds ``phantom`` (it changed meanwhile).
    """
    from carmcheck.match.phantom import default_phantom_path, parse_phantom

    path = Path(phantom_file) if phantom_file is not None else default_phantom_path()
    fmt = "yaml" if path.suffix.lower() in {".yaml", ".yml"} else "json"
    try:
        text = path.read_text(encoding="utf-8")
    except OSError as exc:
        raise InputError(f"cannot read phantom file {path}: {exc.strerror or exc}",
                         hint="check the path") from exc
    with _quiet():
        same = parse_phantom(text, fmt=fmt, source=str(path)).sha256() == phantom.sha256()
    if not same:  # the file changed since it was loaded: store nothing uncertain
        raise InputError(f"phantom file {path} changed while it was read", hint="run it again")
    return text, fmt


@contextlib.contextmanager
def _quiet() -> Iterator[None]:
    """Parsing a phantom again does not repeat its load warnings (coplanar, ...) to the user."""
    from carmcheck.match.phantom import PhantomWarning

    with warnings.catch_warnings():
        warnings.simplefilter("ignore", PhantomWarning)
        yield


def stored_phantom(rec: Any):
    """The phantom stored with a calibration record, parsed with today's parser; None when the
    record predates the registry keeping phantom files."""
    from carmcheck.match.phantom import parse_phantom

    if rec.phantom_text is None:
        return None
    with _quiet():
        return parse_phantom(rec.phantom_text, fmt=rec.phantom_format,
                             source=f"stored with calibration {rec.id}")


def _baseline_phantom(rec: Any):
    """The phantom of one baseline: stored with it, or the bundled one when its hash says so."""
    from carmcheck.match.phantom import default_phantom

    phantom = stored_phantom(rec)
    if phantom is not None:
        return phantom
    if rec.phantom_sha256 == default_phantom().sha256():
        return default_phantom()
    raise InputError(
        f"the {rec.view} baseline of {rec.serial} (calibration {rec.id}) was stored before the "
        f"registry kept phantom files; it records phantom {rec.phantom_name!r} (sha256 "
        f"{rec.phantom_sha256[:12]}...)",
        hint="pass that phantom's file with --phantom FILE",
    )


def load_phantom_for(phantom_file: Path | None, baselines: dict[str, Any]):
    """The phantom of the serial's baselines; ``--phantom`` must be the same phantom (exit 3)."""
    from carmcheck.match.phantom import load_phantom

    if phantom_file is not None:
        phantom = load_phantom(phantom_file)
        sha = phantom.sha256()
        for v, rec in baselines.items():
            stored = stored_phantom(rec)
            ref = stored.sha256() if stored is not None else rec.phantom_sha256
            if ref != sha:
                raise InputError(
                    f"the {v} baseline (calibration {rec.id}) was calibrated with phantom "
                    f"{rec.phantom_name!r} (sha256 {ref[:12]}...), not with {phantom.name!r} "
                    f"from {phantom_file} (sha256 {sha[:12]}...)",
                    hint=("drop --phantom to use the baseline's phantom" if stored is not None
                          else "pass the phantom file the baseline was calibrated with")
                    + f", or calibrate {rec.serial} again with --phantom {phantom_file}",
                )
        return phantom
    phantoms = {v: _baseline_phantom(rec) for v, rec in baselines.items()}
    if len({p.sha256() for p in phantoms.values()}) > 1:
        names = ", ".join(f"{v} {p.name!r} (calibration {baselines[v].id})"
                          for v, p in phantoms.items())
        serial = next(iter(baselines.values())).serial
        raise InputError(
            f"the baselines of {serial} were calibrated with different phantoms: {names}",
            hint=f"calibrate {serial} again with one phantom, or promote matching calibrations "
            "with carmcheck registry promote",
        )
    return next(iter(phantoms.values()))


def ingest_phantom(reg: Any, phantom_file: Path | None, serial: str | None = None):
    """The phantom to match images with before their serial is known: ``--phantom``, else the
    baseline phantom of ``serial``, else the one stored with the registry's latest calibration,
    else the bundled one. :func:`carmcheck.qa.routine.check_ingested` matches the images again
    with the serial's baseline phantom when it turns out to be another."""
    from carmcheck.match.phantom import default_phantom, load_phantom

    if phantom_file is not None:
        return load_phantom(phantom_file)
    if serial is not None:
        recs = reg.baselines(serial)
        if recs:
            try:
                return load_phantom_for(None, recs)
            except InputError:
                pass  # the check says what is wrong once it knows the serial
    latest = reg.latest_calibration()
    found = stored_phantom(latest) if latest is not None else None
    return found if found is not None else default_phantom()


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
