"""Helpers for the registry tests: workers, crash and consistency checks, fixtures' records,
0.1.0's schema for upgrade tests, and the PostgreSQL server of the run.

Run as a script, this is the *worker* a test starts in a subprocess (or, faster, in a child forked
from the test process: :class:`Forked`):

    python tests/registry_helpers.py crash DB SEED        # calibrate-like transactions, forever
    python tests/registry_helpers.py concurrent DB WORKER N GO_FILE
    python tests/registry_helpers.py same_file DB WORKER GO_FILE
    python tests/registry_helpers.py cli ARGS...           # carmcheck ARGS on fake images

The crash worker prints ``ready`` once the registry is open, ``begin <batch>`` before each
transaction and ``committed <batch>`` after each commit returns, so the parent knows which
results must be in the registry after it kills the worker.

Imported, it offers :func:`kill_at_random_moments` (start a worker, SIGKILL it at a seeded random
moment, collect what it said it committed), :func:`consistency_problems` and
:func:`command_consistency_problems` (integrity, foreign keys and whole-or-nothing invariants,
checked with plain sqlite3 or psycopg so a registry bug cannot hide itself), and
:class:`PgSchemas` (a schema per test module on the server of ``CARMCHECK_TEST_POSTGRES``).
"""

from __future__ import annotations

import contextlib
import hashlib
import json
import os
import random
import signal
import sqlite3
import subprocess
import sys
import time
from collections import Counter
from pathlib import Path

HERE = Path(__file__).resolve()
SERIALS = ("E0284", "E1272", "E1938", "E1090", "E2706")


def worker_command(*args: str) -> list[str]:
    """argv running this file as a worker with the current interpreter."""
    return [sys.executable, str(HERE), *map(str, args)]


class Forked:
    """A worker run in a child forked from the test process, with a ``Popen``-like face.

    The child has every module loaded already, so it starts in milliseconds instead of the
    ~0.5 s an interpreter needs to import carmcheck, pydantic and SQLAlchemy; it is a process of
    its own all the same (its own registry connection, killed for real). ``mode`` and ``args``
    are those of the command line of this file. The child leaves with ``os._exit``: nothing the
    parent opened (a server connection, a SQLite file) is finalised in it.
    """

    def __init__(self, mode: str, *args: object, env: dict | None = None) -> None:
        import traceback

        self.argv = [mode, *map(str, args)]

        out_r, out_w = os.pipe()
        err_r, err_w = os.pipe()
        self.pid = os.fork()
        if self.pid == 0:  # the child
            code = 0
            try:
                os.close(out_r)
                os.close(err_r)
                os.dup2(out_w, 1)
                os.dup2(err_w, 2)
                sys.stdout = open(1, "w", buffering=1, closefd=False)  # noqa: SIM115
                sys.stderr = open(2, "w", buffering=1, closefd=False)  # noqa: SIM115
                os.environ.update(env or {})
                _run_mode(mode, [str(a) for a in args])
            except SystemExit as exc:
                code = exc.code if isinstance(exc.code, int) else 1
            except BaseException:  # noqa: BLE001 - reported like an interpreter would
                traceback.print_exc()
                code = 1
            finally:
                with contextlib.suppress(Exception):
                    sys.stdout.flush()
                    sys.stderr.flush()
                os._exit(code)
        os.close(out_w)
        os.close(err_w)
        self.stdout = open(out_r, encoding="utf-8")  # noqa: SIM115
        self.stderr = open(err_r, encoding="utf-8")  # noqa: SIM115
        self.returncode: int | None = None

    def poll(self) -> int | None:
        if self.returncode is None:
            pid, status = os.waitpid(self.pid, os.WNOHANG)
            if pid:
                self.returncode = os.waitstatus_to_exitcode(status)
        return self.returncode

    def wait(self, timeout: float | None = None) -> int:
        deadline = None if timeout is None else time.monotonic() + timeout
        while self.poll() is None:
            if deadline is not None and time.monotonic() > deadline:
                raise subprocess.TimeoutExpired(f"forked {self.pid}", timeout)
            time.sleep(0.002)
        return self.returncode

    def send_signal(self, sig: int) -> None:
        if self.poll() is None:
            os.kill(self.pid, sig)

    def kill(self) -> None:
        self.send_signal(signal.SIGKILL)

    def communicate(self, timeout: float | None = None) -> tuple[str, str]:
        import threading

        texts = {}

        def read(name: str, fh) -> None:
            texts[name] = fh.read()
            fh.close()

        readers = [threading.Thread(target=read, args=(n, fh), daemon=True)
                   for n, fh in (("out", self.stdout), ("err", self.stderr))]
        for t in readers:
            t.start()
        self.wait(timeout)
        for t in readers:
            t.join(timeout)
        return texts.get("out", ""), texts.get("err", "")



