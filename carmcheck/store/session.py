"""An open registry connection: opening and refusing, migrating, transactions, reads.

:class:`RegistrySession` is the base of :class:`carmcheck.store.registry.Registry`; the record
API lives in the modules named after what they store. It holds one SQLAlchemy connection for its
lifetime. Reads need no transaction (each read call ends its own); every write runs inside
:meth:`RegistrySession.transaction`, which takes the write lock up front on both backends.
"""

from __future__ import annotations

import contextlib
import os
import random
import time
from collections.abc import Iterator
from datetime import datetime, timezone
from pathlib import Path
from typing import Any
from urllib.parse import quote

import sqlalchemy as sa

from carmcheck.errors import RegistryError
from carmcheck.store import engine
from carmcheck.store.engine import driver_message, is_disconnect, postgres_engine, sqlite_engine
from carmcheck.store.location import ENV_VAR, Location, resolve_location
from carmcheck.store.migrate import SCHEMA_VERSION, read_version, upgrade
from carmcheck.store.schema import ADDED_IN, schema_migrations
from carmcheck.store.values import as_utc, utc_text

_HINT_PATH = f"pass --db PATH or set {ENV_VAR} to a writable file"
#: connections a forked child inherited and must never close
_FORKED_COPIES: list[Any] = []


