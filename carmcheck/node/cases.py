"""What became of each image the node received: its case, and the case's state on disk.

An instance is **received** once its file is in ``images/`` (the C-STORE is answered only then).
It stays there, where the registry's acquisition points to it, and its fate is a *case*:

- ``pair``: an AP and a LAT image of one serial and date, to be checked;
- ``unpaired``: an image that found no partner within ``--pair-timeout-s``, or can never pair;
- ``rejected``: an image that could not be read (moved to ``rejected/``; its case is its result).

A case file ``cases/<serial>/<case>.json`` moves through three states, each written atomically
(:meth:`carmcheck.node.spool.Spool.write_json`), each step safe to repeat after a crash:

``paired``
    The case exists: its images are taken. Next: the check (for a pair), the result file.
``reported``
    The result file is written (and the check stored). Next: the HTML report, the hook.
``done``
    ``--on-result`` has run.

A pair's check is stored in the registry before its result file is written; a node that stops
in between finds the stored check (:func:`carmcheck.qa.routine.stored_check`) instead of
storing a second one. Case ids are derived from the images' content, so the same pair gets the
same id (and the same result file name) however often it is processed.
"""

from __future__ import annotations

import datetime as dt
import hashlib
from typing import Literal

from pydantic import BaseModel, ConfigDict

__all__ = ["Case", "NodeResult", "case_id"]

Kind = Literal["pair", "unpaired", "rejected"]
State = Literal["paired", "reported", "done"]


def case_id(kind: Kind, when: dt.datetime | None, *sha256: str) -> str:
    """``YYYYMMDD_HHMMSS_<hash>`` (acquisition time of the first image; a hash of the images'
    content); lone and rejected images carry their kind as a suffix."""
    stamp = when.strftime("%Y%m%d_%H%M%S") if when is not None else "nodate"
    h = hashlib.sha256("".join(sha256).encode()).hexdigest()[:10]
    return f"{stamp}_{h}" + ("" if kind == "pair" else f"_{kind}")


class Case(BaseModel):
    """One case file (see the module docstring)."""

    model_config = ConfigDict(frozen=True)

    id: str
    kind: Kind
    state: State
    serial: str | None
    date: str | None = None
    #: spool-relative image paths: ``{"AP": ..., "LAT": ...}`` for a pair, one view otherwise
    images: dict[str, str]
    sha256: dict[str, str]
    #: why a lone image is unpaired
    reason: str | None = None
    #: the spool-relative result file, its status (the exit code check gives) and check id
    result: str | None = None
    status: int | None = None
    check_id: int | None = None


class NodeResult(BaseModel):
    """The result file of a case that is no stored check (a check's file is the check's JSON).

    ``status`` is the exit code ``carmcheck check`` gives the same images: 3, refused.
    """

    kind: Literal["refused", "unpaired", "rejected"]
    status: int = 3
    serial: str | None
    date: str | None = None
    reason: str
    #: spool-relative image paths
    files: dict[str, str]
