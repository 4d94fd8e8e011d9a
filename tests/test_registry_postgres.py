"""The PostgreSQL registry: URLs and the password kept out of every message and log, connection
refusals, the server-side read-only guard, newer / foreign / older schemas, the upgrade from
schema 2, and a server restart while eight ``check`` commands run.

Skipped (one reason) without CARMCHECK_TEST_POSTGRES; the restart test also needs
CARMCHECK_TEST_POSTGRES_RESTART, the command that restarts that server (.ci/postgres sets both).
"""

from __future__ import annotations

import datetime as dt
import json
import logging
import os
import re
import shlex
import subprocess
import sys
import threading
import time
from pathlib import Path
from urllib.parse import quote, urlsplit

import pytest

sys.path.insert(0, str(Path(__file__).parent))
from registry_helpers import PG_ENV, PG_SKIP  # noqa: E402

if not os.environ.get(PG_ENV, "").strip():  # the one line that says how to run them all
    pytest.skip(PG_SKIP, allow_module_level=True)

import fleet_fixture as ff  # noqa: E402
from registry_fixtures import _pg_module_url, pg_schemas, pg_url  # noqa: E402,F401
from registry_helpers import (  # noqa: E402
    COMMIT_MARK,
    PG_RESTART_ENV,
    TX_MARK,
    Forked,
    command_consistency_problems,
    copy_records,
    pg_connect,
    postgres_base_url,
)

from carmcheck.store.location import resolve_location  # noqa: E402
from carmcheck.store.registry import SCHEMA_VERSION, Registry, RegistryError  # noqa: E402

SERIAL = "E0284"


def _password(url: str) -> str:
    return urlsplit(url).password or ""


# ---- URLs and the password -----------------------------------------------------------------


def test_urls_are_parsed_and_shown_without_the_password() -> None:
    loc = resolve_location("postgresql://qa:s3cr%3At@db.example.org:5433/carmcheck?sslmode=require")
    assert (loc.backend, loc.user, loc.password, loc.host, loc.port, loc.database) == (
        "postgresql", "qa", "s3cr:t", "db.example.org", 5433, "carmcheck")
    assert loc.query == {"sslmode": "require"} and loc.path is None
    assert loc.display == "postgresql://qa:***@db.example.org:5433/carmcheck?sslmode=require"
    assert loc.scrub("auth failed for s3cr:t and s3cr%3At") == "auth failed for *** and ***"
    assert resolve_location("postgres://qa@h/db").display == "postgresql://qa@h/db"
    assert resolve_location("postgresql+psycopg://h/db").display == "postgresql://h/db"
    shown = resolve_location("postgresql://qa@h/db?password=hunter2&sslmode=disable").display
    assert shown == "postgresql://qa@h/db?password=***&sslmode=disable"
    assert "x" not in resolve_location("postgresql://qa:x@h/db").display.split("@")[0][3:]
    with pytest.raises(RegistryError) as info:
        resolve_location("postgresql://qa@h:notaport/db")
    assert str(info.value).startswith("registry URL is malformed")


def test_a_refused_connection_is_one_line_without_the_password() -> None:
    base = postgres_base_url()
    parts = urlsplit(base)
    wrong = f"postgresql://{parts.username}:not-the-Password-{os.getpid()}@{parts.hostname}:" \
            f"{parts.port}{parts.path}"
    with pytest.raises(RegistryError) as info:
        Registry.open(wrong)
    text = str(info.value)
    assert text.startswith(f"cannot connect to registry postgresql://{parts.username}:***@"
                           f"{parts.hostname}:{parts.port}{parts.path}: ")
    assert "password authentication failed" in text and "not-the-Password" not in text
    assert "\n" not in text
    with pytest.raises(RegistryError) as info:  # nobody listens there
        Registry.open(f"postgresql://{parts.username}:not-the-Password@127.0.0.1:1/db")
    assert "cannot connect to registry" in str(info.value)
    assert "not-the-Password" not in str(info.value)


