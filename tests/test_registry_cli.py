"""Issue 8 items 2 and 3 at the command level: real ``carmcheck calibrate``, ``perturb`` and
``check`` processes (on the fake images of tests/fleet_fixture.py) SIGKILLed at random moments,
and eight of them writing one registry at once.

The commands run unmodified; the ``cli`` mode of tests/registry_helpers.py only swaps the image
loader for the fake one and marks transactions on stderr. Set CARMCHECK_CLI_CRASH_RUNS for more
kills than the default.
"""

from __future__ import annotations

import datetime as dt
import json
import os
import subprocess
import sys
import time
from pathlib import Path

import pytest

sys.path.insert(0, str(Path(__file__).parent))
import fleet_fixture as ff  # noqa: E402
from registry_helpers import (  # noqa: E402
    Forked,
    command_consistency_problems,
    copy_records,
    kill_cli_at_random_moments,
    worker_command,
)

from registry_fixtures import BACKENDS, pg_schemas  # noqa: E402,F401

from carmcheck.store.registry import Registry  # noqa: E402

pytestmark = pytest.mark.slow
RUNS = int(os.environ.get("CARMCHECK_CLI_CRASH_RUNS", "6"))
SERIAL = "E0284"


@pytest.fixture(scope="module")
def base(tmp_path_factory) -> Path:
    """E0284 calibrated from its four fleet pairs and studied (5 trials): the folder."""
    from typer.testing import CliRunner

    from carmcheck.cli import app

    root = tmp_path_factory.mktemp("cli-registry")
    db = ff.build_registry(root, (SERIAL,))
    res = CliRunner().invoke(app, ["perturb", "--db", str(db), "--serial", SERIAL, "--focal",
                                   "500", "--trials", "5"])
    assert res.exit_code == 0, res.output
    return root


def _counts(db) -> dict:
    with Registry.open(db, readonly=True) as reg:
        return reg.counts()


def _calibrate_files(folder: Path) -> list[Path]:
    unit = ff.unit_spec(SERIAL)
    files = []
    for k, pair in enumerate(unit.pairs):
        files += ff.write_pair(folder, SERIAL, when=pair.acquired_at + dt.timedelta(days=400),
                               seed=5000 + 10 * k, placement=pair.placement)
    return files


def test_commands_killed_at_random_moments(base: Path, tmp_path: Path) -> None:
    db = ff.copy_registry(base, tmp_path / "reg")
    before = _counts(db)
    cal_files = _calibrate_files(tmp_path / "recal")
    pairs = [ff.write_pair(tmp_path / f"chk{i}", SERIAL, when=dt.datetime(2026, 2, 2, 9) +
                           dt.timedelta(days=i), seed=700 + 10 * i) for i in range(RUNS)]
    commands = [
        lambda i: ["check", "--db", str(db), *map(str, pairs[i])],
        lambda i: ["perturb", "--db", str(db), "--serial", SERIAL, "--focal", "500",
                   "--trials", "5"],
        lambda i: ["calibrate", "--db", str(db), *map(str, cal_files)],
    ]
    runs = kill_cli_at_random_moments(
        lambda i: commands[i % 3](i), runs=RUNS, seed=88, env={"CARMCHECK_TEST_TX_PAUSE_S": "0.03"},
    )
    for r in runs:  # killed, or finished cleanly before the kill: never a traceback
        assert r["returncode"] in (-9, 0), r["stderr"][-2000:]
        assert "Traceback" not in r["stderr"]
    assert any(r["began"] and not r["committed"] and r["returncode"] == -9 for r in runs), \
        "no kill landed inside a transaction"

    assert command_consistency_problems(db) == []
    after = _counts(db)
    table = {"check": "checks", "perturb": "studies", "calibrate": "calibrations"}
    for kind, name in table.items():
        mine = [r for r in runs if r["argv"][0] == kind]
        rows = after[name] - before[name]
        per = 2 if kind == "calibrate" else 1  # a calibrate stores AP and LAT
        committed = sum(r["committed"] or r["returncode"] == 0 for r in mine)
        began = sum(r["began"] for r in mine)
        assert per * committed <= rows <= per * began, (kind, rows, committed, began)
    with Registry.open(db) as reg:  # still opens for writing, and is sound
        assert reg.verify() == []
    res = subprocess.run(worker_command("cli", "history", SERIAL, "--db", str(db), "--json"),
                         capture_output=True, text=True, timeout=60)  # a fresh interpreter
    assert res.returncode == 0, res.stderr
    assert len(json.loads(res.stdout)["checks"]) == after["checks"]


@pytest.fixture(params=BACKENDS)
def base_db(request, base: Path, tmp_path: Path) -> str:
    """A copy of the base registry on the backend of the test."""
    db = ff.copy_registry(base, tmp_path / "reg")
    if request.param == "sqlite":
        return str(db)
    return copy_records(db, request.getfixturevalue("pg_schemas").fresh())


