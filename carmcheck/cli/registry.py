"""carmcheck registry: look after the registry itself (info, migrate, promote, export, import,
verify, phantom).

Each sub-command opens the registry named by ``--db`` / ``$CARMCHECK_DB`` (a SQLite file or a
PostgreSQL URL, docs/registry.md) and says what it did in one line or a short table; ``--json``
writes one JSON document to stdout instead.
"""

from __future__ import annotations

import os
from pathlib import Path
from typing import Any, Optional

import typer

from carmcheck.cli.app import app
from carmcheck.cli.history import db_option

registry_app = typer.Typer(
    name="registry",
    help="The registry itself: info, migrate, promote, export, import, verify, phantom.",
    no_args_is_help=True,
    add_completion=False,
    rich_markup_mode=None,
)
app.add_typer(registry_app, name="registry")

JSON_OPTION_HELP = "Write the result as JSON to stdout."


def _out():
    from carmcheck.cli.output import console

    out = console()
    if not out.is_terminal:
        out.width = max(out.width, 132)
    return out


def _say(text: str) -> None:
    _out().print(text, markup=False, soft_wrap=True)


@registry_app.command("info")
def info_command(
    db: Optional[Path] = db_option(),
    as_json: bool = typer.Option(False, "--json", help=JSON_OPTION_HELP),
) -> None:
    """Backend, location, schema version, migrations and row counts of the registry.

    Reads only (an older schema is shown as it is). Exit 3 when it cannot be opened.
    """
    from carmcheck.store.registry import Registry

    with Registry.open(db, readonly=True) as reg:
        info = reg.info()
    if as_json:
        from carmcheck.cli.output import emit_json

        emit_json(info)
        return
    where = info["registry"]
    if info["backend"] == "sqlite":
        size = info["size_bytes"] / 1e6
        _say(f"registry {where}: SQLite, journal {info['journal_mode']}, {size:.2f} MB")
    else:
        _say(f"registry {where}: PostgreSQL {info['server_version']}")
    version, mine = info["schema_version"], info["carmcheck_schema_version"]
    state = ("current" if version == mine else
             f"older than this carmcheck ({mine}): carmcheck registry migrate upgrades it")
    _say(f"schema version {version}, {state}")
    for m in info["migrations"]:
        _say(f"  migration {m['version']} ({m['applied_at'][:19].replace('T', ' ')} UTC): "
             f"{m['description']}")
    counts = info["counts"]
    shown = ["devices", "acquisitions", "calibrations", "baseline_promotions", "studies", "checks"]
    _say("records: " + ", ".join(f"{counts[t]} {t.replace('_', ' ')}" for t in shown
                                 if t in counts))


@registry_app.command("migrate")
def migrate_command(
    db: Optional[Path] = db_option(),
    as_json: bool = typer.Option(False, "--json", help=JSON_OPTION_HELP),
) -> None:
    """Bring the registry to this carmcheck's schema version (create it when it does not exist).

    All pending migrations run in one transaction; nothing existing is rewritten. Every writing
    command does the same when it opens an older registry; this one does only that. Exit 3 when
    the registry is newer than this carmcheck or cannot be opened.
    """
    from carmcheck.store.registry import SCHEMA_VERSION, Registry

    with Registry.open(db) as reg:
        before = reg.migrated_from
        applied = [(v, d) for v, _, d in reg.migrations() if before is not None and v > before]
        where = reg.location.display
    if as_json:
        from carmcheck.cli.output import emit_json

        emit_json({"registry": where, "schema_version": SCHEMA_VERSION, "from_version": before,
                   "applied": [{"version": v, "description": d} for v, d in applied]})
        return
    if before is None:
        _say(f"registry {where}: schema version {SCHEMA_VERSION} is current; nothing to do")
        return
    what = "created with" if before == 0 else f"migrated from schema version {before} to"
    _say(f"registry {where}: {what} schema version {SCHEMA_VERSION}")
    for v, d in applied:
        _say(f"  applied migration {v}: {d}")


