"""Shared plumbing of the experiment commands (trap, sweep, …): options, the instrument,
calibration, progress, and writing results so that nothing is lost on failure."""

from __future__ import annotations

import functools
import json
import math
from collections.abc import Callable
from pathlib import Path
from typing import Any

import click
from tqdm import tqdm

from ekstretch import __version__
from ekstretch.commands.common import write_json
from ekstretch.config import Settings


def experiment_options(f: Callable) -> Callable:
    """--timing, --frame-ms, --exposure-ms, --controller, --calibration, --backend,
    --hardware, --force, --json."""
    opts = [
        click.option("--json", "as_json", is_flag=True, help="Print the summary as JSON."),
        click.option("--allow-unstable-gain", "allow_unstable_gain", is_flag=True,
                     callback=_allow_unstable, expose_value=False,
                     help="Accept a P gain above 1.5x the predicted instability gain (up to "
                          "10x): for demonstrating the loss of stability."),
        click.option("--force", is_flag=True,
                     help="Write into a non-empty --out folder, replacing its run files "
                          "(other files, e.g. a calibration.json, are kept)."),
        click.option("--hardware", type=str, default=None, callback=_load_hardware_profile,
                     metavar="PROFILE",
                     help="Hardware profile for --backend micromanager: a TOML file or a "
                          "built-in name (twin: the twin through pymmcore-plus, real time)."),
        click.option("--backend", type=click.Choice(["sim", "micromanager"]), default="sim",
                     show_default=True,
                     help="Instrument backend: the digital twin on virtual time (sim), or "
                          "Micro-Manager camera + NI-DAQ outputs (micromanager)."),
        click.option("--calibration", "calibration_path",
                     type=click.Path(exists=True, dir_okay=False), default=None,
                     help="calibration.json to use (default: calibrate first)."),
        click.option("--controller", type=click.Choice(["proportional", "predictive"]),
                     default=None,
                     help="Feedback law (default: settings, proportional)."),
        click.option("--exposure-ms", type=click.FloatRange(min=0, min_open=True), default=None,
                     help="Exposure, ms (≤ frame; a strobed exposure). Default: = frame."),
        click.option("--frame-ms", type=click.FloatRange(min=0, min_open=True), default=None,
                     help="Frame period, ms (default: preset)."),
        click.option("--timing", type=click.Choice(["asap", "frame"]), default=None,
                     help="asap: act right after tracking; frame: the paper's one-frame latency."),
    ]
    for o in opts:
        f = o(f)
    return f


def _allow_unstable(ctx: click.Context, param: click.Parameter, value: bool) -> bool:
    """--allow-unstable-gain: read by :func:`unstable_override` (keeps the commands' signatures)."""
    ctx.meta["ekstretch.allow_unstable_gain"] = bool(value)
    return value


def unstable_override() -> dict[str, Any]:
    """The settings override of --allow-unstable-gain for the current command."""
    ctx = click.get_current_context(silent=True)
    on = bool(ctx is not None and ctx.meta.get("ekstretch.allow_unstable_gain"))
    return {"control.allow_unstable_gain": True if on else None}


def dashboard_options(f: Callable) -> Callable:
    """--dashboard, --host, --port, --realtime, passed on as one ``dashboard`` argument (a
    :class:`~ekstretch.dashboard.session.DashboardOptions`); use it with
    ``with dashboard_session(dashboard, title, instrument) as hub: run_…(…, observer=hub)``."""

    @functools.wraps(f)
    def wrapper(*args: Any, dashboard_on: bool, dash_host: str, dash_port: int,
                realtime: bool, **kwargs: Any) -> Any:
        opts = None
        if dashboard_on or realtime:  # the dashboard's modules only when asked for
            from ekstretch.dashboard.session import DashboardOptions

            opts = DashboardOptions(dashboard_on, dash_host, dash_port, realtime)
        return f(*args, dashboard=opts, **kwargs)

    opts = [
        click.option("--realtime", is_flag=True,
                     help="Pace the twin to wall time (a watched dashboard, demos)."),
        click.option("--port", "dash_port", type=click.IntRange(0, 65535), default=8765,
                     show_default=True, help="Dashboard port (0: a free one, printed)."),
        click.option("--host", "dash_host", default="127.0.0.1", show_default=True,
                     help="Dashboard address; off loopback, controls need the printed token."),
        click.option("--dashboard", "dashboard_on", is_flag=True,
                     help="Serve a live web dashboard of the run (URL printed on stderr)."),
    ]
    for o in opts:
        wrapper = o(wrapper)
    return wrapper


def _load_hardware_profile(ctx: click.Context, param: click.Parameter,
                           value: str | None) -> Any:
    """--hardware callback: the validated profile, so a bad profile fails before any run."""
    if value is None:
        return None
    from ekstretch.hardware.profile import ProfileError, load_profile

    try:
        return load_profile(value)
    except ProfileError as exc:
        raise click.BadParameter(str(exc), ctx=ctx, param=param) from None


