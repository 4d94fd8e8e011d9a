"""The registry: schema and migrations, refusals that leave the file unchanged, idempotent ingest,
baseline semantics, atomic transactions, the patient-key guard, record round trips."""

from __future__ import annotations

import hashlib
import json
import math
import os
import sqlite3
import subprocess
import sys
from datetime import datetime, timedelta, timezone
from pathlib import Path

import numpy as np
import pytest
from pydantic import BaseModel

import carmcheck.store.registry as registry
from carmcheck.store.registry import (
    MIGRATIONS,
    SCHEMA_VERSION,
    PatientDataError,
    Registry,
    RegistryError,
    assert_no_patient_keys,
    resolve_db_path,
)

PH = {"phantom_name": "carmcheck-default", "phantom_sha256": "ab" * 32}

# Released migrations are frozen: editing one would leave existing registries behind.
FROZEN_MIGRATIONS = {
    1: "devices, acquisitions, calibrations",
    2: "tolerance studies and routine checks",
}


def sha(text: str) -> str:
    return hashlib.sha256(text.encode()).hexdigest()


def view_result(f: float = 4800.0, cx: float = 512.0, cy: float = 510.0) -> dict:
    return {"f_px": f, "cx_px": cx, "cy_px": cy, "f_mm": f * 0.21,
            "std": {"f_px": 2.0, "cx_px": 1.5, "cy_px": 1.4}, "rms_px": 0.25, "images": 2,
            "dropped": []}


def add_cal(reg: Registry, serial: str = "E0284", view: str = "AP", *, key: str = "a",
            no_baseline: bool = False, created_at=None, **res) -> int:
    ids = [reg.add_acquisition(serial, f"/x/{key}{i}.dcm", sha(f"{serial}{view}{key}{i}"),
                               view=view)[0] for i in range(2)]
    return reg.add_calibration(serial, view, view_result(**res), acquisition_ids=ids,
                               no_baseline=no_baseline, created_at=created_at, **PH)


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


def test_import_is_light() -> None:
    code = ("import sys, carmcheck.store.registry as r; "
            "bad = [m for m in ('sqlite3', 'platformdirs', 'numpy', 'typer', 'rich') "
            "if m in sys.modules]; print(bad)")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True)
    assert out.stdout.strip() == "[]"


# ---- schema and migrations -----------------------------------------------------------------


def test_new_registry_schema_and_pragmas(reg: Registry, db: Path) -> None:
    assert reg.schema_version() == SCHEMA_VERSION == 2
    assert [(v, d) for v, _, d in reg.migrations()] == sorted(FROZEN_MIGRATIONS.items())
    c = reg._conn
    assert c.execute("PRAGMA journal_mode").fetchone()[0] == "wal"
    assert c.execute("PRAGMA synchronous").fetchone()[0] == 2  # FULL
    assert c.execute("PRAGMA foreign_keys").fetchone()[0] == 1
    assert c.execute("PRAGMA busy_timeout").fetchone()[0] == 30000
    assert c.execute("PRAGMA user_version").fetchone()[0] == SCHEMA_VERSION
    tables = set(reg.counts())
    assert {"devices", "acquisitions", "calibrations", "calibration_acquisitions", "studies",
            "study_calibrations", "checks", "check_acquisitions", "check_calibrations",
            "schema_migrations"} == tables


def test_released_migrations_are_frozen() -> None:
    assert {v: d for v, d, _ in MIGRATIONS} == FROZEN_MIGRATIONS
    assert [v for v, _, _ in MIGRATIONS] == list(range(1, SCHEMA_VERSION + 1))


def _make_v1(db: Path) -> None:
    """A registry as carmcheck with schema 1 left it, built by hand with plain sqlite3."""
    db.parent.mkdir(parents=True, exist_ok=True)
    conn = sqlite3.connect(db)
    conn.executescript(registry._SCHEMA_MIGRATIONS_DDL + ";" + MIGRATIONS[0][2])
    conn.execute("INSERT INTO schema_migrations VALUES (1, '2025-01-02T03:04:05+00:00', "
                 "'devices, acquisitions, calibrations')")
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


