"""The routine check of one AP/LAT pair, from image files to a stored result.

``carmcheck check`` (a pair, or every pair of a folder) and the DICOM node (``carmcheck serve``)
run this one path: ingest both files (load, detect, match), decide which is AP and which LAT and
refuse swaps and twins, read the serial's baseline, tolerance study and phantom from the
registry (images matched with another phantom than the baseline's are matched again with it), run :func:`carmcheck.qa.check.run_check`, and store both acquisitions and the check in
one transaction.

The registry is passed in (a :class:`carmcheck.store.registry.Registry`, or anything with its
public methods); this module imports neither the store nor the CLI. Everything ``check`` refuses
with exit 3 (an unreadable or unmatched image, swapped views, an unknown serial, no baseline, no
tolerance study, too few shared BBs) is a :class:`CheckRefused` value from :func:`check_files`
and :func:`check_ingested`; a registry that cannot be read or written raises
:class:`~carmcheck.errors.RegistryError` (a node retries it; it is not the images' fault).
"""

from __future__ import annotations

import logging
from pathlib import Path
from typing import Any, Literal

from pydantic import BaseModel, ConfigDict, PrivateAttr

from carmcheck.errors import EXIT_FAIL, EXIT_OK, AnalysisError, CarmcheckError, InputError
from carmcheck.image.load import ImageMeta
from carmcheck.qa.check import CheckResult
from carmcheck.qa.ingest import Acquisition

__all__ = [
    "FileIngest",
    "CheckDone",
    "CheckRefused",
    "Outcome",
    "phantom_of",
    "ingest_file",
    "validate_pair",
    "store_check",
    "check_ingested",
    "check_files",
    "stored_check",
    "one_line",
    "fmt",
]

log = logging.getLogger("carmcheck.qa.check")


class FileIngest(BaseModel):
    """One file after :func:`ingest_file`: the acquisition, or why the file cannot be used.

    ``readable`` False: the file could not be loaded as an image at all (``not_an_image``: it is
    no image file, e.g. a README or a DICOMDIR). ``readable`` True with an ``error``: the header
    was read (``meta``) but detection or matching cannot go on.
    """

    model_config = ConfigDict(frozen=True)

    path: str
    readable: bool
    not_an_image: bool = False
    acquisition: Acquisition | None = None
    meta: ImageMeta | None = None
    error: str | None = None

    @property
    def header(self) -> ImageMeta | None:
        """The header facts, from the acquisition or from the load alone."""
        return self.acquisition.meta if self.acquisition is not None else self.meta


class CheckDone(BaseModel):
    """A check that ran and was stored: its result, id and the exit code ``check`` gives it."""

    model_config = ConfigDict(frozen=True)

    serial: str
    result: CheckResult
    check_id: int
    status: Literal[0, 1]


class CheckRefused(BaseModel):
    """A pair ``check`` refuses (exit 3): the one-line reason; nothing was stored."""

    model_config = ConfigDict(frozen=True)

    serial: str | None
    error: str
    status: int = 3
    _exc: CarmcheckError | None = PrivateAttr(default=None)

    @classmethod
    def of(cls, exc: CarmcheckError, serial: str | None) -> CheckRefused:
        out = cls(serial=serial, error=str(exc), status=exc.exit_code)
        out._exc = exc
        return out

    def exception(self) -> CarmcheckError:
        """The typed error to raise at a command's edge (its message and exit code)."""
        return self._exc if self._exc is not None else InputError(self.error)


Outcome = CheckDone | CheckRefused


def phantom_of(phantom_file: Path | str | None):
    """``--phantom FILE``'s phantom, or the bundled one (what images are matched with before
    their serial, and so their baseline's phantom, is known; :func:`check_ingested` matches
    them again when the baseline's is another)."""
    from carmcheck.match.phantom import default_phantom, load_phantom

    return load_phantom(Path(phantom_file)) if phantom_file is not None else default_phantom()


