"""The node's spool folder: every file the node keeps, written so that a crash loses nothing.

Layout below ``--spool DIR`` (names carry the serial, the acquisition date and the SOP instance
UID from the header, never a patient identifier)::

    .lock                                     held by the node using the spool (one at a time)
    tmp/                                      partial writes; emptied when the node starts
    images/<serial>/<YYYYMMDD>/<SOPInstanceUID>.dcm     every instance received
    rejected/<serial>/<YYYYMMDD>/<SOPInstanceUID>.dcm   instances that could not be read,
    rejected/<serial>/<YYYYMMDD>/<SOPInstanceUID>.dcm.reason.txt   and why
    cases/<serial>/<case>.json                what became of each pair or lone image
    results/<serial>/<case>.json              the result document (and <case>.html for a check)

Durable writes: a temporary file in ``tmp/`` is written, fsynced, renamed into place and the
directory fsynced (new directories too, up to the spool), so a file is either whole in its place
or not there at all, also after a power cut. ``tmp/`` lives in the spool, on the same file
system, so the rename is atomic.
"""

from __future__ import annotations

import contextlib
import hashlib
import json
import os
import re
import tempfile
import threading
from pathlib import Path
from typing import Any

__all__ = ["Spool", "safe_name", "safe_uid", "date_dir", "write_durable", "fsync_dir"]

_UNSAFE = re.compile(r"[^A-Za-z0-9._-]")
_UID = re.compile(r"[0-9]+(\.[0-9]+)*")


def safe_name(text: str | None, *, empty: str = "no-serial") -> str:
    """A header value as one path component: letters, digits, ``. _ -`` only, at most 64 long."""
    s = _UNSAFE.sub("_", (text or "").strip())[:64].lstrip(".")
    return s or empty


def safe_uid(uid: str | None) -> str:
    """A SOP instance UID as a file name; a malformed one becomes its hash (a name either way)."""
    u = str(uid or "").strip().rstrip("\0")
    if len(u) <= 64 and _UID.fullmatch(u):
        return u
    return "uid-" + hashlib.sha256(u.encode("utf-8", "replace")).hexdigest()[:32]


def date_dir(text: str | None) -> str:
    """``YYYYMMDD`` from a DICOM DA or DT value, or ``nodate``."""
    m = re.match(r"\s*(\d{8})", str(text or ""))
    return m.group(1) if m else "nodate"


def fsync_dir(path: Path) -> None:
    """Make a rename or a new entry in ``path`` durable."""
    fd = os.open(path, os.O_RDONLY | getattr(os, "O_DIRECTORY", 0))
    try:
        os.fsync(fd)
    finally:
        os.close(fd)


def _ensure_dir(path: Path, root: Path) -> None:
    """``mkdir -p`` below ``root``, each new directory's parent fsynced."""
    missing = []
    p = path
    while not p.exists() and p != root and root in p.parents:
        missing.append(p)
        p = p.parent
    for d in reversed(missing):
        with contextlib.suppress(FileExistsError):
            d.mkdir()
        fsync_dir(d.parent)


def write_durable(dest: Path, data: bytes, *, tmp_dir: Path, root: Path) -> None:
    """Write ``data`` to ``dest``: temporary file, fsync, rename, fsync the directory.

    Raises
    ------
    OSError
        Nothing was written (the temporary file is removed).
    """
    _ensure_dir(dest.parent, root)
    fd, tmp = tempfile.mkstemp(dir=tmp_dir, prefix=dest.name[:40] + ".", suffix=".part")
    try:
        with os.fdopen(fd, "wb") as fh:
            fh.write(data)
            fh.flush()
            os.fsync(fh.fileno())
        os.replace(tmp, dest)
    except BaseException:
        with contextlib.suppress(OSError):
            os.unlink(tmp)
        raise
    fsync_dir(dest.parent)


def _sha256(path: Path) -> str:
    h = hashlib.sha256()
    with path.open("rb") as fh:
        for block in iter(lambda: fh.read(1 << 20), b""):
            h.update(block)
    return h.hexdigest()


