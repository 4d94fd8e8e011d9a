"""carmcheck history: a serial's calibrations, tolerance studies and checks over time.

Also home of :func:`db_option`, the ``--db`` option every command shares. It lives here (not in
carmcheck.store.registry) so that command modules can use it at import time without loading the
registry, SQLAlchemy and pydantic: import ``carmcheck.store.registry`` inside the command function.
"""

from __future__ import annotations

import os
from pathlib import Path
from typing import Any, Optional

import typer

from carmcheck.cli.app import app

ENV_VAR = "CARMCHECK_DB"  # same as carmcheck.store.registry.ENV_VAR (kept literal: no import)

DB_OPTION_HELP = (
    "Registry: a SQLite file (PATH or sqlite:///PATH) or a PostgreSQL database "
    "(postgresql://USER@HOST:PORT/DBNAME). Precedence: --db, then $CARMCHECK_DB, then "
    "registry.sqlite in the platform user-data directory (see docs/registry.md)."
)


def _db_value(value: str) -> str:
    """The ``--db`` text as given (a URL keeps its ``//``); a directory is a usage error."""
    from carmcheck.store.location import is_url

    if value and not is_url(value) and Path(value).expanduser().is_dir():
        raise typer.BadParameter(f"file {value!r} is a directory.")
    return value


def db_option() -> Any:
    """The shared ``--db PATH|URL`` option: ``db: Optional[Path] = db_option()``.

    The value is the text given (``str``, whatever the annotation; ``None`` when not given):
    pass it to ``carmcheck.store.registry.Registry.open(db)`` or ``resolve_location(db)``, which
    apply the precedence --db > $CARMCHECK_DB > default and tell a file from a URL.
    """
    return typer.Option(
        None, "--db", help=DB_OPTION_HELP, metavar="PATH|URL", show_default=False,
        parser=_db_value,  # the registry says why it cannot use a file (exit 3), not click (exit 2)
    )


def _fmt(value: float | None, digits: int = 2, *, signed: bool = False) -> str:
    if value is None:
        return "-"
    return f"{value:+.{digits}f}" if signed else f"{value:.{digits}f}"


def _when(dt: Any) -> str:
    return dt.strftime("%Y-%m-%d %H:%M")


def _table(title: str, columns: list[str], rows: list[list[str]]) -> Any:
    from rich import box
    from rich.table import Table

    t = Table(title=title, title_justify="left", box=box.SIMPLE_HEAD, pad_edge=False,
                  collapse_padding=True)
    for col in columns:
        left = col in ("date (UTC)", "verdict", "baseline", "view", "note")
        t.add_column(col, justify="left" if left else "right", no_wrap=True)
    for row in rows:
        t.add_row(*row)
    return t


def _render(history: Any) -> None:
    from carmcheck.cli.output import console

    out = console()
    if not out.is_terminal:
        out.width = max(out.width, 132)  # files and pipes: do not squeeze the tables
    dev = history.device
    label = history.serial
    if dev is not None and (dev.manufacturer or dev.model):
        label += " (" + " ".join(x for x in (dev.manufacturer, dev.model) if x) + ")"
    out.print(f"{label}: registry {history.registry}")

    for view in ("AP", "LAT"):
        rows = []
        for c in (c for c in history.calibrations if c.view == view):
            ch = c.change
            rows.append([
                _when(c.created_at), str(c.id), _fmt(c.f_px), _fmt(c.std_f_px),
                _fmt(ch.delta_f_px if ch else None, signed=True),
                _fmt(c.cx_px), _fmt(c.cy_px),
                _fmt(ch.delta_cx_px if ch else None, signed=True),
                _fmt(ch.delta_cy_px if ch else None, signed=True),
                _fmt(c.rms_px, 3), str(c.n_images),
                "current" if c.is_baseline else ("no" if c.no_baseline else ""),
            ])
        if rows:
            out.print(_table(
                f"{view} calibrations (d_ = change from the previous {view} calibration)",
                ["date (UTC)", "id", "f_px", "std_f", "d_f_px", "cx_px", "cy_px", "d_cx_px",
                 "d_cy_px", "rms_px", "images", "baseline"],
                rows,
            ))
    if not history.calibrations:
        out.print("No calibrations.")

    if history.promotions:
        out.print(_table(
            "Baseline promotions (carmcheck registry promote)",
            ["date (UTC)", "id", "view", "calibration", "replaced", "note"],
            [[_when(p.created_at), str(p.id), p.view, str(p.calibration_id),
              "-" if p.previous_calibration_id is None else str(p.previous_calibration_id),
              p.note or ""] for p in history.promotions],
        ))

    if history.studies:
        out.print(_table(
            "Tolerance studies",
            ["date (UTC)", "id", "verdict", "bound_focal_px", "bound_pp_px"],
            [[_when(s.created_at), str(s.id), s.verdict, _fmt(s.bound_focal_px, 1),
              _fmt(s.bound_pp_px, 1)] for s in history.studies],
        ))

    if history.checks:
        out.print(_table(
            "Checks",
            ["date (UTC)", "id", "verdict", "rmse_mm", "reproj_px", "drift_f_px", "drift_pp_px"],
            [[_when(k.created_at), str(k.id), k.verdict, _fmt(k.rmse_mm, 3),
              _fmt(k.reprojection_px), _fmt(k.drift_f_px, signed=True), _fmt(k.drift_pp_px)]
             for k in history.checks],
        ))
    else:
        out.print("No checks.")


@app.command("history")
def history_command(
    serial: str = typer.Argument(..., metavar="SERIAL", help="DeviceSerialNumber of the C-arm."),
    db: Optional[Path] = db_option(),
    as_json: bool = typer.Option(False, "--json", help="Write the history as JSON to stdout."),
) -> None:
    """Show a serial's calibrations, tolerance studies and checks over time, with the change in
    f and principal point between consecutive calibrations of each view.

    Exit 0 when the serial has records (whatever their verdicts: history reports, it does not
    judge; use 'carmcheck check' for a verdict), 3 when it has none or the registry cannot be
    read.
    """
    from carmcheck.cli.qa_records import note_outdated
    from carmcheck.errors import InputError
    from carmcheck.store.registry import Registry, resolve_location

    loc = resolve_location(db)
    # a file: read-write when possible, so an older schema is upgraded; read-only (never creating
    # or changing anything) when the file or its directory is not writable or it does not exist.
    # A server: read-only, an older schema read as it is.
    path = loc.path
    writable = (path is not None and path.is_file() and os.access(path, os.W_OK)
                and os.access(path.parent, os.W_OK))
    with Registry.open(path or db, readonly=not writable) as reg:
        note_outdated(reg)
        hist = reg.history(serial)
        if hist.empty:
            known = [d.serial for d in reg.devices()]
            hint = "run 'carmcheck calibrate' first"
            if known:
                shown = ", ".join(known[:10]) + (", ..." if len(known) > 10 else "")
                hint += f" (serials in this registry: {shown})"
            raise InputError(f"no records for serial {hist.serial} in registry {reg.path}",
                             hint=hint)
    if as_json:
        from carmcheck.cli.output import emit_json

        emit_json(hist)
    else:
        _render(hist)
