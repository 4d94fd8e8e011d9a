"""carmcheck perturb: the per-serial tolerance study on the serial's stored AP/LAT pairs."""

from __future__ import annotations

from pathlib import Path
from typing import Any, Optional

import typer

from carmcheck.cli.app import app
from carmcheck.cli.history import db_option



def parallel_map(jobs: int):
    """``map_fn(func, items)`` running in ``jobs`` processes (None for one process)."""
    if jobs <= 1:
        return None
    from carmcheck import parallel  # spawned, single-threaded workers (issue 7)

    return lambda fn, items: parallel.parallel_map(fn, items, jobs=jobs)


def study_pairs(reg: Any, serial: str, baselines: dict[str, Any]):
    """The serial's stored AP/LAT pairs: the baseline calibrations' images, paired by date.

    Returns
    -------
    pairs : list of StudyPair
    notes : list of str
        One line per stored image that could not be paired.
    """
    from carmcheck.cli.qa_records import observation_from_record, parse_time
    from carmcheck.qa.pairing import FileInfo, pair_files
    from carmcheck.qa.tolerance import StudyPair

    records = {}
    for v in ("AP", "LAT"):
        for aid in baselines[v].acquisition_ids:
            rec = reg.acquisition(aid)
            if rec is not None:
                records[rec.sha256] = rec
    infos = [
        FileInfo(
            path=f"acquisition {r.id} ({r.view}, sha256 {r.sha256[:12]})",
            serial=serial, view=r.view if r.view in ("AP", "LAT") else None,
            acquired_at=parse_time(r.acquired_at), sha256=r.sha256,
        )
        for r in records.values()
    ]
    pairing = pair_files(infos)
    pairs = [
        StudyPair(
            observation_from_record(records[p.ap.sha256]),
            observation_from_record(records[p.lat.sha256]),
            p.date,
        )
        for p in pairing.pairs
    ]
    notes = [f"{u.path} left out of the study: {u.reason}" for u in pairing.unpaired]
    return pairs, notes


def print_study(study: Any, *, stored_id: int | None = None) -> None:
    """The study's table and verdict on stdout (text)."""
    from carmcheck.cli.output import console
    from carmcheck.reports.text import STUDY_HEADERS, study_rows, table

    out = console()
    p = study.params
    out.print(
        f"Tolerance study of {study.serial}: {study.pairs} stored AP/LAT pairs, {p.trials} "
        f"trials per level and pair, seed {p.seed}, engine {p.engine}, hold-out "
        + (f"{p.holdout} BBs per fold (PnP and phantom registration on the other BBs)"
           if p.holdout else "off (scored on the fit BBs, as the paper)"),
        soft_wrap=True, markup=False,
    )
    for line in table(STUDY_HEADERS, study_rows(study.levels)):
        out.print(line, markup=False, soft_wrap=True)
    c = study.criteria
    out.print(
        f"criteria per level: p95 RMSE <= {c.max_rmse_mm:g} mm, mean reprojection <= "
        f"{c.max_reproj_px:g} px per view, no failed trial; RMSE after rigid Procrustes, "
        "mean±std over the trials that did not fail",
        soft_wrap=True, markup=False,
    )
    bound = (
        "none (the smallest focal level already fails)" if study.bound_focal_px is None
        else f"±{study.bound_focal_px:g} px focal at ±{study.bound_pp_px:g} px principal point"
    )
    out.print(f"verdict: {study.verdict}   tolerance bound: {bound}", markup=False)
    for r in study.reasons:
        out.print(f"  - {r}", markup=False, soft_wrap=True)
    from carmcheck.reports.text import PAIR_HEADERS, pair_rows

    top = max(study.levels, key=lambda x: (x.focal_px, x.pp_px))
    out.print(f"per stored pair, at ±{top.focal_px:g} px focal / ±{top.pp_px:g} px principal point:",
              markup=False)
    for line in table(PAIR_HEADERS, pair_rows(study)):
        out.print(line, markup=False, soft_wrap=True)
    for n in study.notes:
        out.print(f"  note: {n}", markup=False, soft_wrap=True)
    if stored_id is not None:
        out.print(f"stored as tolerance study {stored_id}", markup=False)


