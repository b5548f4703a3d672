"""Storage of runs: one crash-safe folder layout for every run kind, and its one reader.

:mod:`.writer` (the dataset writer, a sink of the run engine's documents), :mod:`.reader`
(:func:`~ekstretch.data.reader.open_run`), :mod:`.runfolder` (locks, atomic writes, new and
resumed folders), :mod:`.video` (OME-TIFF stacks) and :mod:`.dataset` (the dataset format).

Public: the modules listed in ``__all__`` (import them by name; nothing is loaded here).
"""

__all__ = ["dataset", "reader", "runfolder", "video", "writer"]