def test_eight_commands_at_once(base_db: str, tmp_path: Path) -> None:
    db = base_db
    # eight on SQLite; four on PostgreSQL, whose eight writers are the registry-level test's
    # (tests/test_registry_concurrency.py) and eight real checks benchmarks/registry.py's
    n = 4 if db.startswith("postgresql") else 8
    before = _counts(db)
    pairs = [ff.write_pair(tmp_path / f"chk{i}", SERIAL, when=dt.datetime(2026, 3, 1, 9) +
                           dt.timedelta(days=i), seed=900 + 10 * i) for i in range(n // 2)]
    argvs = [["check", "--json", "--db", str(db), *map(str, p)] for p in pairs]
    argvs += [["perturb", "--json", "--db", str(db), "--serial", SERIAL, "--focal", "500",
               "--trials", "5", "--seed", str(s)] for s in range(n // 2)]
    # each write holds the lock a little longer than it would, so that the eight collide
    env = {"CARMCHECK_TEST_TX_PAUSE_S": "0.05"}
    t0 = time.perf_counter()
    procs = [Forked("cli", *a, env=env) for a in argvs]
    outs = [p.communicate(timeout=300) for p in procs]
    elapsed = time.perf_counter() - t0
    for p, (out, err) in zip(procs, outs):
        assert p.returncode == 0, err[-2000:]
        assert "locked" not in err and "busy" not in err and "carmcheck: error" not in err, err
    assert command_consistency_problems(db) == []
    after = _counts(db)
    assert after["checks"] - before["checks"] == n // 2
    assert after["studies"] - before["studies"] == n // 2
    with Registry.open(db, readonly=True) as reg:
        stored_checks = [c.result for c in reg.checks(SERIAL)]
        stored_studies = [s.result for s in reg.studies(SERIAL)]
    for (out, _), argv in zip(outs, argvs):  # every result is there, exactly as printed
        doc = json.loads(out)
        assert doc in (stored_checks if argv[0] == "check" else stored_studies)
    assert elapsed < 300


def _commands(db: Path, folder: Path) -> dict[str, list[str]]:
    ap, lat = ff.write_pair(folder, SERIAL, when=dt.datetime(2026, 4, 1, 9), seed=4242)
    return {
        "calibrate": ["calibrate", "--db", str(db), str(ap), str(lat)],
        "perturb": ["perturb", "--db", str(db), "--serial", SERIAL, "--focal", "500",
                    "--trials", "5"],
        "check": ["check", "--db", str(db), str(ap), str(lat)],
        "report": ["report", SERIAL, "--db", str(db)],
        "history": ["history", SERIAL, "--db", str(db)],
    }


@pytest.mark.parametrize("command", ["calibrate", "perturb", "check", "report", "history"])
def test_every_command_refuses_a_newer_schema_and_leaves_it(base: Path, tmp_path: Path,
                                                           command: str, monkeypatch) -> None:
    import sqlite3

    from typer.testing import CliRunner

    import carmcheck.qa.ingest
    from carmcheck.cli import app
    from carmcheck.store.registry import SCHEMA_VERSION

    monkeypatch.setattr(carmcheck.qa.ingest, "ingest_image", ff.fake_ingest)
    db = ff.copy_registry(base, tmp_path / "reg")
    conn = sqlite3.connect(db)
    conn.execute("INSERT INTO schema_migrations VALUES (99, '2031-01-01T00:00:00+00:00', 'x')")
    conn.commit()
    conn.close()
    before = db.read_bytes()
    res = CliRunner().invoke(app, _commands(db, tmp_path / "img")[command])
    assert res.exit_code == 3, res.output
    assert res.stderr == (f"carmcheck: error: registry {db} has schema version 99, newer than "
                          f"this carmcheck ({SCHEMA_VERSION}); upgrade carmcheck\n")
    assert db.read_bytes() == before


@pytest.mark.parametrize("command", ["calibrate", "perturb", "check"])
def test_writing_commands_refuse_an_uncreatable_path(tmp_path: Path, command: str,
                                                     monkeypatch) -> None:
    from typer.testing import CliRunner

    import carmcheck.qa.ingest
    from carmcheck.cli import app

    monkeypatch.setattr(carmcheck.qa.ingest, "ingest_image", ff.fake_ingest)
    blocker = tmp_path / "afile"
    blocker.write_text("")
    db = blocker / "registry.sqlite"
    res = CliRunner().invoke(app, _commands(db, tmp_path / "img")[command])
    assert res.exit_code == 3, res.output
    assert res.stderr == (
        f"carmcheck: error: cannot open registry {db}: {blocker} exists and is not a directory; "
        "pass --db PATH or set CARMCHECK_DB to a writable file\n")
