"""Tracking: from a camera frame (or the ROI around the object) to the object's position,
extension and intensity — pure array code, numba kernels on the hot path, no I/O or clock.

:mod:`.cluster` (the paper's density clustering grown from a start pixel), :mod:`.detect`
(the default tracker's lazily computed detection image and its clustering), :mod:`.threshold`
(background statistics, the automatic and local thresholds), :mod:`.measure` (centroid,
extension, moments; :func:`~ekstretch.tracking.measure.track_frame_local`, one frame of the
default tracker), :mod:`.roi` (:class:`~ekstretch.tracking.roi.RoiTracker`: the ROI that
follows the object, loss and identity checks), :mod:`.search` (candidates in a search frame),
:mod:`.offline` (``track_stack`` for recorded stacks), :mod:`.stack_io` (reading TIFF stacks)
and :mod:`.reference` (the pure-Python transcription, a test oracle). ``tracking.calibration``
re-exports :mod:`ekstretch.calibration` under its old name. See docs/tracking.md.

Public: the modules listed in ``__all__`` (import them by name; nothing is loaded here).
"""

__all__ = ["cluster", "detect", "measure", "offline", "reference", "roi", "search", "stack_io",
           "threshold"]
