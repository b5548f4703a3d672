"""Storage of runs: one crash-safe folder layout for every run kind, and its one reader.

:mod:`.writer` (the dataset writer, a sink of the run engine's documents), :mod:`.reader`
(:func:`~ekstretch.data.reader.open_run`), :mod:`.runfolder` (locks, refusals, new folders),
:mod:`.zarr_video` (molecule videos as OME-Zarr, written frame by frame) and :mod:`.video`
(OME-TIFF stacks for ``simulate`` and ``export``).

Public: the modules listed in ``__all__`` (import them by name; nothing is loaded here).
"""

__all__ = ["reader", "runfolder", "video", "writer", "zarr_video"]