class RegistrySession:
    """Connection lifetime, transactions and reads; see :class:`~carmcheck.store.registry.Registry`.

    Attributes
    ----------
    location : Location
    path : Path or str
        The SQLite file, or (PostgreSQL) the URL as shown, password masked.
    readonly : bool
    backend : {"sqlite", "postgresql"}
    """

    def __init__(self, eng: Any, conn: Any, location: Location, *, readonly: bool) -> None:
        self._engine = eng
        self._conn = conn
        self.location = location
        self.path: Path | str = location.path if location.path is not None else location.display
        self.readonly = readonly
        self.backend = location.backend
        self.journal_mode: str | None = None
        #: the version of the file as opened (below SCHEMA_VERSION only when read-only), and the
        #: version it had before this open migrated it
        self._version = SCHEMA_VERSION
        self.migrated_from: int | None = None
        self._depth = 0
        self._read_depth = 0
        self._pid = os.getpid()
        #: the time stamp of every row written in the current transaction (taken at BEGIN)
        self._tx_time: datetime | None = None
        #: the serials whose device row the current transaction has made sure of
        self._tx_devices: set[str] = set()

    # ---- opening ---------------------------------------------------------------------------

    @classmethod
    def open(cls, db: Path | str | None = None, *, readonly: bool = False) -> Any:
        """Open (and if needed create and migrate) the registry.

        Parameters
        ----------
        db : Path or str, optional
            The ``--db`` value: a file path, ``sqlite:///PATH`` or ``postgresql://...``; ``None``
            means ``$CARMCHECK_DB`` or the platform default file.
        readonly : bool
            Open for reading only: never creates, migrates or writes anything. An older schema
            is read as it is (what it lacks reads as empty).

        Raises
        ------
        RegistryError
            The path cannot be created or written (``cannot open registry <path>: <reason>``),
            the server cannot be reached, the database is not a carmcheck registry, has a newer
            schema than this carmcheck, or (read-only) does not exist or is empty. Nothing is
            changed in any of these cases.
        """
        loc = resolve_location(db)
        if loc.is_sqlite:
            try:
                return cls._open_sqlite(loc, readonly=readonly)
            except OSError as exc:  # e.g. a parent directory that cannot be searched
                reason = exc.strerror or str(exc)
                raise RegistryError(f"cannot open registry {loc.path}: {reason}",
                                    hint=_HINT_PATH) from exc
        return cls._open_postgres(loc, readonly=readonly)

    @classmethod
    def _open_sqlite(cls, loc: Location, *, readonly: bool) -> Any:
        path = loc.path
        assert path is not None
        if path.is_dir():
            raise RegistryError(f"cannot open registry {path}: it is a directory", hint=_HINT_PATH)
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
            _check_writable(path)
            uri = "file:" + _uri_path(path) + "?mode=rwc"
        try:
            return cls._connect_sqlite(loc, uri, readonly=readonly)
        except RegistryError as exc:
            cause = getattr(exc.__cause__, "orig", exc.__cause__)
            text = str(cause)
            if not (readonly and isinstance(exc.__cause__, sa.exc.OperationalError)
                    and ("readonly" in text or "unable to open" in text)):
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
        return cls._connect_sqlite(loc, uri + "&immutable=1", readonly=True)

    @classmethod
    def _connect_sqlite(cls, loc: Location, uri: str, *, readonly: bool) -> Any:
        eng = sqlite_engine(uri)
        try:
            conn = eng.connect()
        except sa.exc.DBAPIError as exc:
            eng.dispose()
            raise RegistryError(f"cannot open registry {loc.path}: {exc.orig}",
                                hint=_HINT_PATH) from exc
        return cls._start(eng, conn, loc, readonly=readonly)

    @classmethod
    def _open_postgres(cls, loc: Location, *, readonly: bool) -> Any:
        try:
            import psycopg  # noqa: F401 - the driver; say so plainly when it is missing
        except ImportError as exc:
            raise RegistryError(
                f"cannot open registry {loc.display}: the PostgreSQL driver psycopg is not "
                "installed", hint="pip install 'psycopg[binary]'",
            ) from exc
        eng = postgres_engine(loc, readonly=readonly)
        try:
            conn = eng.connect()
        except sa.exc.DBAPIError as exc:
            eng.dispose()
            raise RegistryError(
                f"cannot connect to registry {loc.display}: {driver_message(exc, loc)}",
                hint=f"check that the server runs and the URL in --db / {ENV_VAR}; keep the "
                "password in ~/.pgpass or PGPASSWORD rather than in the URL",
            ) from None
        return cls._start(eng, conn, loc, readonly=readonly)

    @classmethod
    def _start(cls, eng: Any, conn: Any, loc: Location, *, readonly: bool) -> Any:
        reg = cls(eng, conn, loc, readonly=readonly)
        try:
            reg._setup()
        except BaseException:
            reg.close()
            raise
        return reg

    def _setup(self) -> None:
        loc = self.location
        try:
            version = read_version(self._conn, loc.display)
            self._end_read()
        except sa.exc.DBAPIError as exc:
            text = driver_message(exc, loc)
            if loc.is_sqlite and ("not a database" in text or "malformed" in text):
                raise RegistryError(
                    f"registry {loc.path} is not an SQLite database or is damaged ({text})",
                    hint="point --db at a carmcheck registry, or restore it from a backup",
                ) from exc
            raise RegistryError(f"cannot open registry {loc.display}: {text}") from exc
        if version > SCHEMA_VERSION:
            raise RegistryError(
                f"registry {loc.display} has schema version {version}, newer than this "
                f"carmcheck ({SCHEMA_VERSION})",
                hint="upgrade carmcheck",
            )
        self._version = version
        if self.readonly:
            if version == 0:
                raise RegistryError(
                    f"registry {loc.display} is empty and cannot be set up read-only",
                    hint=f"run '{loc.migrate_command()}' (or any writing command) once",
                )
            return
        try:
            if loc.is_sqlite:
                self._retry_busy(self._set_journal_mode)
                self._conn.exec_driver_sql("PRAGMA synchronous = FULL")
                self._end_read()
        except sa.exc.DBAPIError as exc:
            raise RegistryError(
                f"cannot open registry {loc.display}: {driver_message(exc, loc)}") from exc
        if version < SCHEMA_VERSION:
            self._migrate()

    def _set_journal_mode(self) -> None:
        mode = self._conn.exec_driver_sql("PRAGMA journal_mode = WAL").scalar()
        self._end_read()
        self.journal_mode = str(mode).lower()

    def _migrate(self) -> None:
        with self.transaction():
            # another process may have migrated while we waited for the write lock
            version = read_version(self._conn, self.location.display)
            if version > SCHEMA_VERSION:  # pragma: no cover - raced with a newer carmcheck
                raise RegistryError(
                    f"registry {self.location.display} has schema version {version}, newer "
                    f"than this carmcheck ({SCHEMA_VERSION})",
                    hint="upgrade carmcheck",
                )
            if version < SCHEMA_VERSION:
                upgrade(self._conn, version=version, stamp=self._tx_time)
                self.migrated_from = version
        self._version = SCHEMA_VERSION

    # ---- lifetime --------------------------------------------------------------------------

    def close(self) -> None:
        """Close the connection (idempotent; a forked child only drops its copy)."""
        if self._conn is not None:
            if os.getpid() == self._pid:
                with contextlib.suppress(Exception):  # a dead server cannot be told goodbye
                    self._conn.close()
                self._engine.dispose()
            else:  # kept alive: finalising the copy would end the parent's server session
                _FORKED_COPIES.append((self._conn, self._engine))
            self._conn = None

    def __enter__(self) -> Any:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    def __repr__(self) -> str:
        return f"Registry({str(self.path)!r}, readonly={self.readonly})"

    # ---- transactions ----------------------------------------------------------------------

    def _retry_busy(self, fn: Any, *, what: str = "lock") -> Any:
        """Run ``fn``; when another writer holds the lock past the timeout, back off and retry."""
        delay, attempts = 0.05, engine.BUSY_RETRIES + 1
        for attempt in range(attempts):
            try:
                return fn()
            except sa.exc.DBAPIError as exc:
                if not engine.is_busy(exc):
                    raise
                with contextlib.suppress(sa.exc.DBAPIError):
                    self._conn.rollback()
                if attempt == attempts - 1:
                    raise RegistryError(
                        f"registry {self.location.display} is busy: another process has held "
                        f"the {what} too long ({driver_message(exc, self.location)})",
                        hint="try again when the other carmcheck has finished",
                    ) from exc
                time.sleep(delay * (1 + random.random()))
                delay = min(delay * 2, 2.0)
        raise AssertionError("unreachable")  # pragma: no cover

    def _begin_write(self) -> Any:
        """Begin the outermost write transaction holding the write lock; returns it."""
        conn = self._conn

        def begin() -> Any:
            if conn.in_transaction():  # a read's implicit transaction
                conn.rollback()
            if self.location.is_sqlite:
                conn.info["begin"] = "write"
                try:
                    tx = conn.begin()
                finally:
                    conn.info["begin"] = None
                self._tx_time = datetime.now(timezone.utc)
                return tx
            tx = conn.begin()
            try:
                conn.exec_driver_sql(
                    f"SET LOCAL lock_timeout = '{int(engine.BUSY_TIMEOUT_S * 1000)}ms'")
                conn.exec_driver_sql(engine.WRITE_LOCK_SQL)
                # the server's clock, read once the lock is held: time stamps follow the order
                # of the writes whichever workstation made them
                self._tx_time = conn.exec_driver_sql("SELECT clock_timestamp()").scalar()
            except BaseException:
                tx.rollback()
                raise
            return tx

        return self._reconnecting(lambda: self._retry_busy(begin, what="write lock"))

    def _reconnecting(self, fn: Any) -> Any:
        """Run ``fn`` (which starts from no transaction); when the server went away since the
        last use (a restart, say), connect again and retry for up to ``RECONNECT_S``: nothing of
        this command is in flight, so it can wait for the server rather than fail."""
        deadline = time.monotonic() + engine.RECONNECT_S
        while True:
            try:
                return fn()
            except sa.exc.DBAPIError as exc:
                if not is_disconnect(exc) or time.monotonic() > deadline:
                    raise
                _rollback(self._conn)  # a broken connection is replaced on its next use
                time.sleep(0.25)

    @contextlib.contextmanager
    def transaction(self) -> Iterator[Any]:
        """One atomic unit of writes: it lands whole or not at all.

        The write lock is taken up front (SQLite ``BEGIN IMMEDIATE``, PostgreSQL an advisory
        lock), so concurrent writers queue (for up to ``BUSY_TIMEOUT_S``, then retried with
        backoff) instead of failing or racing. Nested calls become savepoints: an exception
        inside undoes the inner block only if the caller catches it. Database errors raised
        inside become :class:`RegistryError`; a connection lost on the way says whether the
        result may have been stored. (The API's own write methods join an open transaction
        without a savepoint: :meth:`_writing`.)
        """
        if self.readonly:
            raise RegistryError(
                f"registry {self.location.display} was opened read-only",
                hint="this is a carmcheck bug",
            )
        self._check_process()
        conn = self._conn
        if self._depth:
            savepoint = conn.begin_nested()
            self._depth += 1
            try:
                yield self
            except BaseException:
                if savepoint.is_active:
                    savepoint.rollback()
                self._tx_devices.clear()  # a device row made inside is gone again
                raise
            else:
                savepoint.commit()
            finally:
                self._depth -= 1
            return

        try:
            tx = self._begin_write()
        except sa.exc.DBAPIError as exc:
            raise self._write_error(exc, committing=False) from None
        self._depth = 1
        committing = False
        try:
            yield self
            committing = True
            tx.commit()
        except sa.exc.DBAPIError as exc:
            _rollback(conn)
            raise self._write_error(exc, committing=committing) from (
                None if is_disconnect(exc) else exc)
        except BaseException:
            _rollback(conn)
            raise
        finally:
            self._depth = 0
            self._tx_time = None
            self._tx_devices.clear()

    @contextlib.contextmanager
    def _writing(self) -> Iterator[Any]:
        """The writes of one API call: its own transaction, or part of the caller's.

        Inside the caller's transaction it takes no savepoint (two round trips per call on a
        server): every API call checks its arguments before its first write, so one that fails
        has written nothing, and a database error aborts the caller's transaction anyway.
        """
        if self._depth:
            self._check_process()
            yield self
        else:
            with self.transaction():
                yield self

    def _write_error(self, exc: BaseException, *, committing: bool) -> RegistryError:
        loc = self.location
        text = driver_message(exc, loc)
        if is_disconnect(exc):
            if committing:
                hint = ("the server may have stored the result before the connection broke: "
                        "look with 'carmcheck history' before running the command again")
            else:
                hint = "nothing of this command was stored; run it again once the server is back"
            return RegistryError(f"lost the connection to registry {loc.display} ({text})",
                                 hint=hint)
        return RegistryError(f"cannot write registry {loc.display}: {text}")

    @contextlib.contextmanager
    def _snapshot(self) -> Iterator[None]:
        """Reads that see one consistent state of the registry (for export)."""
        conn = self._conn
        if self._depth:
            yield
            return
        self._end_read()
        if self.location.is_sqlite:
            conn.info["begin"] = "snapshot"
            try:
                tx = conn.begin()
            finally:
                conn.info["begin"] = None
        else:
            tx = conn.begin()
            conn.exec_driver_sql("SET TRANSACTION ISOLATION LEVEL REPEATABLE READ, READ ONLY")
        self._read_depth += 1
        try:
            yield
        finally:
            self._read_depth -= 1
            _rollback(conn, tx)

    @contextlib.contextmanager
    def _reading(self) -> Iterator[None]:
        """Group the reads of one call: on PostgreSQL one transaction, ended at the end."""
        self._read_depth += 1
        try:
            yield
        finally:
            self._read_depth -= 1
            if not self._read_depth and not self._depth:
                self._end_read()

    # ---- small helpers ---------------------------------------------------------------------

    def _check_process(self) -> None:
        # connections must not be used across fork(); a worker process opens its own
        if os.getpid() != self._pid:
            raise RegistryError(
                f"registry {self.location.display} was opened in another process",
                hint="this is a carmcheck bug: open the registry in the worker process",
            )

    def _stamp(self, when: datetime | None = None) -> datetime:
        """``when`` (an imported record's time) or the current transaction's time stamp."""
        return as_utc(when if when is not None else (self._tx_time or datetime.now(timezone.utc)))

    def _end_read(self) -> None:
        if self._conn is not None and self._conn.in_transaction() and not self._depth:
            _rollback(self._conn)

    def _q(self, stmt: Any) -> list[Any]:
        """Rows (as mappings) of a SELECT; outside a transaction the read ends its own."""
        self._check_process()
        if isinstance(stmt, str):
            stmt = sa.text(stmt)

        def read() -> list[Any]:
            return self._conn.execute(stmt).mappings().all()

        try:
            if self._depth or self._read_depth:
                rows = read()  # inside a transaction: a lost connection ends it
            else:
                rows = self._reconnecting(read)  # a read of its own is read again
        except sa.exc.DBAPIError as exc:
            if self._depth:
                raise  # transaction() reports it
            _rollback(self._conn)
            raise RegistryError(
                f"cannot read registry {self.location.display}: "
                f"{driver_message(exc, self.location)}") from exc
        if not self._read_depth and not self._depth:
            self._end_read()
        return rows

    def _x(self, stmt: Any, params: Any = None) -> Any:
        """Execute a write inside the current transaction."""
        assert self._depth, "writes run inside transaction()"
        return self._conn.execute(stmt, params) if params is not None else self._conn.execute(stmt)

    def _links(self, table: Any, key: str, other: str, keys: list[int]) -> dict[int, list[int]]:
        """``{k: [other ids, in order]}`` of a link table for the rows ``keys``, in one query."""
        out: dict[int, list[int]] = {int(k): [] for k in keys}
        if out:
            rows = self._q(sa.select(table.c[key], table.c[other])
                           .where(table.c[key].in_(list(out)))
                           .order_by(table.c[key], table.c[other]))
            for r in rows:
                out[int(r[key])].append(int(r[other]))
        return out

    def _insert_links(self, table: Any, key: str, value: int, other: str,
                      ids: list[int]) -> None:
        """The rows of a link table joining ``key = value`` to each of ``ids``."""
        if ids:
            self._x(table.insert(), [{key: value, other: i} for i in ids])

    def _require_ids(self, table: Any, ids: list[int], what: str) -> None:
        """Every id is a row of ``table`` (checked before anything is written)."""
        if ids:
            found = {int(r["id"]) for r in self._q(
                sa.select(table.c.id).where(table.c.id.in_(ids)))}
            missing = [i for i in ids if i not in found]
            if missing:
                raise ValueError(f"unknown {what} ids {missing}")

    def schema_version(self) -> int:
        """The schema version of the open registry (:data:`SCHEMA_VERSION` unless read-only)."""
        rows = self._q("SELECT max(version) AS v FROM schema_migrations")
        return int(rows[0]["v"] or 0)

    def migrations(self) -> list[tuple[int, str, str]]:
        """The applied migrations: ``(version, applied_at, description)``, oldest first."""
        t = schema_migrations
        rows = self._q(sa.select(t).order_by(t.c.version))
        return [(int(r["version"]), utc_text(r["applied_at"]), r["description"]) for r in rows]

    def _has(self, table: str) -> bool:
        """Whether the schema as opened has ``table`` (an older one read as it is may not)."""
        return not any(table in tables for v, (tables, _) in ADDED_IN.items() if v > self._version)

    def _columns(self, table: Any) -> list[Any]:
        """The columns of ``table`` the schema as opened has."""
        missing = {c for v, (_, cols) in ADDED_IN.items() if v > self._version
                   for c in cols.get(table.name, ())}
        return [c for c in table.columns if c.name not in missing]

    @property
    def outdated(self) -> bool:
        """Opened read-only with a schema older than this carmcheck's (read as it is)."""
        return self._version < SCHEMA_VERSION


