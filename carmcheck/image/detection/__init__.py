"""The stages of BB detection; the entry point is :func:`carmcheck.image.detect.detect_bbs`."""
