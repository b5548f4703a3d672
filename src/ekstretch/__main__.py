"""``python -m ekstretch`` = the ``ekstretch`` command."""

from ekstretch.cli import run

run()