@registry_app.command("promote")
def promote_command(
    calibration_ids: list[int] = typer.Argument(
        ..., metavar="CALIBRATION_ID...", show_default=False,
        help="The calibrations to make the baseline of their serial and view (the ids of "
        "'carmcheck history SERIAL').",
    ),
    note: Optional[str] = typer.Option(None, "--note", metavar="TEXT",
                                       help="Why, kept with the promotion."),
    db: Optional[Path] = db_option(),
    as_json: bool = typer.Option(False, "--json", help=JSON_OPTION_HELP),
) -> None:
    """Make calibrations the baseline of their serial and view, such as ones stored with
    calibrate --no-baseline.

    The promotion is recorded (who was the baseline before, when, --note); no calibration is
    changed. From then on perturb and check compare against it, until a later calibration or
    promotion. All ids are promoted in one transaction. A calibration that already is the
    baseline is left as it is. Exit 3 for an unknown id.
    """
    from carmcheck.cli.output import notice
    from carmcheck.store.registry import Registry

    if len(set(calibration_ids)) != len(calibration_ids):
        raise typer.BadParameter("an id is given twice", param_hint="'CALIBRATION_ID...'")
    done: list[Any] = []
    with Registry.open(db) as reg:
        with reg.transaction():
            for cid in calibration_ids:
                done.append((cid, reg.promote(cid, note=note)))
        serials = {}
        for cid, _ in done:
            rec = reg.calibration(cid)
            serials.setdefault(rec.serial, []).append(rec)
        study = {s: reg.latest_study(s) for s in serials}
    if as_json:
        from carmcheck.cli.output import emit_json

        emit_json([{"calibration_id": cid, "promoted": p is not None,
                    "promotion": p.model_dump(mode="json") if p is not None else None}
                   for cid, p in done])
        return
    for cid, p in done:
        if p is None:
            _say(f"calibration {cid} already is the baseline of its view; nothing recorded")
        else:
            was = ("no baseline" if p.previous_calibration_id is None
                   else f"calibration {p.previous_calibration_id}")
            _say(f"calibration {cid} is the {p.view} baseline of {p.serial} from now on "
                 f"(promotion {p.id}; before: {was})")
    for serial, recs in serials.items():
        s = study[serial]
        if any(p is not None for _, p in done) and (
                s is None or not {r.id for r in recs} <= set(s.calibration_ids)):
            notice(f"carmcheck registry promote: the tolerance study of {serial} was not made on "
                   f"the new baseline; run carmcheck perturb --serial {serial} before the next "
                   "check")


@registry_app.command("export")
def export_command(
    file: Path = typer.Argument(..., metavar="FILE", dir_okay=False, show_default=False,
                                help="The JSON-lines file to write ('-' for stdout)."),
    force: bool = typer.Option(False, "--force", help="Replace FILE if it exists."),
    db: Optional[Path] = db_option(),
) -> None:
    """Write every record of the registry to FILE as JSON lines (lossless: ids, JSON payloads
    and time stamps as stored), from one consistent snapshot.

    For moving a site from one registry to another (e.g. SQLite to PostgreSQL) with
    'carmcheck registry import'. Reads only. The file is written whole or not at all.
    """
    import sys
    import tempfile

    from carmcheck.cli.output import notice
    from carmcheck.errors import InputError
    from carmcheck.store.registry import Registry

    to_stdout = str(file) == "-"
    if not to_stdout and file.exists() and not force:
        raise InputError(f"{file} exists",
                         hint="choose another FILE, or pass --force to replace it")
    if not to_stdout and not (file.parent if str(file.parent) else Path(".")).is_dir():
        raise InputError(f"the directory of {file} does not exist", hint="choose another FILE")
    with Registry.open(db, readonly=True) as reg:
        where = reg.location.display
        if to_stdout:
            counts = reg.export_records(sys.stdout)
            sys.stdout.flush()
        else:
            fd, tmp = tempfile.mkstemp(prefix=f".{file.name}.", dir=file.parent or ".")
            try:
                with os.fdopen(fd, "w", encoding="utf-8") as fh:
                    counts = reg.export_records(fh)
                    fh.flush()
                    os.fsync(fh.fileno())
                os.replace(tmp, file)
            except BaseException:
                Path(tmp).unlink(missing_ok=True)
                raise
    total = sum(counts.values())
    notice(f"carmcheck registry export: {total} rows from {where} "
           + ("to stdout" if to_stdout else f"to {file}")
           + f" ({counts.get('calibrations', 0)} calibrations, {counts.get('checks', 0)} checks)")


