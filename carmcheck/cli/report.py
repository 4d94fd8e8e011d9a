"""carmcheck report: a serial's calibration QA report, or one row per serial with --all."""

from __future__ import annotations

import datetime as dt
from pathlib import Path
from typing import Any, Optional

import typer

from carmcheck.cli.app import app
from carmcheck.cli.history import db_option

FORMATS = ("text", "json", "html")


def _overlay_sources(reg: Any, serial: str, checks: list, baselines: dict):
    """Images for the overlays: the latest check's pair, else the baseline calibration's first
    image of each view. Returns ``[(OverlaySource, pixels-or-None)]``; the pixels are read only
    when the stored file is still there with the same sha256."""
    from carmcheck.cli.qa_records import parse_time
    from carmcheck.store.registry import file_sha256
    from carmcheck.reports.model import Detection, OverlaySource

    picks: dict[str, tuple[Any, str]] = {}
    if checks:
        for aid in checks[-1].acquisition_ids:
            rec = reg.acquisition(aid)
            if rec is not None and rec.view in ("AP", "LAT"):
                picks.setdefault(rec.view, (rec, "latest check"))
    for v in ("AP", "LAT"):
        if v not in picks and v in baselines and baselines[v].acquisition_ids:
            rec = reg.acquisition(baselines[v].acquisition_ids[0])
            if rec is not None:
                picks[v] = (rec, "baseline calibration")
    out = []
    for v in ("AP", "LAT"):
        if v not in picks:
            continue
        rec, origin = picks[v]
        det = rec.detections if isinstance(rec.detections, dict) else {}
        dets = [Detection(id=m.get("id"), x=m["x_px"], y=m["y_px"]) for m in det.get("matched", [])]
        shape = (rec.tags or {}).get("shape")
        note = None
        pixels = None
        path = Path(rec.path)
        try:
            if not path.is_file():
                note = "the image file is no longer where it was read from"
            elif file_sha256(path) != rec.sha256:
                note = "the image file has changed since it was stored (sha256 differs)"
        except OSError as exc:
            note = f"the image file cannot be read ({exc.strerror or 'OS error'})"
        out.append((
            OverlaySource(
                view=v, origin=origin, sha256_12=rec.sha256[:12],
                acquired_at=parse_time(rec.acquired_at), detections=dets,
                image_shape=tuple(shape) if shape else None, image_available=note is None,
                note=note,
            ),
            path if note is None else None,
        ))
    return out


def build_serial_report(reg: Any, serial: str, *, now: dt.datetime, max_age_days: float):
    """The :class:`SerialReport` of one serial plus the image paths for the overlays."""
    from carmcheck import __version__
    from carmcheck.cli.qa_records import known_serials_hint
    from carmcheck.errors import InputError
    from carmcheck.reports.build import serial_report

    import logging

    logging.getLogger("carmcheck.report").debug("report %s from registry %s", serial, reg.path)
    device = reg.device(serial)
    if device is None:
        raise InputError(f"serial {serial} is not in the registry", hint=known_serials_hint(reg))
    baselines = reg.baselines(serial)
    checks = reg.checks(serial)
    sources = _overlay_sources(reg, serial, checks, baselines)
    report = serial_report(
        serial, device=device, baselines=baselines, study=reg.latest_study(serial),
        checks=checks, overlays=[s for s, _ in sources], now=now, max_age_days=max_age_days,
        version=__version__,
    )
    return report, {s.view: p for s, p in sources}


def serial_figures(report: Any, image_paths: dict[str, Path | None]) -> dict[str, bytes]:
    """The PNG figures of the HTML report."""
    from carmcheck.errors import CarmcheckError
    from carmcheck.image.load import load_image
    from carmcheck.reports.figures import overlay_png, study_png, trend_png

    figs: dict[str, bytes] = {}
    if report.study is not None:
        figs["study"] = study_png(report.study)
    if report.checks:
        figs["trend"] = trend_png(report.checks)
    for o in report.overlays:
        pixels = None
        path = image_paths.get(o.view)
        if path is not None:
            try:
                pixels = load_image(path).pixels
            except CarmcheckError:
                pixels = None
        figs[f"overlay:{o.view}"] = overlay_png(o, pixels)
    return figs