def _rollback(conn: Any, tx: Any = None) -> None:
    try:
        if tx is not None:
            tx.rollback()
        elif conn.in_transaction():
            conn.rollback()
    except sa.exc.DBAPIError:  # the transaction may already be gone (e.g. a lost connection)
        pass


def _check_writable(path: Path) -> None:
    parent = path.parent
    try:
        parent.mkdir(parents=True, exist_ok=True)
    except FileExistsError as exc:
        raise RegistryError(
            f"cannot open registry {path}: {parent} exists and is not a directory",
            hint=_HINT_PATH,
        ) from exc
    except OSError as exc:
        reason = exc.strerror or str(exc)
        raise RegistryError(
            f"cannot open registry {path}: cannot create directory {parent}: {reason}",
            hint=_HINT_PATH,
        ) from exc
    if path.exists() and not os.access(path, os.W_OK):
        raise RegistryError(f"cannot open registry {path}: the file is read-only",
                            hint=_HINT_PATH)
    if not os.access(parent, os.W_OK | os.X_OK):
        # SQLite needs the directory too (journal, -wal and -shm files)
        raise RegistryError(
            f"cannot open registry {path}: directory {parent} is not writable", hint=_HINT_PATH)


def _uri_path(path: Path) -> str:
    text = path.absolute().as_posix()
    if not text.startswith("/"):  # Windows: file:/C:/dir/registry.sqlite
        text = "/" + text
    return quote(text, safe="/:")
