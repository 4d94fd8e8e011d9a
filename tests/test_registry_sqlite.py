"""The SQLite registry file: where it lives, its settings (WAL, synchronous=FULL, foreign keys,
busy timeout), upgrading the files carmcheck 0.1.0 wrote (schema 1 and 2), and the refusals that
leave a file unchanged (newer schema, not a database, a foreign database, paths that cannot be
used, run as user nobody)."""

from __future__ import annotations

import os
import sqlite3
import sys
from pathlib import Path

import pytest

sys.path.insert(0, str(Path(__file__).parent))
from registry_helpers import HEAD_TABLES, add_cal, make_legacy_registry, sha  # noqa: E402

from carmcheck.store.registry import (  # noqa: E402
    SCHEMA_VERSION,
    Registry,
    RegistryError,
    resolve_db_path,
    resolve_location,
)

@pytest.fixture
def db(tmp_path: Path) -> Path:
    return tmp_path / "reg" / "registry.sqlite"


@pytest.fixture
def reg(db: Path):
    with Registry.open(db) as r:
        yield r


def file_state(db: Path) -> bytes:
    return db.read_bytes()


# ---- paths ---------------------------------------------------------------------------------


def test_db_path_precedence(tmp_path: Path, monkeypatch) -> None:
    monkeypatch.setenv("XDG_DATA_HOME", str(tmp_path / "xdg"))
    monkeypatch.delenv("CARMCHECK_DB", raising=False)
    import platformdirs

    default = Path(platformdirs.user_data_dir("carmcheck", appauthor=False)) / "registry.sqlite"
    assert resolve_db_path(None) == default == tmp_path / "xdg" / "carmcheck" / "registry.sqlite"
    monkeypatch.setenv("CARMCHECK_DB", str(tmp_path / "env.sqlite"))
    assert resolve_db_path(None) == tmp_path / "env.sqlite"
    assert resolve_db_path("") == tmp_path / "env.sqlite"  # an empty --db is "not given"
    assert resolve_db_path(tmp_path / "opt.sqlite") == tmp_path / "opt.sqlite"
    assert resolve_db_path("~/x.sqlite") == Path.home() / "x.sqlite"


def test_open_without_db_uses_env(tmp_path: Path, monkeypatch) -> None:
    monkeypatch.setenv("CARMCHECK_DB", str(tmp_path / "env" / "r.sqlite"))
    with Registry.open() as reg:
        assert reg.path == tmp_path / "env" / "r.sqlite"
    assert (tmp_path / "env" / "r.sqlite").is_file()


def test_awkward_path_characters(tmp_path: Path) -> None:
    db = tmp_path / "QA 2026 ?#%20 é" / "registry.sqlite"
    with Registry.open(db) as reg:
        add_cal(reg)
    assert db.is_file()
    with Registry.open(db, readonly=True) as reg:
        assert len(reg.calibrations("E0284")) == 1


def test_sqlite_urls(tmp_path: Path, monkeypatch) -> None:
    monkeypatch.chdir(tmp_path)
    assert resolve_db_path("sqlite:///rel/r.sqlite") == Path("rel/r.sqlite")  # SQLAlchemy's form
    assert resolve_db_path(f"sqlite:///{tmp_path}/r.sqlite") == tmp_path / "r.sqlite"
    assert resolve_location(f"sqlite:///{tmp_path}/r.sqlite").display == str(tmp_path / "r.sqlite")
    with Registry.open("sqlite:///rel/r.sqlite") as reg:
        assert reg.backend == "sqlite" and reg.path == Path("rel/r.sqlite")
    assert (tmp_path / "rel" / "r.sqlite").is_file()
    for bad in ("sqlite://", "sqlite:///"):
        with pytest.raises(RegistryError) as info:
            resolve_location(bad)
        assert "names no file" in str(info.value)
    with pytest.raises(RegistryError) as info:
        resolve_location("mysql://u@h/db")
    assert str(info.value) == (
        "unsupported registry URL scheme 'mysql'; give a file path, sqlite:///PATH or "
        "postgresql://USER@HOST:PORT/DBNAME in --db or CARMCHECK_DB")
    # a path that only looks odd is still a path
    assert resolve_location("C:/QA/registry.sqlite").backend == "sqlite"


