"""The device registry: one SQLite file holding every calibration, tolerance study and check.

This is the only module that talks to the database. Hospitals keep these records for years, so
the file is a versioned schema with recorded migrations, written in WAL mode with
``synchronous=FULL`` (a committed result survives a power cut, not only a crash), and every
command's writes go into one transaction::

    from carmcheck.store.registry import Registry

    with Registry.open(db) as reg:            # db from --db; None = CARMCHECK_DB or the default
        with reg.transaction():               # BEGIN IMMEDIATE ... COMMIT, or ROLLBACK on error
            acq_id, _ = reg.add_acquisition(serial, path, view="AP", tags=tags)
            reg.add_calibration(serial, "AP", view_result, acquisition_ids=[acq_id],
                                phantom_name=ph.name, phantom_sha256=ph_sha)

Results are stored whole as JSON (``model.model_dump_json()``) next to indexed key columns and
read back as the record models below, whose ``.result`` is the stored JSON as a dict. Nothing
keyed like a patient identifier (PatientName, PatientID, ... at any depth) is ever stored: such a
payload raises :class:`PatientDataError` and the transaction rolls back.

Import cost: stdlib + pydantic only (``sqlite3`` and ``platformdirs`` are imported on first use,
models are built on first use), but pydantic itself is tens of ms, so command modules import this
module inside their command functions; the shared ``--db`` option is
:func:`carmcheck.cli.history.db_option`, which imports nothing of the registry.
See docs/registry.md for the schema, migrations, file location and backup advice.
"""

from __future__ import annotations

import contextlib
import hashlib
import json
import math
import os
import random
import re
import time
from collections.abc import Iterable, Iterator, Sequence
from datetime import datetime, timezone
from pathlib import Path
from typing import TYPE_CHECKING, Any

from pydantic import BaseModel, ConfigDict

from carmcheck.errors import RegistryError

if TYPE_CHECKING:  # pragma: no cover
    import sqlite3

__all__ = [
    "SCHEMA_VERSION",
    "MIGRATIONS",
    "ENV_VAR",
    "DEFAULT_FILENAME",
    "BUSY_TIMEOUT_S",
    "BUSY_RETRIES",
    "Registry",
    "RegistryError",
    "PatientDataError",
    "DeviceRecord",
    "AcquisitionRecord",
    "CalibrationRecord",
    "StudyRecord",
    "CheckRecord",
    "CalibrationChange",
    "HistoryCalibration",
    "HistoryStudy",
    "HistoryCheck",
    "History",
    "resolve_db_path",
    "default_db_path",
    "file_sha256",
    "assert_no_patient_keys",
]

ENV_VAR = "CARMCHECK_DB"
DEFAULT_FILENAME = "registry.sqlite"
#: how long a writer waits for another one before giving up (SQLite's busy handler)
BUSY_TIMEOUT_S = 30.0
#: then this many further attempts with exponential backoff (a safety net; see transaction())
BUSY_RETRIES = 5
VIEWS = ("AP", "LAT")

# --------------------------------------------------------------------------------------------
# Schema. Each migration is applied once, in order, inside one transaction, and recorded in
# schema_migrations. Never edit a released migration: append a new one.
# JSON columns hold UTF-8 JSON text (validated in Python; no dependency on SQLite's JSON1).
# Timestamps are ISO 8601 UTC text ("2026-12-13T13:18:03.123456+00:00"), which sorts in time.
# --------------------------------------------------------------------------------------------

_MIGRATION_1 = """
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

_MIGRATION_2 = """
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

#: (version, description, SQL script); applied in order, each in the opening transaction
MIGRATIONS: tuple[tuple[int, str, str], ...] = (
    (1, "devices, acquisitions, calibrations", _MIGRATION_1),
    (2, "tolerance studies and routine checks", _MIGRATION_2),
)
SCHEMA_VERSION = MIGRATIONS[-1][0]

_SCHEMA_MIGRATIONS_DDL = """
CREATE TABLE IF NOT EXISTS schema_migrations (
    version      INTEGER PRIMARY KEY,
    applied_at   TEXT NOT NULL,
    description  TEXT NOT NULL
)
"""


# --------------------------------------------------------------------------------------------
# Paths
# --------------------------------------------------------------------------------------------


def default_db_path() -> Path:
    """The platform user-data location: ``user_data_dir("carmcheck") / "registry.sqlite"``."""
    from platformdirs import user_data_dir

    return Path(user_data_dir("carmcheck", appauthor=False)) / DEFAULT_FILENAME


def resolve_db_path(db: Path | str | None = None) -> Path:
    """Where the registry lives: ``--db`` beats ``$CARMCHECK_DB`` beats the platform default.

    Parameters
    ----------
    db : Path or str, optional
        The ``--db`` option; ``None`` or ``""`` means not given.

    Returns
    -------
    Path
        The database file (``~`` expanded; not checked, not created).
    """
    if db is not None and str(db).strip():
        return Path(db).expanduser()
    env = os.environ.get(ENV_VAR, "").strip()
    if env:
        return Path(env).expanduser()
    return default_db_path()


def file_sha256(path: Path | str) -> str:
    """Hex SHA-256 of a file's bytes (the acquisition identity)."""
    digest = hashlib.sha256()
    with open(path, "rb") as fh:
        for chunk in iter(lambda: fh.read(1 << 20), b""):
            digest.update(chunk)
    return digest.hexdigest()


# --------------------------------------------------------------------------------------------
# Privacy guard and JSON payloads
# --------------------------------------------------------------------------------------------

# DICOM keywords of the Patient and Study identification modules, normalised (lower case, no
# separators). Any key beginning with "patient" is refused too, except the two below, which
# describe the image geometry rather than the person.
_PATIENT_KEYS = frozenset(
    k.lower()
    for k in (
        "OtherPatientIDs",
        "OtherPatientIDsSequence",
        "OtherPatientNames",
        "IssuerOfPatientID",
        "IssuerOfPatientIDQualifiersSequence",
        "TypeOfPatientID",
        "EthnicGroup",
        "MedicalRecordLocator",
        "MilitaryRank",
        "BranchOfService",
        "ResponsiblePerson",
        "ResponsiblePersonRole",
        "ResponsibleOrganization",
        "ReferringPhysicianName",
        "ReferringPhysicianAddress",
        "ReferringPhysicianTelephoneNumbers",
        "ReferringPhysicianIdentificationSequence",
        "PhysiciansOfRecord",
        "NameOfPhysiciansReadingStudy",
        "PerformingPhysicianName",
        "OperatorsName",
        "RequestingPhysician",
        "AccessionNumber",
        "StudyID",
        "StudyInstanceUID",
        "AdmissionID",
        "CountryOfResidence",
        "RegionOfResidence",
        "MedicalAlerts",
        "Allergies",
        "Occupation",
        "AdditionalPatientHistory",
        "PregnancyStatus",
        "LastMenstrualDate",
        "SmokingStatus",
    )
)
_PATIENT_PREFIX_ALLOWED = frozenset({"patientposition", "patientorientation"})
# a tag written as a number: group 0010 is the Patient module
_PATIENT_TAG = re.compile(r"^(?:x|0x)?0010[0-9a-f]{4}$")


