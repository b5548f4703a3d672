"""The ``ekstretch`` command line."""

from __future__ import annotations

import click

from ekstretch import __version__
from ekstretch.commands.analyze import analyze, report
from ekstretch.commands.bench import bench
from ekstretch.commands.calibrate import calibrate
from ekstretch.commands.classify import classify
from ekstretch.commands.config_show import config
from ekstretch.commands.hardware import hardware
from ekstretch.commands.simulate import simulate
from ekstretch.commands.sort import sort
from ekstretch.commands.stretch import stretch
from ekstretch.commands.sweep import sweep
from ekstretch.commands.track import track
from ekstretch.commands.trap import trap
from ekstretch.commands.tune import tune
from ekstretch.commands.view import view


@click.group(context_settings={"help_option_names": ["-h", "--help"]})
@click.version_option(__version__, prog_name="ekstretch")
def main() -> None:
    """ekstretch: automated electrokinetic trapping, stretching and sorting of single
    molecules, on a physics digital twin (default) or a real microscope."""


main.add_command(config)
main.add_command(simulate)
main.add_command(trap)
main.add_command(sweep)
main.add_command(stretch)
main.add_command(sort)
main.add_command(track)
main.add_command(bench)
main.add_command(calibrate)
main.add_command(hardware)
main.add_command(tune)
main.add_command(analyze)
main.add_command(report)
main.add_command(view)
main.add_command(classify)

if __name__ == "__main__":  # pragma: no cover
    main()