# ---- settings, schema and migrations -------------------------------------------------------


def _pragma(reg: Registry, name: str):
    value = reg._conn.exec_driver_sql(f"PRAGMA {name}").scalar()
    reg._conn.rollback()
    return value


def test_new_registry_schema_and_pragmas(reg: Registry, db: Path) -> None:
    assert reg.schema_version() == SCHEMA_VERSION == 3
    assert reg.journal_mode == _pragma(reg, "journal_mode") == "wal"
    assert _pragma(reg, "synchronous") == 2  # FULL
    assert _pragma(reg, "foreign_keys") == 1
    assert _pragma(reg, "busy_timeout") == 30000
    assert _pragma(reg, "user_version") == SCHEMA_VERSION
    assert set(reg.counts()) == HEAD_TABLES
    assert reg.verify() == []


def _fill_v1(db: Path) -> None:
    """A schema-1 registry (carmcheck 0.1.0) with one device, acquisition and calibration."""
    make_legacy_registry(db, 1)
    conn = sqlite3.connect(db)
    conn.execute("INSERT INTO devices VALUES ('E1272', 'GE', 'OEC 9900', "
                 "'2025-01-02T03:04:05+00:00')")
    conn.execute("INSERT INTO acquisitions (id, serial, path, sha256, view, tags, created_at) "
                 "VALUES (1, 'E1272', '/old/ap.dcm', ?, 'AP', '{}', "
                 "'2025-01-02T03:04:05+00:00')", (sha("old"),))
    conn.execute(
        "INSERT INTO calibrations (id, serial, view, f_px, cx_px, cy_px, n_images, phantom_name, "
        "phantom_sha256, carmcheck_version, created_at, result) VALUES (1, 'E1272', 'AP', "
        "4801.5, 511.0, 509.0, 1, 'old-phantom', ?, '0.0.9', '2025-01-02T03:04:05+00:00', "
        "'{\"f_px\": 4801.5}')", ("cd" * 32,))
    conn.execute("INSERT INTO calibration_acquisitions VALUES (1, 1)")
    conn.commit()
    conn.close()


def _fill_v2(db: Path) -> None:
    """A schema-2 registry (carmcheck 0.1.0): a calibrated, studied and checked serial."""
    make_legacy_registry(db, 2)
    conn = sqlite3.connect(db)
    t = "2025-06-01T10:00:00.000000+00:00"
    conn.execute("INSERT INTO devices VALUES ('E0284', 'GE', 'OEC 9900 Elite', ?)", (t,))
    for i, view in ((1, "AP"), (2, "LAT")):
        conn.execute("INSERT INTO acquisitions (id, serial, path, sha256, view, tags, detections, "
                     "created_at) VALUES (?, 'E0284', ?, ?, ?, '{\"shape\":[1024,1024]}', "
                     "'{\"matched\":[]}', ?)", (i, f"/x/{view}.dcm", sha(view), view, t))
        conn.execute(
            "INSERT INTO calibrations (id, serial, view, f_px, cx_px, cy_px, std_f_px, n_images, "
            "phantom_name, phantom_sha256, no_baseline, carmcheck_version, created_at, result) "
            "VALUES (?, 'E0284', ?, ?, 512.0, 510.0, 2.5, 1, 'carmcheck-default', ?, 0, '0.1.0', "
            "?, '{}')", (i, view, 4800.0 + 50 * (i - 1), "ab" * 32, t))
        conn.execute("INSERT INTO calibration_acquisitions VALUES (?, ?)", (i, i))
    conn.execute("INSERT INTO studies VALUES (1, 'E0284', 'PASS', 500.0, 200.0, '{}', '0.1.0', "
                 "?, '{\"n\":1}')", (t,))
    conn.executemany("INSERT INTO study_calibrations VALUES (1, ?)", [(1,), (2,)])
    conn.execute("INSERT INTO checks VALUES (1, 'E0284', 'PASS', 0.07, 1.2, 3.0, 2.0, 1, '0.1.0', "
                 "?, '{\"k\":1}')", (t,))
    conn.executemany("INSERT INTO check_acquisitions VALUES (1, ?)", [(1,), (2,)])
    conn.executemany("INSERT INTO check_calibrations VALUES (1, ?)", [(1,), (2,)])
    conn.commit()
    conn.close()