class PatientDataError(RegistryError):
    """A payload handed to the registry carries a patient identifier; nothing was stored."""


def _normalise_key(key: str) -> str:
    return re.sub(r"[^0-9a-z]", "", key.lower())


def _is_patient_key(key: str) -> bool:
    k = _normalise_key(key)
    if k.startswith("patient") and k not in _PATIENT_PREFIX_ALLOWED:
        return True
    return k in _PATIENT_KEYS or bool(_PATIENT_TAG.match(k))


def assert_no_patient_keys(payload: Any, *, where: str = "payload") -> None:
    """Raise :class:`PatientDataError` if any mapping key, at any depth, names a patient field.

    Keys are compared case- and separator-insensitively (``PatientName``, ``patient_name``,
    ``PATIENT-NAME``, ``(0010,0010)`` are all refused). Lists and tuples are searched too.
    """
    stack: list[tuple[Any, str]] = [(payload, where)]
    while stack:
        obj, at = stack.pop()
        if isinstance(obj, BaseModel):
            obj = obj.model_dump()
        if isinstance(obj, dict):
            for key, value in obj.items():
                if isinstance(key, str) and _is_patient_key(key):
                    raise PatientDataError(
                        f"refusing to store patient identifier {key!r} (at {at}.{key}) in the "
                        "registry",
                        hint="this is a carmcheck bug, please report it; nothing was stored",
                    )
                stack.append((value, f"{at}.{key}"))
        elif isinstance(obj, (list, tuple)):
            stack.extend((v, f"{at}[{i}]") for i, v in enumerate(obj))


def _jsonable(obj: Any) -> Any:
    """Plain JSON types: numpy scalars/arrays, paths, datetimes converted; NaN/inf -> None."""
    if obj is None or isinstance(obj, (bool, str, int)):
        return obj
    if isinstance(obj, float):
        return obj if math.isfinite(obj) else None
    if isinstance(obj, BaseModel):
        return json.loads(obj.model_dump_json())
    if isinstance(obj, dict):
        return {str(k): _jsonable(v) for k, v in obj.items()}
    if isinstance(obj, (list, tuple, set, frozenset)):
        return [_jsonable(v) for v in obj]
    if isinstance(obj, Path):
        return str(obj)
    if isinstance(obj, datetime):
        return obj.isoformat()
    if hasattr(obj, "tolist"):  # numpy array or scalar, without importing numpy
        return _jsonable(obj.tolist())
    raise TypeError(f"cannot store {type(obj).__name__} in the registry as JSON")


def _dump(payload: Any, where: str) -> str:
    """Serialise a result for a JSON column after the patient-key guard."""
    if isinstance(payload, BaseModel):
        data = json.loads(payload.model_dump_json())  # the model's own serialisation
    else:
        data = _jsonable(payload)
    assert_no_patient_keys(data, where=where)
    return json.dumps(_jsonable(data), ensure_ascii=False, allow_nan=False, separators=(",", ":"))


def _as_dict(payload: Any) -> dict:
    if isinstance(payload, BaseModel):
        return json.loads(payload.model_dump_json())
    if isinstance(payload, dict):
        return payload
    return {}


def _utc_text(when: datetime | None) -> str:
    if when is None:
        when = datetime.now(timezone.utc)
    elif when.tzinfo is None:  # naive datetimes are taken as UTC
        when = when.replace(tzinfo=timezone.utc)
    return when.astimezone(timezone.utc).isoformat(timespec="microseconds")


def _carmcheck_version() -> str:
    from carmcheck import __version__

    return __version__


def _serial(serial: str) -> str:
    if not isinstance(serial, str) or not serial.strip():
        raise RegistryError("a device serial must be a non-empty string", hint="pass --serial")
    return serial.strip()  # DICOM pads strings with spaces


def _view(view: str | None, *, optional: bool = False) -> str | None:
    if view is None and optional:
        return None
    if view not in VIEWS:
        raise ValueError(f"view must be 'AP' or 'LAT', not {view!r}")
    return view


def _opt_float(value: Any) -> float | None:
    if value is None:
        return None
    value = float(value)
    return value if math.isfinite(value) else None


# --------------------------------------------------------------------------------------------
# Record models (what the registry hands back)
# --------------------------------------------------------------------------------------------


class _Record(BaseModel):
    model_config = ConfigDict(frozen=True, defer_build=True)  # cheap import; built on use


class DeviceRecord(_Record):
    """One C-arm, keyed by its DeviceSerialNumber."""

    serial: str
    manufacturer: str | None = None
    model: str | None = None
    first_seen: datetime


class AcquisitionRecord(_Record):
    """One ingested image file (identified by the SHA-256 of its bytes)."""

    id: int
    serial: str
    path: str
    sha256: str
    view: str | None = None
    acquired_at: str | None = None
    pixel_spacing_mm: float | None = None
    tags: dict = {}
    detections: Any = None
    created_at: datetime


class CalibrationRecord(_Record):
    """One view's intrinsics from ``carmcheck calibrate``; ``result`` is the stored JSON."""

    id: int
    serial: str
    view: str
    f_px: float
    cx_px: float
    cy_px: float
    k1: float | None = None
    k2: float | None = None
    std_f_px: float | None = None
    std_cx_px: float | None = None
    std_cy_px: float | None = None
    rms_px: float | None = None
    n_images: int
    pixel_spacing_mm: float | None = None
    f_mm: float | None = None
    phantom_name: str
    phantom_sha256: str
    no_baseline: bool = False
    carmcheck_version: str
    created_at: datetime
    acquisition_ids: list[int] = []
    result: dict = {}


class StudyRecord(_Record):
    """One tolerance study (``carmcheck perturb``); ``result`` is the stored JSON."""

    id: int
    serial: str
    verdict: str
    bound_focal_px: float | None = None
    bound_pp_px: float | None = None
    criteria: dict = {}
    carmcheck_version: str
    created_at: datetime
    calibration_ids: list[int] = []
    result: dict = {}