def test_migrates_v1_database(db: Path) -> None:
    _make_v1(db)
    with Registry.open(db) as reg:
        assert reg.schema_version() == SCHEMA_VERSION
        applied = reg.migrations()
        assert [v for v, _, _ in applied] == [1, 2]
        assert applied[0][1] == "2025-01-02T03:04:05+00:00"  # history of migrations kept
        old = reg.baseline("E1272", "AP")
        assert old is not None and old.f_px == 4801.5 and old.acquisition_ids == [1]
        assert old.result == {"f_px": 4801.5} and old.carmcheck_version == "0.0.9"
        # the new tables work on the upgraded file
        reg.add_check("E1272", {"ok": True}, verdict="PASS", rmse_mm=0.1, acquisition_ids=[1],
                      calibration_ids=[old.id])
        assert reg.checks("E1272")[0].calibration_ids == [1]
        assert reg.verify() == []
    with Registry.open(db) as reg:  # reopening applies nothing twice
        assert [v for v, _, _ in reg.migrations()] == [1, 2]


def test_readonly_open_of_an_older_schema_refuses_and_changes_nothing(db: Path) -> None:
    _make_v1(db)
    before = file_state(db)
    with pytest.raises(RegistryError) as info:
        Registry.open(db, readonly=True)
    assert str(info.value) == (
        f"registry {db} has schema version 1, older than this carmcheck ({SCHEMA_VERSION}) and "
        "cannot be upgraded read-only; run a writing command (e.g. 'carmcheck calibrate') on it "
        "once")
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


def test_readonly_open_reads_and_refuses_writes(db: Path) -> None:
    with Registry.open(db) as reg:
        add_cal(reg)
    before = file_state(db)
    with Registry.open(db, readonly=True) as ro:
        assert ro.baseline("E0284", "AP") is not None
        with pytest.raises(RegistryError):
            ro.add_study("E0284", {}, verdict="PASS", bound_focal_px=1.0, criteria={})
    assert file_state(db) == before


def _as_nobody(path: Path, *, readonly: bool = False) -> str:
    """Registry.open(path) in a forked child running as user nobody; returns what happened.

    Root ignores file modes, so the tests drop privileges (fork without exec: the interpreter
    may live where nobody cannot read it).
    """
    import sqlite3  # noqa: F401 - loaded before the fork, while files are readable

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


# ---- acquisitions --------------------------------------------------------------------------


def test_same_file_twice_changes_nothing(reg: Registry, tmp_path: Path) -> None:
    img = tmp_path / "ap.dcm"
    img.write_bytes(b"DICM" + bytes(range(256)) * 10)
    aid, created = reg.add_acquisition("E0284", img, view="AP", tags={"Manufacturer": "GE"},
                                       detections=[{"id": "B01", "xy_px": [1.0, 2.0]}])
    assert created
    counts = reg.counts()
    first = reg.acquisition(aid)
    copy = tmp_path / "copy.dcm"
    copy.write_bytes(img.read_bytes())
    again, created = reg.add_acquisition("E0284", copy, view="LAT", tags={"Other": 1})
    assert (again, created) == (aid, False)
    assert reg.counts() == counts
    assert reg.acquisition(aid) == first  # not even the view or the path changed
    assert first.sha256 == hashlib.sha256(img.read_bytes()).hexdigest()
    assert first.detections == [{"id": "B01", "xy_px": [1.0, 2.0]}]
    assert reg.acquisition_by_sha256(first.sha256.upper()) == first


def test_same_file_for_another_serial_is_an_error(reg: Registry) -> None:
    reg.add_acquisition("E0284", "/x/a.dcm", sha("a"))
    counts = reg.counts()
    with pytest.raises(RegistryError) as info:
        reg.add_acquisition("E1272", "/y/a.dcm", sha("a"))
    assert "is already registered for serial E0284, not E1272" in str(info.value)
    assert reg.counts() == counts


def test_acquisitions_by_view_and_serial_trimmed(reg: Registry) -> None:
    reg.add_acquisition("E0284 ", "/x/a.dcm", sha("a"), view="AP")  # DICOM space padding
    reg.add_acquisition("E0284", "/x/b.dcm", sha("b"), view="LAT")
    assert [a.path for a in reg.acquisitions("E0284")] == ["/x/a.dcm", "/x/b.dcm"]
    assert [a.path for a in reg.acquisitions("E0284", view="LAT")] == ["/x/b.dcm"]
    assert [d.serial for d in reg.devices()] == ["E0284"]
    with pytest.raises(RegistryError):
        reg.add_acquisition("  ", "/x/c.dcm", sha("c"))
    with pytest.raises(ValueError):
        reg.add_acquisition("E0284", "/x/c.dcm", sha("c"), view="PA")


def test_upsert_device_keeps_known_fields(reg: Registry) -> None:
    reg.upsert_device("E0284", manufacturer="GE")
    d = reg.upsert_device("E0284", model="OEC 9900 Elite")
    assert (d.manufacturer, d.model) == ("GE", "OEC 9900 Elite")
    first_seen = d.first_seen
    assert reg.upsert_device("E0284", manufacturer="GE Healthcare").first_seen == first_seen