def _rows(db: Path) -> dict:
    conn = sqlite3.connect(f"file:{db}?mode=ro", uri=True)
    try:
        tables = [r[0] for r in conn.execute(
            "SELECT name FROM sqlite_master WHERE type='table' AND name NOT IN "
            "('schema_migrations', 'alembic_version', 'baseline_promotions') ORDER BY name")]
        return {t: conn.execute(f'SELECT * FROM "{t}" ORDER BY 1, 2').fetchall() for t in tables}
    finally:
        conn.close()


def test_migrates_v1_database(db: Path) -> None:
    _fill_v1(db)
    with Registry.open(db) as reg:
        assert reg.schema_version() == SCHEMA_VERSION and reg.migrated_from == 1
        applied = reg.migrations()
        assert [v for v, _, _ in applied] == [1, 2, 3]
        assert applied[0][1] == "2025-01-02T03:04:05.000000+00:00"  # history of migrations kept
        old = reg.baseline("E1272", "AP")
        assert old is not None and old.f_px == 4801.5 and old.acquisition_ids == [1]
        assert old.result == {"f_px": 4801.5} and old.carmcheck_version == "0.0.9"
        assert old.phantom_text is None  # stored before the registry kept phantom files
        # the new tables work on the upgraded file
        reg.add_check("E1272", {"ok": True}, verdict="PASS", rmse_mm=0.1, acquisition_ids=[1],
                      calibration_ids=[old.id])
        assert reg.checks("E1272")[0].calibration_ids == [1]
        assert reg.verify() == []
        assert _pragma(reg, "user_version") == SCHEMA_VERSION
    with Registry.open(db) as reg:  # reopening applies nothing twice
        assert [v for v, _, _ in reg.migrations()] == [1, 2, 3] and reg.migrated_from is None


def test_migrates_v2_database_without_loss(db: Path) -> None:
    _fill_v2(db)
    before = _rows(db)
    with Registry.open(db) as reg:
        assert reg.migrated_from == 2
        assert [v for v, _, _ in reg.migrations()] == [1, 2, 3]
        assert {v: r.id for v, r in reg.baselines("E0284").items()} == {"AP": 1, "LAT": 2}
        assert reg.latest_study("E0284").calibration_ids == [1, 2]
        assert reg.checks("E0284")[0].result == {"k": 1}
        assert reg.verify() == []
    after = _rows(db)
    # every row of every table is as it was, plus the two new (empty) calibration columns
    assert set(after) == set(before)
    for table, rows in before.items():
        extra = 2 if table == "calibrations" else 0
        assert after[table] == [r + (None,) * extra for r in rows]


@pytest.mark.parametrize("version", [1, 2])
def test_readonly_open_reads_an_older_schema_as_it_is(db: Path, version: int) -> None:
    (_fill_v1 if version == 1 else _fill_v2)(db)
    before = file_state(db)
    with Registry.open(db, readonly=True) as reg:
        assert reg.outdated and reg.schema_version() == version
        serial = "E1272" if version == 1 else "E0284"
        assert reg.baseline(serial, "AP").phantom_text is None
        assert reg.promotions(serial) == []
        assert len(reg.checks(serial)) == (0 if version == 1 else 1)
        assert reg.history(serial).calibrations
        assert reg.verify() == []  # what this version should hold is sound
    assert file_state(db) == before


