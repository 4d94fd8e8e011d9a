"""carmcheck registry info / migrate / promote / export / import / verify / phantom, and report
and history on a registry of an older schema: exit codes and exact messages."""

from __future__ import annotations

import datetime as dt
import json
import os
import sqlite3
import sys
from pathlib import Path

import pytest
from typer.testing import CliRunner

sys.path.insert(0, str(Path(__file__).parent))
import fleet_fixture as ff  # noqa: E402
from registry_fixtures import (  # noqa: E402,F401
    _pg_module_url, _sqlite_template, any_db, pg_schemas, pg_url,
)
from registry_helpers import copy_records, make_legacy_registry  # noqa: E402

from carmcheck.cli import app  # noqa: E402
from carmcheck.store.registry import SCHEMA_VERSION, Registry  # noqa: E402

runner = CliRunner()
SERIAL = "E0284"


def _run(*args):
    return runner.invoke(app, [str(a) for a in args])


@pytest.fixture(scope="module")
def studied(tmp_path_factory) -> Path:
    return ff.cached_studied_registry(tmp_path_factory, trials=5) / "registry.sqlite"


@pytest.fixture
def db(any_db, studied):
    """The studied fleet registry (E0284 and E1272) on the backend of the test."""
    if isinstance(any_db, Path):
        return ff.copy_registry(studied.parent, any_db.parent)
    return copy_records(studied, any_db)


def _shown(db) -> str:
    with Registry.open(db, readonly=True) as reg:
        return reg.location.display


def test_info(db) -> None:
    res = _run("registry", "info", "--db", db, "--json")
    assert res.exit_code == 0, res.output
    info = json.loads(res.stdout)
    assert info["schema_version"] == SCHEMA_VERSION and info["counts"]["devices"] == 2
    res = _run("registry", "info", "--db", db)
    assert res.exit_code == 0
    lines = res.stdout.splitlines()
    assert lines[0].startswith(f"registry {_shown(db)}: ")
    assert lines[1] == f"schema version {SCHEMA_VERSION}, current"
    assert lines[-1].startswith("records: 2 devices, 16 acquisitions, 4 calibrations, "
                                "0 baseline promotions, 2 studies, 0 checks")


def test_info_of_a_missing_file(tmp_path: Path) -> None:
    db = tmp_path / "none.sqlite"
    res = _run("registry", "info", "--db", db)
    assert res.exit_code == 3 and res.stderr == (
        f"carmcheck: error: registry {db} does not exist; check --db / CARMCHECK_DB, or run "
        "'carmcheck calibrate' to create it\n")
    assert not db.exists()


def test_promote_a_no_baseline_calibration(db, tmp_path: Path, monkeypatch) -> None:
    import carmcheck.qa.ingest

    monkeypatch.setattr(carmcheck.qa.ingest, "ingest_image", ff.fake_ingest)
    files = []
    for k, pair in enumerate(ff.unit_spec(SERIAL).pairs[:2]):
        files += ff.write_pair(tmp_path / "recal", SERIAL, when=pair.acquired_at
                               + dt.timedelta(days=300), seed=7000 + 10 * k,
                               placement=pair.placement)
    res = _run("calibrate", "--db", db, "--no-baseline", "--json", *files)
    assert res.exit_code == 0, res.output
    with Registry.open(db, readonly=True) as reg:
        new = {c.view: c.id for c in reg.calibrations(SERIAL) if c.no_baseline}
        old = {v: r.id for v, r in reg.baselines(SERIAL).items()}
    res = _run("registry", "promote", new["AP"], new["LAT"], "--note", "service 2026-11",
               "--db", db)
    assert res.exit_code == 0, res.output
    assert res.stdout.splitlines() == [
        f"calibration {new['AP']} is the AP baseline of {SERIAL} from now on (promotion 1; "
        f"before: calibration {old['AP']})",
        f"calibration {new['LAT']} is the LAT baseline of {SERIAL} from now on (promotion 2; "
        f"before: calibration {old['LAT']})"]
    assert res.stderr == (
        f"carmcheck registry promote: the tolerance study of {SERIAL} was not made on the new "
        f"baseline; run carmcheck perturb --serial {SERIAL} before the next check\n")
    with Registry.open(db, readonly=True) as reg:
        assert {v: r.id for v, r in reg.baselines(SERIAL).items()} == new
        assert [p.note for p in reg.promotions(SERIAL)] == ["service 2026-11"] * 2
    res = _run("history", SERIAL, "--db", db)
    assert "Baseline promotions (carmcheck registry promote)" in res.stdout
    assert "service 2026-11" in res.stdout
    # a check compares against the promoted baseline, and says the study was made on another
    ap, lat = ff.write_pair(tmp_path / "chk", SERIAL, when=dt.datetime(2026, 12, 1, 9), seed=71)
    res = _run("check", "--db", db, "--json", ap, lat)
    assert res.exit_code in (0, 1), res.output
    doc = json.loads(res.stdout)
    with Registry.open(db, readonly=True) as reg:
        study = reg.latest_study(SERIAL).id
        assert reg.checks(SERIAL)[-1].calibration_ids == sorted(new.values())
    assert (f"the tolerance study {study} predates the current baseline; rerun carmcheck "
            f"perturb --serial {SERIAL}") in doc["notes"]
    res = _run("registry", "promote", new["AP"], "--db", db, "--json")
    assert res.exit_code == 0
    assert json.loads(res.stdout) == [{"calibration_id": new["AP"], "promoted": False,
                                       "promotion": None}]
    res = _run("registry", "promote", 999, "--db", db)
    assert res.exit_code == 3 and res.stderr == (
        f"carmcheck: error: calibration 999 is not in registry {_shown(db)}; 'carmcheck "
        "history SERIAL' lists the calibration ids\n")
    res = _run("registry", "promote", 1, 1, "--db", db)
    assert res.exit_code == 2 and "an id is given twice" in res.stderr