# ---- calibrations and baselines ------------------------------------------------------------


def test_baseline_is_latest_unless_no_baseline(reg: Registry) -> None:
    assert reg.baseline("E0284", "AP") is None
    c1 = add_cal(reg, key="1", f=4800.0)
    assert reg.baseline("E0284", "AP").id == c1
    c2 = add_cal(reg, key="2", f=4810.0, no_baseline=True)
    assert reg.baseline("E0284", "AP").id == c1  # a --no-baseline calibration is kept aside
    assert reg.calibration(c2).no_baseline is True
    lat = add_cal(reg, view="LAT", key="3", f=4850.0)
    assert reg.baseline("E0284", "AP").id == c1  # views are independent
    c4 = add_cal(reg, key="4", f=4805.0)
    assert reg.baseline("E0284", "AP").id == c4
    assert {v: r.id for v, r in reg.baselines("E0284").items()} == {"AP": c4, "LAT": lat}
    assert [c.id for c in reg.calibrations("E0284", view="AP")] == [c1, c2, c4]
    assert reg.baseline("E1272", "AP") is None


def test_baseline_follows_created_at_for_imported_records(reg: Registry) -> None:
    now = datetime.now(timezone.utc)
    recent = add_cal(reg, key="1", created_at=now)
    add_cal(reg, key="2", created_at=now - timedelta(days=400))  # an older record imported later
    assert reg.baseline("E0284", "AP").id == recent
    naive = add_cal(reg, key="3", created_at=datetime(2030, 1, 1, 12, 0))  # naive = UTC
    rec = reg.baseline("E0284", "AP")
    assert rec.id == naive and rec.created_at == datetime(2030, 1, 1, 12, tzinfo=timezone.utc)


def test_calibration_columns_from_result(reg: Registry) -> None:
    cid = add_cal(reg, f=4812.5, cx=500.25, cy=520.75)
    c = reg.calibration(cid)
    assert (c.f_px, c.cx_px, c.cy_px, c.std_f_px, c.std_cx_px, c.std_cy_px, c.rms_px,
            c.n_images) == (4812.5, 500.25, 520.75, 2.0, 1.5, 1.4, 0.25, 2)
    assert math.isclose(c.f_mm, 4812.5 * 0.21)
    assert c.k1 is None and c.phantom_name == "carmcheck-default"
    assert c.carmcheck_version == __import__("carmcheck").__version__
    assert c.result == view_result(4812.5, 500.25, 520.75)
    assert len(c.acquisition_ids) == 2


def test_calibration_needs_acquisitions_of_its_serial(reg: Registry) -> None:
    other, _ = reg.add_acquisition("E1272", "/y/a.dcm", sha("y"))
    counts = reg.counts()
    with pytest.raises(RegistryError) as info:
        reg.add_calibration("E0284", "AP", view_result(), acquisition_ids=[other], **PH)
    assert str(info.value) == ("acquisitions of serial E1272 cannot be used for serial E0284; "
                               "give images of one C-arm per command")
    with pytest.raises(ValueError):
        reg.add_calibration("E0284", "AP", view_result(), acquisition_ids=[], **PH)
    with pytest.raises(ValueError):
        reg.add_calibration("E0284", "AP", view_result(), acquisition_ids=[999], **PH)
    with pytest.raises(ValueError):
        reg.add_calibration("E0284", "AP", {"f_px": float("nan"), "cx_px": 1, "cy_px": 1},
                            acquisition_ids=[other], **PH)
    assert reg.counts() == counts


# ---- transactions --------------------------------------------------------------------------


def test_exception_in_transaction_leaves_nothing(reg: Registry) -> None:
    add_cal(reg, key="keep")
    counts = reg.counts()
    with pytest.raises(RuntimeError):
        with reg.transaction():
            add_cal(reg, key="gone1")
            add_cal(reg, view="LAT", key="gone2")
            reg.add_study("E0284", {}, verdict="PASS", bound_focal_px=500.0, criteria={})
            reg.upsert_device("E9999")
            raise RuntimeError("the analysis failed half-way")
    assert reg.counts() == counts
    assert reg.device("E9999") is None
    # and the connection is usable afterwards
    add_cal(reg, key="after")
    assert reg.counts()["calibrations"] == counts["calibrations"] + 1


def test_nested_transaction_is_a_savepoint(reg: Registry) -> None:
    with reg.transaction():
        keep = add_cal(reg, key="k")
        try:
            with reg.transaction():
                add_cal(reg, key="inner")
                raise KeyError("inner fails, caller carries on")
        except KeyError:
            pass
    assert [c.id for c in reg.calibrations("E0284")] == [keep]
    assert reg.verify() == []


