"""The stages of BB detection; the entry point is :func:`carmcheck.detect.detect_bbs`."""
