"""The node's events: one model for the log line on stderr and the ``--json`` status line.

Each event is one line: for people (stderr, ``carmcheck serve: ...``) or, with ``--json``, one
JSON object per line on stdout for a supervisor (``{"event": "checked", "time": ..., ...}``),
fields without a value left out. No patient identifier is in any of them: serials, dates, spool
paths (named by serial, date and SOP instance UID), AE titles, verdicts and reasons only.
"""

from __future__ import annotations

import datetime as dt
import sys
import threading
from typing import Literal

from pydantic import BaseModel

__all__ = ["NodeEvent", "Emitter"]

EventName = Literal[
    "listening",  # the node accepts associations
    "recovered",  # what a restart found in the spool
    "association-refused",  # a calling AE title not in --allow-ae
    "received",  # an instance is on disk (the C-STORE was answered success)
    "duplicate",  # the same instance again: kept once
    "store-failed",  # an instance could not be stored: the sender was told to retry
    "rejected",  # an instance could not be read: rejected/ holds it and its reason
    "paired",  # an AP and a LAT image make a case
    "checked",  # a pair's check is stored and its result file written
    "refused",  # a pair check refuses (exit 3 of carmcheck check): result file with the reason
    "unpaired",  # an image found no partner in time, or can never pair
    "report-failed",  # the HTML report could not be written (the result file stands)
    "hook-failed",  # --on-result failed
    "registry-error",  # the registry could not be used: the case is retried
    "internal-error",  # a bug: the node goes on, the case is resumed at the next start
    "stopping",
    "stopped",
]


class NodeEvent(BaseModel):
    """One thing that happened in the node."""

    event: EventName
    time: dt.datetime
    serial: str | None = None
    date: str | None = None
    view: str | None = None
    #: spool-relative paths: the image, the pair's images, the result file
    file: str | None = None
    files: dict[str, str] | None = None
    result: str | None = None
    status: int | None = None
    verdict: str | None = None
    check_id: int | None = None
    reason: str | None = None
    calling_ae: str | None = None
    #: listening: where; recovered: counts
    port: int | None = None
    ae_title: str | None = None
    counts: dict[str, int] | None = None
    #: checked / refused: seconds from the arrival of the pair's second image to its result file
    seconds: float | None = None
    #: a checked pair's line as check DIR prints it
    summary: str | None = None

    def line(self) -> str:
        """The event for people, one line."""
        e = self.event
        to = f" -> {self.result}" if self.result else ""
        if e == "listening":
            return f"listening on port {self.port} as {self.ae_title}" + (
                f" (spool {self.file})" if self.file else "")
        if e == "recovered":
            return "spool: " + ", ".join(f"{n} {k}" for k, n in (self.counts or {}).items())
        if e == "association-refused":
            return f"refused an association from {self.calling_ae!r}: {self.reason}"
        if e in ("received", "duplicate"):
            src = f" from {self.calling_ae}" if self.calling_ae else ""
            return f"{e} {self.file}{src}" + (" (kept once)" if e == "duplicate" else "")
        if e == "paired":
            return f"paired {self.serial} {self.date}: {self.files['AP']} {self.files['LAT']}"
        if e == "checked":
            return f"{self.summary}{to}"
        if e == "refused":
            return f"REFUSED {self.serial} {self.date} {' '.join((self.files or {}).values())}: " \
                   f"{self.reason}{to}"
        if e == "unpaired":
            return f"UNPAIRED {self.file}: {self.reason}{to}"
        if e == "rejected":
            return f"REJECTED {self.file}: {self.reason}{to}"
        what = self.file or self.result or ""
        return f"{e}" + (f" {what}" if what else "") + (f": {self.reason}" if self.reason else "")


class Emitter:
    """Writes events, one line each, from any thread: JSON on stdout or text on stderr."""

    def __init__(self, *, as_json: bool) -> None:
        self.as_json = as_json
        self._lock = threading.Lock()

    def __call__(self, event: str, **fields) -> NodeEvent:
        ev = NodeEvent(event=event, time=dt.datetime.now(dt.timezone.utc), **fields)
        with self._lock:
            if self.as_json:
                sys.stdout.write(ev.model_dump_json(exclude_none=True) + "\n")
                sys.stdout.flush()
            else:
                sys.stderr.write("carmcheck serve: " + " ".join(ev.line().split()) + "\n")
                sys.stderr.flush()
        return ev