@pytest.mark.parametrize("journal", ["delete", "wal"])
def test_newer_schema_is_refused_and_unchanged(db: Path, journal: str) -> None:
    with Registry.open(db) as reg:
        add_cal(reg)
    conn = sqlite3.connect(db)
    conn.execute("INSERT INTO schema_migrations VALUES (7, '2030-01-01T00:00:00+00:00', 'x')")
    conn.commit()
    conn.execute(f"PRAGMA journal_mode = {journal}")
    conn.close()
    before = file_state(db)
    for readonly in (False, True):
        with pytest.raises(RegistryError) as info:
            Registry.open(db, readonly=readonly)
        assert str(info.value) == (
            f"registry {db} has schema version 7, newer than this carmcheck ({SCHEMA_VERSION}); "
            "upgrade carmcheck")
        assert file_state(db) == before
    conn = sqlite3.connect(db)
    assert conn.execute("PRAGMA journal_mode").fetchone()[0] == journal
    conn.close()


def test_not_a_database(db: Path) -> None:
    db.parent.mkdir(parents=True)
    db.write_bytes(b"this is not sqlite\n" * 100)
    before = file_state(db)
    with pytest.raises(RegistryError) as info:
        Registry.open(db)
    assert str(info.value).startswith(f"registry {db} is not an SQLite database or is damaged")
    assert str(info.value).endswith(
        "; point --db at a carmcheck registry, or restore it from a backup")
    assert file_state(db) == before


def test_foreign_sqlite_database(db: Path) -> None:
    db.parent.mkdir(parents=True)
    conn = sqlite3.connect(db)
    conn.execute("CREATE TABLE patients (id)")
    conn.commit()
    conn.close()
    before = file_state(db)
    with pytest.raises(RegistryError) as info:
        Registry.open(db)
    assert str(info.value) == (
        f"{db} is an SQLite database but not a carmcheck registry (tables: patients); point "
        "--db at a carmcheck registry or a new file")
    assert file_state(db) == before


# ---- paths that cannot be used -------------------------------------------------------------


def test_directory_cannot_be_created(tmp_path: Path) -> None:
    blocker = tmp_path / "afile"
    blocker.write_text("x")
    db = blocker / "sub" / "registry.sqlite"
    with pytest.raises(RegistryError) as info:
        Registry.open(db)
    assert str(info.value) == (
        f"cannot open registry {db}: cannot create directory {db.parent}: Not a directory; "
        "pass --db PATH or set CARMCHECK_DB to a writable file")
    with pytest.raises(RegistryError) as info:
        Registry.open(blocker / "registry.sqlite")
    assert str(info.value) == (
        f"cannot open registry {blocker / 'registry.sqlite'}: {blocker} exists and is not a "
        "directory; pass --db PATH or set CARMCHECK_DB to a writable file")


def test_path_is_a_directory(tmp_path: Path) -> None:
    with pytest.raises(RegistryError) as info:
        Registry.open(tmp_path)
    assert str(info.value).startswith(f"cannot open registry {tmp_path}: it is a directory")


def test_readonly_open_never_creates(tmp_path: Path) -> None:
    db = tmp_path / "nowhere" / "registry.sqlite"
    with pytest.raises(RegistryError) as info:
        Registry.open(db, readonly=True)
    assert str(info.value) == (
        f"registry {db} does not exist; check --db / CARMCHECK_DB, or run 'carmcheck calibrate' "
        "to create it")
    assert not db.parent.exists()


def test_unsearchable_parent(open_dir: Path) -> None:
    hidden = open_dir / "hidden"
    hidden.mkdir()
    hidden.chmod(0o700)
    db = hidden / "registry.sqlite"
    assert _as_nobody(db) == (
        f"cannot open registry {db}: Permission denied; pass --db PATH or set CARMCHECK_DB to a "
        "writable file")


def test_readonly_open_of_an_empty_file_is_refused(db: Path) -> None:
    db.parent.mkdir(parents=True)
    db.touch()
    with pytest.raises(RegistryError) as info:
        Registry.open(db, readonly=True)
    assert str(info.value) == (
        f"registry {db} is empty and cannot be set up read-only; run 'carmcheck registry "
        f"migrate --db {db}' (or any writing command) once")
    assert db.read_bytes() == b""