def test_the_password_is_in_no_output_and_no_log(pg_url: str, tmp_path: Path,
                                                 monkeypatch) -> None:
    """Every command, plainly and with --debug (every logger at DEBUG, captured), and failures."""
    from typer.testing import CliRunner

    import carmcheck.qa.ingest
    from carmcheck.cli import app

    password = _password(pg_url)
    assert len(password) >= 8
    monkeypatch.setattr(carmcheck.qa.ingest, "ingest_image", ff.fake_ingest)
    monkeypatch.delenv("CARMCHECK_DB", raising=False)
    records: list[str] = []

    class Capture(logging.Handler):
        def emit(self, record: logging.LogRecord) -> None:
            records.append(f"{record.name} {record.getMessage()} {record.args!r}")

    root = logging.getLogger()
    handler, level = Capture(level=logging.DEBUG), root.level
    root.addHandler(handler)
    root.setLevel(logging.DEBUG)
    try:
        unit = ff.unit_spec(SERIAL)
        files = []
        for pair in unit.pairs[:2]:
            files += ff.write_pair(tmp_path / "cal", SERIAL, when=pair.acquired_at,
                                   seed=pair.seed_ap % 100000, placement=pair.placement)
        ap, lat = ff.write_pair(tmp_path / "chk", SERIAL, when=dt.datetime(2026, 5, 1, 9),
                                seed=77)
        runs = []
        for debug in ([], ["--debug"]):
            for args in (
                ["calibrate", "--db", pg_url, *map(str, files)],
                ["perturb", "--db", pg_url, "--serial", SERIAL, "--focal", "300", "--trials", "3"],
                ["check", "--db", pg_url, "--json", str(ap), str(lat)],
                ["report", SERIAL, "--db", pg_url, "--format", "json"],
                ["history", SERIAL, "--db", pg_url, "--json"],
                ["registry", "info", "--db", pg_url, "--json"],
                ["registry", "verify", "--db", pg_url],
                ["registry", "export", "--db", pg_url, str(tmp_path / f"x{len(debug)}.jsonl")],
                ["history", "E9999", "--db", pg_url],  # an error naming the registry
                ["registry", "promote", "999", "--db", pg_url],
            ):
                res = CliRunner().invoke(app, [*debug, *args])
                runs.append((debug + args, res.exit_code, res.stdout + res.stderr))
        monkeypatch.setenv("CARMCHECK_DB", pg_url)
        res = CliRunner().invoke(app, ["--debug", "registry", "info"])
        runs.append((["--debug", "registry", "info"], res.exit_code, res.stdout + res.stderr))
    finally:
        root.removeHandler(handler)
        root.setLevel(level)
    for args, code, text in runs:
        assert code in (0, 1, 3), (args, text)
        assert "Traceback" not in text or args[0] == "--debug", (args, text)
        assert password not in text, args
        assert quote(password) not in text, args
    assert [c for a, c, _ in runs if "E9999" in a] == [3, 3]
    assert any("***@" in t for _, _, t in runs)
    assert records, "debug logging produced no records to search"
    assert not [r for r in records if password in r]
    for p in tmp_path.glob("*.jsonl"):
        assert password not in p.read_text()


# ---- refusals and the read-only guard ------------------------------------------------------


def test_readonly_is_enforced_by_the_server(pg_url: str) -> None:
    import sqlalchemy as sa

    Registry.open(pg_url).close()
    with Registry.open(pg_url, readonly=True) as reg:
        with pytest.raises(sa.exc.InternalError, match="read-only transaction"):
            reg._conn.exec_driver_sql("INSERT INTO devices VALUES ('X', NULL, NULL, now())")
        reg._conn.rollback()
        assert reg.devices() == []


def test_newer_schema_is_refused_and_unchanged(pg_url: str) -> None:
    Registry.open(pg_url).close()
    conn = pg_connect(pg_url)
    conn.execute("INSERT INTO schema_migrations VALUES (7, now(), 'from the future')")
    for readonly in (False, True):
        with pytest.raises(RegistryError) as info:
            Registry.open(pg_url, readonly=readonly)
        assert str(info.value) == (
            f"registry {resolve_location(pg_url).display} has schema version 7, newer than this "
            f"carmcheck ({SCHEMA_VERSION}); upgrade carmcheck")
    assert conn.execute("SELECT count(*) FROM schema_migrations").fetchone()[0] == 4
    conn.close()