def test_other_connections_see_nothing_before_commit(reg: Registry, db: Path) -> None:
    with reg.transaction():
        add_cal(reg)
        with Registry.open(db, readonly=True) as other:
            assert other.calibrations("E0284") == []
    with Registry.open(db, readonly=True) as other:
        assert len(other.calibrations("E0284")) == 1


def test_one_time_stamp_per_transaction(reg: Registry) -> None:
    with reg.transaction():
        a = add_cal(reg, key="a")
        b = add_cal(reg, view="LAT", key="b")
        k = reg.add_check("E0284", {}, verdict="PASS", rmse_mm=0.1, calibration_ids=[a, b])
    later = add_cal(reg, key="c")
    stamps = {reg.calibration(a).created_at, reg.calibration(b).created_at,
              reg.check(k).created_at, *(x.created_at for x in reg.acquisitions("E0284")[:4])}
    assert len(stamps) == 1
    assert reg.calibration(later).created_at > stamps.pop()


def test_connection_refused_after_fork(reg: Registry) -> None:
    add_cal(reg)
    pid = os.fork()
    if pid == 0:
        code = 1
        try:
            reg.calibrations("E0284")
        except RegistryError as exc:
            code = 0 if "was opened in another process" in str(exc) else 2
        finally:
            reg.close()  # drops the child's copy without closing the parent's connection
            os._exit(code)
    _, status = os.waitpid(pid, 0)
    assert os.waitstatus_to_exitcode(status) == 0
    assert len(reg.calibrations("E0284")) == 1  # the parent's connection is fine


def test_sqlite_error_becomes_registry_error(reg: Registry) -> None:
    with pytest.raises(RegistryError) as info:
        with reg.transaction():
            reg._conn.execute("INSERT INTO devices (serial, first_seen) VALUES ('', 'x')")
    assert str(info.value).startswith(f"cannot write registry {reg.path}: CHECK constraint")
    assert reg.devices() == []


# ---- privacy -------------------------------------------------------------------------------


@pytest.mark.parametrize("key", [
    "PatientName", "patientid", "PATIENT_BIRTH_DATE", "Patient-Sex", "OtherPatientIDs",
    "AccessionNumber", "ReferringPhysicianName", "(0010,0010)", "00100020", "patients_age",
])
def test_patient_keys_refused_anywhere(reg: Registry, key: str) -> None:
    counts = reg.counts()
    nested = {"views": {"AP": {"images": [{"tags": {key: "DOE^JOHN"}}]}}}
    with pytest.raises(PatientDataError) as info:
        reg.add_check("E0284", nested, verdict="PASS", rmse_mm=0.1)
    assert str(info.value) == (
        f"refusing to store patient identifier {key!r} (at result.views.AP.images[0].tags."
        f"{key}) in the registry; this is a carmcheck bug, please report it; nothing was stored")
    with pytest.raises(PatientDataError):
        reg.add_acquisition("E0284", "/x/a.dcm", sha("a"), tags={key: "x"})
    with pytest.raises(PatientDataError):
        reg.add_acquisition("E0284", "/x/a.dcm", sha("a"), detections=[{"meta": {key: 1}}])
    with pytest.raises(PatientDataError):
        reg.add_study("E0284", {}, verdict="PASS", bound_focal_px=1.0, criteria={key: 1})
    with pytest.raises(PatientDataError):
        with reg.transaction():  # in a command's transaction: everything before is undone too
            add_cal(reg)
            reg.add_check("E0284", nested, verdict="PASS", rmse_mm=0.1)
    assert reg.counts() == counts


def test_patient_key_in_a_pydantic_model(reg: Registry) -> None:
    class Header(BaseModel):
        Manufacturer: str
        PatientID: str

    class Result(BaseModel):
        verdict: str
        header: Header

    with pytest.raises(PatientDataError):
        reg.add_check("E0284", Result(verdict="PASS", header=Header(Manufacturer="GE",
                                                                    PatientID="123")),
                      verdict="PASS", rmse_mm=0.1)
    assert reg.checks("E0284") == []


def test_geometry_keys_and_values_allowed() -> None:
    assert_no_patient_keys({"PatientPosition": "HFS", "PatientOrientation": ["L", "P"],
                            "note": "PatientName", "tags": ["PatientID"]})


# ---- records and payloads ------------------------------------------------------------------