class CheckRecord(_Record):
    """One routine check (``carmcheck check``); ``result`` is the stored JSON."""

    id: int
    serial: str
    verdict: str
    rmse_mm: float | None = None
    reprojection_px: float | None = None
    drift_f_px: float | None = None
    drift_pp_px: float | None = None
    study_id: int | None = None
    carmcheck_version: str
    created_at: datetime
    acquisition_ids: list[int] = []
    calibration_ids: list[int] = []
    result: dict = {}


class CalibrationChange(_Record):
    """Change from the previous calibration of the same serial and view."""

    previous_id: int
    days: float
    delta_f_px: float
    delta_cx_px: float
    delta_cy_px: float
    delta_pp_px: float  # length of the principal point's move


class HistoryCalibration(_Record):
    id: int
    created_at: datetime
    view: str
    f_px: float
    cx_px: float
    cy_px: float
    std_f_px: float | None = None
    std_cx_px: float | None = None
    std_cy_px: float | None = None
    rms_px: float | None = None
    f_mm: float | None = None
    n_images: int
    phantom_name: str
    no_baseline: bool
    is_baseline: bool  # the current baseline of its view
    carmcheck_version: str
    change: CalibrationChange | None = None  # None for the first calibration of a view


class HistoryStudy(_Record):
    id: int
    created_at: datetime
    verdict: str
    bound_focal_px: float | None = None
    bound_pp_px: float | None = None


class HistoryCheck(_Record):
    id: int
    created_at: datetime
    verdict: str
    rmse_mm: float | None = None
    reprojection_px: float | None = None
    drift_f_px: float | None = None
    drift_pp_px: float | None = None


class History(_Record):
    """Everything ``carmcheck history`` shows for one serial, oldest first."""

    serial: str
    registry: str
    device: DeviceRecord | None = None
    calibrations: list[HistoryCalibration] = []
    studies: list[HistoryStudy] = []
    checks: list[HistoryCheck] = []

    @property
    def empty(self) -> bool:
        return not (self.calibrations or self.studies or self.checks)


# --------------------------------------------------------------------------------------------
# The registry
# --------------------------------------------------------------------------------------------


def _is_busy(exc: BaseException) -> bool:
    text = str(exc).lower()
    return "locked" in text or "busy" in text


def _split_sql(script: str) -> list[str]:
    """Split a migration script into statements (executescript would COMMIT our transaction)."""
    import sqlite3

    statements, current = [], ""
    for line in script.splitlines(keepends=True):
        current += line
        if sqlite3.complete_statement(current):
            if current.strip():
                statements.append(current.strip())
            current = ""
    if current.strip():
        raise ValueError(f"incomplete SQL statement in migration: {current.strip()[:60]}")
    return statements


