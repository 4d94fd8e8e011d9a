"""Concurrency: eight processes writing one registry at once all succeed, on both backends.

They (children forked from the test process, each with its own connection) start together on a
registry that does not exist yet (a new SQLite file, an empty PostgreSQL schema), so they also
race to create the schema, then each runs a mix of
perturb-like (study) and check-like (two acquisitions + check) transactions, holding the write
lock a few ms each time. A writer waits for a held lock and gives a clean error past the timeout.
"""

from __future__ import annotations

import json
import sqlite3
import subprocess
import sys
import time
from pathlib import Path

import pytest

sys.path.insert(0, str(Path(__file__).parent))
from registry_fixtures import BACKENDS, pg_schemas  # noqa: E402,F401
from registry_helpers import Forked, pg_connect, release_together  # noqa: E402

from carmcheck.store import engine  # noqa: E402
from carmcheck.store.registry import Registry, RegistryError  # noqa: E402

WORKERS = 8
PER_WORKER = 6
SAME_FILE = 4  # processes registering the same two files at once


@pytest.fixture(params=BACKENDS)
def new_db(request, tmp_path):
    """A registry that does not exist yet: a file path, or an empty PostgreSQL schema."""
    if request.param == "sqlite":
        return str(tmp_path / "shared" / "registry.sqlite")
    return request.getfixturevalue("pg_schemas").fresh()


def test_eight_writers_at_once_all_succeed(new_db: str, tmp_path: Path) -> None:
    go = tmp_path / "go"
    procs = [Forked("concurrent", new_db, w, PER_WORKER, go) for w in range(WORKERS)]
    release_together(go, WORKERS, procs=procs)
    release_together(Path(f"{go}.opened"), WORKERS, procs=procs)
    outs = [p.communicate(timeout=120) for p in procs]
    codes = [p.returncode for p in procs]
    assert codes == [0] * WORKERS, [err[-1500:] for _, err in outs]
    errs = "".join(err for _, err in outs)
    assert "locked" not in errs and "busy" not in errs and errs == "", errs

    reported = [json.loads(line) for out, _ in outs for line in out.splitlines()]
    assert len(reported) == WORKERS * PER_WORKER

    with Registry.open(new_db) as reg:
        assert reg.verify() == []
        counts = reg.counts()
        n_checks = WORKERS * (PER_WORKER // 2)
        assert counts["studies"] == WORKERS * PER_WORKER - n_checks
        assert counts["checks"] == n_checks
        assert counts["acquisitions"] == 2 * n_checks
        assert counts["check_acquisitions"] == 2 * n_checks
        assert counts["schema_migrations"] == len(reg.migrations())  # migrated exactly once
        for rec in reported:  # every result there, with its own payload and serial
            row = reg.study(rec["id"]) if rec["kind"] == "study" else reg.check(rec["id"])
            assert row is not None and row.result == {"tag": rec["tag"]}
            assert row.serial == rec["serial"]
    waits = sorted(r["waited_s"] for r in reported)
    # they did contend: somebody waited for the lock (else this test proves nothing)
    assert waits[-1] > 0.002, waits[-5:]


def test_the_same_file_registered_at_once_is_one_acquisition(new_db: str, tmp_path: Path) -> None:
    """Processes ingest the same two images (same sha256) at once: two rows, one id each."""
    Registry.open(new_db).close()
    go = tmp_path / "go"
    procs = [Forked("same_file", new_db, w, go) for w in range(SAME_FILE)]
    release_together(go, SAME_FILE, procs=procs)
    outs = [p.communicate(timeout=120) for p in procs]
    assert [p.returncode for p in procs] == [0] * SAME_FILE, [e[-1500:] for _, e in outs]
    reported = [json.loads(out) for out, _ in outs]
    assert len({tuple(r["ids"]) for r in reported}) == 1  # every process got the same ids
    assert sum(r["created"] for r in reported) == 2  # and exactly one created each row
    with Registry.open(new_db, readonly=True) as reg:
        assert reg.counts()["acquisitions"] == 2 and reg.counts()["devices"] == 1
        assert reg.counts()["checks"] == SAME_FILE  # each process's check, linking the two
        assert reg.verify() == []


def _hold_write_lock(db: str):
    """Another process's write lock: BEGIN IMMEDIATE on SQLite, the advisory lock on PostgreSQL.

    Returns a function that releases it.
    """
    if not db.startswith("postgresql"):
        holder = sqlite3.connect(db, isolation_level=None)
        holder.execute("BEGIN IMMEDIATE")
        return lambda: (holder.execute("ROLLBACK"), holder.close())
    holder = pg_connect(db)
    holder.execute(engine.WRITE_LOCK_SQL.replace("pg_advisory_xact_lock", "pg_advisory_lock"))
    return holder.close


def test_a_writer_waits_for_a_held_lock(new_db: str) -> None:
    """A second writer blocks until the first lets go of the write lock, then succeeds."""
    Registry.open(new_db).close()
    release = _hold_write_lock(new_db)
    proc = subprocess.Popen(
        [sys.executable, "-c",
         "import sys, time; from carmcheck.store.registry import Registry\n"
         "with Registry.open(sys.argv[1]) as r:\n"
         "    print('ready', flush=True)\n"
         "    t = time.perf_counter()\n"
         "    r.add_study('E1', {'a': 1}, verdict='PASS', bound_focal_px=1.0, criteria={})\n"
         "    print(round(time.perf_counter() - t, 3))", new_db],
        stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
    )
    try:
        assert proc.stdout.readline().strip() == "ready"
        time.sleep(0.5)
        assert proc.poll() is None  # still waiting for the lock
    finally:
        release()
    out, err = proc.communicate(timeout=30)
    assert proc.returncode == 0, err
    assert float(out) >= 0.45  # it waited for the holder, then wrote
    with Registry.open(new_db) as reg:
        assert len(reg.studies("E1")) == 1


def test_busy_after_the_timeout_is_a_clean_error(new_db: str, monkeypatch) -> None:
    Registry.open(new_db).close()
    monkeypatch.setattr(engine, "BUSY_TIMEOUT_S", 0.05)
    monkeypatch.setattr(engine, "BUSY_RETRIES", 1)
    release = _hold_write_lock(new_db)
    try:
        with Registry.open(new_db) as reg:
            with pytest.raises(RegistryError) as info:
                reg.add_study("E1", {}, verdict="PASS", bound_focal_px=None, criteria={})
            assert str(info.value).startswith(
                f"registry {reg.location.display} is busy: another process has held the write "
                "lock too long")
            assert str(info.value).endswith("; try again when the other carmcheck has finished")
            assert reg.studies("E1") == []  # and the connection is fine afterwards
    finally:
        release()
    monkeypatch.undo()
    assert engine.BUSY_TIMEOUT_S == 30.0  # the real setting is untouched