# ---------------------------------------------------------------------------------------------
# Registries as carmcheck 0.1.0 wrote them (schema 1 and 2: plain SQL, before Alembic), made by
# hand for the upgrade tests. Frozen: this is what existing sites have on disk.
# ---------------------------------------------------------------------------------------------

LEGACY_SCHEMA_MIGRATIONS_DDL = """
CREATE TABLE IF NOT EXISTS schema_migrations (
    version      INTEGER PRIMARY KEY,
    applied_at   TEXT NOT NULL,
    description  TEXT NOT NULL
)
"""

LEGACY_V1_SQL = """
CREATE TABLE devices (
    serial        TEXT PRIMARY KEY NOT NULL CHECK (length(serial) > 0),
    manufacturer  TEXT,
    model         TEXT,
    first_seen    TEXT NOT NULL
);
CREATE TABLE acquisitions (
    id                INTEGER PRIMARY KEY,
    serial            TEXT NOT NULL REFERENCES devices(serial),
    path              TEXT NOT NULL,
    sha256            TEXT NOT NULL UNIQUE CHECK (length(sha256) = 64),
    view              TEXT CHECK (view IS NULL OR view IN ('AP', 'LAT')),
    acquired_at       TEXT,
    pixel_spacing_mm  REAL,
    tags              TEXT NOT NULL DEFAULT '{}',
    detections        TEXT,
    created_at        TEXT NOT NULL
);
CREATE INDEX acquisitions_by_serial ON acquisitions(serial, view);
CREATE TABLE calibrations (
    id                 INTEGER PRIMARY KEY,
    serial             TEXT NOT NULL REFERENCES devices(serial),
    view               TEXT NOT NULL CHECK (view IN ('AP', 'LAT')),
    f_px               REAL NOT NULL,
    cx_px              REAL NOT NULL,
    cy_px              REAL NOT NULL,
    k1                 REAL,
    k2                 REAL,
    std_f_px           REAL,
    std_cx_px          REAL,
    std_cy_px          REAL,
    rms_px             REAL,
    n_images           INTEGER NOT NULL CHECK (n_images >= 1),
    pixel_spacing_mm   REAL,
    f_mm               REAL,
    phantom_name       TEXT NOT NULL,
    phantom_sha256     TEXT NOT NULL,
    no_baseline        INTEGER NOT NULL DEFAULT 0 CHECK (no_baseline IN (0, 1)),
    carmcheck_version  TEXT NOT NULL,
    created_at         TEXT NOT NULL,
    result             TEXT NOT NULL
);
CREATE INDEX calibrations_by_serial ON calibrations(serial, view, created_at);
CREATE TABLE calibration_acquisitions (
    calibration_id  INTEGER NOT NULL REFERENCES calibrations(id) ON DELETE CASCADE,
    acquisition_id  INTEGER NOT NULL REFERENCES acquisitions(id),
    PRIMARY KEY (calibration_id, acquisition_id)
) WITHOUT ROWID;
CREATE INDEX calibration_acquisitions_by_acquisition
    ON calibration_acquisitions(acquisition_id);
"""

LEGACY_V2_SQL = """
CREATE TABLE studies (
    id                 INTEGER PRIMARY KEY,
    serial             TEXT NOT NULL REFERENCES devices(serial),
    verdict            TEXT NOT NULL CHECK (length(verdict) > 0),
    bound_focal_px     REAL,
    bound_pp_px        REAL,
    criteria           TEXT NOT NULL DEFAULT '{}',
    carmcheck_version  TEXT NOT NULL,
    created_at         TEXT NOT NULL,
    result             TEXT NOT NULL
);
CREATE INDEX studies_by_serial ON studies(serial, created_at);
CREATE TABLE study_calibrations (
    study_id        INTEGER NOT NULL REFERENCES studies(id) ON DELETE CASCADE,
    calibration_id  INTEGER NOT NULL REFERENCES calibrations(id),
    PRIMARY KEY (study_id, calibration_id)
) WITHOUT ROWID;
CREATE TABLE checks (
    id                 INTEGER PRIMARY KEY,
    serial             TEXT NOT NULL REFERENCES devices(serial),
    verdict            TEXT NOT NULL CHECK (length(verdict) > 0),
    rmse_mm            REAL,
    reprojection_px    REAL,
    drift_f_px         REAL,
    drift_pp_px        REAL,
    study_id           INTEGER REFERENCES studies(id),
    carmcheck_version  TEXT NOT NULL,
    created_at         TEXT NOT NULL,
    result             TEXT NOT NULL
);
CREATE INDEX checks_by_serial ON checks(serial, created_at);
CREATE TABLE check_acquisitions (
    check_id        INTEGER NOT NULL REFERENCES checks(id) ON DELETE CASCADE,
    acquisition_id  INTEGER NOT NULL REFERENCES acquisitions(id),
    PRIMARY KEY (check_id, acquisition_id)
) WITHOUT ROWID;
CREATE TABLE check_calibrations (
    check_id        INTEGER NOT NULL REFERENCES checks(id) ON DELETE CASCADE,
    calibration_id  INTEGER NOT NULL REFERENCES calibrations(id),
    PRIMARY KEY (check_id, calibration_id)
) WITHOUT ROWID;
"""

