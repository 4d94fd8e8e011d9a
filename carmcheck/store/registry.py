"""The device registry: every calibration, tolerance study and check, in SQLite or PostgreSQL.

This package is the only code that talks to the database. Hospitals keep these records for
years, so the database has a versioned schema with recorded migrations (Alembic), every
command's writes go into one transaction, and a result reported as stored survives a crash (and
on SQLite, with WAL and ``synchronous=FULL``, a power cut)::

    from carmcheck.store.registry import Registry

    with Registry.open(db) as reg:            # --db: a path, sqlite:///PATH or postgresql://...
        with reg.transaction():               # all or nothing; writers queue on the write lock
            acq_id, _ = reg.add_acquisition(serial, path, view="AP", tags=tags)
            reg.add_calibration(serial, "AP", view_result, acquisition_ids=[acq_id],
                                phantom_name=ph.name, phantom_sha256=ph_sha)

Results are stored whole as JSON (``model.model_dump_json()``) next to indexed key columns and
read back as the record models of :mod:`carmcheck.store.records`, whose ``.result`` is the stored
JSON as a dict. Nothing keyed like a patient identifier (PatientName, PatientID, ... at any depth)
is ever stored: such a payload raises :class:`PatientDataError` and the transaction rolls back.

The parts: :mod:`~carmcheck.store.location` (what ``--db`` names), :mod:`~carmcheck.store.engine`
(the two backends), :mod:`~carmcheck.store.schema` and :mod:`~carmcheck.store.migrate` (tables and
versions), :mod:`~carmcheck.store.session` (opening, transactions, reads), and the record API in
:mod:`~carmcheck.store.acquisitions`, :mod:`~carmcheck.store.calibrations`,
:mod:`~carmcheck.store.results`, :mod:`~carmcheck.store.history`,
:mod:`~carmcheck.store.maintenance` and :mod:`~carmcheck.store.exchange`.

Import cost: this module loads pydantic and SQLAlchemy Core (no driver); the SQLite dialect or
psycopg loads on :meth:`Registry.open`, Alembic only when a migration is due (docs/registry.md,
"Start-up cost"). So command modules import this module inside their command functions; the
shared ``--db`` option is :func:`carmcheck.cli.history.db_option`, which imports nothing of the
registry.
See docs/registry.md for the schema, migrations, backends and backups.
"""

from __future__ import annotations

from carmcheck.errors import RegistryError
from carmcheck.store.location import (
    DEFAULT_FILENAME,
    ENV_VAR,
    Location,
    default_db_path,
    resolve_db_path,
    resolve_location,
)
from carmcheck.store.migrate import MIGRATIONS, SCHEMA_VERSION
from carmcheck.store.privacy import PatientDataError, assert_no_patient_keys
from carmcheck.store import records
from carmcheck.store.records import *  # noqa: F403 - the record models are part of this API
from carmcheck.store.acquisitions import AcquisitionsAPI
from carmcheck.store.calibrations import CalibrationsAPI
from carmcheck.store.exchange import ExchangeAPI
from carmcheck.store.history import HistoryAPI
from carmcheck.store.maintenance import MaintenanceAPI
from carmcheck.store.results import ResultsAPI
from carmcheck.store.session import RegistrySession
from carmcheck.store.values import file_sha256

__all__ = [
    "SCHEMA_VERSION",
    "MIGRATIONS",
    "ENV_VAR",
    "DEFAULT_FILENAME",
    "Registry",
    "RegistryError",
    "PatientDataError",
    "Location",
    *records.__all__,
    "resolve_location",
    "resolve_db_path",
    "default_db_path",
    "file_sha256",
    "assert_no_patient_keys",
]


class Registry(AcquisitionsAPI, CalibrationsAPI, ResultsAPI, HistoryAPI, MaintenanceAPI,
               ExchangeAPI, RegistrySession):
    """An open registry. Create with :meth:`Registry.open`; use as a context manager.

    Reads need no transaction. Every write method runs in :meth:`transaction`; group a
    command's writes into one ``with reg.transaction():`` block so they land whole or not at all.
    Rows written in one transaction share one ``created_at`` (the moment it took the write lock)
    unless ``created_at=`` is passed (importing older records; naive datetimes are UTC). Do not
    use a Registry in a process forked after opening it: open one per process.
    """