def _write(out: Path, text: str) -> None:
    from carmcheck.errors import InputError

    try:
        out.write_text(text, encoding="utf-8")
    except OSError as exc:
        raise InputError(f"cannot write {out}: {exc.strerror or exc}",
                         hint="choose another --out path") from exc


def fleet(reg: Any, *, now: dt.datetime, max_age_days: float):
    from carmcheck import __version__
    from carmcheck.reports.build import fleet_report, fleet_row

    rows = []
    for d in reg.devices():
        rows.append(fleet_row(
            d.serial, device=d, baselines=reg.baselines(d.serial), study=reg.latest_study(d.serial),
            checks=reg.checks(d.serial), now=now, max_age_days=max_age_days,
        ))
    return fleet_report(rows, now=now, max_age_days=max_age_days, version=__version__)


@app.command("report")
def report_command(
    serial: Optional[str] = typer.Argument(None, metavar="SERIAL", show_default=False,
                                           help="The C-arm serial to report on."),
    all_serials: bool = typer.Option(False, "--all", help="One row per serial in the registry."),
    fmt: str = typer.Option("text", "--format", metavar="text|json|html", help="Output format."),
    out: Optional[Path] = typer.Option(None, "--out", metavar="FILE", dir_okay=False,
                                       help="Write the report to FILE instead of stdout."),
    max_age_days: str = typer.Option(
        "30", "--max-age-days", metavar="DAYS",
        help="A serial without a check within this many days is STALE.",
    ),
    db: Optional[Path] = db_option(),
) -> None:
    """Report a serial's baseline, latest tolerance study, check history and detection overlays,
    or with --all one row per serial (last calibration, bound, last check, PASS/FAIL/STALE).

    HTML is one self-contained file (figures embedded) that prints well. Exit 1 when a current
    verdict shown (latest study, latest check) is FAIL; exit 3 for an unknown serial.
    """
    from carmcheck.cli.simulate import parse_number

    if fmt not in FORMATS:
        raise typer.BadParameter(f"{fmt!r} is not a format; valid: text, json or html",
                                 param_hint="'--format'")
    age = parse_number("--max-age-days", max_age_days, minimum=0, exclusive=True, unit="days")
    if all_serials and serial:
        raise typer.BadParameter("give a SERIAL or --all, not both", param_hint="'SERIAL'")
    if not all_serials and not serial:
        raise typer.BadParameter("give a SERIAL, or --all for every serial", param_hint="'SERIAL'")
    if out is not None and not (out.parent if str(out.parent) else Path(".")).is_dir():
        raise typer.BadParameter(f"the directory of {str(out)!r} does not exist",
                                 param_hint="'--out'")

    from carmcheck.cli.output import notice
    from carmcheck.cli.qa_records import note_outdated
    from carmcheck.store.registry import Registry

    now = dt.datetime.now(dt.timezone.utc)
    with Registry.open(db, readonly=True) as reg:
        note_outdated(reg)
        if all_serials:
            report = fleet(reg, now=now, max_age_days=age)
            failing = report.any_fail
            paths: dict = {}
        else:
            report, paths = build_serial_report(reg, serial, now=now, max_age_days=age)
            failing = report.status.overall == "FAIL"

    if fmt == "json":
        text = report.model_dump_json(indent=2) + "\n"
    elif fmt == "text":
        from carmcheck.reports.text import fleet_text, serial_text

        text = fleet_text(report) if all_serials else serial_text(report)
    else:
        from carmcheck.reports.html import fleet_html, serial_html

        text = fleet_html(report) if all_serials else serial_html(report, serial_figures(report, paths))
    if out is not None:
        _write(out, text)
        notice(f"carmcheck report: wrote {out}")
    else:
        import sys

        sys.stdout.write(text)
        sys.stdout.flush()
    if failing:
        raise typer.Exit(1)