def test_a_schema_of_another_application_is_refused(pg_schemas) -> None:
    url = pg_schemas.fresh()
    conn = pg_connect(url)
    conn.execute("CREATE TABLE patients (id int)")
    with pytest.raises(RegistryError) as info:
        Registry.open(url)
    assert str(info.value) == (
        f"{resolve_location(url).display} is a PostgreSQL database but not a carmcheck registry "
        "(tables: patients); point --db at a carmcheck registry, an empty database, or an empty "
        "schema (...?options=-csearch_path%3Dcarmcheck)")
    names = {r[0] for r in conn.execute("SELECT table_name FROM information_schema.tables "
                                        "WHERE table_schema = current_schema()")}
    assert names == {"patients"}  # nothing created beside it
    conn.close()


def test_an_empty_database_cannot_be_read(pg_schemas) -> None:
    url = pg_schemas.fresh()
    with pytest.raises(RegistryError) as info:
        Registry.open(url, readonly=True)
    shown = resolve_location(url).display
    assert str(info.value) == (
        f"registry {shown} is empty and cannot be set up read-only; run 'carmcheck registry "
        f"migrate --db {shlex.quote(shown)}' (or any writing command) once")


def test_schema_2_is_read_as_it_is_then_upgraded(pg_schemas) -> None:
    """A PostgreSQL registry left at schema 2 (by Alembic, as a previous carmcheck would have)."""
    import sqlalchemy as sa
    from alembic import command

    from carmcheck.store.migrate import _config

    url = pg_schemas.fresh()
    loc = resolve_location(url)
    from carmcheck.store.engine import postgres_engine

    eng = postgres_engine(loc, readonly=False)
    with eng.begin() as conn:
        conn.info["carmcheck_migration_stamp"] = dt.datetime(2025, 1, 1, tzinfo=dt.timezone.utc)
        command.upgrade(_config(conn), "0002")
        conn.execute(sa.text(
            "INSERT INTO devices VALUES ('E1', 'GE', 'OEC', now()); "
            "INSERT INTO acquisitions (serial, path, sha256, view, tags, created_at) VALUES "
            f"('E1', '/a.dcm', '{'a' * 64}', 'AP', '{{}}', now()); "
            "INSERT INTO calibrations (serial, view, f_px, cx_px, cy_px, n_images, phantom_name, "
            "phantom_sha256, carmcheck_version, created_at, result) VALUES ('E1', 'AP', 4800, "
            "512, 512, 1, 'p', 'x', '0.1.0', now(), '{}'); "
            "INSERT INTO calibration_acquisitions VALUES (1, 1)"))
    eng.dispose()
    with Registry.open(url, readonly=True) as reg:
        assert reg.outdated and reg.schema_version() == 2
        assert reg.baseline("E1", "AP").phantom_text is None and reg.promotions("E1") == []
    with Registry.open(url) as reg:
        assert reg.migrated_from == 2 and reg.schema_version() == SCHEMA_VERSION
        assert [v for v, _, _ in reg.migrations()] == [1, 2, 3]
        assert reg.baseline("E1", "AP").f_px == 4800.0
        assert reg.verify() == []


# ---- a server restart in the middle of checks ----------------------------------------------


def _studied_postgres(tmp_path_factory, url: str) -> str:
    """The studied fleet registry (SQLite, tests/fleet_fixture.py) moved into ``url``."""
    return copy_records(ff.cached_studied_registry(tmp_path_factory, trials=5)
                        / "registry.sqlite", url)


