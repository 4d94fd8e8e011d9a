"""carmcheck check: the routine constancy check of AP/LAT pairs against the serial's baseline."""

from __future__ import annotations

from pathlib import Path
from typing import Any, Optional

import typer

from carmcheck.cli.app import app
from carmcheck.cli.history import db_option


def print_check(result: Any, check_id: int) -> None:
    from carmcheck.cli.output import console
    from carmcheck.qa.routine import fmt as _f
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


def list_tree(folder: Path) -> list[Path]:
    """Every file under ``folder`` (subfolders too; hidden files and folders left out), sorted."""
    out = []
    for p in sorted(folder.rglob("*")):
        rel = p.relative_to(folder).parts
        if p.is_file() and not any(part.startswith(".") for part in rel):
            out.append(p)
    return out


def _check_dir(folder: Path, *, serial: str | None, phantom_file: Path | None,
               max_rmse_mm: float, pixel_spacing: float | None, db: Path | None,
               as_json: bool, jobs: int) -> int:
    import functools
    import time

    from carmcheck.cli.output import console, emit_json, notice, progress
    from carmcheck.parallel import effective_jobs, parallel_map
    from carmcheck.qa.pairing import FileInfo, pair_files
    from carmcheck.qa.records import ingest_phantom
    from carmcheck.qa.routine import CheckRefused, check_ingested, ingest_file, one_line
    from carmcheck.store.registry import Registry

    t0 = time.perf_counter()
    # a phantom file that cannot be read stops here, before any image; without one, the images
    # are matched with the registry's phantom (and again with their baseline's if another)
    with Registry.open(db) as reg:
        phantom = ingest_phantom(reg, phantom_file, serial)
    files = list_tree(folder)
    n_jobs = effective_jobs(jobs, len(files))
    with progress(len(files), "reading images", enabled=not as_json) as advance:
        ingested = parallel_map(
            functools.partial(ingest_file, phantom=phantom, pixel_spacing_mm=pixel_spacing),
            files, jobs=n_jobs, on_result=lambda _: advance(),
        )
    skipped = [f for f in ingested if f.not_an_image]
    by_path = {f.path: f for f in ingested if not f.not_an_image}
    infos = []
    for f in by_path.values():
        meta = f.header
        if meta is None:
            infos.append(FileInfo(path=f.path, error=f.error))
        else:
            infos.append(FileInfo(path=f.path, serial=meta.serial, view=meta.view,
                                  acquired_at=meta.acquired_at, sha256=meta.sha256))
    pairing = pair_files(infos, serial=serial)
    entries: list[dict] = []
    lines: list[str] = []
    with Registry.open(db) as reg:
        for pair in pairing.pairs:
            ap, lat = by_path[pair.ap.path], by_path[pair.lat.path]
            entry = {"serial": pair.serial, "date": pair.date.isoformat(), "ap": pair.ap.path,
                     "lat": pair.lat.path}
            broken = next((f for f in (ap, lat) if f.acquisition is None), None)
            if broken is not None:
                outcome = CheckRefused(serial=pair.serial, error=broken.error or "not readable")
            else:
                outcome = check_ingested(
                    reg, {"AP": ap.acquisition, "LAT": lat.acquisition}, serial=pair.serial,
                    phantom_file=phantom_file, max_rmse_mm=max_rmse_mm, phantom=phantom,
                )
            if isinstance(outcome, CheckRefused):
                entry.update(verdict="ERROR", error=outcome.error, check_id=None, result=None)
                lines.append(f"ERROR {pair.serial} {pair.date.isoformat()} {pair.ap.path} "
                             f"{pair.lat.path}: {outcome.error}")
            else:
                entry.update(verdict=outcome.result.verdict, error=None,
                             check_id=outcome.check_id,
                             result=outcome.result.model_dump(mode="json"))
                lines.append(one_line(outcome.result, pair.ap.path, pair.lat.path))
            entries.append(entry)
    for u in pairing.unpaired:
        entries.append({"file": u.path, "verdict": "UNPAIRED", "reason": u.reason})
        lines.append(f"UNPAIRED {u.path}: {u.reason}")
    for f in skipped:
        entries.append({"file": f.path, "verdict": "SKIPPED", "reason": f.error})
        lines.append(f"SKIPPED {f.path}: {f.error}")
    verdicts = [e["verdict"] for e in entries]
    if as_json:
        emit_json(entries)
    else:
        out = console()
        for line in lines:
            out.print(line, markup=False, soft_wrap=True)
        out.print(
            f"{verdicts.count('PASS')} PASS, {verdicts.count('FAIL')} FAIL, "
            f"{verdicts.count('ERROR')} not checked, {verdicts.count('UNPAIRED')} files unpaired, "
            f"{verdicts.count('SKIPPED')} files skipped",
            markup=False,
        )
        n = len(pairing.pairs)
        if n:
            took = time.perf_counter() - t0
            notice(f"carmcheck check: {len(files)} files, {n} pairs in {took:.1f} s "
                   f"({took / n:.2f} s a pair, {n_jobs} job{'s' if n_jobs > 1 else ''})")
    if "FAIL" in verdicts:
        return 1
    if not pairing.pairs:
        notice(f"carmcheck: error: no AP/LAT pair found in {folder}; see the files listed above")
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
    jobs: str = typer.Option("1", "--jobs", metavar="N",
                             help="DIR: processes reading the images (results do not depend on it)."),
    db: Optional[Path] = db_option(),
    as_json: bool = typer.Option(False, "--json", help="Write the result as JSON to stdout."),
) -> None:
    """Routine constancy check of one AP/LAT pair, or of every pair in a folder.

    PnP with the serial's baseline intrinsics, triangulation of the BBs, 3D RMSE against the
    phantom; today's intrinsics re-estimated from the pair and their drift from the baseline.
    PASS when the RMSE meets --max-rmse-mm and, in each view, |Δf| lies inside the latest
    tolerance study's bound and |Δcx|, |Δcy| inside its largest principal-point level. No study
    yet: exit 3. With DIR, the files of the folder and its subfolders are grouped by serial and
    acquisition date into AP/LAT pairs, one line per pair; images that cannot be paired are
    listed, and files that are no images (sidecars, DICOMDIR, notes) are listed as skipped.
    Exit 1 if any pair FAILs, 3 if any image could not be checked.
    """
    from carmcheck.cli.simulate import parse_number

    crit = parse_number("--max-rmse-mm", max_rmse_mm, minimum=0, exclusive=True, unit="mm")
    n_jobs = parse_number("--jobs", jobs, integer=True, minimum=1, maximum=256)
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
                          pixel_spacing=pixel_spacing, db=db, as_json=as_json, jobs=n_jobs)
        if code:
            raise typer.Exit(code)
        return
    if len(paths) != 2:
        raise typer.BadParameter(f"got {len(paths)} paths; give AP LAT (two images) or one DIR",
                                 param_hint="'AP LAT | DIR'")
    from carmcheck.cli.output import emit_json
    from carmcheck.qa.routine import CheckRefused, check_files
    from carmcheck.store.registry import Registry

    with Registry.open(db) as reg:
        outcome = check_files(reg, paths[0], paths[1], serial=serial, phantom_file=phantom_file,
                              max_rmse_mm=crit, pixel_spacing_mm=pixel_spacing)
    if isinstance(outcome, CheckRefused):
        raise outcome.exception()
    if as_json:
        emit_json(outcome.result)
    else:
        print_check(outcome.result, outcome.check_id)
    if outcome.status:
        raise typer.Exit(outcome.status)
