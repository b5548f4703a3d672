"""``ekstretch view DIR``: browse a recorded stretch dataset in the dashboard's page."""

from __future__ import annotations

import time

import click

from ekstretch.dashboard.session import DEFAULT_PORT


@click.command()
@click.argument("directory", type=click.Path(exists=True, file_okay=False))
@click.option("--host", default="127.0.0.1", show_default=True,
              help="Address to listen on (the dataset is read-only; nothing can be changed).")
@click.option("--port", type=click.IntRange(0, 65535), default=DEFAULT_PORT, show_default=True,
              help="Port (0: a free one, printed).")
@click.option("--max-seconds", type=click.FloatRange(min=0, min_open=True), default=None,
              help="Stop serving after this long (default: until Ctrl-C).")
def view(directory: str, host: str, port: int, max_seconds: float | None) -> None:
    """Browse the dataset in DIRECTORY (written by ``ekstretch stretch``): the molecule list,
    each molecule's video frame by frame with its centroid, its trajectory and its flags."""
    from ekstretch.dashboard.server import DashboardServer
    from ekstretch.dashboard.viewer import DatasetViewer, ViewerError

    try:
        viewer = DatasetViewer(directory)
    except ViewerError as exc:
        raise click.UsageError(str(exc)) from None
    try:
        server = DashboardServer(viewer=viewer, host=host, port=port).start()
    except OSError as exc:
        viewer.close()
        raise click.ClickException(f"{exc} (choose another --port, or 0 for a free one)") \
            from None
    n = len(viewer.molecules())
    click.echo(f"viewing {directory} ({n} molecules): {server.url}", err=False)
    click.echo("press Ctrl-C to stop", err=True)
    deadline = None if max_seconds is None else time.monotonic() + max_seconds
    try:
        while deadline is None or time.monotonic() < deadline:
            time.sleep(0.2)
    except KeyboardInterrupt:
        pass
    finally:
        server.close()
        viewer.close()
