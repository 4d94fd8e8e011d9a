"""Synthetic data: the renderer, the image writers and the sample fleet.

:mod:`carmcheck.synth.render` (physically based radiographs with truth), :mod:`carmcheck.synth.export`
(DICOM / PNG / TIFF and truth sidecars), :mod:`carmcheck.synth.fleet` (the sample fleet's spec).
"""
