"""Concurrency (issue 8 item 3): eight processes writing one registry at once all succeed.

They start together on a file that does not exist yet (so they also race to create the schema),
then each runs a mix of perturb-like (study) and check-like (two acquisitions + check)
transactions, holding the write lock a few ms each time.
"""

from __future__ import annotations

import json
import sqlite3
import subprocess
import sys
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).parent))
from registry_helpers import worker_command  # noqa: E402

import pytest  # noqa: E402

from carmcheck.store.registry import BUSY_TIMEOUT_S, Registry, RegistryError  # noqa: E402

WORKERS = 8
PER_WORKER = 6


def test_eight_writers_at_once_all_succeed(tmp_path: Path) -> None:
    db = tmp_path / "shared" / "registry.sqlite"
    go = tmp_path / "go"
    procs = [
        subprocess.Popen(worker_command("concurrent", db, w, PER_WORKER, go),
                         stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
        for w in range(WORKERS)
    ]
    time.sleep(0.3)  # let them import; they spin on the go file
    go.touch()
    outs = [p.communicate(timeout=120) for p in procs]
    codes = [p.returncode for p in procs]
    assert codes == [0] * WORKERS, [err[-1500:] for _, err in outs]
    errs = "".join(err for _, err in outs)
    assert "locked" not in errs and "busy" not in errs and errs == "", errs

    reported = [json.loads(line) for out, _ in outs for line in out.splitlines()]
    assert len(reported) == WORKERS * PER_WORKER

    with Registry.open(db) as reg:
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


def test_a_writer_waits_for_a_held_lock(tmp_path: Path) -> None:
    """A second writer blocks on BEGIN IMMEDIATE until the first commits, then succeeds."""
    db = tmp_path / "registry.sqlite"
    Registry.open(db).close()
    holder = sqlite3.connect(db, isolation_level=None)
    holder.execute("BEGIN IMMEDIATE")
    proc = subprocess.Popen(
        [sys.executable, "-c",
         "import sys, time; from carmcheck.store.registry import Registry\n"
         "with Registry.open(sys.argv[1]) as r:\n"
         "    print('ready', flush=True)\n"
         "    t = time.perf_counter()\n"
         "    r.add_study('E1', {'a': 1}, verdict='PASS', bound_focal_px=1.0, criteria={})\n"
         "    print(round(time.perf_counter() - t, 3))", str(db)],
        stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
    )
    try:
        assert proc.stdout.readline().strip() == "ready"
        time.sleep(0.5)
        assert proc.poll() is None  # still waiting for the lock
    finally:
        holder.execute("COMMIT")
        holder.close()
    out, err = proc.communicate(timeout=30)
    assert proc.returncode == 0, err
    assert float(out) >= 0.45  # it waited for the holder, then wrote
    with Registry.open(db) as reg:
        assert len(reg.studies("E1")) == 1


def test_busy_after_the_timeout_is_a_clean_error(tmp_path: Path, monkeypatch) -> None:
    import carmcheck.store.registry as registry

    db = tmp_path / "registry.sqlite"
    Registry.open(db).close()
    monkeypatch.setattr(registry, "BUSY_TIMEOUT_S", 0.05)
    monkeypatch.setattr(registry, "BUSY_RETRIES", 1)
    holder = sqlite3.connect(db, isolation_level=None)
    holder.execute("BEGIN IMMEDIATE")
    try:
        with Registry.open(db) as reg:
            with pytest.raises(RegistryError) as info:
                reg.add_study("E1", {}, verdict="PASS", bound_focal_px=None, criteria={})
        assert str(info.value).startswith(f"registry {db} is busy: another process has held "
                                          "the write lock too long")
        assert str(info.value).endswith("; try again when the other carmcheck has finished")
    finally:
        holder.execute("ROLLBACK")
        holder.close()
    assert BUSY_TIMEOUT_S == 30.0  # the real setting is untouched
