"""The camera: projection, PnP and calibration of the intrinsics K (stage 3).

:mod:`carmcheck.geometry.projection` (pinhole projection, triangulation, Procrustes),
:mod:`carmcheck.geometry.pnp` (a checked PnP), :mod:`carmcheck.geometry.calibrate` (K per view).
Pure numpy / OpenCV: it imports no other stage.
"""
