"""Stage 1, the image: loading (DICOM, PNG, TIFF, BMP), BB detection to sub-pixel accuracy, overlays.

:mod:`carmcheck.image.load` reads files, :mod:`carmcheck.image.detect` is the detection pipeline
(:func:`~carmcheck.image.detect.detect_bbs`), :mod:`carmcheck.image.detection` its stages,
:mod:`carmcheck.image.overlay` draws the result.
"""