LEGACY_MIGRATIONS = {1: ("devices, acquisitions, calibrations", LEGACY_V1_SQL),
                     2: ("tolerance studies and routine checks", LEGACY_V2_SQL)}


def make_legacy_registry(db: Path, version: int,
                         applied_at: str = "2025-01-02T03:04:05+00:00") -> None:
    """An empty registry of schema ``version`` (1 or 2) exactly as carmcheck 0.1.0 created it:
    schema_migrations, the migrations' SQL, and PRAGMA user_version."""
    db.parent.mkdir(parents=True, exist_ok=True)
    conn = sqlite3.connect(db)
    try:
        conn.execute("PRAGMA journal_mode = WAL")
        conn.executescript(LEGACY_SCHEMA_MIGRATIONS_DDL)
        for v in range(1, version + 1):
            description, script = LEGACY_MIGRATIONS[v]
            conn.executescript(script)
            conn.execute("INSERT INTO schema_migrations VALUES (?, ?, ?)",
                         (v, applied_at, description))
        conn.execute(f"PRAGMA user_version = {version}")
        conn.commit()
    finally:
        conn.close()



# ---------------------------------------------------------------------------------------------
# Records for the API tests
# ---------------------------------------------------------------------------------------------

PH = {"phantom_name": "carmcheck-default", "phantom_sha256": "ab" * 32}


def sha(text: str) -> str:
    return hashlib.sha256(text.encode()).hexdigest()


def view_result(f: float = 4800.0, cx: float = 512.0, cy: float = 510.0) -> dict:
    """A calibrate result of one view (the per-view JSON contract)."""
    return {"f_px": f, "cx_px": cx, "cy_px": cy, "f_mm": f * 0.21,
            "std": {"f_px": 2.0, "cx_px": 1.5, "cy_px": 1.4}, "rms_px": 0.25, "images": 2,
            "dropped": []}


def add_cal(reg, serial: str = "E0284", view: str = "AP", *, key: str = "a",
            no_baseline: bool = False, created_at=None, **res) -> int:
    """A calibration of two new acquisitions; its id."""
    ids = [reg.add_acquisition(serial, f"/x/{key}{i}.dcm", sha(f"{serial}{view}{key}{i}"),
                               view=view)[0] for i in range(2)]
    return reg.add_calibration(serial, view, view_result(**res), acquisition_ids=ids,
                               no_baseline=no_baseline, created_at=created_at, **PH)


def copy_records(src, dst):
    """Every record of registry ``src`` into the new registry ``dst`` (export, then import):
    how a test or a benchmark puts a SQLite fixture on PostgreSQL."""
    import io

    from carmcheck.store.registry import Registry

    buf = io.StringIO()
    with Registry.open(src, readonly=True) as reg:
        reg.export_records(buf)
    with Registry.open(dst) as reg:
        reg.import_records(buf.getvalue().splitlines())
    return dst

# ---------------------------------------------------------------------------------------------
# PostgreSQL: one server for the whole run, one schema per test module
# ---------------------------------------------------------------------------------------------

PG_ENV = "CARMCHECK_TEST_POSTGRES"
PG_RESTART_ENV = "CARMCHECK_TEST_POSTGRES_RESTART"
PG_SKIP = ("the registry tests ran on SQLite only; for PostgreSQL too set "
           f"{PG_ENV}=postgresql://USER:PASSWORD@HOST:PORT/DBNAME (bash .ci/run starts a "
           "server; or eval \"$(bash .ci/postgres start)\")")
#: the tables of the current schema (a schema holding exactly these is reused, emptied)
HEAD_TABLES = {
    "alembic_version", "schema_migrations", "devices", "acquisitions", "calibrations",
    "calibration_acquisitions", "studies", "study_calibrations", "checks", "check_acquisitions",
    "check_calibrations", "baseline_promotions",
}
DELETE_ORDER = ("check_calibrations", "check_acquisitions", "checks", "study_calibrations",
                "studies", "baseline_promotions", "calibration_acquisitions", "calibrations",
                "acquisitions", "devices")
ID_TABLES = ("acquisitions", "calibrations", "studies", "checks", "baseline_promotions")


def postgres_base_url() -> str:
    """The server URL of the test run; skips the calling test (one reason for all) without."""
    import pytest  # here, not at the top: the worker processes of this file need no pytest

    url = os.environ.get(PG_ENV, "").strip()
    if not url:
        pytest.skip(PG_SKIP)
    return url


