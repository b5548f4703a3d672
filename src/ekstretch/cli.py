"""The ``ekstretch`` command line."""

from __future__ import annotations

import click

from ekstretch import __version__
from ekstretch.commands.analyze import analyze, report
from ekstretch.commands.bench import bench
from ekstretch.commands.calibrate import calibrate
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
    from ekstretch.engine import signals

    # SIGTERM/SIGHUP/SIGQUIT (and SIGINT, even when started in the background) raise at any
    # stage — calibration, tuning, writing — so every ``finally`` puts the outputs at 0 V
    signals.install()


def run(argv: list[str] | None = None) -> None:
    """The ``ekstretch`` program: :func:`main`, with a termination signal ending the process
    with one line (outputs already at 0 V by then) and exit code 128 + the signal's number."""
    from ekstretch.engine.signals import Terminated

    try:
        main.main(args=argv, prog_name="ekstretch")
    except Terminated as exc:
        click.echo(f"ekstretch: {exc}; outputs at 0 V", err=True)
        raise SystemExit(128 + exc.signum) from None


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

if __name__ == "__main__":  # pragma: no cover
    run()
