"""The registry-record glue now lives in :mod:`carmcheck.qa.records` (the DICOM node shares it);
the names stay importable from here for the commands."""

from carmcheck.qa.records import *  # noqa: F401,F403
from carmcheck.qa.records import __all__  # noqa: F401