def ingest_file(path: Path | str, *, phantom_file: Path | str | None = None,
                pixel_spacing_mm: float | None = None, phantom: Any = None) -> FileIngest:
    """Load, detect and match one file; never raises for a file that cannot be used.

    Matched with ``phantom`` (a Phantom) when given, else with ``phantom_file``'s. Raises only for
    a ``phantom_file`` that cannot be read. A top-level function of picklable arguments:
    ``check DIR --jobs N`` and the node map it over worker processes.
    """
    from carmcheck.errors import NotAnImageError
    from carmcheck.image.load import load_image
    from carmcheck.qa import ingest

    p = str(path)
    if phantom is None:  # a bad phantom file is the caller's error, not the image's
        phantom = phantom_of(phantom_file)
    try:
        acq = ingest.ingest_image(p, phantom=phantom, pixel_spacing_mm=pixel_spacing_mm)
    except CarmcheckError as exc:
        try:  # loadable, then detection refused it: keep the header to pair it by
            meta = load_image(p).meta
        except NotAnImageError as no_image:
            return FileIngest(path=p, readable=False, not_an_image=True, error=str(no_image))
        except CarmcheckError:
            return FileIngest(path=p, readable=False, error=str(exc))
        return FileIngest(path=p, readable=True, meta=meta, error=str(exc))
    return FileIngest(path=p, readable=True, acquisition=acq)


def validate_pair(acq: dict[str, Acquisition], *, serial: str | None,
                  matched: bool = True) -> str:
    """Which image is which: refuse twins, swaps and one view twice; both matched; one serial.

    Parameters
    ----------
    acq : dict
        ``{"AP": Acquisition, "LAT": Acquisition}`` as the caller gave them.
    serial : str, optional
        ``--serial``: the device when the files carry none.
    matched : bool
        False: every check but the matching (the serial is known before the phantom is).

    Returns
    -------
    str
        The serial of the pair.

    Raises
    ------
    InputError, AnalysisError
        What ``check`` answers with exit 3.
    """
    given = {v: a.path for v, a in acq.items()}
    if acq["AP"].sha256 == acq["LAT"].sha256:
        raise InputError(
            f"{given['AP']} and {given['LAT']} are the same image (same sha256)",
            hint="give the AP image and the LAT image of one pair",
        )
    tagged = {v: a.meta.view for v, a in acq.items()}
    if tagged["AP"] == "LAT" and tagged["LAT"] == "AP":
        raise InputError(
            f"AP and LAT are swapped: {given['AP']} is a LAT image and {given['LAT']} an AP "
            "image (PositionerPrimaryAngle)",
            hint="give the AP image first and the LAT image second",
        )
    for v, other in (("AP", "LAT"), ("LAT", "AP")):
        if tagged[v] == other and tagged[other] in (other, None):
            raise InputError(
                f"both images are {other} views: {given[v]} is tagged {other} "
                f"(PositionerPrimaryAngle), and {given[other]} is "
                + ("tagged " + other if tagged[other] else "not tagged"),
                hint="give the AP image first and the LAT image second",
            )
    for v in ("AP", "LAT"):
        if matched:
            acq[v].require_matched()
    serials = {a.meta.serial for a in acq.values() if a.meta.serial}
    if serial is None:
        if len(serials) > 1:
            raise InputError(
                f"the AP and LAT images come from two serials ({', '.join(sorted(serials))})",
                hint="give a pair of one C-arm",
            )
        if not serials:
            raise InputError("the images have no DeviceSerialNumber", hint="pass --serial")
        return serials.pop()
    other = [a for a in acq.values() if a.meta.serial and a.meta.serial != serial]
    if other:
        raise InputError(
            f"{other[0].path} has DeviceSerialNumber {other[0].meta.serial}, not {serial}",
            hint="give the images of one C-arm, or drop --serial",
        )
    return serial


