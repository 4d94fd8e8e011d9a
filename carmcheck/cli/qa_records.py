"""The registry-record glue now lives in :mod:`carmcheck.qa.records` (the DICOM node shares it);
the names stay importable from here for the commands, with what only a command does
(:func:`note_outdated`: a notice on stderr)."""

from typing import Any

from carmcheck.qa.records import *  # noqa: F401,F403
from carmcheck.qa.records import __all__ as _records_all

__all__ = [*_records_all, "note_outdated"]


def note_outdated(reg: Any) -> None:
    """One line on stderr when a read-only open reads an older schema as it is."""
    if getattr(reg, "outdated", False):
        from carmcheck.cli.output import notice
        from carmcheck.store.registry import SCHEMA_VERSION

        notice(f"carmcheck: note: registry {reg.location.display} has schema version "
               f"{reg.schema_version()}, older than this carmcheck ({SCHEMA_VERSION}); it is read "
               f"as it is; '{reg.location.migrate_command()}' upgrades it")
