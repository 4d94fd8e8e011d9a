"""Reports of a serial and of the fleet: one pydantic model rendered as text, JSON or HTML.

:mod:`carmcheck.reports.model` holds the models, :mod:`carmcheck.reports.build` assembles them
from registry records (choosing, never computing), :mod:`carmcheck.reports.text` and
:mod:`carmcheck.reports.html` render them.
"""