def store_check(reg: Any, serial: str, acq: dict[str, Acquisition], *,
                phantom_file: Path | None, max_rmse_mm: float) -> tuple[CheckResult, int]:
    """Check one validated pair against the registry's baseline and study, and store it.

    The acquisitions and the check are written in one transaction.

    Returns
    -------
    (CheckResult, int)
        The result and its check id.

    Raises
    ------
    InputError, AnalysisError
        Unknown serial, no baseline, another phantom, no tolerance study, too few shared BBs.
    RegistryError
        The registry cannot be read or written.
    """
    from carmcheck.qa.check import CheckCriteria, run_check
    from carmcheck.qa.records import (
        baseline_views,
        load_phantom_for,
        observation_from_acquisition,
        require_baselines,
        study_bound,
    )

    recs = require_baselines(reg, serial)
    phantom = load_phantom_for(phantom_file, recs)
    study = reg.latest_study(serial)
    if study is None:
        raise AnalysisError(
            f"serial {serial} has no tolerance study, so the drift of its intrinsics cannot be "
            "judged",
            hint=f"run carmcheck perturb --serial {serial} --focal 500 first",
        )
    bound = study_bound(study)
    log.debug(
        "check %s: baseline calibrations %s, tolerance study %d (bound %s px), images %s",
        serial, [recs[v].id for v in ("AP", "LAT")], study.id, bound.bound_focal_px,
        [acq[v].sha256[:12] for v in ("AP", "LAT")],
    )
    obs = {v: observation_from_acquisition(acq[v], v) for v in ("AP", "LAT")}
    result = run_check(serial, obs["AP"], obs["LAT"], phantom, baseline_views(recs), bound,
                       criteria=CheckCriteria(max_rmse_mm=max_rmse_mm))
    base_at = max(r.created_at for r in recs.values())
    # a promoted baseline may be older than the study and still not the one it was made on
    if study.created_at < base_at or not {r.id for r in recs.values()} <= set(
            study.calibration_ids):
        result = result.model_copy(update={"notes": result.notes + [
            f"the tolerance study {study.id} predates the current baseline; rerun carmcheck "
            f"perturb --serial {serial}"]})
    drift_f = [abs(d.df_px) for d in result.drift.values() if d.df_px is not None]
    drift_pp = [max(abs(d.dcx_px), abs(d.dcy_px)) for d in result.drift.values()
                if d.dcx_px is not None]
    reproj = [f.rms_px for f in result.fits.values() if f.rms_px is not None]
    with reg.transaction():
        acq_ids = []
        for v in ("AP", "LAT"):
            a = acq[v]
            aid, _ = reg.add_acquisition(
                serial, a.path, a.sha256, view=v, tags=a.registry_tags(),
                detections=a.registry_detections(),
                acquired_at=a.meta.acquired_at.isoformat() if a.meta.acquired_at else None,
                pixel_spacing_mm=a.pixel_spacing_mm,
            )
            acq_ids.append(aid)
        check_id = reg.add_check(
            serial, result, verdict=result.verdict, rmse_mm=result.rmse_mm,
            acquisition_ids=acq_ids, calibration_ids=[recs[v].id for v in ("AP", "LAT")],
            study_id=study.id, reprojection_px=max(reproj) if reproj else None,
            drift_f_px=max(drift_f) if drift_f else None,
            drift_pp_px=max(drift_pp) if drift_pp else None,
        )
    return result, check_id


def _done(serial: str, result: CheckResult, check_id: int) -> CheckDone:
    return CheckDone(serial=serial, result=result, check_id=check_id,
                     status=EXIT_FAIL if result.verdict == "FAIL" else EXIT_OK)


def _matched_with_baseline_phantom(reg: Any, serial: str, acq: dict[str, Acquisition], *,
                                   phantom_file: Path | None, phantom: Any) -> dict:
    """``acq`` (matched with ``phantom``), or matched again with the serial's baseline phantom
    when that is another (images of one unit matched with another unit's phantom)."""
    from carmcheck.qa import ingest
    from carmcheck.qa.records import load_phantom_for

    recs = reg.baselines(serial)
    if len(recs) < 2:
        return acq  # store_check says what is missing
    own = load_phantom_for(phantom_file, recs)
    used = phantom if phantom is not None else phantom_of(phantom_file)
    if own.sha256() == used.sha256():
        return acq
    log.debug("check %s: matching again with the baseline's phantom %r", serial, own.name)
    return {v: ingest.ingest_image(
        a.path, phantom=own,
        pixel_spacing_mm=a.pixel_spacing_mm if a.spacing_source == "option" else None)
        for v, a in acq.items()}