def open_instrument(settings: Settings, backend: str, hardware: Any,
                    run_dir: Path | None = None) -> Any:
    """The instrument for --backend/--hardware, with device failures as clear CLI errors
    (``run_dir``: where the output card and guardian log, on hardware)."""
    from ekstretch.hardware.base import HardwareError
    from ekstretch.protocols.backend import make_instrument

    if backend == "micromanager" and hardware is None:
        raise click.UsageError("--backend micromanager needs --hardware PROFILE "
                               "(a TOML file, or the built-in 'twin')")
    if backend != "micromanager" and hardware is not None:
        raise click.UsageError(f"--hardware applies to --backend micromanager, not {backend!r}")
    if backend == "sim":
        return make_instrument(settings, backend)
    try:
        return make_instrument(settings, backend, hardware=hardware, run_dir=run_dir)
    except (HardwareError, ValueError) as exc:
        raise click.ClickException(f"cannot open hardware {hardware.name!r}: {exc}") from None


def new_run_folder(out: str, force: bool, settings: Settings, backend: str,
                   hardware: Any) -> tuple[Path, Any]:
    """Lock a new run folder (refused if it holds anything, unless ``force``), then open the
    instrument with its output logs in that folder; a failure to open leaves no folder behind.
    Returns (folder, instrument)."""
    from ekstretch.data.runfolder import RunFolderError, abandon_new, prepare_new

    try:
        root = prepare_new(out, force)
    except RunFolderError as exc:
        raise click.UsageError(str(exc)) from None
    try:
        return root, open_instrument(settings, backend, hardware, run_dir=root)
    except BaseException:
        abandon_new(root)
        raise


def timing_overrides(frame_ms: float | None, exposure_ms: float | None) -> dict[str, Any]:
    """Settings overrides for --frame-ms/--exposure-ms (exposure follows the frame if unset)."""
    out: dict[str, Any] = {}
    if frame_ms is not None:
        out["timing.frame_s"] = frame_ms / 1e3
        out["timing.exposure_s"] = (exposure_ms if exposure_ms is not None else frame_ms) / 1e3
        out["timing.dt_s"] = None
    elif exposure_ms is not None:
        out["timing.exposure_s"] = exposure_ms / 1e3
    return out


def fit_time_step(overrides: dict[str, Any], base: Settings) -> dict[str, Any]:
    """Adapt to a short --frame-ms: shrink the Brownian step (dt ≤ frame/4) and the search
    and tracking ROIs so their rolling readout fits in the frame (noted on stderr). Also
    applies --allow-unstable-gain."""
    overrides.update(unstable_override())
    fs = overrides.get("timing.frame_s")
    if fs is not None and not 1e-3 <= fs <= 1.0:
        return overrides  # refused by the settings' bounds, in one line
    if fs is not None and base.timing.dt_s > fs / 4:
        overrides["timing.dt_s"] = fs / 8
    else:
        overrides.pop("timing.dt_s", None)
    if fs is not None:
        max_rows = int(fs / (base.device.camera.line_time_us * 1e-6))
        for key, cur in (("tracking.search_px", base.tracking.search_px),
                         ("tracking.roi_px", base.tracking.roi_px)):
            if cur > max_rows:
                new = max(16, max_rows - max_rows % 8)
                overrides[key] = new
                click.echo(f"note: {key.split('.')[1]} {cur} → {new} px so the readout fits "
                           f"the {fs * 1e3:g} ms frame", err=True)
    return overrides


def obtain_calibration(instrument: Any, settings: Settings, path: str | None,
                       quiet: bool) -> Any:
    """Load --calibration, or calibrate the instrument now (outputs at 0 V afterwards).

    On hardware (and the twin behind Micro-Manager): the instrument method with the sample in
    the device (streak image + one held object, :func:`~ekstretch.protocols.calibrate_instrument.
    calibrate_instrument`, at most 4 min). On the twin: tracer velocimetry on a separate tracer
    sample of the same device (faster in wall time at equal accuracy; docs/calibration.md)."""
    from ekstretch.calibration import Calibration

    if path is not None:
        try:
            return Calibration.load(path)
        except (OSError, ValueError) as exc:
            raise click.UsageError(f"cannot use --calibration {path}: {exc}") from None
    from ekstretch.calibration import CalibrationError
    from ekstretch.protocols.calibrate import calibrate_twin
    from ekstretch.protocols.calibrate_instrument import (
        CalibrationProgressBar,
        calibrate_instrument,
    )

    if not quiet:
        click.echo("calibrating (no --calibration given) …", err=True)
    try:
        if instrument.microscope is not None:  # the twin: calibrate on a tracer sample
            return calibrate_twin(settings)
        max_s = 240.0
        return calibrate_instrument(instrument, settings, max_duration_s=max_s,
                                    sinks=[CalibrationProgressBar(max_s, quiet)])
    except CalibrationError as exc:
        raise click.ClickException(
            f"calibration failed: {exc} (outputs at 0 V; check the sample and the field of "
            "view, or pass --calibration FILE)"
        ) from None