def _as_nobody(path: Path, *, readonly: bool = False) -> str:
    """Registry.open(path) in a forked child running as user nobody; returns what happened.

    Root ignores file modes, so the tests drop privileges (fork without exec: the interpreter
    may live where nobody cannot read it).
    """
    import tempfile

    # every module an open needs is loaded before the fork, while the files are readable
    with tempfile.TemporaryDirectory() as warm:
        Registry.open(Path(warm) / "warm.sqlite").close()

    if os.geteuid() != 0:
        try:
            Registry.open(path, readonly=readonly).close()
            return "opened"
        except RegistryError as exc:
            return str(exc)
    r, w = os.pipe()
    pid = os.fork()
    if pid == 0:  # child
        try:
            os.close(r)
            os.setgid(65534)
            os.setuid(65534)
            try:
                Registry.open(path, readonly=readonly).close()
                text = "opened"
            except RegistryError as exc:
                text = str(exc)
            except BaseException as exc:  # noqa: BLE001
                text = f"unexpected {type(exc).__name__}: {exc}"
            os.write(w, text.encode())
        finally:
            os._exit(0)
    os.close(w)
    with os.fdopen(r, "rb") as fh:
        text = fh.read().decode()
    os.waitpid(pid, 0)
    return text


@pytest.fixture
def open_dir():
    """A directory user nobody can reach (pytest's tmp_path lives under a 0700 directory)."""
    import shutil
    import tempfile

    path = Path(tempfile.mkdtemp(prefix="carmcheck-reg-", dir="/tmp"))
    path.chmod(0o755)
    yield path
    for p in [path, *path.rglob("*")]:
        if p.is_dir():
            p.chmod(0o755)
    shutil.rmtree(path)


def test_read_only_file_is_refused_for_writing_but_readable(open_dir: Path) -> None:
    db = open_dir / "registry.sqlite"
    with Registry.open(db) as reg:
        add_cal(reg)
    db.chmod(0o444)
    before = file_state(db)
    assert _as_nobody(db) == (
        f"cannot open registry {db}: the file is read-only; pass --db PATH or set CARMCHECK_DB "
        "to a writable file")
    assert _as_nobody(db, readonly=True) == "opened"
    assert file_state(db) == before


def test_unreadable_file(open_dir: Path) -> None:
    db = open_dir / "registry.sqlite"
    Registry.open(db).close()
    db.chmod(0o200)
    for readonly in (False, True):
        assert _as_nobody(db, readonly=readonly) == (
            f"cannot open registry {db}: the file is not readable (permission denied); ask for "
            "read access, or pass --db PATH or set CARMCHECK_DB to another file")


def test_read_only_copy_with_pending_wal_is_not_read_stale(open_dir: Path) -> None:
    """A -wal with commits but no -shm (a crashed writer's files, copied) cannot be read by a
    user who may not write: refused rather than shown without its latest records."""
    import shutil

    live = open_dir / "live.sqlite"
    reg = Registry.open(live)
    try:
        add_cal(reg)
        copy_dir = open_dir / "copy"
        copy_dir.mkdir()
        for suffix in ("", "-wal"):
            shutil.copy(f"{live}{suffix}", copy_dir / f"registry.sqlite{suffix}")
    finally:
        reg.close()
    db = copy_dir / "registry.sqlite"
    db.chmod(0o444)
    copy_dir.chmod(0o555)
    assert _as_nobody(db, readonly=True) == (
        f"registry {db} has pending writes in registry.sqlite-wal that cannot be read without "
        "write access to its directory; run carmcheck once as a user who can write it, or copy "
        "the three files")


def test_unwritable_directory_is_refused(open_dir: Path) -> None:
    locked = open_dir / "locked"
    locked.mkdir()
    locked.chmod(0o555)
    db = locked / "registry.sqlite"
    assert _as_nobody(db) == (
        f"cannot open registry {db}: directory {locked} is not writable; pass --db PATH or set "
        "CARMCHECK_DB to a writable file")
    assert not db.exists()
    deeper = locked / "sub" / "registry.sqlite"
    assert _as_nobody(deeper) == (
        f"cannot open registry {deeper}: cannot create directory {deeper.parent}: Permission "
        "denied; pass --db PATH or set CARMCHECK_DB to a writable file")
