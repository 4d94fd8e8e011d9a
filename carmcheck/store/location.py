"""Where the registry lives: ``--db`` / ``CARMCHECK_DB`` as a SQLite file or a PostgreSQL URL.

``--db`` beats ``$CARMCHECK_DB`` beats the platform default file. A value is a PostgreSQL registry
when it starts with ``postgresql://`` (or ``postgres://``, ``postgresql+psycopg://``), a SQLite
registry when it is a path or a ``sqlite:///PATH`` URL (three slashes and a relative path, four
for an absolute one, as in SQLAlchemy). A password in a URL is never shown: every message uses
:attr:`Location.display` (``postgresql://user:***@host:5432/db``), and :func:`scrub` takes it out of
any text a driver hands back. Stdlib only: resolving a location loads no database library.
"""

from __future__ import annotations

import os
from dataclasses import dataclass, field, replace
from pathlib import Path
from urllib.parse import quote, unquote, urlsplit

from carmcheck.errors import RegistryError

__all__ = [
    "ENV_VAR",
    "DEFAULT_FILENAME",
    "Location",
    "resolve_location",
    "resolve_db_path",
    "default_db_path",
    "is_url",
]

ENV_VAR = "CARMCHECK_DB"
DEFAULT_FILENAME = "registry.sqlite"
_PG_SCHEMES = {"postgresql", "postgres", "postgresql+psycopg"}
_HINT_URL = (
    "give a file path, sqlite:///PATH or postgresql://USER@HOST:PORT/DBNAME in --db or "
    f"{ENV_VAR}"
)
#: passwords shorter than this are not searched for in messages (they would match anything)
_MIN_SCRUB = 3


@dataclass(frozen=True)
class Location:
    """A resolved registry location.

    Attributes
    ----------
    backend : {"sqlite", "postgresql"}
    path : Path or None
        The SQLite file (None for PostgreSQL).
    display : str
        What messages show: the file path, or the URL with the password as ``***``.
    """

    backend: str
    path: Path | None = None
    display: str = ""
    user: str | None = None
    host: str | None = None
    port: int | None = None
    database: str | None = None
    query: dict[str, str] = field(default_factory=dict)
    password: str | None = field(default=None, repr=False)

    @property
    def is_sqlite(self) -> bool:
        return self.backend == "sqlite"

    def scrub(self, text: str) -> str:
        """``text`` with this location's password (plain or URL-encoded) replaced by ``***``."""
        pw = self.password
        if not pw or len(pw) < _MIN_SCRUB:
            return text
        for form in {pw, quote(pw, safe=""), quote(pw)}:
            text = text.replace(form, "***")
        return text

    def migrate_command(self) -> str:
        """The command line that upgrades this registry (for hints)."""
        import shlex

        return f"carmcheck registry migrate --db {shlex.quote(self.display)}"


def is_url(value: str) -> bool:
    """True when ``value`` is written as a URL (``scheme://...``) rather than a file path."""
    head, sep, _ = value.partition("://")
    return bool(sep) and head.replace("+", "").isalnum()


def default_db_path() -> Path:
    """The platform user-data location: ``user_data_dir("carmcheck") / "registry.sqlite"``."""
    from platformdirs import user_data_dir

    return Path(user_data_dir("carmcheck", appauthor=False)) / DEFAULT_FILENAME


def resolve_location(db: Path | str | None = None) -> Location:
    """The registry ``--db`` (or ``$CARMCHECK_DB``, or the default file) names.

    Raises
    ------
    RegistryError
        An unsupported or malformed URL.
    """
    if db is not None and str(db).strip():
        value = str(db).strip()
    else:
        value = os.environ.get(ENV_VAR, "").strip()
    if not value:
        path = default_db_path()
        return Location("sqlite", path=path, display=str(path))
    if isinstance(db, Path) or not is_url(value):
        path = Path(value).expanduser()
        return Location("sqlite", path=path, display=str(path))
    scheme = value.partition("://")[0].lower()
    if scheme == "sqlite":
        return _sqlite_url(value)
    if scheme in _PG_SCHEMES:
        return _postgres_url(value)
    raise RegistryError(f"unsupported registry URL scheme {scheme!r}", hint=_HINT_URL)


def resolve_db_path(db: Path | str | None = None) -> Path:
    """The SQLite file of the registry (``--db`` > ``$CARMCHECK_DB`` > default; ``~`` expanded).

    Raises
    ------
    RegistryError
        The location is a PostgreSQL URL (use :func:`resolve_location`).
    """
    loc = resolve_location(db)
    if loc.path is None:
        raise RegistryError(f"registry {loc.display} is a PostgreSQL database, not a file")
    return loc.path


def _sqlite_url(value: str) -> Location:
    rest = value.split("://", 1)[1]
    if not rest.startswith("/") or rest == "/":
        raise RegistryError(
            f"registry URL {value!r} names no file (an in-memory registry would keep nothing)",
            hint="write sqlite:///relative/path or sqlite:////absolute/path",
        )
    path = Path(unquote(rest[1:].split("?", 1)[0])).expanduser()
    return Location("sqlite", path=path, display=str(path))


def _postgres_url(value: str) -> Location:
    try:
        parts = urlsplit(value)
        port = parts.port
    except ValueError as exc:
        raise RegistryError(f"registry URL is malformed: {exc}", hint=_HINT_URL) from None
    query = {}
    shown_query = []
    for item in filter(None, parts.query.split("&")):
        key, _, val = item.partition("=")
        query[unquote(key)] = unquote(val)
        shown_query.append(f"{key}=***" if unquote(key) == "password" else item)
    password = unquote(parts.password) if parts.password is not None else query.get("password")
    user = unquote(parts.username) if parts.username else None
    database = unquote(parts.path.lstrip("/")) or None
    netloc = ""
    if user is not None:
        netloc = quote(user, safe="") + (":***" if parts.password is not None else "") + "@"
    host = parts.hostname or ""
    netloc += f"[{host}]" if ":" in host else host
    if port is not None:
        netloc += f":{port}"
    display = f"postgresql://{netloc}/{quote(database or '', safe='')}"
    if shown_query:
        display += "?" + "&".join(shown_query)
    loc = Location(
        "postgresql", display=display, user=user, host=parts.hostname, port=port,
        database=database, query=query, password=password,
    )
    return replace(loc, display=loc.scrub(display))