class HoldProgress:
    """A tqdm bar over the hold time showing the protocol state (a lossy sink: it reads frame
    documents on its own thread)."""

    name = "progress"
    critical = False

    def __init__(self, hold_s: float, disable: bool, desc: str = "trap") -> None:
        self.bar = tqdm(total=round(hold_s, 1), unit="s", desc=desc, disable=disable,
                        leave=False, bar_format="{l_bar}{bar}| {n:.1f}/{total:.1f} s "
                        "[{elapsed}<{remaining}{postfix}]")
        self._state = ""
        self._t_hold: float | None = None
        self._n = 0.0

    def __call__(self, doc: dict[str, Any]) -> None:
        """Follow the frames' state and time."""
        if doc["doc"] == "event" and doc.get("name") == "segment_start":
            self._t_hold, self._n = None, 0.0
            self.bar.reset()
            return
        if doc["doc"] != "frame":
            return
        state, t_s = doc["state"], doc["t_s"]
        if state != self._state:
            self._state = state
            self.bar.set_postfix_str(state)
            if state == "hold" and self._t_hold is None:
                self._t_hold = t_s
        if self._t_hold is not None:
            n = min(t_s - self._t_hold, self.bar.total)
            if n - self._n >= 0.5:
                self.bar.update(n - self._n)
                self._n = n

    def close(self) -> None:
        """Close the bar."""
        self.bar.close()


def finish(summary: dict[str, Any], out_dir: Path, as_json: bool, human: str) -> None:
    """Write summary.json, print, and exit non-zero when the run failed."""
    from ekstretch.engine.documents import json_safe

    summary = json_safe(summary)
    summary.setdefault("software_version", __version__)
    write_json(out_dir / "summary.json", summary)
    if as_json:
        click.echo(json.dumps(summary, indent=2, sort_keys=True, allow_nan=False))
    else:
        click.echo(human)
    from ekstretch.engine.engine import FAILURE_REASONS

    reason = summary.get("stop_reason")
    if reason in FAILURE_REASONS or reason == "killed":
        click.echo(f"error: run stopped ({reason}): {summary.get('error')}; outputs at 0 V; "
                   f"data so far kept in {out_dir}", err=True)
        raise SystemExit(1)
    if reason in ("interrupted", "terminated"):
        from ekstretch.engine.signals import received

        click.echo(f"stopped ({summary.get('error') or reason}); outputs at 0 V; data so far "
                   f"kept in {out_dir}", err=True)
        signum = received()
        raise SystemExit(130 if reason == "interrupted" else 128 + (signum or 15))


_DURATION_UNITS = {"h": 3600.0, "hr": 3600.0, "m": 60.0, "min": 60.0, "s": 1.0, "sec": 1.0}
_DURATION_RE = r"(\d+(?:\.\d+)?)\s*(h|hr|min|m|sec|s)"


def parse_duration(text: str, allow_zero: bool = False) -> float:
    """'4h', '30min', '90s', '1h30m' or a bare number of seconds → seconds (> 0, finite; ≥ 0
    with ``allow_zero``)."""
    import re

    t = str(text).strip().lower()
    try:
        total = float(t)
    except ValueError:
        parts = re.findall(_DURATION_RE, t)
        if not parts or re.sub(_DURATION_RE, "", t).strip():
            raise click.BadParameter(
                f"{text!r}: use e.g. 30s, 5min, 4h, 1h30m, or a number of seconds") from None
        total = sum(float(v) * _DURATION_UNITS[u] for v, u in parts)
    if not math.isfinite(total) or total < 0 or (total == 0 and not allow_zero):
        raise click.BadParameter(f"{text!r}: the duration must be a finite time "
                                 f"{'≥' if allow_zero else '>'} 0")
    if total > 7 * 24 * 3600:
        raise click.BadParameter(f"{text!r}: longer than a week; split the run")
    return total


class DurationType(click.ParamType):
    """``--duration``: 30s, 5min, 4h, 1h30m, or a bare number (seconds); > 0, or ≥ 0 with
    ``allow_zero`` (a phase that 0 turns off)."""

    name = "DURATION"

    def __init__(self, allow_zero: bool = False) -> None:
        self.allow_zero = allow_zero

    def convert(self, value: Any, param: Any, ctx: Any) -> float:
        """Seconds."""
        if isinstance(value, (int, float)):
            value = str(value)
        return parse_duration(value, self.allow_zero)


DURATION = DurationType()
DURATION_OR_ZERO = DurationType(allow_zero=True)
"""A duration that may be 0 (off): ``--relax 0``, ``--relax 3s``."""