def test_server_restart_fails_the_commands_in_flight_cleanly(pg_schemas, tmp_path: Path,
                                                             tmp_path_factory) -> None:
    restart = os.environ.get(PG_RESTART_ENV, "").strip()
    if not restart:
        pytest.skip(f"set {PG_RESTART_ENV} to the command that restarts the test server")
    url = _studied_postgres(tmp_path_factory, pg_schemas.fresh())
    password = _password(url)
    with Registry.open(url, readonly=True) as reg:
        before = reg.counts()["checks"]
    # four here (eight, with figures, in benchmarks/registry.py); each write inside a check's
    # transaction pauses, so that the restart finds some inside, some queued on the lock
    pairs = [ff.write_pair(tmp_path / f"p{i}", SERIAL, when=dt.datetime(2026, 6, 1, 9)
                           + dt.timedelta(days=i), seed=300 + 10 * i) for i in range(4)]
    env = {"CARMCHECK_TEST_TX_PAUSE_S": "0.2"}
    procs = [Forked("cli", "check", "--json", "--db", url, *p, env=env) for p in pairs]
    lines: list[list[str]] = [[] for _ in procs]

    def read(k: int) -> None:
        for line in procs[k].stderr:
            lines[k].append(line)

    readers = [threading.Thread(target=read, args=(k,), daemon=True) for k in range(len(procs))]
    for t in readers:
        t.start()
    deadline = time.monotonic() + 120
    # restart once a check has committed and another is inside its transaction
    while time.monotonic() < deadline:
        flat = [ln.strip() for ls in lines for ln in ls]
        if flat.count(COMMIT_MARK) >= 1 and flat.count(TX_MARK) >= 2:
            break
        time.sleep(0.02)
    else:
        pytest.fail("the checks never got going: " + repr(lines))
    subprocess.run(shlex.split(restart), check=True, stdout=subprocess.DEVNULL,
                   stderr=subprocess.DEVNULL, timeout=120)
    outs = []
    for p in procs:  # stderr is read by the threads; a check's JSON fits in the pipe
        p.wait(timeout=180)
        outs.append(p.stdout.read())
    for t in readers:
        t.join(timeout=10)
    codes = [p.returncode for p in procs]
    assert set(codes) <= {0, 3} and 3 in codes and 0 in codes, codes
    stored = 0
    for code, out, err in zip(codes, outs, ("".join(ls) for ls in lines)):
        assert "Traceback" not in err and password not in err + out
        if code == 0:
            json.loads(out)
            stored += 1
            continue
        assert out == ""
        message = [ln for ln in err.splitlines() if not ln.startswith("carmcheck-test:")]
        assert len(message) == 1, err
        assert re.fullmatch(
            r"carmcheck: error: lost the connection to registry postgresql://[^:]+:\*\*\*@\S+ "
            r"\(.+\); (nothing of this command was stored; run it again once the server is back"
            r"|the server may have stored the result before the connection broke: look with "
            r"'carmcheck history' before running the command again)", message[0]), message[0]
        stored += "may have stored" in message[0]  # committed or not: at most this many
    assert command_consistency_problems(url) == []  # nothing half-written
    with Registry.open(url) as reg:
        new = reg.counts()["checks"] - before
        assert codes.count(0) <= new <= stored
        assert reg.verify() == []
    # and the registry works again
    again = Forked("cli", "check", "--json", "--db", url, *pairs[0])
    _, err = again.communicate(timeout=120)
    assert again.returncode == 0, err


def test_a_registry_open_across_a_restart_connects_again(pg_url: str) -> None:
    """Between two uses (perturb computing, say) nothing is in flight: it waits for the server."""
    restart = os.environ.get(PG_RESTART_ENV, "").strip()
    if not restart:
        pytest.skip(f"set {PG_RESTART_ENV} to the command that restarts the test server")
    with Registry.open(pg_url) as reg:
        reg.upsert_device(SERIAL)
        subprocess.run(shlex.split(restart), check=True, stdout=subprocess.DEVNULL,
                       stderr=subprocess.DEVNULL, timeout=120)
        assert [d.serial for d in reg.devices()] == [SERIAL]  # a read of its own, read again
        subprocess.run(shlex.split(restart), check=True, stdout=subprocess.DEVNULL,
                       stderr=subprocess.DEVNULL, timeout=120)
        sid = reg.add_study(SERIAL, {"n": 1}, verdict="PASS", bound_focal_px=1.0, criteria={})
        assert reg.study(sid).result == {"n": 1}