def schema_url(base: str, schema: str) -> str:
    """``base`` with ``search_path`` set to ``schema`` (libpq options in the URL's query)."""
    sep = "&" if "?" in base else "?"
    return f"{base}{sep}options=-csearch_path%3D{schema}"


class PgSchemas:
    """Creates and drops the schemas of one test module on the shared server."""

    def __init__(self, base: str, tag: str) -> None:
        import psycopg

        self.base = base
        self.tag = "t_" + "".join(c if c.isalnum() else "_" for c in tag.lower())[:30]
        self._conn = psycopg.connect(base, autocommit=True)
        self.made: list[str] = []

    @property
    def conn(self):
        """The admin connection; a new one after a server restart broke it."""
        import psycopg

        try:
            self._conn.execute("SELECT 1")
        except psycopg.OperationalError:
            self._conn = psycopg.connect(self.base, autocommit=True)
        return self._conn

    def fresh(self) -> str:
        """A new, empty schema; its URL."""
        name = f"{self.tag}_{os.getpid()}_{len(self.made)}_{random.randrange(16**6):06x}"
        self.conn.execute(f'CREATE SCHEMA "{name}"')
        self.made.append(name)
        return schema_url(self.base, name)

    def reset(self, url: str) -> str:
        """The schema of ``url`` emptied of records (kept when it holds the current schema
        untouched, else dropped and made again): every test starts from an empty registry."""
        name = url.rsplit("%3D", 1)[1]
        conn = self.conn
        tables = {r[0] for r in conn.execute(
            "SELECT table_name FROM information_schema.tables WHERE table_schema = %s", (name,))}
        if tables == HEAD_TABLES:
            from carmcheck.store.registry import SCHEMA_VERSION

            version = conn.execute(
                f'SELECT max(version) FROM "{name}".schema_migrations').fetchone()[0]
            if version == SCHEMA_VERSION:
                # DELETE, children first, is some 20 times faster than TRUNCATE on tiny tables
                with conn.transaction():
                    for t in DELETE_ORDER:
                        conn.execute(f'DELETE FROM "{name}".{t}')
                    for t in ID_TABLES:
                        conn.execute(
                            f"SELECT setval(pg_get_serial_sequence('\"{name}\".{t}', 'id'), 1, "
                            "false)")
                return url
        if tables:
            conn.execute(f'DROP SCHEMA "{name}" CASCADE')
            conn.execute(f'CREATE SCHEMA "{name}"')
        return url

    def close(self) -> None:
        conn = self.conn
        for name in self.made:
            conn.execute(f'DROP SCHEMA IF EXISTS "{name}" CASCADE')
        conn.close()


def pg_connect(url: str):
    """A plain psycopg connection to a test schema (for checks that bypass the registry)."""
    import psycopg

    base, _, schema = url.rpartition("options=-csearch_path%3D")
    return psycopg.connect(base.rstrip("?&"), autocommit=True, options=f"-csearch_path={schema}")


# ---------------------------------------------------------------------------------------------
# Workers
# ---------------------------------------------------------------------------------------------


def _detections(rng: random.Random, n: int = 32) -> list[dict]:
    return [
        {"id": f"B{i:02d}", "xy_px": [rng.uniform(0, 1024), rng.uniform(0, 1024)],
         "sigma_px": rng.uniform(0.01, 0.1)}
        for i in range(n)
    ]


def write_batch(reg, batch: str, rng: random.Random, *, pause_s: float = 0.0) -> None:
    """One calibrate + perturb + check worth of rows in ONE transaction (a realistic command).

    4 acquisitions (2 AP, 2 LAT), 2 calibrations with 2 join rows each, 1 study linked to both
    calibrations, 1 check linked to the 4 acquisitions and 2 calibrations. Short pauses between
    the writes widen the window in which a kill lands mid-transaction.
    """
    serial = rng.choice(SERIALS)

    def pause() -> None:
        if pause_s:
            time.sleep(rng.uniform(0, pause_s))

    with reg.transaction():
        reg.upsert_device(serial, manufacturer="GE", model="OEC 9900 Elite")
        acq = {"AP": [], "LAT": []}
        for k, view in enumerate(("AP", "AP", "LAT", "LAT")):
            sha = hashlib.sha256(f"{batch}/{k}".encode()).hexdigest()
            aid, created = reg.add_acquisition(
                serial, f"/exports/{batch}/{view}{k}.dcm", sha, view=view,
                tags={"batch": batch, "Manufacturer": "GE", "DeviceSerialNumber": serial},
                detections=_detections(rng),
            )
            assert created
            acq[view].append(aid)
            pause()
        cal_ids = []
        for view, f in (("AP", 4800.0), ("LAT", 4850.0)):
            result = {
                "batch": batch, "view": view, "f_px": f + rng.gauss(0, 3),
                "cx_px": 512 + rng.gauss(0, 2), "cy_px": 512 + rng.gauss(0, 2),
                "std": {"f_px": 2.0, "cx_px": 1.0, "cy_px": 1.0}, "rms_px": 0.2, "images": 2,
                "residuals_px": [rng.gauss(0, 0.2) for _ in range(64)],
            }
            cal_ids.append(reg.add_calibration(
                serial, view, result, acquisition_ids=acq[view],
                phantom_name="carmcheck-default", phantom_sha256="ab" * 32,
            ))
            pause()
        study_id = reg.add_study(
            serial, {"batch": batch, "levels": [[100 * i, rng.random()] for i in range(1, 8)]},
            verdict="PASS", bound_focal_px=500.0, criteria={"rmse_mm": 0.5},
            calibration_ids=cal_ids,
        )
        pause()
        reg.add_check(
            serial, {"batch": batch}, verdict="PASS", rmse_mm=rng.uniform(0.05, 0.2),
            acquisition_ids=acq["AP"] + acq["LAT"], calibration_ids=cal_ids, study_id=study_id,
        )


