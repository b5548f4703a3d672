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
import numpy as np
import pandas as pd
from tqdm import tqdm

from ekstretch import __version__
from ekstretch.commands.common import write_json
from ekstretch.config import Settings


def experiment_options(f: Callable) -> Callable:
    """--timing, --frame-ms, --exposure-ms, --controller, --calibration, --backend,
    --hardware, --json."""
    opts = [
        click.option("--json", "as_json", is_flag=True, help="Print the summary as JSON."),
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


def dashboard_options(f: Callable) -> Callable:
    """--dashboard, --host, --port, --realtime, passed on as one ``dashboard`` argument (a
    :class:`~ekstretch.dashboard.session.DashboardOptions`); use it with
    ``with dashboard_session(dashboard, title, instrument) as hub: run_…(…, observer=hub)``."""

    @functools.wraps(f)
    def wrapper(*args: Any, dashboard_on: bool, dash_host: str, dash_port: int,
                realtime: bool, **kwargs: Any) -> Any:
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
    and tracking ROIs so their rolling readout fits in the frame (noted on stderr)."""
    fs = overrides.get("timing.frame_s")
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
    """Load --calibration, or calibrate the instrument now (outputs at 0 V afterwards)."""
    from ekstretch.tracking.calibration import Calibration

    if path is not None:
        try:
            return Calibration.load(path)
        except (OSError, ValueError) as exc:
            raise click.UsageError(f"cannot use --calibration {path}: {exc}") from None
    from ekstretch.protocols.calibrate import calibrate_twin, run_calibration
    from ekstretch.tracking.calibration import CalibrationError

    if not quiet:
        click.echo("calibrating (no --calibration given) …", err=True)
    try:
        if instrument.microscope is not None:  # the twin: calibrate on a tracer sample
            return calibrate_twin(settings)
        return run_calibration(instrument.camera, instrument.output, instrument.clock, settings)
    except CalibrationError as exc:
        raise click.ClickException(
            f"calibration failed: {exc} (outputs at 0 V; check the sample and the field of "
            "view, or pass --calibration FILE)"
        ) from None


class HoldProgress:
    """A tqdm bar over the hold time, showing the protocol state."""

    def __init__(self, hold_s: float, disable: bool, desc: str = "trap") -> None:
        self.bar = tqdm(total=round(hold_s, 1), unit="s", desc=desc, disable=disable,
                        leave=False, bar_format="{l_bar}{bar}| {n:.1f}/{total:.1f} s "
                        "[{elapsed}<{remaining}{postfix}]")
        self._state = ""
        self._t_hold: float | None = None
        self._n = 0.0

    def __call__(self, state: str, t_s: float) -> None:
        if state != self._state:
            self._state = state
            self.bar.set_postfix_str(state)
            if state == "hold":
                self._t_hold = t_s
        if self._t_hold is not None:
            n = min(t_s - self._t_hold, self.bar.total)
            if n - self._n >= 0.5:
                self.bar.update(n - self._n)
                self._n = n

    def close(self) -> None:
        self.bar.close()


def save_trajectory(records: dict[str, np.ndarray], path: Path) -> None:
    """Per-frame records → Parquet (written to a temp name, then renamed)."""
    df = pd.DataFrame(records)
    tmp = path.with_name(path.name + ".partial")
    df.to_parquet(tmp, index=False)
    tmp.replace(path)


def finish(summary: dict[str, Any], out_dir: Path, as_json: bool, human: str) -> None:
    """Write summary.json, print, and exit non-zero when the run failed."""
    summary = {k: _clean(v) for k, v in summary.items()}
    summary.setdefault("software_version", __version__)
    write_json(out_dir / "summary.json", summary)
    if as_json:
        click.echo(json.dumps(summary, indent=2, sort_keys=True))
    else:
        click.echo(human)
    reason = summary.get("stop_reason")
    if reason in ("error", "camera_timeout", "voltage_limit", "processing_overrun"):
        click.echo(f"error: run stopped ({reason}): {summary.get('error')}; outputs at 0 V; "
                   f"data so far kept in {out_dir}", err=True)
        raise SystemExit(1)
    if reason in ("interrupted", "terminated"):
        click.echo(f"stopped ({reason}); outputs at 0 V; data so far kept in {out_dir}",
                   err=True)
        raise SystemExit(130 if reason == "interrupted" else 143)


def _clean(v: Any) -> Any:
    if isinstance(v, float) and not math.isfinite(v):
        return None
    if isinstance(v, np.generic):
        return _clean(v.item())
    return v