@registry_app.command("import")
def import_command(
    file: Path = typer.Argument(..., metavar="FILE", dir_okay=False, show_default=False,
                                help="A file written by 'carmcheck registry export'."),
    db: Optional[Path] = db_option(),
    as_json: bool = typer.Option(False, "--json", help=JSON_OPTION_HELP),
) -> None:
    """Load an export into an empty registry (created and migrated when needed), in one
    transaction: every row with its id, so that links and history are as they were.

    Exit 3 (nothing imported) when the registry already holds records, or the file is not a
    whole export (truncated, edited, of a newer carmcheck, or carrying a patient identifier).
    """
    from carmcheck.errors import InputError
    from carmcheck.store.registry import Registry

    try:
        fh = file.open(encoding="utf-8")
    except OSError as exc:
        raise InputError(f"cannot read {file}: {exc.strerror or exc}",
                         hint="check the path") from exc
    with fh, Registry.open(db) as reg:
        try:
            counts = reg.import_records(fh, source=str(file))
        except UnicodeDecodeError as exc:
            raise InputError(f"{file} is not UTF-8 text", hint="give a file written by "
                             "'carmcheck registry export'") from exc
        where = reg.location.display
    if as_json:
        from carmcheck.cli.output import emit_json

        emit_json({"registry": where, "rows": counts})
        return
    _say(f"imported {sum(counts.values())} rows from {file} into {where}: "
         + ", ".join(f"{n} {t.replace('_', ' ')}" for t, n in counts.items()))


@registry_app.command("verify")
def verify_command(
    db: Optional[Path] = db_option(),
    as_json: bool = typer.Option(False, "--json", help=JSON_OPTION_HELP),
) -> None:
    """Check the registry: the database's own integrity check (SQLite), the schema, the links
    of every result, and that no stored payload carries a patient identifier.

    Reads only. Exit 0 when sound, 1 when a problem is found (each printed on one line).
    """
    from carmcheck.store.registry import Registry

    with Registry.open(db, readonly=True) as reg:
        problems = reg.verify()
        where = reg.location.display
        version = reg.schema_version()
    if as_json:
        from carmcheck.cli.output import emit_json

        emit_json({"registry": where, "schema_version": version, "ok": not problems,
                   "problems": problems})
    elif problems:
        for p in problems:
            _say(f"problem: {p}")
        _say(f"registry {where}: {len(problems)} problems")
    else:
        _say(f"registry {where}: sound (schema version {version})")
    if problems:
        raise typer.Exit(1)


@registry_app.command("phantom")
def phantom_command(
    calibration_id: int = typer.Argument(..., metavar="CALIBRATION_ID", show_default=False,
                                         help="A calibration id ('carmcheck history SERIAL')."),
    db: Optional[Path] = db_option(),
) -> None:
    """Print the phantom file stored with a calibration, exactly as it was given to calibrate
    (pipe it to a file to get the phantom back). Exit 3 when the calibration is unknown or was
    stored before the registry kept phantom files.
    """
    import sys

    from carmcheck.errors import InputError
    from carmcheck.store.registry import Registry

    with Registry.open(db, readonly=True) as reg:
        rec = reg.calibration(calibration_id)
        where = reg.location.display
    if rec is None:
        raise InputError(f"calibration {calibration_id} is not in registry {where}",
                         hint="'carmcheck history SERIAL' lists the calibration ids")
    if rec.phantom_text is None:
        raise InputError(
            f"calibration {calibration_id} was stored before the registry kept phantom files; it "
            f"records phantom {rec.phantom_name!r} (sha256 {rec.phantom_sha256[:12]}...)",
            hint="the file itself is not in the registry")
    sys.stdout.write(rec.phantom_text)
    sys.stdout.flush()