def _crash_worker(db: str, seed: int) -> None:
    from carmcheck.store.registry import Registry

    rng = random.Random(seed)
    with Registry.open(db) as reg:
        print("ready", flush=True)
        n = 0
        while True:
            batch = f"s{seed}n{n}"
            print(f"begin {batch}", flush=True)
            write_batch(reg, batch, rng, pause_s=0.004)
            print(f"committed {batch}", flush=True)
            n += 1


def _barrier(go_file: str, worker: int) -> None:
    """Say this worker is ready, then wait for the parent's go (:func:`release_together`)."""
    Path(f"{go_file}.ready{worker}").touch()
    deadline = time.monotonic() + 120
    while not os.path.exists(go_file):  # start together, to collide on purpose
        if time.monotonic() > deadline:
            raise SystemExit("go file never appeared")
        time.sleep(0.005)


def _concurrent_worker(db: str, worker: int, n: int, go_file: str) -> None:
    from carmcheck.store.registry import Registry

    rng = random.Random(worker)
    _barrier(go_file, worker)  # imports done
    waits = []
    with Registry.open(db) as reg:  # a fresh file: every worker races to create the schema
        # and once all have it open (the one that migrated held the lock a while), they write
        _barrier(f"{go_file}.opened", worker)
        for i in range(n):
            serial = SERIALS[(worker + i) % len(SERIALS)]
            tag = f"w{worker}i{i}"
            t0 = time.perf_counter()
            with reg.transaction():
                waited = time.perf_counter() - t0
                if i % 2 == 0:  # a perturb-like transaction
                    rid = reg.add_study(serial, {"tag": tag}, verdict="PASS",
                                        bound_focal_px=500.0, criteria={"rmse_mm": 0.5})
                    kind = "study"
                else:  # a check-like transaction: ingest two images, then the check
                    ids = []
                    for view in ("AP", "LAT"):
                        sha = hashlib.sha256(f"{tag}/{view}".encode()).hexdigest()
                        aid, _ = reg.add_acquisition(serial, f"/x/{tag}{view}.dcm", sha,
                                                     view=view, tags={"tag": tag})
                        ids.append(aid)
                    rid = reg.add_check(serial, {"tag": tag}, verdict="PASS",
                                        rmse_mm=0.1, acquisition_ids=ids)
                    kind = "check"
                time.sleep(rng.uniform(0, 0.01))  # hold the write lock a little, as a command does
            waits.append(waited)
            print(json.dumps({"kind": kind, "id": rid, "tag": tag, "serial": serial,
                              "waited_s": waited}), flush=True)


def _same_file_worker(db: str, worker: int, go_file: str) -> None:
    """Every worker ingests the same AP and LAT bytes and stores a check linking them."""
    from carmcheck.store.registry import Registry

    with Registry.open(db) as reg:
        _barrier(go_file, worker)
        with reg.transaction():
            ids, created = [], 0
            for view in ("AP", "LAT"):
                sha = hashlib.sha256(f"the same file/{view}".encode()).hexdigest()
                aid, new = reg.add_acquisition("E0284", f"/w{worker}/{view}.dcm", sha, view=view)
                ids.append(aid)
                created += new
            reg.add_check("E0284", {"worker": worker}, verdict="PASS", rmse_mm=0.1,
                          acquisition_ids=ids)
    print(json.dumps({"ids": ids, "created": created}), flush=True)


# ---------------------------------------------------------------------------------------------
# Parent side
# ---------------------------------------------------------------------------------------------


