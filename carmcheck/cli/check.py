"""carmcheck check: the routine constancy check of AP/LAT pairs against the serial's baseline."""

from __future__ import annotations

from pathlib import Path
from typing import Any, Optional

import typer

from carmcheck.cli.app import app
from carmcheck.cli.history import db_option

def ingest_pair(ap_path: Path, lat_path: Path, *, phantom: Any, serial: str | None,
                pixel_spacing: float | None):
    """Ingest both images and decide which is AP and which LAT; refuse swaps and twins (exit 3).

    Returns
    -------
    serial : str
    acquisitions : dict
        ``{"AP": Acquisition, "LAT": Acquisition}`` (matched).
    """
    from carmcheck.errors import InputError
    from carmcheck.qa.ingest import ingest_image

    given = {"AP": ap_path, "LAT": lat_path}
    acq = {v: ingest_image(p, phantom=phantom, pixel_spacing_mm=pixel_spacing) for v, p in given.items()}
    if acq["AP"].sha256 == acq["LAT"].sha256:
        raise InputError(
            f"{ap_path} and {lat_path} are the same image (same sha256)",
            hint="give the AP image and the LAT image of one pair",
        )
    tagged = {v: a.meta.view for v, a in acq.items()}
    if tagged["AP"] == "LAT" and tagged["LAT"] == "AP":
        raise InputError(
            f"AP and LAT are swapped: {ap_path} is a LAT image and {lat_path} an AP image "
            "(PositionerPrimaryAngle)",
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
        serial = serials.pop()
    else:
        other = [a for a in acq.values() if a.meta.serial and a.meta.serial != serial]
        if other:
            raise InputError(
                f"{other[0].path} has DeviceSerialNumber {other[0].meta.serial}, not {serial}",
                hint="give the images of one C-arm, or drop --serial",
            )
    return serial, acq


def check_pair(reg: Any, serial: str, acq: dict, *, phantom_file: Path | None,
               max_rmse_mm: float, phantom: Any = None, reingest: Any = None):
    """Check one ingested pair against the registry's baseline and study, and store the result.

    ``phantom`` is the phantom ``acq`` was matched with; when the serial's baseline has another
    one, ``reingest(baseline_phantom)`` gives the pair matched with that instead.

    Returns
    -------
    (CheckResult, int)
        The result and its check id.
    """
    from carmcheck.qa.check import CheckCriteria, run_check
    from carmcheck.cli.qa_records import (
        baseline_views,
        load_phantom_for,
        observation_from_acquisition,
        require_baselines,
        study_bound,
    )
    from carmcheck.errors import AnalysisError

    recs = require_baselines(reg, serial)
    baseline_phantom = load_phantom_for(phantom_file, recs)
    if phantom is not None and reingest is not None and (
            phantom.sha256() != baseline_phantom.sha256()):
        acq = reingest(baseline_phantom)  # matched with another unit's phantom: match again
    phantom = baseline_phantom
    for v in ("AP", "LAT"):
        acq[v].require_matched()
    study = reg.latest_study(serial)
    if study is None:
        raise AnalysisError(
            f"serial {serial} has no tolerance study, so the drift of its intrinsics cannot be "
            "judged",
            hint=f"run carmcheck perturb --serial {serial} --focal 500 first",
        )
    bound = study_bound(study)
    import logging

    logging.getLogger("carmcheck.qa.check").debug(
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


def _f(v: float | None, d: int = 1, sign: bool = True) -> str:
    return "n/a" if v is None else (f"{v:+.{d}f}" if sign else f"{v:.{d}f}")


def one_line(result: Any, ap: str, lat: str) -> str:
    """``VERDICT serial date AP LAT RMSE ... drift ...`` (the DIR mode line)."""
    d = result.drift
    when = result.acquired_at.date().isoformat() if result.acquired_at else "date?"
    return (
        f"{result.verdict} {result.serial} {when} {ap} {lat} RMSE {_f(result.rmse_mm, 3, False)} mm "
        f"Δf AP {_f(d['AP'].df_px)} px LAT {_f(d['LAT'].df_px)} px"
        + (f": {'; '.join(result.reasons)}" if result.reasons else "")
    )


def print_check(result: Any, check_id: int) -> None:
    from carmcheck.cli.output import console
    from carmcheck.reports.text import table

    out = console()
    b = result.bound
    bound = "none" if b.bound_focal_px is None else f"±{b.bound_focal_px:g} px"
    out.print(
        f"Check of {result.serial}: {result.points} BBs reconstructed, 3D RMSE "
        f"{_f(result.rmse_mm, 3, False)} mm (max {_f(result.max_error_mm, 3, False)} mm; criterion "
        f"{result.criteria.max_rmse_mm:g} mm)", markup=False, soft_wrap=True,
    )
    rows = []
    for v in ("AP", "LAT"):
        f, d = result.fits[v], result.drift[v]
        rows.append([
            v, "ok" if f.ok else "FAILED", _f(f.rms_px, 2, False),
            "n/a" if d.f_px is None else f"{d.f_px:.1f} ± {_f(d.std_f_px, 1, False)}",
            _f(d.df_px), _f(d.df_mm), _f(d.dcx_px), _f(d.dcy_px),
            {True: "yes", False: "NO", None: "n/a"}[d.within_bound],
        ])
    for line in table(("view", "PnP", "RMS px", "f today px", "Δf px", "Δf mm", "Δcx px",
                       "Δcy px", "in bound"), rows):
        out.print(line, markup=False, soft_wrap=True)
    when = f" of {b.tolerance_study_at:%Y-%m-%d}" if b.tolerance_study_at else ""
    out.print(
        f"bound from tolerance study {b.tolerance_study_id}{when} ({b.verdict}): focal {bound}, principal "
        f"point ±{b.max_pp_px:g} px", markup=False, soft_wrap=True,
    )
    out.print(f"verdict: {result.verdict}", markup=False)
    for r in result.reasons:
        out.print(f"  - {r}", markup=False, soft_wrap=True)
    for n in result.notes:
        out.print(f"  note: {n}", markup=False, soft_wrap=True)
    out.print(f"stored as check {check_id}", markup=False)


def _list_dir(folder: Path) -> list[Path]:
    return sorted(p for p in folder.iterdir() if p.is_file() and not p.name.startswith("."))


def _check_dir(folder: Path, *, serial: str | None, phantom_file: Path | None,
               max_rmse_mm: float, pixel_spacing: float | None, db: Path | None,
               as_json: bool) -> int:
    from carmcheck.cli.output import console, emit_json, notice, progress
    from carmcheck.errors import CarmcheckError
    from carmcheck.qa.ingest import ingest_image
    from carmcheck.cli.qa_records import ingest_phantom
    from carmcheck.qa.pairing import FileInfo, pair_files
    from carmcheck.store.registry import Registry

    files = _list_dir(folder)
    infos, acqs = [], {}
    with Registry.open(db) as reg:
        phantom = ingest_phantom(reg, phantom_file, serial)
        with progress(len(files), "reading images", enabled=not as_json) as advance:
            for p in files:
                try:
                    a = ingest_image(p, phantom=phantom, pixel_spacing_mm=pixel_spacing)
                except CarmcheckError as exc:
                    infos.append(FileInfo(path=str(p), error=str(exc)))
                else:
                    acqs[str(p)] = a
                    infos.append(FileInfo(
                        path=str(p), serial=a.meta.serial, view=a.meta.view,
                        acquired_at=a.meta.acquired_at, sha256=a.sha256,
                    ))
                advance()
        pairing = pair_files(infos, serial=serial)
        entries: list[dict] = []
        lines: list[str] = []
        for pair in pairing.pairs:
            ap, lat = acqs[pair.ap.path], acqs[pair.lat.path]
            entry = {"serial": pair.serial, "date": pair.date.isoformat(), "ap": pair.ap.path,
                     "lat": pair.lat.path}
            def reingest(ph: Any, pair: Any = pair) -> dict:
                return {v: ingest_image(p, phantom=ph, pixel_spacing_mm=pixel_spacing)
                        for v, p in (("AP", pair.ap.path), ("LAT", pair.lat.path))}

            try:
                result, check_id = check_pair(reg, pair.serial, {"AP": ap, "LAT": lat},
                                              phantom_file=phantom_file, max_rmse_mm=max_rmse_mm,
                                              phantom=phantom, reingest=reingest)
            except CarmcheckError as exc:
                entry.update(verdict="ERROR", error=str(exc), check_id=None, result=None)
                lines.append(f"ERROR {pair.serial} {pair.date.isoformat()} {pair.ap.path} "
                             f"{pair.lat.path}: {exc}")
            else:
                entry.update(verdict=result.verdict, error=None, check_id=check_id,
                             result=result.model_dump(mode="json"))
                lines.append(one_line(result, pair.ap.path, pair.lat.path))
            entries.append(entry)
    for u in pairing.unpaired:
        entries.append({"file": u.path, "verdict": "UNPAIRED", "reason": u.reason})
        lines.append(f"UNPAIRED {u.path}: {u.reason}")
    verdicts = [e["verdict"] for e in entries]
    if as_json:
        emit_json(entries)
    else:
        out = console()
        for line in lines:
            out.print(line, markup=False, soft_wrap=True)
        out.print(
            f"{verdicts.count('PASS')} PASS, {verdicts.count('FAIL')} FAIL, "
            f"{verdicts.count('ERROR')} not checked, {verdicts.count('UNPAIRED')} files unpaired",
            markup=False,
        )
    if "FAIL" in verdicts:
        return 1
    if not pairing.pairs:
        notice(f"carmcheck: error: no AP/LAT pair found in {folder}; see the unpaired files above")
        return 3
    if "ERROR" in verdicts or "UNPAIRED" in verdicts:
        notice("carmcheck check: some files were not checked (ERROR/UNPAIRED above); exit 3")
        return 3
    return 0


@app.command("check")
def check_command(
    paths: list[Path] = typer.Argument(
        ..., metavar="AP LAT | DIR", show_default=False,
        help="The AP image and the LAT image of one pair, or one folder of exports.",
    ),
    serial: Optional[str] = typer.Option(
        None, "--serial", help="C-arm serial when the files have no DeviceSerialNumber."
    ),
    phantom_file: Optional[Path] = typer.Option(
        None, "--phantom", metavar="FILE", dir_okay=False,
        help="Phantom of the baseline (default: the one stored with the baseline).",
    ),
    max_rmse_mm: str = typer.Option("0.5", "--max-rmse-mm", metavar="MM",
                                    help="Criterion: 3D RMSE of the pair."),
    pixel_spacing: Optional[float] = typer.Option(
        None, "--pixel-spacing", metavar="MM",
        help="Detector pixel pitch when ImagerPixelSpacing is missing (for Δf in mm).",
    ),
    db: Optional[Path] = db_option(),
    as_json: bool = typer.Option(False, "--json", help="Write the result as JSON to stdout."),
) -> None:
    """Routine constancy check of one AP/LAT pair, or of every pair in a folder.

    PnP with the serial's baseline intrinsics, triangulation of the BBs, 3D RMSE against the
    phantom; today's intrinsics re-estimated from the pair and their drift from the baseline.
    PASS when the RMSE meets --max-rmse-mm and, in each view, |Δf| lies inside the latest
    tolerance study's bound and |Δcx|, |Δcy| inside its largest principal-point level. No study
    yet: exit 3. With DIR, files are grouped by serial and acquisition date into AP/LAT pairs,
    one line per pair; files that cannot be paired are listed. Exit 1 if any pair FAILs, 3 if
    anything could not be checked.
    """
    from carmcheck.cli.simulate import parse_number

    crit = parse_number("--max-rmse-mm", max_rmse_mm, minimum=0, exclusive=True, unit="mm")
    if pixel_spacing is not None and not (0.01 <= pixel_spacing <= 5.0):
        raise typer.BadParameter(f"{pixel_spacing:g} is outside the valid range 0.01 to 5 mm",
                                 param_hint="'--pixel-spacing'")
    if len(paths) == 1:
        if not paths[0].is_dir():
            raise typer.BadParameter(
                f"{paths[0]} is not a folder; give AP LAT (two images) or one folder DIR",
                param_hint="'AP LAT | DIR'",
            )
        code = _check_dir(paths[0], serial=serial, phantom_file=phantom_file, max_rmse_mm=crit,
                          pixel_spacing=pixel_spacing, db=db, as_json=as_json)
        if code:
            raise typer.Exit(code)
        return
    if len(paths) != 2:
        raise typer.BadParameter(f"got {len(paths)} paths; give AP LAT (two images) or one DIR",
                                 param_hint="'AP LAT | DIR'")
    from carmcheck.cli.output import emit_json
    from carmcheck.cli.qa_records import ingest_phantom
    from carmcheck.store.registry import Registry

    with Registry.open(db) as reg:
        phantom = ingest_phantom(reg, phantom_file, serial)
        the_serial, acq = ingest_pair(paths[0], paths[1], phantom=phantom, serial=serial,
                                      pixel_spacing=pixel_spacing)
        result, check_id = check_pair(
            reg, the_serial, acq, phantom_file=phantom_file, max_rmse_mm=crit, phantom=phantom,
            reingest=lambda ph: ingest_pair(paths[0], paths[1], phantom=ph, serial=the_serial,
                                            pixel_spacing=pixel_spacing)[1])
    if as_json:
        emit_json(result)
    else:
        print_check(result, check_id)
    if result.verdict == "FAIL":
        raise typer.Exit(1)
