"""The click commands of the ``ekstretch`` CLI (registered in :mod:`ekstretch.cli`).

One module per command (``trap``, ``sweep``, ``calibrate``, ``tune``, ``stretch``, ``sort``,
``simulate``, ``track``, ``analyze``/``report``, ``view``, ``hardware``, ``bench``,
``config show``) plus the shared plumbing: :mod:`.common` (settings options),
:mod:`.experiment` (experiment options, the instrument, the calibration) and
:mod:`.dataset_run` (new or resumed molecule runs on the run engine).

Public: the modules listed in ``__all__`` (import them by name; nothing is loaded here).
"""

__all__ = ["analyze", "bench", "calibrate", "common", "config_show", "dataset_run", "experiment",
           "hardware", "simulate", "sort", "stretch", "sweep", "track", "trap", "tune", "view"]
