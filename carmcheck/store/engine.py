"""SQLAlchemy engines for the two backends, and what a driver error means.

SQLite (stdlib ``sqlite3``): the connection is opened by carmcheck (a ``file:`` URI with
``mode=ro`` / ``rwc`` / ``immutable``), in driver autocommit, so that carmcheck emits the BEGIN
itself: ``BEGIN IMMEDIATE`` for a write transaction (writers queue on the lock instead of failing
when a read would have to upgrade), plain ``BEGIN`` for a snapshot, nothing for a single read.
Every connection gets ``busy_timeout`` and ``foreign_keys = ON``; the opener sets WAL and
``synchronous = FULL``.

PostgreSQL (psycopg 3): writers take a transaction-scoped advisory lock (one key per schema),
so that they queue exactly as on SQLite and two writers can never race on the same acquisition
or device; readers do not take it. A read-only registry connects with
``default_transaction_read_only=on``, so even a carmcheck bug cannot write through it.
"""

from __future__ import annotations

import sqlite3
from typing import Any

import sqlalchemy as sa
from sqlalchemy import event
from sqlalchemy.pool import NullPool

from carmcheck.store.location import Location

__all__ = ["BUSY_TIMEOUT_S", "BUSY_RETRIES", "RECONNECT_S", "WRITE_LOCK_SQL", "sqlite_engine",
           "postgres_engine", "driver_message", "is_busy", "is_disconnect"]

#: how long a writer waits for another one before giving up (SQLite's busy handler, PostgreSQL's
#: lock_timeout on the advisory lock)
BUSY_TIMEOUT_S = 30.0
#: then this many further attempts with exponential backoff
BUSY_RETRIES = 5
#: how long a command that lost its server between two uses of the registry (a restart) tries
#: to connect again before it gives up
RECONNECT_S = 20.0
#: the writers' lock on PostgreSQL: 0x43415243 ("CARC") and the schema
WRITE_LOCK_SQL = "SELECT pg_advisory_xact_lock(1128354371, hashtext(current_schema()))"
CONNECT_TIMEOUT_S = 10


def sqlite_engine(uri: str) -> sa.Engine:
    """An engine whose connections open ``uri`` (a ``file:`` URI) with the registry's settings."""
    from carmcheck.store import engine as this  # read the module's settings at connect time

    def connect() -> sqlite3.Connection:
        return sqlite3.connect(uri, uri=True, timeout=this.BUSY_TIMEOUT_S, isolation_level=None,
                               check_same_thread=False)

    eng = sa.create_engine("sqlite://", creator=connect, poolclass=NullPool, hide_parameters=True)

    @event.listens_for(eng, "connect")
    def _settings(dbapi_conn: Any, _record: Any) -> None:
        cur = dbapi_conn.cursor()
        cur.execute(f"PRAGMA busy_timeout = {int(this.BUSY_TIMEOUT_S * 1000)}")
        cur.execute("PRAGMA foreign_keys = ON")
        cur.close()

    @event.listens_for(eng, "begin")
    def _begin(conn: Any) -> None:
        mode = conn.info.get("begin")
        if mode == "write":
            conn.exec_driver_sql("BEGIN IMMEDIATE")
        elif mode == "snapshot":
            conn.exec_driver_sql("BEGIN")

    return eng


def postgres_engine(loc: Location, *, readonly: bool) -> sa.Engine:
    """An engine for ``loc`` (psycopg 3), one connection at a time."""
    query = {k: v for k, v in loc.query.items() if k != "password"}
    options = query.pop("options", "")
    if readonly:
        options = (options + " -c default_transaction_read_only=on").strip()
    connect_args: dict[str, Any] = {"application_name": "carmcheck"}
    if "connect_timeout" not in query:
        connect_args["connect_timeout"] = CONNECT_TIMEOUT_S
    if options:
        connect_args["options"] = options
    url = sa.engine.URL.create(
        "postgresql+psycopg", username=loc.user, password=loc.password, host=loc.host,
        port=loc.port, database=loc.database, query=query,
    )
    return sa.create_engine(url, poolclass=NullPool, hide_parameters=True,
                            connect_args=connect_args)


def _orig(exc: BaseException) -> BaseException:
    return getattr(exc, "orig", None) or exc


def driver_message(exc: BaseException, loc: Location) -> str:
    """The driver's own words (not SQLAlchemy's wrapping), on one line, without the password."""
    text = str(_orig(exc)).strip() or type(_orig(exc)).__name__
    return loc.scrub(" ".join(text.split()))


def is_busy(exc: BaseException) -> bool:
    """Another writer held the lock longer than the busy timeout."""
    orig = _orig(exc)
    if getattr(orig, "sqlstate", None) == "55P03":  # lock_not_available (lock_timeout)
        return True
    if isinstance(orig, sqlite3.OperationalError):
        text = str(orig).lower()
        return "locked" in text or "busy" in text
    return False


def is_disconnect(exc: BaseException) -> bool:
    """The server went away or cannot be reached (restart, network): the connection is gone,
    not the data."""
    if isinstance(exc, sa.exc.DBAPIError) and exc.connection_invalidated:
        return True
    orig = _orig(exc)
    state = getattr(orig, "sqlstate", None)
    if state is None:
        # psycopg: an OperationalError the server did not send (no SQLSTATE) is libpq's own:
        # the connection failed or broke
        return type(orig).__module__.startswith("psycopg") and type(orig).__name__ == \
            "OperationalError"
    return state.startswith("08") or state in ("57P01", "57P02", "57P03")