@app.command("perturb")
def perturb_command(
    serial: str = typer.Option(..., "--serial", help="C-arm serial whose stored pairs to study."),
    focal: Optional[str] = typer.Option(
        None, "--focal", metavar="PX",
        help="Largest focal-length perturbation, px (levels 100, 200, ... up to it); required "
        "unless --focal-levels is given.",
    ),
    pp: str = typer.Option(
        "200", "--pp", metavar="PX",
        help="Largest principal-point perturbation, px (levels 20, 50, 100, 200 up to it).",
    ),
    focal_levels: Optional[str] = typer.Option(
        None, "--focal-levels", metavar="PX,PX,...",
        help="Explicit focal levels instead of the ones --focal implies.",
    ),
    pp_levels: Optional[str] = typer.Option(
        None, "--pp-levels", metavar="PX,PX,...",
        help="Explicit principal-point levels instead of the ones --pp implies.",
    ),
    trials: str = typer.Option("1000", "--trials", metavar="N", help="Trials per level and pair."),
    seed: str = typer.Option("0", "--seed", metavar="N", help="Random seed (>= 0)."),
    max_rmse_mm: str = typer.Option(
        "0.5", "--max-rmse-mm", metavar="MM", help="Criterion: p95 3D RMSE per level."
    ),
    max_reproj_px: str = typer.Option(
        "5", "--max-reproj-px", metavar="PX", help="Criterion: mean reprojection error per view."
    ),
    holdout: str = typer.Option(
        "0", "--holdout", metavar="K",
        help="Score K held-out BBs (rotating): PnP and phantom registration on the other BBs; 0 = off.",
    ),
    phantom_file: Optional[Path] = typer.Option(
        None, "--phantom", metavar="FILE", dir_okay=False,
        help="Phantom of the baseline (default: the one stored with the baseline).",
    ),
    plot: Optional[Path] = typer.Option(
        None, "--plot", metavar="FILE.png", dir_okay=False,
        help="Also draw RMSE and reprojection against the focal level.",
    ),
    jobs: str = typer.Option("1", "--jobs", metavar="N", help="Processes (pairs run in parallel)."),
    engine: Optional[str] = typer.Option(
        None, "--engine", metavar="batched|opencv",
        help="Monte Carlo engine (default: batched; opencv is the per-trial reference).",
    ),
    db: Optional[Path] = db_option(),
    as_json: bool = typer.Option(False, "--json", help="Write the result as JSON to stdout."),
) -> None:
    """Tolerance study of one C-arm: how much intrinsic error its AP/LAT reconstruction tolerates.

    On every stored AP/LAT pair of the serial's baseline calibration, each trial perturbs each
    view's focal length by U(-1,1)*level and each principal-point coordinate by U(-1,1)*level,
    re-estimates both poses by PnP, triangulates the BBs and scores RMSE after rigid Procrustes
    and the reprojection error. A level passes when no trial failed, p95 RMSE <= --max-rmse-mm
    and the mean reprojection of each view <= --max-reproj-px; PASS when every level passes.
    The tolerance bound is the largest focal level up to which every level passes. The result is
    stored in the registry; exit 1 when the verdict is FAIL.
    """
    from carmcheck.cli.simulate import check_plot_path, parse_engine, parse_levels, parse_number
    from carmcheck.qa.tolerance import default_focal_levels, default_pp_levels

    if focal is None and focal_levels is None:
        raise typer.BadParameter("give the largest focal perturbation, e.g. --focal 500 (or "
                                 "--focal-levels)", param_hint="'--focal'")
    focal_px = (parse_number("--focal", focal, minimum=0, exclusive=True, maximum=5000, unit="px")
                if focal is not None else None)
    pp_px = parse_number("--pp", pp, minimum=0, maximum=1000, unit="px")
    n_trials = parse_number("--trials", trials, integer=True, minimum=1, maximum=1_000_000)
    n_seed = parse_number("--seed", seed, integer=True, minimum=0, maximum=2**63 - 1)
    rmse_crit = parse_number("--max-rmse-mm", max_rmse_mm, minimum=0, exclusive=True, unit="mm")
    reproj_crit = parse_number("--max-reproj-px", max_reproj_px, minimum=0, exclusive=True, unit="px")
    k_hold = parse_number("--holdout", holdout, integer=True, minimum=0, maximum=10_000)
    n_jobs = parse_number("--jobs", jobs, integer=True, minimum=1, maximum=256)
    eng = parse_engine(engine)
    f_levels = (list(parse_levels("--focal-levels", focal_levels)) if focal_levels
                else default_focal_levels(focal_px))
    p_levels = list(parse_levels("--pp-levels", pp_levels)) if pp_levels else default_pp_levels(pp_px)
    if not any(f > 0 for f in f_levels):
        raise typer.BadParameter("needs a level above 0 px", param_hint="'--focal-levels'")
    check_plot_path(plot)

    from carmcheck.cli.output import emit_json, notice, progress
    from carmcheck.cli.qa_records import baseline_views, load_phantom_for, require_baselines
    from carmcheck.store.registry import Registry
    from carmcheck.qa.tolerance import PerturbCriteria, run_study

    with Registry.open(db) as reg:
        recs = require_baselines(reg, serial)
        phantom = load_phantom_for(phantom_file, recs)
        pairs, notes = study_pairs(reg, serial, recs)
        import logging

        logging.getLogger("carmcheck.perturb").debug(
            "perturb %s: %d stored pairs from calibrations %s, %d x %d levels, %d trials, "
            "engine %s, jobs %d", serial, len(pairs), [recs[v].id for v in ("AP", "LAT")],
            len(f_levels), len(p_levels), n_trials, eng, n_jobs,
        )
        for n in notes:
            notice(f"carmcheck perturb: {n}")
        criteria = PerturbCriteria(max_rmse_mm=rmse_crit, max_reproj_px=reproj_crit)
        map_fn = parallel_map(n_jobs)
        with progress(len(pairs), f"perturb {serial}", enabled=not as_json and map_fn is None) as adv:
            study = run_study(
                serial, pairs, phantom, baseline_views(recs),
                focal_levels=f_levels, pp_levels=p_levels, trials=n_trials, seed=n_seed,
                criteria=criteria, holdout=k_hold, engine=eng, map_fn=map_fn, on_pair=adv,
                notes=notes,
            )
        with reg.transaction():
            study_id = reg.add_study(
                serial, study, verdict=study.verdict, bound_focal_px=study.bound_focal_px,
                bound_pp_px=study.bound_pp_px, criteria=criteria,
                calibration_ids=[recs[v].id for v in ("AP", "LAT")],
            )
    if plot is not None:
        from carmcheck.reports.study_plot import plot_tolerance_levels

        plot_tolerance_levels(study.levels, plot, title=f"{serial}: tolerance study")
        notice(f"carmcheck perturb: wrote {plot}")
    if as_json:
        emit_json(study)
    else:
        print_study(study, stored_id=study_id)
    if study.verdict == "FAIL":
        raise typer.Exit(1)
