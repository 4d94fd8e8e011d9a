"""Crash consistency (issue 8 item 2): a writer SIGKILLed at random moments loses nothing committed
and leaves no half-written result; the registry still opens. On both backends: for PostgreSQL
the client dies mid-transaction and the server must roll it back.

The worker (tests/registry_helpers.py, in a child forked from the test process) writes a
calibrate + perturb + check worth of rows per transaction in a loop. Set CARMCHECK_CRASH_KILLS
to kill more often than the default (e.g. 200 for a thorough run; PostgreSQL gets half as many).
"""

from __future__ import annotations

import os
import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).parent))
from registry_helpers import (  # noqa: E402
    Forked,
    batch_seconds,
    command_consistency_problems,
    consistency_problems,
    kill_at_random_moments,
)

from registry_fixtures import BACKENDS, pg_schemas  # noqa: E402,F401

import pytest  # noqa: E402

from carmcheck.store.registry import SCHEMA_VERSION, Registry  # noqa: E402

KILLS = int(os.environ.get("CARMCHECK_CRASH_KILLS", "24"))


@pytest.fixture(params=BACKENDS)
def new_db(request, tmp_path):
    """A function giving registries that do not exist yet (files, or empty schemas)."""
    if request.param == "sqlite":
        return lambda i: tmp_path / f"registry{i}.sqlite"
    schemas = request.getfixturevalue("pg_schemas")
    return lambda i: schemas.fresh()


def test_sigkill_at_random_moments_leaves_whole_results(new_db) -> None:
    db = new_db(0)
    sqlite = isinstance(db, Path)
    kills = KILLS if sqlite else max(8, KILLS // 2)
    # the kills come within about three batches of the start, however fast the machine is now
    runs = kill_at_random_moments(
        lambda i: Forked("crash", db, 1000 + i), db, kills=kills, seed=20261213,
        max_delay_s=3.0 * batch_seconds(db),
    )
    committed = [b for r in runs for b in r["committed"]]
    # every run was really killed, by us, and said nothing on stderr before
    assert all(r["returncode"] == -9 for r in runs), [r["returncode"] for r in runs]
    assert all("Traceback" not in r["stderr"] for r in runs), [r["stderr"] for r in runs]

    problems, counts = consistency_problems(db, committed=committed)
    assert problems == []
    assert command_consistency_problems(db) == []  # the generic (CLI-level) checker agrees
    # the test means something only if kills landed after work was committed, and some batches
    # died mid-transaction (more started than were kept is not observable; at least commits are)
    assert committed, "no run committed anything before being killed: raise max_delay_s"
    mid = sum(r["in_transaction"] for r in runs)
    assert mid >= kills // 4, f"only {mid} of {kills} kills landed inside a transaction"
    assert counts["checks"] >= len(committed)

    with Registry.open(db) as reg:  # still opens read-write, and is sound by its own check too
        assert reg.schema_version() == SCHEMA_VERSION
        assert reg.verify() == []
        assert reg.counts()["calibrations"] == 2 * counts["checks"]


def test_kill_during_creation_of_a_new_registry(new_db) -> None:
    """Kills right after start, on fresh registries: schema creation is atomic too."""
    for i in range(4):
        db = new_db(i + 1)
        runs = kill_at_random_moments(
            lambda _i: Forked("crash", db, 7 + i), db, kills=1, seed=i,
            max_delay_s=0.4 if isinstance(db, Path) else 1.0, wait_ready=False,
        )
        if not isinstance(db, Path) or db.exists():
            problems, counts = consistency_problems(db, committed=runs[0]["committed"])
            assert problems == []
            # schema creation is one transaction: no tables at all, or every migration applied
            assert not counts or counts["schema_migrations"] == SCHEMA_VERSION, counts
        with Registry.open(db) as reg:
            assert reg.schema_version() == SCHEMA_VERSION
            assert reg.verify() == []


def test_helper_detects_a_partial_result(tmp_path: Path) -> None:
    """The checker itself can fail: a calibration without its join rows is reported."""
    import sqlite3

    db = tmp_path / "registry.sqlite"
    runs = kill_at_random_moments(lambda i: Forked("crash", db, i), db, kills=3,
                                  seed=1, max_delay_s=0.3)
    committed = [b for r in runs for b in r["committed"]]
    assert committed
    assert consistency_problems(db, committed=committed)[0] == []
    conn = sqlite3.connect(db)
    conn.execute("PRAGMA foreign_keys = OFF")
    # delete one join row of the first calibration, as a non-atomic writer could leave it
    cal_id, acq_id = conn.execute(
        "SELECT calibration_id, acquisition_id FROM calibration_acquisitions LIMIT 1").fetchone()
    conn.execute("DELETE FROM calibration_acquisitions WHERE calibration_id = ? AND "
                 "acquisition_id = ?", (cal_id, acq_id))
    conn.commit()
    conn.close()
    problems, _ = consistency_problems(db)
    assert any(f"calibration {cal_id} has 1 acquisitions" in p for p in problems), problems
    # and the generic checker catches a calibrate that kept one view only
    conn = sqlite3.connect(db)
    conn.execute("PRAGMA foreign_keys = OFF")
    conn.execute("DELETE FROM calibrations WHERE id = ?", (cal_id,))
    conn.commit()
    conn.close()
    assert any("stored views" in p for p in command_consistency_problems(db))
