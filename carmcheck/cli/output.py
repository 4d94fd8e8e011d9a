"""Terminal output shared by the commands: JSON to stdout alone, people's text via rich."""

from __future__ import annotations

import contextlib
import json
import sys
from collections.abc import Iterator
from typing import Any

from pydantic import BaseModel


def emit_json(payload: BaseModel | dict | list) -> None:
    """Write one JSON document to stdout (nothing else ever goes to stdout with ``--json``)."""
    if isinstance(payload, BaseModel):
        text = payload.model_dump_json(indent=2)
    else:
        text = json.dumps(payload, indent=2, allow_nan=False)
    sys.stdout.write(text + "\n")
    sys.stdout.flush()


def console(*, stderr: bool = False):
    """A rich console on stdout (results) or stderr (progress, notices)."""
    from rich.console import Console

    return Console(stderr=stderr, highlight=False, soft_wrap=False)


def notice(message: str) -> None:
    """One line for people on stderr (never mixed into JSON on stdout)."""
    sys.stderr.write(" ".join(message.split()) + "\n")


@contextlib.contextmanager
def progress(total: int, description: str, *, enabled: bool = True) -> Iterator[Any]:
    """A rich progress bar on stderr, shown only when stderr is a terminal and ``enabled``.

    Yields a callable ``advance(n=1)``.
    """
    if not (enabled and sys.stderr.isatty()):
        yield lambda n=1: None
        return
    from rich.progress import Progress

    with Progress(console=console(stderr=True), transient=True) as bar:
        task = bar.add_task(description, total=total)
        yield lambda n=1: bar.advance(task, n)
