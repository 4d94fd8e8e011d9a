"""carmcheck: C-arm calibration QA from AP/LAT radiographs of a BB phantom."""

__version__ = "0.1.0"