class Registry:
    """An open registry. Create with :meth:`Registry.open`; use as a context manager.

    Reads need no transaction. Every write method runs in :meth:`transaction`; group a
    command's writes into one ``with reg.transaction():`` block so they land whole or not at all.
    Rows written in one transaction share one ``created_at`` (the moment it took the write lock)
    unless ``created_at=`` is passed (importing older records; naive datetimes are UTC). Do not
    use a Registry in a process forked after opening it: open one per process.
    """

    def __init__(self, conn: sqlite3.Connection, path: Path, *, readonly: bool) -> None:
        self._conn = conn
        self.path = path
        self.readonly = readonly
        self._depth = 0
        self._pid = os.getpid()
        #: the time stamp of every row written in the current transaction (taken at BEGIN)
        self._tx_time: datetime | None = None

    # ---- opening ---------------------------------------------------------------------------

    @classmethod
    def open(cls, db: Path | str | None = None, *, readonly: bool = False) -> Registry:
        """Open (and if needed create and migrate) the registry.

        Parameters
        ----------
        db : Path or str, optional
            The ``--db`` value; resolved with :func:`resolve_db_path`.
        readonly : bool
            Open for reading only: never creates, migrates or writes anything.

        Raises
        ------
        RegistryError
            The path cannot be created or written (``cannot open registry <path>: <reason>``),
            is not a carmcheck registry, has a newer schema than this carmcheck, or (read-only)
            does not exist or has an older schema that needs upgrading first. The file is left
            unchanged in every case.
        """
        path = resolve_db_path(db)
        hint_path = f"pass --db PATH or set {ENV_VAR} to a writable file"
        try:
            return cls._open(path, readonly=readonly, hint_path=hint_path)
        except OSError as exc:  # e.g. a parent directory that cannot be searched
            reason = exc.strerror or str(exc)
            raise RegistryError(f"cannot open registry {path}: {reason}", hint=hint_path) from exc

    @classmethod
    def _open(cls, path: Path, *, readonly: bool, hint_path: str) -> Registry:
        import sqlite3

        if path.is_dir():
            raise RegistryError(
                f"cannot open registry {path}: it is a directory", hint=hint_path
            )
        if path.exists() and not os.access(path, os.R_OK):
            raise RegistryError(
                f"cannot open registry {path}: the file is not readable (permission denied)",
                hint=f"ask for read access, or pass --db PATH or set {ENV_VAR} to another file",
            )
        if readonly:
            if not path.exists():
                raise RegistryError(
                    f"registry {path} does not exist",
                    hint=f"check --db / {ENV_VAR}, or run 'carmcheck calibrate' to create it",
                )
            uri = "file:" + _uri_path(path) + "?mode=ro"
        else:
            parent = path.parent
            try:
                parent.mkdir(parents=True, exist_ok=True)
            except FileExistsError as exc:
                raise RegistryError(
                    f"cannot open registry {path}: {parent} exists and is not a directory",
                    hint=hint_path,
                ) from exc
            except OSError as exc:
                reason = exc.strerror or str(exc)
                raise RegistryError(
                    f"cannot open registry {path}: cannot create directory {parent}: {reason}",
                    hint=hint_path,
                ) from exc
            if path.exists() and not os.access(path, os.W_OK):
                raise RegistryError(
                    f"cannot open registry {path}: the file is read-only", hint=hint_path
                )
            if not os.access(parent, os.W_OK | os.X_OK):
                # SQLite needs the directory too (journal, -wal and -shm files)
                raise RegistryError(
                    f"cannot open registry {path}: directory {parent} is not writable",
                    hint=hint_path,
                )
            uri = "file:" + _uri_path(path) + "?mode=rwc"

        try:
            return cls._connect(path, uri, readonly=readonly)
        except RegistryError as exc:
            cause = exc.__cause__
            if not (readonly and isinstance(cause, sqlite3.OperationalError)
                    and ("readonly" in str(cause) or "unable to open" in str(cause))):
                raise
        # A WAL file we may not write: SQLite cannot create the shared-memory (-shm) file it
        # needs even to read. Read it as an immutable snapshot, which is exact only when no
        # writes are pending in the -wal file; otherwise say so rather than show stale records.
        wal = path.with_name(path.name + "-wal")
        if wal.exists() and wal.stat().st_size > 0:
            raise RegistryError(
                f"registry {path} has pending writes in {wal.name} that cannot be read without "
                "write access to its directory",
                hint="run carmcheck once as a user who can write it, or copy the three files",
            )
        return cls._connect(path, uri + "&immutable=1", readonly=True)

    @classmethod
    def _connect(cls, path: Path, uri: str, *, readonly: bool) -> Registry:
        import sqlite3

        try:
            conn = sqlite3.connect(
                uri, uri=True, timeout=BUSY_TIMEOUT_S, isolation_level=None,
                check_same_thread=False,
            )
        except sqlite3.Error as exc:
            raise RegistryError(
                f"cannot open registry {path}: {exc}",
                hint=f"pass --db PATH or set {ENV_VAR} to a writable file",
            ) from exc
        reg = cls(conn, path, readonly=readonly)
        try:
            reg._setup()
        except BaseException:
            conn.close()
            raise
        return reg

    def _setup(self) -> None:
        import sqlite3

        conn, path = self._conn, self.path
        conn.row_factory = sqlite3.Row
        try:
            conn.execute(f"PRAGMA busy_timeout = {int(BUSY_TIMEOUT_S * 1000)}")
            conn.execute("PRAGMA foreign_keys = ON")
            version = self._read_version()
        except sqlite3.DatabaseError as exc:
            if "not a database" in str(exc) or "malformed" in str(exc):
                raise RegistryError(
                    f"registry {path} is not an SQLite database or is damaged ({exc})",
                    hint="point --db at a carmcheck registry, or restore it from a backup",
                ) from exc
            raise RegistryError(f"cannot open registry {path}: {exc}") from exc

        if version > SCHEMA_VERSION:
            raise RegistryError(
                f"registry {path} has schema version {version}, newer than this carmcheck "
                f"({SCHEMA_VERSION})",
                hint="upgrade carmcheck",
            )
        if self.readonly:
            if version < SCHEMA_VERSION:
                what = "is empty" if version == 0 else (
                    f"has schema version {version}, older than this carmcheck ({SCHEMA_VERSION})"
                )
                raise RegistryError(
                    f"registry {path} {what} and cannot be upgraded read-only",
                    hint="run a writing command (e.g. 'carmcheck calibrate') on it once",
                )
            return
        try:
            self._retry_busy(lambda: self._set_journal_mode())
            conn.execute("PRAGMA synchronous = FULL")
            if version < SCHEMA_VERSION:
                self._migrate()
        except sqlite3.Error as exc:
            raise RegistryError(f"cannot open registry {path}: {exc}") from exc

    def _set_journal_mode(self) -> None:
        mode = self._conn.execute("PRAGMA journal_mode = WAL").fetchone()[0]
        self.journal_mode = str(mode).lower()

    def _read_version(self) -> int:
        conn = self._conn
        names = {
            r[0]
            for r in conn.execute("SELECT name FROM sqlite_master WHERE type = 'table'")
        }
        if "schema_migrations" in names:
            row = conn.execute("SELECT max(version) FROM schema_migrations").fetchone()
            return int(row[0] or 0)
        user_tables = {n for n in names if not n.startswith("sqlite_")}
        if user_tables:
            raise RegistryError(
                f"{self.path} is an SQLite database but not a carmcheck registry "
                f"(tables: {', '.join(sorted(user_tables)[:5])})",
                hint="point --db at a carmcheck registry or a new file",
            )
        return 0

    def _migrate(self) -> None:
        with self.transaction():
            # another process may have migrated while we waited for the write lock
            self._conn.execute(_SCHEMA_MIGRATIONS_DDL)
            version = self._read_version()
            if version > SCHEMA_VERSION:  # pragma: no cover - raced with a newer carmcheck
                raise RegistryError(
                    f"registry {self.path} has schema version {version}, newer than this "
                    f"carmcheck ({SCHEMA_VERSION})",
                    hint="upgrade carmcheck",
                )
            for number, description, script in MIGRATIONS:
                if number <= version:
                    continue
                for statement in _split_sql(script):
                    self._conn.execute(statement)
                self._conn.execute(
                    "INSERT INTO schema_migrations (version, applied_at, description) "
                    "VALUES (?, ?, ?)",
                    (number, self._stamp(), description),
                )
            self._conn.execute(f"PRAGMA user_version = {SCHEMA_VERSION}")

    # ---- lifetime --------------------------------------------------------------------------

    def close(self) -> None:
        """Close the connection (idempotent; a forked child only drops its copy)."""
        if self._conn is not None:
            if os.getpid() == self._pid:
                self._conn.close()
            self._conn = None  # type: ignore[assignment]

    def __enter__(self) -> Registry:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    def __repr__(self) -> str:
        return f"Registry({str(self.path)!r}, readonly={self.readonly})"

    # ---- transactions ----------------------------------------------------------------------

    def _retry_busy(self, fn: Any, *, what: str = "lock") -> Any:
        """Run ``fn``; on SQLITE_BUSY (after the busy timeout) back off and retry a few times."""
        import sqlite3

        delay, attempts = 0.05, BUSY_RETRIES + 1
        for attempt in range(attempts):
            try:
                return fn()
            except sqlite3.OperationalError as exc:
                if not _is_busy(exc) or attempt == attempts - 1:
                    if _is_busy(exc):
                        raise RegistryError(
                            f"registry {self.path} is busy: another process has held the "
                            f"{what} too long ({exc})",
                            hint="try again when the other carmcheck has finished",
                        ) from exc
                    raise
                time.sleep(delay * (1 + random.random()))
                delay = min(delay * 2, 2.0)
        raise AssertionError("unreachable")  # pragma: no cover

    @contextlib.contextmanager
    def transaction(self) -> Iterator[Registry]:
        """One atomic unit of writes: ``BEGIN IMMEDIATE`` ... ``COMMIT``, ROLLBACK on any error.

        ``BEGIN IMMEDIATE`` takes the write lock up front, so concurrent writers queue (for up to
        :data:`BUSY_TIMEOUT_S`, then retried with backoff) instead of failing with "database is
        locked" when a read would have to upgrade to a write. Nested calls become savepoints:
        an exception inside undoes the inner block only if the caller catches it.
        SQLite errors raised inside become :class:`RegistryError`.
        """
        import sqlite3

        if self.readonly:
            raise RegistryError(
                f"registry {self.path} was opened read-only", hint="this is a carmcheck bug"
            )
        self._check_process()
        conn = self._conn
        if self._depth:
            name = f"sp{self._depth}"
            conn.execute(f"SAVEPOINT {name}")
            self._depth += 1
            try:
                yield self
            except BaseException:
                conn.execute(f"ROLLBACK TO {name}")
                conn.execute(f"RELEASE {name}")
                raise
            else:
                conn.execute(f"RELEASE {name}")
            finally:
                self._depth -= 1
            return

        self._retry_busy(lambda: conn.execute("BEGIN IMMEDIATE"), what="write lock")
        self._depth = 1
        self._tx_time = datetime.now(timezone.utc)
        try:
            yield self
            self._retry_busy(lambda: conn.execute("COMMIT"), what="write lock")
        except sqlite3.Error as exc:
            _rollback(conn)
            raise RegistryError(f"cannot write registry {self.path}: {exc}") from exc
        except BaseException:
            _rollback(conn)
            raise
        finally:
            self._depth = 0
            self._tx_time = None

    # ---- small helpers ---------------------------------------------------------------------

    def _check_process(self) -> None:
        # SQLite connections must not be used across fork(); a worker process opens its own
        if os.getpid() != self._pid:
            raise RegistryError(
                f"registry {self.path} was opened in another process",
                hint="this is a carmcheck bug: open the registry in the worker process",
            )

    def _stamp(self, when: datetime | None = None) -> str:
        """``when`` (an imported record's time) or the current transaction's time stamp."""
        return _utc_text(when if when is not None else self._tx_time)

    def _q(self, sql: str, params: Sequence[Any] = ()) -> list[Any]:
        import sqlite3

        self._check_process()
        try:
            return self._conn.execute(sql, params).fetchall()
        except sqlite3.Error as exc:
            raise RegistryError(f"cannot read registry {self.path}: {exc}") from exc

    def _ensure_device(self, serial: str) -> None:
        self._conn.execute(
            "INSERT OR IGNORE INTO devices (serial, first_seen) VALUES (?, ?)",
            (serial, self._stamp()),
        )

    def _ids(self, sql: str, key: int) -> list[int]:
        return [int(r[0]) for r in self._q(sql, (key,))]

    def schema_version(self) -> int:
        """The schema version of the open file (equals :data:`SCHEMA_VERSION` once opened)."""
        row = self._q("SELECT max(version) FROM schema_migrations")
        return int(row[0][0] or 0)

    def migrations(self) -> list[tuple[int, str, str]]:
        """The applied migrations: ``(version, applied_at, description)``, oldest first."""
        return [
            (int(r[0]), r[1], r[2])
            for r in self._q(
                "SELECT version, applied_at, description FROM schema_migrations ORDER BY version"
            )
        ]

    # ---- devices ---------------------------------------------------------------------------

    def upsert_device(
        self, serial: str, *, manufacturer: str | None = None, model: str | None = None
    ) -> DeviceRecord:
        """Create the device if new; set manufacturer / model when given (others unchanged)."""
        serial = _serial(serial)
        with self.transaction():
            self._ensure_device(serial)
            self._conn.execute(
                "UPDATE devices SET manufacturer = coalesce(?, manufacturer), "
                "model = coalesce(?, model) WHERE serial = ?",
                (manufacturer, model, serial),
            )
        device = self.device(serial)
        assert device is not None
        return device

    def device(self, serial: str) -> DeviceRecord | None:
        """The device with this serial, or None."""
        rows = self._q("SELECT * FROM devices WHERE serial = ?", (_serial(serial),))
        return DeviceRecord(**dict(rows[0])) if rows else None

    def devices(self) -> list[DeviceRecord]:
        """All devices, by serial."""
        return [DeviceRecord(**dict(r)) for r in self._q("SELECT * FROM devices ORDER BY serial")]

    # ---- acquisitions ----------------------------------------------------------------------

    def add_acquisition(
        self,
        serial: str,
        path: Path | str,
        sha256: str | None = None,
        *,
        view: str | None = None,
        tags: dict | BaseModel | None = None,
        detections: Any = None,
        acquired_at: str | None = None,
        pixel_spacing_mm: float | None = None,
        created_at: datetime | None = None,
    ) -> tuple[int, bool]:
        """Record an image file; the same bytes (same SHA-256) twice change nothing.

        Parameters
        ----------
        serial : str
            DeviceSerialNumber (the device row is created if new).
        path : Path or str
            Where the file was read from (stored as given).
        sha256 : str, optional
            Hex SHA-256 of the file's bytes; computed from ``path`` when omitted.
        view : {"AP", "LAT"}, optional
        tags : dict or BaseModel, optional
            The non-identifying header tags carmcheck keeps (refused if any is a patient key).
        detections : dict, list or BaseModel, optional
            The BB detections, stored as JSON.

        Returns
        -------
        (int, bool)
            The acquisition id and whether it was created (False: already there, untouched).

        Raises
        ------
        RegistryError
            The file is already registered for another serial.
        """
        serial = _serial(serial)
        view = _view(view, optional=True)
        if sha256 is None:
            sha256 = file_sha256(path)
        sha256 = sha256.lower()
        if not re.fullmatch(r"[0-9a-f]{64}", sha256):
            raise ValueError(f"sha256 must be 64 hex digits, not {sha256!r}")
        if tags is not None and not isinstance(tags, (dict, BaseModel)):
            raise TypeError(f"tags must be a dict or a pydantic model, not {type(tags).__name__}")
        tags_json = _dump(tags if tags is not None else {}, "tags")
        det_json = None if detections is None else _dump(detections, "detections")
        with self.transaction():
            row = self._conn.execute(
                "SELECT id, serial FROM acquisitions WHERE sha256 = ?", (sha256,)
            ).fetchone()
            if row is not None:
                if row["serial"] != serial:
                    raise RegistryError(
                        f"file {path} (sha256 {sha256[:12]}...) is already registered for serial "
                        f"{row['serial']}, not {serial}",
                        hint="check the --serial option and the DeviceSerialNumber tag",
                    )
                return int(row["id"]), False
            self._ensure_device(serial)
            cur = self._conn.execute(
                "INSERT INTO acquisitions (serial, path, sha256, view, acquired_at, "
                "pixel_spacing_mm, tags, detections, created_at) VALUES (?,?,?,?,?,?,?,?,?)",
                (
                    serial, str(path), sha256, view, acquired_at, _opt_float(pixel_spacing_mm),
                    tags_json, det_json, self._stamp(created_at),
                ),
            )
            return int(cur.lastrowid), True

    def acquisition(self, acquisition_id: int) -> AcquisitionRecord | None:
        """One acquisition by id, or None."""
        rows = self._q("SELECT * FROM acquisitions WHERE id = ?", (acquisition_id,))
        return _acquisition(rows[0]) if rows else None

    def acquisition_by_sha256(self, sha256: str) -> AcquisitionRecord | None:
        """The acquisition with these bytes, or None."""
        rows = self._q("SELECT * FROM acquisitions WHERE sha256 = ?", (sha256.lower(),))
        return _acquisition(rows[0]) if rows else None

    def acquisitions(self, serial: str, *, view: str | None = None) -> list[AcquisitionRecord]:
        """A serial's acquisitions (optionally of one view), oldest first."""
        serial = _serial(serial)
        if view is None:
            rows = self._q(
                "SELECT * FROM acquisitions WHERE serial = ? ORDER BY created_at, id", (serial,)
            )
        else:
            rows = self._q(
                "SELECT * FROM acquisitions WHERE serial = ? AND view = ? "
                "ORDER BY created_at, id",
                (serial, _view(view)),
            )
        return [_acquisition(r) for r in rows]

    # ---- calibrations ----------------------------------------------------------------------

    def add_calibration(
        self,
        serial: str,
        view: str,
        result: BaseModel | dict,
        *,
        acquisition_ids: Iterable[int],
        phantom_name: str,
        phantom_sha256: str,
        no_baseline: bool = False,
        f_px: float | None = None,
        cx_px: float | None = None,
        cy_px: float | None = None,
        k1: float | None = None,
        k2: float | None = None,
        std_f_px: float | None = None,
        std_cx_px: float | None = None,
        std_cy_px: float | None = None,
        rms_px: float | None = None,
        n_images: int | None = None,
        pixel_spacing_mm: float | None = None,
        f_mm: float | None = None,
        created_at: datetime | None = None,
    ) -> int:
        """Store one view's calibration with links to the acquisitions it used.

        Key columns not passed are read from ``result`` when it follows the per-view JSON
        contract of ``carmcheck calibrate`` (``f_px``, ``cx_px``, ``cy_px``, ``f_mm``,
        ``std: {f_px, cx_px, cy_px}``, ``rms_px``, ``images``, and ``k1`` / ``k2`` or
        ``distortion: {k1, k2}``); ``n_images`` defaults to the number of acquisitions.

        Parameters
        ----------
        serial : str
        view : {"AP", "LAT"}
        result : BaseModel or dict
            Stored whole as JSON (the model's ``model_dump_json()``).
        acquisition_ids : iterable of int
            At least one; each must belong to ``serial``.
        phantom_name, phantom_sha256 : str
            The phantom definition used.
        no_baseline : bool
            ``carmcheck calibrate --no-baseline``: keep the record but do not make it the
            baseline.

        Returns
        -------
        int
            The calibration id.
        """
        serial = _serial(serial)
        view = _view(view)
        acq_ids = sorted({int(a) for a in acquisition_ids})
        if not acq_ids:
            raise ValueError("a calibration needs at least one acquisition id")
        res = _as_dict(result)
        std = res.get("std") if isinstance(res.get("std"), dict) else {}
        dist = res.get("distortion") if isinstance(res.get("distortion"), dict) else {}

        def pick(given: Any, *candidates: Any) -> Any:
            if given is not None:
                return given
            return next((c for c in candidates if c is not None), None)

        values = {
            "f_px": _opt_float(pick(f_px, res.get("f_px"))),
            "cx_px": _opt_float(pick(cx_px, res.get("cx_px"))),
            "cy_px": _opt_float(pick(cy_px, res.get("cy_px"))),
        }
        for key, value in values.items():
            if value is None:
                raise ValueError(f"calibration needs a finite {key} (argument or result[{key!r}])")
        n = pick(n_images, res.get("images") if isinstance(res.get("images"), int) else None,
                 res.get("n_images"))
        payload = _dump(result, "result")
        with self.transaction():
            self._ensure_device(serial)
            self._check_acquisitions(serial, acq_ids)
            cur = self._conn.execute(
                "INSERT INTO calibrations (serial, view, f_px, cx_px, cy_px, k1, k2, std_f_px, "
                "std_cx_px, std_cy_px, rms_px, n_images, pixel_spacing_mm, f_mm, phantom_name, "
                "phantom_sha256, no_baseline, carmcheck_version, created_at, result) "
                "VALUES (?,?,?,?,?,?,?,?,?,?,?,?,?,?,?,?,?,?,?,?)",
                (
                    serial, view, values["f_px"], values["cx_px"], values["cy_px"],
                    _opt_float(pick(k1, res.get("k1"), dist.get("k1"))),
                    _opt_float(pick(k2, res.get("k2"), dist.get("k2"))),
                    _opt_float(pick(std_f_px, std.get("f_px"), res.get("std_f_px"))),
                    _opt_float(pick(std_cx_px, std.get("cx_px"), res.get("std_cx_px"))),
                    _opt_float(pick(std_cy_px, std.get("cy_px"), res.get("std_cy_px"))),
                    _opt_float(pick(rms_px, res.get("rms_px"))),
                    int(n if n is not None else len(acq_ids)),
                    _opt_float(pick(pixel_spacing_mm, res.get("pixel_spacing_mm"))),
                    _opt_float(pick(f_mm, res.get("f_mm"))),
                    str(phantom_name), str(phantom_sha256), int(bool(no_baseline)),
                    _carmcheck_version(), self._stamp(created_at), payload,
                ),
            )
            cal_id = int(cur.lastrowid)
            self._conn.executemany(
                "INSERT INTO calibration_acquisitions (calibration_id, acquisition_id) "
                "VALUES (?, ?)",
                [(cal_id, a) for a in acq_ids],
            )
        return cal_id

    def _check_acquisitions(self, serial: str, acq_ids: Sequence[int]) -> None:
        if not acq_ids:
            return
        marks = ",".join("?" * len(acq_ids))
        rows = self._conn.execute(
            f"SELECT id, serial FROM acquisitions WHERE id IN ({marks})", list(acq_ids)
        ).fetchall()
        found = {int(r["id"]): r["serial"] for r in rows}
        missing = [a for a in acq_ids if a not in found]
        if missing:
            raise ValueError(f"unknown acquisition ids {missing}")
        other = sorted({s for s in found.values() if s != serial})
        if other:
            raise RegistryError(
                f"acquisitions of serial {', '.join(other)} cannot be used for serial {serial}",
                hint="give images of one C-arm per command",
            )

    def calibration(self, calibration_id: int) -> CalibrationRecord | None:
        """One calibration by id, or None."""
        rows = self._q("SELECT * FROM calibrations WHERE id = ?", (calibration_id,))
        return self._calibration(rows[0]) if rows else None

    def calibrations(self, serial: str, *, view: str | None = None) -> list[CalibrationRecord]:
        """A serial's calibrations (optionally of one view), oldest first."""
        serial = _serial(serial)
        sql, params = "SELECT * FROM calibrations WHERE serial = ?", [serial]
        if view is not None:
            sql += " AND view = ?"
            params.append(_view(view))
        rows = self._q(sql + " ORDER BY created_at, id", params)
        return [self._calibration(r) for r in rows]

    def baseline(self, serial: str, view: str) -> CalibrationRecord | None:
        """The current baseline: the latest calibration of serial/view not stored with
        ``no_baseline=True`` (latest by ``created_at``, then by id), or None."""
        rows = self._q(
            "SELECT * FROM calibrations WHERE serial = ? AND view = ? AND no_baseline = 0 "
            "ORDER BY created_at DESC, id DESC LIMIT 1",
            (_serial(serial), _view(view)),
        )
        return self._calibration(rows[0]) if rows else None

    def baselines(self, serial: str) -> dict[str, CalibrationRecord]:
        """The current baseline of each view that has one: ``{"AP": ..., "LAT": ...}``."""
        out = {}
        for view in VIEWS:
            rec = self.baseline(serial, view)
            if rec is not None:
                out[view] = rec
        return out

    def _calibration(self, row: Any) -> CalibrationRecord:
        data = dict(row)
        data["no_baseline"] = bool(data["no_baseline"])
        data["result"] = json.loads(data["result"])
        data["acquisition_ids"] = self._ids(
            "SELECT acquisition_id FROM calibration_acquisitions WHERE calibration_id = ? "
            "ORDER BY acquisition_id",
            data["id"],
        )
        return CalibrationRecord(**data)

    # ---- tolerance studies -----------------------------------------------------------------

    def add_study(
        self,
        serial: str,
        result: BaseModel | dict,
        *,
        verdict: str,
        bound_focal_px: float | None,
        criteria: BaseModel | dict,
        bound_pp_px: float | None = None,
        calibration_ids: Iterable[int] = (),
        created_at: datetime | None = None,
    ) -> int:
        """Store a tolerance study (``carmcheck perturb``).

        Parameters
        ----------
        verdict : str
            E.g. "PASS" / "FAIL".
        bound_focal_px : float or None
            The largest focal-length error (px) that still meets the criteria.
        criteria : dict or BaseModel
            The acceptance criteria used (stored as JSON).
        bound_pp_px : float, optional
            The same for the principal point.
        calibration_ids : iterable of int
            The baseline calibrations the study started from.

        Returns
        -------
        int
            The study id.
        """
        serial = _serial(serial)
        cal_ids = sorted({int(c) for c in calibration_ids})
        payload = _dump(result, "result")
        crit = _dump(criteria, "criteria")
        with self.transaction():
            self._ensure_device(serial)
            cur = self._conn.execute(
                "INSERT INTO studies (serial, verdict, bound_focal_px, bound_pp_px, criteria, "
                "carmcheck_version, created_at, result) VALUES (?,?,?,?,?,?,?,?)",
                (
                    serial, str(verdict), _opt_float(bound_focal_px), _opt_float(bound_pp_px),
                    crit, _carmcheck_version(), self._stamp(created_at), payload,
                ),
            )
            study_id = int(cur.lastrowid)
            self._conn.executemany(
                "INSERT INTO study_calibrations (study_id, calibration_id) VALUES (?, ?)",
                [(study_id, c) for c in cal_ids],
            )
        return study_id

    def study(self, study_id: int) -> StudyRecord | None:
        """One study by id, or None."""
        rows = self._q("SELECT * FROM studies WHERE id = ?", (study_id,))
        return self._study(rows[0]) if rows else None

    def studies(self, serial: str) -> list[StudyRecord]:
        """A serial's tolerance studies, oldest first."""
        rows = self._q(
            "SELECT * FROM studies WHERE serial = ? ORDER BY created_at, id", (_serial(serial),)
        )
        return [self._study(r) for r in rows]

    def latest_study(self, serial: str) -> StudyRecord | None:
        """The serial's most recent tolerance study, or None."""
        rows = self._q(
            "SELECT * FROM studies WHERE serial = ? ORDER BY created_at DESC, id DESC LIMIT 1",
            (_serial(serial),),
        )
        return self._study(rows[0]) if rows else None

    def _study(self, row: Any) -> StudyRecord:
        data = dict(row)
        data["result"] = json.loads(data["result"])
        data["criteria"] = json.loads(data["criteria"])
        data["calibration_ids"] = self._ids(
            "SELECT calibration_id FROM study_calibrations WHERE study_id = ? "
            "ORDER BY calibration_id",
            data["id"],
        )
        return StudyRecord(**data)

    # ---- checks ----------------------------------------------------------------------------

    def add_check(
        self,
        serial: str,
        result: BaseModel | dict,
        *,
        verdict: str,
        rmse_mm: float | None,
        acquisition_ids: Iterable[int] = (),
        calibration_ids: Iterable[int] = (),
        study_id: int | None = None,
        reprojection_px: float | None = None,
        drift_f_px: float | None = None,
        drift_pp_px: float | None = None,
        created_at: datetime | None = None,
    ) -> int:
        """Store a routine check (``carmcheck check``).

        Parameters
        ----------
        verdict : str
            E.g. "PASS" / "FAIL".
        rmse_mm : float or None
            The check's 3D reconstruction RMSE.
        acquisition_ids : iterable of int
            The images checked (each must belong to ``serial``).
        calibration_ids : iterable of int
            The baseline calibrations compared against.
        study_id : int, optional
            The tolerance study whose bounds judged the check.
        reprojection_px, drift_f_px, drift_pp_px : float, optional
            Largest reprojection error, and the largest change of f and of the principal point
            from the baseline over the views (per-view figures belong in ``result``).

        Returns
        -------
        int
            The check id.
        """
        serial = _serial(serial)
        acq_ids = sorted({int(a) for a in acquisition_ids})
        cal_ids = sorted({int(c) for c in calibration_ids})
        payload = _dump(result, "result")
        with self.transaction():
            self._ensure_device(serial)
            self._check_acquisitions(serial, acq_ids)
            cur = self._conn.execute(
                "INSERT INTO checks (serial, verdict, rmse_mm, reprojection_px, drift_f_px, "
                "drift_pp_px, study_id, carmcheck_version, created_at, result) "
                "VALUES (?,?,?,?,?,?,?,?,?,?)",
                (
                    serial, str(verdict), _opt_float(rmse_mm), _opt_float(reprojection_px),
                    _opt_float(drift_f_px), _opt_float(drift_pp_px), study_id,
                    _carmcheck_version(), self._stamp(created_at), payload,
                ),
            )
            check_id = int(cur.lastrowid)
            self._conn.executemany(
                "INSERT INTO check_acquisitions (check_id, acquisition_id) VALUES (?, ?)",
                [(check_id, a) for a in acq_ids],
            )
            self._conn.executemany(
                "INSERT INTO check_calibrations (check_id, calibration_id) VALUES (?, ?)",
                [(check_id, c) for c in cal_ids],
            )
        return check_id

    def check(self, check_id: int) -> CheckRecord | None:
        """One check by id, or None."""
        rows = self._q("SELECT * FROM checks WHERE id = ?", (check_id,))
        return self._check(rows[0]) if rows else None

    def checks(self, serial: str) -> list[CheckRecord]:
        """A serial's checks, oldest first."""
        rows = self._q(
            "SELECT * FROM checks WHERE serial = ? ORDER BY created_at, id", (_serial(serial),)
        )
        return [self._check(r) for r in rows]

    def _check(self, row: Any) -> CheckRecord:
        data = dict(row)
        data["result"] = json.loads(data["result"])
        data["acquisition_ids"] = self._ids(
            "SELECT acquisition_id FROM check_acquisitions WHERE check_id = ? "
            "ORDER BY acquisition_id",
            data["id"],
        )
        data["calibration_ids"] = self._ids(
            "SELECT calibration_id FROM check_calibrations WHERE check_id = ? "
            "ORDER BY calibration_id",
            data["id"],
        )
        return CheckRecord(**data)

    # ---- history and verification ----------------------------------------------------------

    def history(self, serial: str) -> History:
        """A serial's calibrations, studies and checks, oldest first, with each calibration's
        change from the previous one of the same view."""
        serial = _serial(serial)
        cals = self.calibrations(serial)
        current = {v: b.id for v, b in self.baselines(serial).items()}
        previous: dict[str, CalibrationRecord] = {}
        hist_cals = []
        for c in cals:
            prev = previous.get(c.view)
            change = None
            if prev is not None:
                dcx, dcy = c.cx_px - prev.cx_px, c.cy_px - prev.cy_px
                change = CalibrationChange(
                    previous_id=prev.id,
                    days=(c.created_at - prev.created_at).total_seconds() / 86400.0,
                    delta_f_px=c.f_px - prev.f_px,
                    delta_cx_px=dcx,
                    delta_cy_px=dcy,
                    delta_pp_px=math.hypot(dcx, dcy),
                )
            previous[c.view] = c
            hist_cals.append(
                HistoryCalibration(
                    id=c.id, created_at=c.created_at, view=c.view, f_px=c.f_px, cx_px=c.cx_px,
                    cy_px=c.cy_px, std_f_px=c.std_f_px, std_cx_px=c.std_cx_px,
                    std_cy_px=c.std_cy_px, rms_px=c.rms_px, f_mm=c.f_mm, n_images=c.n_images,
                    phantom_name=c.phantom_name, no_baseline=c.no_baseline,
                    is_baseline=current.get(c.view) == c.id,
                    carmcheck_version=c.carmcheck_version, change=change,
                )
            )
        studies = [
            HistoryStudy(
                id=s.id, created_at=s.created_at, verdict=s.verdict,
                bound_focal_px=s.bound_focal_px, bound_pp_px=s.bound_pp_px,
            )
            for s in self.studies(serial)
        ]
        checks = [
            HistoryCheck(
                id=k.id, created_at=k.created_at, verdict=k.verdict, rmse_mm=k.rmse_mm,
                reprojection_px=k.reprojection_px, drift_f_px=k.drift_f_px,
                drift_pp_px=k.drift_pp_px,
            )
            for k in self.checks(serial)
        ]
        return History(
            serial=serial, registry=str(self.path), device=self.device(serial),
            calibrations=hist_cals, studies=studies, checks=checks,
        )

    def verify(self) -> list[str]:
        """Check the file and the records' invariants; returns the problems (empty = sound).

        ``PRAGMA integrity_check`` and ``foreign_key_check``, and every calibration linked to at
        least one acquisition (a calibration is never stored without its join rows).
        """
        problems = [
            f"integrity_check: {r[0]}"
            for r in self._q("PRAGMA integrity_check")
            if r[0] != "ok"
        ]
        problems += [
            f"foreign_key_check: {r[0]} row {r[1]} -> {r[2]}"
            for r in self._q("PRAGMA foreign_key_check")
        ]
        problems += [
            f"calibration {r[0]} has no acquisitions"
            for r in self._q(
                "SELECT id FROM calibrations WHERE id NOT IN "
                "(SELECT calibration_id FROM calibration_acquisitions)"
            )
        ]
        return problems

    def counts(self) -> dict[str, int]:
        """Row count of every table (for tests, diagnostics and backups)."""
        names = [
            r[0]
            for r in self._q(
                "SELECT name FROM sqlite_master WHERE type = 'table' AND name NOT LIKE 'sqlite_%' "
                "ORDER BY name"
            )
        ]
        return {n: int(self._q(f'SELECT count(*) FROM "{n}"')[0][0]) for n in names}


def _acquisition(row: Any) -> AcquisitionRecord:
    data = dict(row)
    data["tags"] = json.loads(data["tags"]) if data["tags"] else {}
    data["detections"] = json.loads(data["detections"]) if data["detections"] else None
    return AcquisitionRecord(**data)


def _rollback(conn: Any) -> None:
    import sqlite3

    try:
        conn.execute("ROLLBACK")
    except sqlite3.Error:  # the transaction may already be gone (e.g. after a disk error)
        pass


def _uri_path(path: Path) -> str:
    from urllib.parse import quote

    text = path.absolute().as_posix()
    if not text.startswith("/"):  # Windows: file:/C:/dir/registry.sqlite
        text = "/" + text
    return quote(text, safe="/:")