def test_pydantic_result_round_trip_and_nan(reg: Registry) -> None:
    class ViewResult(BaseModel):
        f_px: float
        cx_px: float
        cy_px: float
        residuals_px: list[float]
        note: str | None = None

    model = ViewResult(f_px=4800.0, cx_px=512.0, cy_px=511.0, residuals_px=[0.1, float("nan")])
    aid, _ = reg.add_acquisition("E0284", "/x/a.dcm", sha("a"))
    cid = reg.add_calibration("E0284", "AP", model, acquisition_ids=[aid], **PH)
    rec = reg.calibration(cid)
    assert rec.result == json.loads(model.model_dump_json())
    assert rec.result["residuals_px"] == [0.1, None]
    assert rec.n_images == 1  # defaults to the acquisitions used


def test_numpy_values_in_dict_results(reg: Registry) -> None:
    res = {"rmse_mm": np.float64(0.08), "levels": np.arange(3), "pose": np.eye(2),
           "bad": np.float32("inf"), "path": Path("/x/y"), "n": np.int64(4)}
    kid = reg.add_check("E0284", res, verdict="PASS", rmse_mm=np.float64(0.08),
                        drift_f_px=np.float64("nan"))
    rec = reg.check(kid)
    assert rec.result == {"rmse_mm": 0.08, "levels": [0, 1, 2], "pose": [[1.0, 0.0], [0.0, 1.0]],
                          "bad": None, "path": "/x/y", "n": 4}
    assert rec.rmse_mm == 0.08 and rec.drift_f_px is None


def test_studies_and_checks(reg: Registry) -> None:
    ap = add_cal(reg, key="a")
    lat = add_cal(reg, view="LAT", key="b")
    s1 = reg.add_study("E0284", {"n": 1}, verdict="PASS", bound_focal_px=500.0,
                       criteria={"rmse_mm": 0.5}, calibration_ids=[lat, ap])
    s2 = reg.add_study("E0284", {"n": 2}, verdict="FAIL", bound_focal_px=None,
                       criteria={"rmse_mm": 0.1}, bound_pp_px=200.0)
    assert reg.latest_study("E0284").id == s2
    assert reg.study(s1).calibration_ids == sorted([ap, lat])
    assert reg.study(s1).criteria == {"rmse_mm": 0.5}
    assert [s.verdict for s in reg.studies("E0284")] == ["PASS", "FAIL"]
    acq = [a.id for a in reg.acquisitions("E0284")]
    k = reg.add_check("E0284", {"v": "ok"}, verdict="PASS", rmse_mm=0.07, acquisition_ids=acq,
                      calibration_ids=[ap, lat], study_id=s1, reprojection_px=1.5,
                      drift_f_px=-3.0, drift_pp_px=2.5)
    rec = reg.checks("E0284")[0]
    assert (rec.id, rec.study_id, rec.acquisition_ids, rec.calibration_ids) == (
        k, s1, sorted(acq), sorted([ap, lat]))
    assert (rec.rmse_mm, rec.reprojection_px, rec.drift_f_px, rec.drift_pp_px) == (
        0.07, 1.5, -3.0, 2.5)
    assert reg.latest_study("E1272") is None and reg.checks("E1272") == []
    with pytest.raises(RegistryError):  # a study that does not exist
        reg.add_check("E0284", {}, verdict="PASS", rmse_mm=None, study_id=999)


def test_history_changes_between_consecutive_calibrations(reg: Registry) -> None:
    t0 = datetime(2026, 1, 1, tzinfo=timezone.utc)
    a1 = add_cal(reg, key="1", f=4800.0, cx=512.0, cy=510.0, created_at=t0)
    l1 = add_cal(reg, view="LAT", key="2", f=4850.0, created_at=t0 + timedelta(hours=1))
    a2 = add_cal(reg, key="3", f=4803.0, cx=515.0, cy=506.0, no_baseline=True,
                 created_at=t0 + timedelta(days=30))
    h = reg.history("E0284")
    assert [c.id for c in h.calibrations] == [a1, l1, a2]
    assert h.calibrations[0].change is None and h.calibrations[1].change is None
    ch = h.calibrations[2].change
    assert (ch.previous_id, ch.days, ch.delta_f_px, ch.delta_cx_px, ch.delta_cy_px,
            ch.delta_pp_px) == (a1, 30.0, 3.0, 3.0, -4.0, 5.0)
    assert [c.is_baseline for c in h.calibrations] == [True, True, False]
    assert not h.empty and reg.history("E1272").empty


def test_verify_finds_a_calibration_without_images(reg: Registry) -> None:
    cid = add_cal(reg)
    assert reg.verify() == []
    reg._conn.execute("DELETE FROM calibration_acquisitions WHERE calibration_id = ?", (cid,))
    assert reg.verify() == [f"calibration {cid} has no acquisitions"]