class Spool:
    """The spool folder of one node (see the module docstring for its layout)."""

    def __init__(self, root: Path) -> None:
        self.root = Path(root).absolute()
        self.tmp = self.root / "tmp"
        self.images = self.root / "images"
        self.rejected = self.root / "rejected"
        self.cases = self.root / "cases"
        self.results = self.root / "results"
        self._lock = threading.Lock()

    def lock(self) -> bool:
        """Take the spool for this process (``.lock``, released when the process ends, also
        when it is killed); False when another process holds it."""
        import fcntl

        if not self.root.is_dir():
            self.root.mkdir(parents=True)
            fsync_dir(self.root.parent)
        self._lock_fh = (self.root / ".lock").open("a+")
        try:
            fcntl.flock(self._lock_fh, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except BlockingIOError:
            self._lock_fh.close()
            return False
        return True

    def prepare(self) -> int:
        """Create the folders; empty ``tmp/`` (writes a stopped node left half done).

        Returns the number of partial files removed.
        """
        if not self.root.is_dir():
            self.root.mkdir(parents=True)
            fsync_dir(self.root.parent)
        for d in (self.tmp, self.images, self.rejected, self.cases, self.results):
            _ensure_dir(d, self.root)
        removed = 0
        for p in self.tmp.iterdir():
            with contextlib.suppress(FileNotFoundError):
                p.unlink()
                removed += 1
        return removed

    def rel(self, path: Path | str) -> str:
        """``path`` relative to the spool, with ``/``."""
        return Path(path).absolute().relative_to(self.root).as_posix()

    def path(self, rel: str) -> Path:
        return self.root / rel

    def write(self, dest: Path, data: bytes) -> None:
        write_durable(dest, data, tmp_dir=self.tmp, root=self.root)

    def write_json(self, dest: Path, doc: Any) -> None:
        self.write(dest, (json.dumps(doc, indent=2, allow_nan=False) + "\n").encode("utf-8"))

    # ---- instances ---------------------------------------------------------------------------

    def store_instance(self, data: bytes, *, serial: str | None, date: str | None,
                       uid: str | None, rejected: bool = False) -> tuple[Path, bool]:
        """Store one received instance durably under ``images/`` (or ``rejected/``).

        Returns
        -------
        (Path, bool)
            Where it is, and whether it is new: the same instance (same bytes) sent again is
            kept once; other bytes under a stored UID get the hash of their bytes in the name.

        Raises
        ------
        OSError
            The instance could not be stored (nothing was).
        """
        base = self.rejected if rejected else self.images
        folder = base / safe_name(serial) / date_dir(date)
        dest = folder / f"{safe_uid(uid)}.dcm"
        sha = hashlib.sha256(data).hexdigest()
        with self._lock:  # two associations storing one instance: one file
            if dest.exists():
                if _sha256(dest) == sha:
                    return dest, False
                dest = folder / f"{safe_uid(uid)}.{sha[:12]}.dcm"
                if dest.exists():
                    return dest, False
            self.write(dest, data)
        return dest, True

    def received(self) -> list[Path]:
        """Every instance under ``images/``, oldest arrival first."""
        files = [p for p in self.images.rglob("*.dcm") if p.is_file()]
        return sorted(files, key=lambda p: (p.stat().st_mtime, str(p)))

    def rejected_path(self, image: Path) -> Path:
        """Where :meth:`reject` puts an instance of ``images/``."""
        return self.rejected / image.relative_to(self.images)

    def write_reason(self, rejected: Path, reason: str) -> None:
        """``<instance>.reason.txt`` beside a rejected instance."""
        self.write(rejected.with_name(rejected.name + ".reason.txt"),
                   (reason + "\n").encode("utf-8"))

    def reject(self, image: Path, reason: str) -> Path:
        """Move an instance that could not be read into ``rejected/``, its reason beside it."""
        dest = self.rejected_path(image)
        self.write_reason(dest, reason)
        _ensure_dir(dest.parent, self.root)
        os.replace(image, dest)
        fsync_dir(dest.parent)
        fsync_dir(image.parent)
        return dest

    # ---- cases and results -------------------------------------------------------------------

    def adopt(self, tmp_file: Path, dest: Path) -> None:
        """Move a file another program wrote into ``tmp/`` to ``dest``, durably."""
        with tmp_file.open("rb") as fh:
            os.fsync(fh.fileno())
        _ensure_dir(dest.parent, self.root)
        os.replace(tmp_file, dest)
        fsync_dir(dest.parent)

    def case_file(self, serial: str | None, case_id: str) -> Path:
        return self.cases / safe_name(serial) / f"{case_id}.json"

    def result_file(self, serial: str | None, case_id: str, suffix: str = ".json") -> Path:
        return self.results / safe_name(serial) / f"{case_id}{suffix}"

    def case_files(self) -> list[Path]:
        return sorted(p for p in self.cases.rglob("*.json") if p.is_file())