def test_verify(db) -> None:
    res = _run("registry", "verify", "--db", db)
    assert res.exit_code == 0 and res.stdout == (
        f"registry {_shown(db)}: sound (schema version {SCHEMA_VERSION})\n")
    with Registry.open(db) as reg:
        reg._conn.exec_driver_sql("DELETE FROM calibration_acquisitions WHERE calibration_id = 1")
        reg._conn.commit()
    res = _run("registry", "verify", "--db", db, "--json")
    assert res.exit_code == 1
    assert json.loads(res.stdout)["problems"] == ["calibration 1 has no acquisitions"]
    res = _run("registry", "verify", "--db", db)
    assert res.exit_code == 1 and res.stdout.splitlines() == [
        "problem: calibration 1 has no acquisitions", f"registry {_shown(db)}: 1 problems"]


def test_export_import_from_the_command_line(db, tmp_path: Path) -> None:
    out = tmp_path / "site.jsonl"
    res = _run("registry", "export", out, "--db", db)
    assert res.exit_code == 0, res.output
    assert res.stderr.startswith("carmcheck registry export: ") and f"to {out}" in res.stderr
    assert [p.name for p in tmp_path.iterdir() if p.name.startswith(".site")] == []
    res = _run("registry", "export", out, "--db", db)
    assert res.exit_code == 3 and res.stderr == (
        f"carmcheck: error: {out} exists; choose another FILE, or pass --force to replace it\n")
    assert _run("registry", "export", out, "--db", db, "--force").exit_code == 0
    target = tmp_path / "new" / "registry.sqlite"
    res = _run("registry", "import", out, "--db", target)
    assert res.exit_code == 0, res.output
    assert res.stdout.startswith("imported ") and f"into {target}: 2 devices," in res.stdout
    res = _run("registry", "import", out, "--db", target)
    assert res.exit_code == 3 and "already holds records" in res.stderr
    res = _run("registry", "import", tmp_path / "absent.jsonl", "--db", target)
    assert res.exit_code == 3 and "cannot read" in res.stderr


def test_migrate(tmp_path: Path) -> None:
    db = tmp_path / "v2.sqlite"
    make_legacy_registry(db, 2)
    res = _run("registry", "migrate", "--db", db)
    assert res.exit_code == 0, res.output
    assert res.stdout.splitlines() == [
        f"registry {db}: migrated from schema version 2 to schema version {SCHEMA_VERSION}",
        "  applied migration 3: phantom files with calibrations, baseline promotions"]
    res = _run("registry", "migrate", "--db", db, "--json")
    assert json.loads(res.stdout) == {"registry": str(db), "schema_version": SCHEMA_VERSION,
                                      "from_version": None, "applied": []}
    fresh = tmp_path / "new" / "registry.sqlite"
    res = _run("registry", "migrate", "--db", fresh)
    assert res.stdout.splitlines()[0] == (
        f"registry {fresh}: created with schema version {SCHEMA_VERSION}")


def _as_schema_2(src: Path, dst: Path) -> Path:
    """A copy of ``src`` as carmcheck 0.1.0 would hold it: schema 2, without what 3 added."""
    make_legacy_registry(dst, 2)
    conn = sqlite3.connect(dst)
    conn.execute("ATTACH DATABASE ? AS src", (f"file:{src}?mode=ro",))
    for table in ("devices", "acquisitions", "calibrations", "calibration_acquisitions",
                  "studies", "study_calibrations", "checks", "check_acquisitions",
                  "check_calibrations"):
        cols = [r[1] for r in conn.execute(f"PRAGMA main.table_info({table})")]
        conn.execute(f"INSERT INTO main.{table} SELECT {', '.join(cols)} FROM src.{table}")
    conn.commit()
    conn.execute("DETACH DATABASE src")
    conn.close()
    return dst


def test_report_and_history_read_an_older_schema_as_it_is(studied, tmp_path: Path,
                                                          monkeypatch) -> None:
    import carmcheck.cli.history

    db = _as_schema_2(studied, tmp_path / "old" / "registry.sqlite")
    before = db.read_bytes()
    note = (f"carmcheck: note: registry {db} has schema version 2, older than this carmcheck "
            f"({SCHEMA_VERSION}); it is read as it is; 'carmcheck registry migrate --db {db}' "
            "upgrades it")
    res = _run("report", SERIAL, "--db", db, "--format", "json")
    assert res.exit_code == 0, res.output
    assert res.stderr.splitlines() == [note]
    assert json.loads(res.stdout)["serial"] == SERIAL
    # history upgrades a file it may write; one it may not (root may write any) is read
    real_access = os.access
    monkeypatch.setattr(carmcheck.cli.history.os, "access",
                        lambda p, mode: not mode & os.W_OK and real_access(p, mode))
    res = _run("history", SERIAL, "--db", db, "--json")
    assert res.exit_code == 0 and res.stderr.splitlines() == [note]
    assert len(json.loads(res.stdout)["calibrations"]) == 2
    assert db.read_bytes() == before
