"""Stage 5, the verdict: one serial's images become a tolerance study or a routine check.

:mod:`carmcheck.qa.ingest` (one file: load, detect, match), :mod:`carmcheck.qa.pairing` (AP/LAT pairs
of a folder), :mod:`carmcheck.qa.tolerance` (the per-serial tolerance study),
:mod:`carmcheck.qa.check` (the routine constancy check).
"""