def check_ingested(reg: Any, acq: dict[str, Acquisition], *, serial: str | None,
                   phantom_file: Path | None, max_rmse_mm: float,
                   phantom: Any = None) -> Outcome:
    """:func:`validate_pair` then :func:`store_check` on two ingested images.

    ``phantom`` is the phantom the images were matched with (default: ``phantom_file``'s, or the
    bundled one); when the serial's baseline phantom is another, they are matched again with it.

    Returns
    -------
    CheckDone or CheckRefused
        Refused: whatever ``check`` answers with exit 3, nothing stored.

    Raises
    ------
    RegistryError
        The registry cannot be read or written.
    """
    try:
        the_serial = validate_pair(acq, serial=serial, matched=False)
        acq = _matched_with_baseline_phantom(reg, the_serial, acq, phantom_file=phantom_file,
                                             phantom=phantom)
        the_serial = validate_pair(acq, serial=serial)
    except (InputError, AnalysisError) as exc:
        return CheckRefused.of(exc, serial)
    try:
        result, check_id = store_check(reg, the_serial, acq, phantom_file=phantom_file,
                                       max_rmse_mm=max_rmse_mm)
    except (InputError, AnalysisError) as exc:
        return CheckRefused.of(exc, the_serial)
    return _done(the_serial, result, check_id)


def check_files(reg: Any, ap_path: Path, lat_path: Path, *, serial: str | None,
                phantom_file: Path | None, max_rmse_mm: float,
                pixel_spacing_mm: float | None = None) -> Outcome:
    """The routine check of an AP file and a LAT file (``carmcheck check AP LAT``).

    Returns
    -------
    CheckDone or CheckRefused

    Raises
    ------
    RegistryError
        The registry cannot be read or written.
    """
    from carmcheck.qa import ingest
    from carmcheck.qa.records import ingest_phantom

    phantom = ingest_phantom(reg, phantom_file, serial)  # the serial is known after the header
    try:
        acq = {v: ingest.ingest_image(p, phantom=phantom, pixel_spacing_mm=pixel_spacing_mm)
               for v, p in (("AP", ap_path), ("LAT", lat_path))}
    except (InputError, AnalysisError) as exc:
        return CheckRefused.of(exc, serial)
    return check_ingested(reg, acq, serial=serial, phantom_file=phantom_file,
                          max_rmse_mm=max_rmse_mm, phantom=phantom)


def stored_check(reg: Any, serial: str, ap_sha256: str, lat_sha256: str) -> CheckDone | None:
    """The check already stored for exactly these two images, or None.

    A node that was stopped between storing a check and writing its result file finds the check
    here instead of storing it a second time.
    """
    ids = []
    for sha in (ap_sha256, lat_sha256):
        rec = reg.acquisition_by_sha256(sha)
        if rec is None or rec.serial != serial:
            return None
        ids.append(rec.id)
    for rec in reversed(reg.checks(serial)):
        if sorted(rec.acquisition_ids) == sorted(ids):
            return _done(serial, CheckResult.model_validate(rec.result), rec.id)
    return None


def fmt(v: float | None, d: int = 1, sign: bool = True) -> str:
    """A figure with ``d`` decimals (signed unless ``sign`` is False); ``n/a`` for None."""
    return "n/a" if v is None else (f"{v:+.{d}f}" if sign else f"{v:.{d}f}")


def one_line(result: CheckResult, ap: str, lat: str) -> str:
    """``VERDICT serial date AP LAT RMSE ... drift ...``: one pair in one line."""
    d = result.drift
    when = result.acquired_at.date().isoformat() if result.acquired_at else "date?"
    return (
        f"{result.verdict} {result.serial} {when} {ap} {lat} RMSE {fmt(result.rmse_mm, 3, False)} mm "
        f"Δf AP {fmt(d['AP'].df_px)} px LAT {fmt(d['LAT'].df_px)} px"
        + (f": {'; '.join(result.reasons)}" if result.reasons else "")
    )