def release_together(go: Path, workers: int, *, procs=(), timeout_s: float = 120.0) -> None:
    """Wait until every worker is at the barrier ``go``, then let them all go at once; the
    concurrent worker has a second one, ``go.opened``, once its registry is open."""
    deadline = time.monotonic() + timeout_s
    while not all(Path(f"{go}.ready{w}").exists() for w in range(workers)):
        if time.monotonic() > deadline or any(p.poll() not in (None, 0) for p in procs):
            raise AssertionError("the workers never got ready")
        time.sleep(0.01)
    go.touch()


def batch_seconds(db, *, runs: int = 3) -> float:
    """How long the first :func:`write_batch` (with the crash worker's pauses) of a new
    connection takes here and now, as a killed worker's first batch does (a new PostgreSQL
    session warms its caches on it), in a throw-away copy of the kind of registry ``db`` is."""
    import tempfile

    from carmcheck.store.registry import Registry

    times = []
    with tempfile.TemporaryDirectory() as tmp:
        target = Path(tmp) / "timing.sqlite" if isinstance(db, Path) else db
        rng = random.Random(0)
        for i in range(runs):
            with Registry.open(target) as reg:
                t = time.perf_counter()
                write_batch(reg, f"timing{i}", rng, pause_s=0.004)
                times.append(time.perf_counter() - t)
        if not isinstance(db, Path):  # leave the PostgreSQL schema empty again
            with Registry.open(target) as reg, reg.transaction():
                for table in DELETE_ORDER:
                    reg._conn.exec_driver_sql(f"DELETE FROM {table}")
    return sorted(times)[len(times) // 2]


def kill_at_random_moments(
    start_run, db: Path, *, kills: int, seed: int, max_delay_s: float = 0.12,
    wait_ready: bool = True, timeout_s: float = 30.0,
) -> list[dict]:
    """Start ``start_run(i)`` ``kills`` times; SIGKILL each run at a seeded random moment.

    Parameters
    ----------
    start_run : callable(int) -> Popen or Forked
        Starts run ``i`` (e.g. ``lambda i: Forked("crash", db, i)``), with text pipes.
    db : Path
        The registry every run writes (only used to report).
    kills : int
    seed : int
        Seeds the moments: the same seed kills at the same delays.
    max_delay_s : float
        The kill comes uniform(0, max_delay_s) after the run printed ``ready`` (or after start
        when ``wait_ready`` is False, or for every fourth run, to hit start-up and migration).

    Returns
    -------
    list of dict
        Per run: ``delay_s``, ``after_ready``, ``committed`` (lines ``committed X`` it printed),
        ``in_transaction`` (its last line was ``begin X``), ``returncode``, ``stderr``.
    """
    rng = random.Random(seed)
    runs = []
    for i in range(kills):
        delay = rng.uniform(0, max_delay_s)
        after_ready = wait_ready and i % 4 != 0
        proc = start_run(i)
        try:
            if after_ready:
                line = proc.stdout.readline()  # blocks until the worker opened the registry
                if line.strip() != "ready":
                    proc.kill()
                    out, err = proc.communicate(timeout=timeout_s)
                    raise AssertionError(f"worker did not get ready: {line!r} {err[-2000:]}")
            time.sleep(delay)
            proc.send_signal(signal.SIGKILL)
            out, err = proc.communicate(timeout=timeout_s)
        finally:
            if proc.poll() is None:
                proc.kill()
                proc.wait()
        lines = out.splitlines()
        committed = [ln.split(None, 1)[1] for ln in lines if ln.startswith("committed ")]
        # killed between "begin X" and "committed X": inside (or at the edge of) a transaction
        in_transaction = bool(lines) and lines[-1].startswith("begin ")
        runs.append({"delay_s": delay, "after_ready": after_ready, "committed": committed,
                     "in_transaction": in_transaction, "returncode": proc.returncode,
                     "stderr": err})
    return runs


TX_MARK = "carmcheck-test: transaction"
COMMIT_MARK = "carmcheck-test: committed"


def kill_cli_at_random_moments(
    args_for_run, *, runs: int, seed: int, max_start_delay_s: float = 0.5,
    max_tx_delay_s: float = 0.1, env: dict | None = None, timeout_s: float = 120.0,
) -> list[dict]:
    """SIGKILL ``carmcheck ARGS`` runs (``cli`` mode, :func:`_cli`, forked: :class:`Forked`):
    even runs at uniform(0, max_tx_delay_s) after their transaction began, odd runs at
    uniform(0, max_start_delay_s) after start.

    Returns per run: ``argv`` (the carmcheck arguments), ``delay_s``, ``at_transaction``,
    ``began`` / ``committed`` (the markers seen), ``returncode``, ``stdout``, ``stderr``.
    """
    rng = random.Random(seed)
    out_runs = []
    for i in range(runs):
        argv = [str(a) for a in args_for_run(i)]
        at_tx = i % 2 == 0
        delay = rng.uniform(0, max_tx_delay_s if at_tx else max_start_delay_s)
        proc = Forked("cli", *argv, env=env)
        seen: list[str] = []
        try:
            if at_tx:
                while True:  # the command writes only at its end: wait for its transaction
                    line = proc.stderr.readline()
                    if not line:
                        break
                    seen.append(line)
                    if line.strip() == TX_MARK:
                        break
            time.sleep(delay)
            proc.send_signal(signal.SIGKILL)
            out, err = proc.communicate(timeout=timeout_s)
        finally:
            if proc.poll() is None:
                proc.kill()
                proc.wait()
        err = "".join(seen) + err
        lines = [ln.strip() for ln in err.splitlines()]
        out_runs.append({"argv": argv, "delay_s": delay, "at_transaction": at_tx,
                         "began": TX_MARK in lines, "committed": COMMIT_MARK in lines,
                         "returncode": proc.returncode, "stdout": out, "stderr": err})
    return out_runs


class _Plain:
    """A DB-API connection to a registry past carmcheck's code: sqlite3 for a file, psycopg for
    a PostgreSQL URL; ``agg(x)`` is the dialect's comma-joining aggregate."""

    def __init__(self, db) -> None:
        self.sqlite = not str(db).startswith("postgresql")
        if self.sqlite:
            self.conn = sqlite3.connect(f"file:{db}?mode=ro", uri=True)
        else:
            self.conn = pg_connect(str(db))

    def rows(self, sql: str) -> list:
        return list(self.conn.execute(sql))

    def agg(self, expr: str) -> str:
        return f"group_concat({expr})" if self.sqlite else f"string_agg({expr}, ',')"

    def tables(self) -> list[str]:
        if self.sqlite:
            sql = "SELECT name FROM sqlite_master WHERE type='table' AND name NOT LIKE 'sqlite_%'"
        else:
            sql = ("SELECT table_name FROM information_schema.tables "
                   "WHERE table_schema = current_schema()")
        return [r[0] for r in self.rows(sql)]

    def integrity(self) -> list[str]:
        """SQLite's own checks (PostgreSQL enforces foreign keys itself)."""
        if not self.sqlite:
            return []
        problems = [f"integrity: {r[0]}" for r in self.rows("PRAGMA integrity_check")
                    if r[0] != "ok"]
        return problems + [f"foreign key: {r}" for r in self.rows("PRAGMA foreign_key_check")]

    def close(self) -> None:
        self.conn.close()


def consistency_problems(db, *, committed: list[str] = ()) -> tuple[list[str], dict]:
    """Whole-or-nothing check of a registry written by :func:`write_batch`, past the registry.

    Returns the problems (empty = consistent) and the row counts. Invariants: integrity_check
    ok, no foreign-key violations, and every batch either absent or complete (4 acquisitions,
    2 calibrations with 2 acquisitions each, 1 study with 2 calibrations, 1 check with 4
    acquisitions and 2 calibrations); every batch in ``committed`` present.
    """
    plain = _Plain(db)
    try:
        problems = plain.integrity()
        tables = plain.tables()
        counts = {t: plain.rows(f'SELECT count(*) FROM "{t}"')[0][0] for t in tables}
        if "checks" not in tables:  # killed before or during the schema creation
            if any(counts.get(t) for t in ("devices", "acquisitions", "calibrations")):
                problems.append(f"rows without a complete schema: {counts}")
            if committed:
                problems.append(f"committed batches missing: {committed}")
            return problems, counts

        def batches(sql: str, key: str = "batch") -> Counter:
            return Counter(json.loads(r[0])[key] for r in plain.rows(sql))

        acq = batches("SELECT tags FROM acquisitions")
        cal = batches("SELECT result FROM calibrations")
        stu = batches("SELECT result FROM studies")
        chk = batches("SELECT result FROM checks")
        for b in set(acq) | set(cal) | set(stu) | set(chk):
            got = (acq[b], cal[b], stu[b], chk[b])
            if got != (4, 2, 1, 1):
                problems.append(f"batch {b} is partial: acq/cal/study/check = {got}")
        for cal_id, n in plain.rows(
            "SELECT c.id, count(j.acquisition_id) FROM calibrations c LEFT JOIN "
            "calibration_acquisitions j ON j.calibration_id = c.id GROUP BY c.id"):
            if n != 2:
                problems.append(f"calibration {cal_id} has {n} acquisitions, not 2")
        for sid, n in plain.rows(
            "SELECT s.id, count(j.calibration_id) FROM studies s LEFT JOIN study_calibrations j "
            "ON j.study_id = s.id GROUP BY s.id"):
            if n != 2:
                problems.append(f"study {sid} has {n} calibrations, not 2")
        for cid, na, nc in plain.rows(
            "SELECT k.id, (SELECT count(*) FROM check_acquisitions a WHERE a.check_id = k.id), "
            "(SELECT count(*) FROM check_calibrations c WHERE c.check_id = k.id) FROM checks k"):
            if (na, nc) != (4, 2):
                problems.append(f"check {cid} links {na} acquisitions, {nc} calibrations")
        missing = [b for b in committed if chk[b] != 1]
        if missing:
            problems.append(f"committed batches missing: {missing}")
        return problems, counts
    finally:
        plain.close()


def command_consistency_problems(db) -> list[str]:
    """Whole-or-nothing check of a registry written by carmcheck commands (CLI-level tests).

    Needs no knowledge of what the runs wrote: rows of one transaction share ``created_at``, so
    the calibrations of one ``calibrate`` are a complete AP + LAT pair, each with at least one
    acquisition; a ``perturb`` study links an AP and a LAT baseline; a ``check`` links its AP
    and LAT acquisitions and both baselines, and its acquisitions are stored with it.
    """
    plain = _Plain(db)
    agg = plain.agg
    try:
        problems = plain.integrity()
        if "checks" not in plain.tables():
            return problems
        for serial, at, views in plain.rows(
                f"SELECT serial, created_at, {agg('view')} FROM calibrations "
                "GROUP BY serial, created_at"):
            if sorted(views.split(",")) != ["AP", "LAT"]:
                problems.append(f"calibrate of {serial} at {at} stored views {views}")
        for (cid,) in plain.rows(
                "SELECT id FROM calibrations WHERE id NOT IN "
                "(SELECT calibration_id FROM calibration_acquisitions)"):
            problems.append(f"calibration {cid} has no acquisitions")
        for sid, views in plain.rows(
                f"SELECT s.id, (SELECT {agg('c.view')} FROM study_calibrations j JOIN "
                "calibrations c ON c.id = j.calibration_id WHERE j.study_id = s.id) FROM studies s"):
            if sorted((views or "").split(",")) != ["AP", "LAT"]:
                problems.append(f"study {sid} links baselines {views}")
        for kid, at, acq_views, n_cal in plain.rows(
                f"SELECT k.id, k.created_at, (SELECT {agg('a.view')} FROM check_acquisitions j "
                "JOIN acquisitions a ON a.id = j.acquisition_id WHERE j.check_id = k.id), "
                "(SELECT count(*) FROM check_calibrations j WHERE j.check_id = k.id) FROM checks k"):
            if set((acq_views or "").split(",")) != {"AP", "LAT"} or n_cal != 2:
                problems.append(f"check {kid} links acquisitions {acq_views}, {n_cal} baselines")
        return problems
    finally:
        plain.close()


def _cli(args: list[str]) -> None:
    """Run ``carmcheck ARGS`` on fake images (tests/fleet_fixture.py) with marked transactions.

    On stderr it says ``carmcheck-test: transaction`` when a command's outermost transaction
    has begun and ``carmcheck-test: committed`` once it has committed; with
    ``CARMCHECK_TEST_TX_PAUSE_S`` set, every write inside sleeps that long, so a kill can land
    mid-transaction. The command's own code is untouched.
    """
    import contextlib
    import functools

    sys.path.insert(0, str(HERE.parent))
    import fleet_fixture

    import carmcheck.qa.ingest
    from carmcheck.store.registry import Registry

    carmcheck.qa.ingest.ingest_image = fleet_fixture.fake_ingest
    pause_s = float(os.environ.get("CARMCHECK_TEST_TX_PAUSE_S", "0") or 0)
    original = Registry.transaction

    @contextlib.contextmanager
    def transaction(self):
        outer = self._depth == 0
        with original(self) as reg:
            if outer:
                sys.stderr.write("carmcheck-test: transaction\n")
                sys.stderr.flush()
            yield reg
        if outer:
            sys.stderr.write("carmcheck-test: committed\n")
            sys.stderr.flush()

    Registry.transaction = transaction
    if pause_s:
        for name in ("add_acquisition", "add_calibration", "add_study", "add_check"):
            method = getattr(Registry, name)

            def slowed(self, *a, _m=method, **k):
                out = _m(self, *a, **k)
                time.sleep(pause_s)
                return out

            setattr(Registry, name, functools.wraps(method)(slowed))
    from carmcheck.cli import main

    sys.argv = ["carmcheck", *args]
    main()


def _run_mode(mode: str, args: list[str]) -> None:
    if mode == "cli":
        _cli(args)
    elif mode == "crash":
        _crash_worker(args[0], int(args[1]))
    elif mode == "concurrent":
        _concurrent_worker(args[0], int(args[1]), int(args[2]), args[3])
    elif mode == "same_file":
        _same_file_worker(args[0], int(args[1]), args[2])
    else:
        raise SystemExit(f"unknown mode {mode!r}")


if __name__ == "__main__":
    _run_mode(sys.argv[1], sys.argv[2:])
