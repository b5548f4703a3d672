"""Moved to :mod:`ekstretch.calibration` (record, streak, held, velocimetry); this module
re-exports the old names so ``from ekstretch.tracking.calibration import Calibration`` keeps
working."""

from ekstretch.calibration import *  # noqa: F403
from ekstretch.calibration import __all__  # noqa: F401
