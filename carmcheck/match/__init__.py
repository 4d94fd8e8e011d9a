"""Stage 2, the ids: the phantom model and the assignment of detections to its BBs.

:mod:`carmcheck.match.phantom` is the phantom file and model, :mod:`carmcheck.match.matcher` the
matcher (:func:`~carmcheck.match.matcher.match_bbs`).
"""
