"""``ekstretch sort``: classify each trapped molecule and send it to the left or right outlet.

Settings come as for every experiment (preset ← ``--config`` TOML ← options); the sort's own
settings may sit in a ``[sort]`` table of the same TOML file (see :class:`SortConfig`), and the
options override them.
"""

from __future__ import annotations

import copy
import math
from dataclasses import asdict
from typing import TYPE_CHECKING, Any, Literal

import click
from pydantic import BaseModel, ConfigDict, Field, ValidationError

from ekstretch.commands.common import settings_options
from ekstretch.commands.experiment import (
    DURATION,
    dashboard_options,
    experiment_options,
    finish,
    fit_time_step,
    timing_overrides,
    unstable_override,
)

if TYPE_CHECKING:
    from ekstretch.protocols.classify import Classifier

DEFAULT_MIXTURE = "lambda:t4=1:1"


class SortConfig(BaseModel):
    """The ``[sort]`` table of a settings TOML file (all optional; options override).

    ``classifier``: ``extension`` | ``intensity`` | ``shape`` | ``module:function`` |
    ``path/file.py:function``; ``threshold`` in the classified feature's units; ``sides``:
    preset → side (the ground truth side of each class, and the built-ins' class labels).
    """

    model_config = ConfigDict(extra="forbid")

    classifier: str = "extension"
    threshold: float | None = None
    long_side: Literal["left", "right"] = "right"
    sides: dict[str, Literal["left", "right"]] = Field(default_factory=dict)
    left_um: float = Field(-30.0, lt=0)
    right_um: float = Field(40.0, gt=0)
    move_speed_um_per_s: float = Field(10.0, gt=0)
    move_V: float = Field(5.0, ge=0)
    relax_s: float = Field(3.0, ge=0)
    search_V: float = Field(20.0, ge=0)
    stretch_V: float = Field(50.0, ge=0)
    intensity_tolerance: float = Field(0.25, ge=0, lt=1)
    feedforward: bool = True


def _merge(base: dict, extra: dict) -> dict:
    out = copy.deepcopy(base)
    for k, v in extra.items():
        out[k] = _merge(out[k], v) if isinstance(v, dict) and isinstance(out.get(k), dict) else v
    return out


def load_sort_settings(
    preset: str | None, config_path: str | None, cli: dict[str, Any]
) -> tuple[Any, SortConfig]:
    """Settings and the [sort] table: preset ← TOML file (minus [sort]) ← ``cli`` overrides
    ('section.field' keys, None = unset). ``sample.mixture`` picks the default preset (the
    mixture's longest molecule, whose tracking ROI fits every class)."""
    from ekstretch.commands.common import settings_refused
    from ekstretch.config import (
        ConfigError,
        load_settings,
        read_settings_file,
        settings_for_preset,
        validate_for_run,
    )

    file_data: dict[str, Any] = {}
    if config_path is not None:
        try:
            file_data = read_settings_file(config_path)
        except ConfigError as exc:
            raise settings_refused(exc) from None
    try:
        sort_cfg = SortConfig.model_validate(file_data.pop("sort", {}))
    except ValidationError as exc:
        lines = [f"sort.{'.'.join(map(str, e['loc']))} = {e.get('input')!r}: {e['msg']}"
                 for e in exc.errors()]
        raise click.UsageError("invalid [sort] settings: " + "; ".join(lines)) from None
    nested: dict[str, Any] = {}
    for key, value in cli.items():
        if value is None:
            continue
        node = nested
        *parents, last = key.split(".")
        for p in parents:
            node = node.setdefault(p, {})
        node[last] = value
    data = _merge(file_data, nested)
    name = preset or data.pop("preset", None)
    data.pop("preset", None)
    mixture = data.get("sample", {}).get("mixture") or {}
    if name is None and mixture:
        try:
            name = max(mixture, key=lambda n: settings_for_preset(n, None).contour_length_um)
        except ConfigError as exc:
            raise click.UsageError(str(exc)) from None
    try:
        s = load_settings(name or "t4", None, data)
        validate_for_run(s)
    except ConfigError as exc:
        raise settings_refused(exc) from None
    return s, sort_cfg


def _mixture_option(ctx: click.Context | None, param: click.Parameter | None,
                    value: str | None) -> Any:
    """--mixture callback: parsed and validated against the presets before anything runs."""
    if value is None:
        return None
    from ekstretch.config import preset_names
    from ekstretch.protocols.sort import parse_mixture

    try:
        mix = parse_mixture(value, preset_names())
    except ValueError as exc:
        raise click.BadParameter(str(exc), ctx=ctx, param=param) from None
    if len(mix) < 2:
        raise click.BadParameter(f"{value!r}: sorting needs at least two presets, e.g. "
                                 f"{DEFAULT_MIXTURE}", ctx=ctx, param=param)
    return mix


def _classifier_from_meta(meta: dict[str, Any]) -> Classifier:
    from ekstretch.protocols.classify import ThresholdClassifier, UserFunctionClassifier

    c = meta["classifier"]
    if "spec" in c:
        return UserFunctionClassifier.load(c["spec"])
    return ThresholdClassifier(**c)


@click.command()
@settings_options
@click.option("--mixture", callback=_mixture_option, default=None,
              help="Presets and abundances of the sample, e.g. lambda:t4=1:1 (default: "
                   "sample.mixture of --config, else lambda:t4=1:1).")
@click.option("--duration", type=DURATION, default=None,
              help="Experiment time: 30s, 30min, 4h, … (a bare number is seconds; default "
                   "10min; with --resume: the run's planned total, or a new total).")
@click.option("--classifier", default=None,
              help="extension (default) | intensity | shape | MODULE:FUNCTION | "
                   "FILE.py:FUNCTION (called with the features dict, returns 'left'/'right').")
@click.option("--threshold", type=float, default=None,
              help="Threshold of a built-in classifier, in its feature's units (default: "
                   "geometric mean of the two presets' expected values).")
@click.option("--long-side", type=click.Choice(["left", "right"]), default=None,
              help="Side of the longest preset (default right).")
@click.option("--left-um", type=float, default=None, help="Left target x, µm (default −30).")
@click.option("--right-um", type=float, default=None, help="Right target x, µm (default 40).")
@click.option("--move-speed", type=click.FloatRange(min=0, min_open=True), default=None,
              help="Speed of the moving set-point, µm/s (default 10).")
@click.option("--move-voltage", type=click.FloatRange(min=0), default=None,
              help="Vs during the move, V (default 5).")
@click.option("--relax", "relax_s", type=click.FloatRange(min=0), default=None,
              help="Field-off relaxation after the decision, s (default 3).")
@click.option("--search-voltage", type=click.FloatRange(min=0), default=None,
              help="Vs while searching and capturing, V (default 20).")
@click.option("--stretch-voltage", type=click.FloatRange(min=0), default=None,
              help="Vs while stretching, V (default 50).")
@click.option("--gain", type=click.FloatRange(min=0), default=None,
              help="Proportional gain, V/µm (default: preset).")
@click.option("--resume", "resume_dir", type=click.Path(file_okay=False, exists=True),
              default=None, help="Continue an interrupted sort run in this folder.")
@experiment_options
@dashboard_options
@click.option("--out", type=click.Path(file_okay=False), default=None,
              help="Output folder (a new run).")
def sort(preset, config_path, seed, mixture, duration, classifier, threshold, long_side,
         left_um, right_um, move_speed, move_voltage, relax_s, search_voltage, stretch_voltage,
         gain, resume_dir, as_json, force, hardware, backend, calibration_path, controller,
         exposure_ms, frame_ms, timing, dashboard, out) -> None:
    """Capture, stretch, classify (by maximum extension by default), relax, move each molecule
    to the left or right outlet on a moving set-point, release; writes a dataset like
    ``stretch`` plus purity and recovery against the twin's truth in summary.json."""
    from ekstretch.commands.dataset_run import resume_run, run_session, start_run
    from ekstretch.control.controllers import controller_params, make_controller
    from ekstretch.protocols.classify import (
        ClassifierError,
        ThresholdClassifier,
        UserFunctionClassifier,
        intact_intensity_adu,
        make_classifier,
        plan_for_mixture,
    )
    from ekstretch.protocols.sort import SortParams, SortProtocol, sort_stretch_params

    if (out is None) == (resume_dir is None):
        raise click.UsageError("give either --out DIR (a new run) or --resume DIR")
    if resume_dir is not None:
        run = resume_run(resume_dir, hardware, "sort", duration)
        meta = run.plan
        p = sort_stretch_params(**meta["params"])
        sp = SortParams(**{**meta["sort"], "intensity_bands": tuple(
            tuple(b) for b in meta["sort"]["intensity_bands"])})
        try:
            clf = _classifier_from_meta(meta)
        except ClassifierError as exc:
            from ekstretch.data.runfolder import release_lock

            run.instrument.close()
            release_lock(run.root)
            raise click.UsageError(str(exc)) from None
        side_of_class = meta["side_of_class"]
    else:
        cli = {"sample.mixture": mixture, "seed": seed, "control.gain_V_per_um": gain,
               "control.timing": timing, "control.controller": controller,
               **unstable_override()}
        base, sc = load_sort_settings(preset, config_path, cli)
        ov = fit_time_step(timing_overrides(frame_ms, exposure_ms), base)
        s, sc = load_sort_settings(preset, config_path, {**cli, **ov})
        if not s.sample.mixture:
            s, sc = load_sort_settings(preset, config_path, {
                **cli, **ov, "sample.mixture": _mixture_option(None, None, DEFAULT_MIXTURE)})
        upd = {k: v for k, v in {
            "classifier": classifier, "threshold": threshold, "long_side": long_side,
            "left_um": left_um, "right_um": right_um, "move_speed_um_per_s": move_speed,
            "move_V": move_voltage, "relax_s": relax_s, "search_V": search_voltage,
            "stretch_V": stretch_voltage}.items() if v is not None}
        try:
            sc = SortConfig.model_validate({**sc.model_dump(), **upd})
        except ValidationError as exc:
            raise click.UsageError(str(exc)) from None
        vmax = s.device.electronics.v_max_V
        for v, name in ((sc.search_V, "--search-voltage"), (sc.stretch_V, "--stretch-voltage"),
                        (sc.move_V, "--move-voltage")):
            if v > vmax:
                raise click.UsageError(f"{name} {v} V exceeds the amplifier limit {vmax} V")
        from ekstretch.config import settings_for_preset

        total_s = duration or 600.0
        run = start_run(out, s, backend, hardware, calibration_path, as_json, force, {})
        cal = run.calibration
        eps = cal.strain_rate_per_s_per_V * sc.stretch_V
        try:
            plan = plan_for_mixture(s.sample.mixture, s, eps, sc.long_side, sc.sides)
            clf = make_classifier(sc.classifier, plan, sc.threshold)
        except ClassifierError as exc:
            from ekstretch.data.runfolder import abandon_new

            run.instrument.close()
            abandon_new(run.root)
            raise click.UsageError(str(exc)) from None
        bands = []
        for n in s.sample.mixture:
            obj = s.object if n == s.object.name else settings_for_preset(n, s)
            i0 = intact_intensity_adu(obj, s)
            bands.append(((1 - sc.intensity_tolerance) * i0, (1 + sc.intensity_tolerance) * i0))
        sp = SortParams(left_um=sc.left_um, right_um=sc.right_um,
                        move_speed_um_per_s=sc.move_speed_um_per_s, move_V=sc.move_V,
                        feedforward=sc.feedforward, relax_s=sc.relax_s,
                        intensity_bands=tuple(bands))
        p = sort_stretch_params(
            search_V=sc.search_V, stretch_V=sc.stretch_V, gain_V_per_um=s.control.gain_V_per_um,
            exclude_band_um=s.tracking.exclude_band_um or None, search_px=s.tracking.search_px,
            roi_px=s.tracking.roi_px, max_jump_um=s.tracking.jump_um,
            release_um=max(abs(sc.left_um), sc.right_um) + 15.0,
        )
        side_of_class = plan.side_of_class
        if isinstance(clf, UserFunctionClassifier):
            clf_meta: dict[str, Any] = {"spec": clf.spec}
        elif isinstance(clf, ThresholdClassifier):
            clf_meta = asdict(clf)
        else:
            raise TypeError(f"cannot record classifier {clf!r} in the run's plan")
        run.plan = {"params": p.__dict__, "sort": asdict(sp), "classifier": clf_meta,
                    "side_of_class": plan.side_of_class, "expected_features": plan.expected,
                    "duration_s": total_s, "search_V": p.search_V, "stretch_V": p.stretch_V,
                    "gain_V_per_um": p.gain_V_per_um, "equilibrate_s": p.equilibrate_s,
                    "mixture": dict(s.sample.mixture)}
    s, cal = run.settings, run.calibration
    ctrl = make_controller(s.control.controller, p.gain_V_per_um, p.search_V,
                           s.device.electronics.v_max_V,
                           **controller_params(s.control.controller, s, cal))

    def machine(r: Any) -> SortProtocol:
        t = s.tracking
        return SortProtocol(
            r.instrument.camera.sensor_shape, tuple(cal.stagnation_px),
            r.instrument.camera.pixel_um, p, s.timing.frame_s, s.device.electronics.v_max_V,
            t.threshold_adu, t.neighborhood, t.min_density, r.next_molecule_id, r.t_offset_s,
            classifier=clf, sort=sp, strain_rate_per_s_per_V=float(cal.strain_rate_per_s_per_V),
            drift_um_per_s_per_V=float(cal.drift_um_per_s_per_V), side_of_class=side_of_class)

    sm = run_session(run, "sort", dashboard, as_json, ctrl, machine)
    thr = getattr(clf, "threshold", None)

    def pct(v: Any) -> str:
        return f"{v:.0%}" if isinstance(v, float) and math.isfinite(v) else "n/a"

    def num(v: Any, fmt: str) -> str:
        return format(v, fmt) if isinstance(v, (int, float)) and math.isfinite(v) else "n/a"

    human = (
        f"{sm['sorted']} molecules sorted in {sm['elapsed_s'] / 60:.1f} min "
        f"({num(sm['molecules_per_hour'], '.0f')}/h): {sm['sent_left']} left, "
        f"{sm['sent_right']} right by {clf.name}"
        f"{f' (threshold {thr:.3g})' if thr is not None else ''}; purity "
        f"{pct(sm['purity'])}, recovery {pct(sm['recovery'])}; move rms error "
        f"{num(sm['move_rms_error_um_median'], '.2f')} µm (median); unsorted {sm['unsorted']}, "
        f"lost {sm['lost']}; stop: {sm['stop_reason']}\n"
        f"wrote {run.root}/ (molecules.parquet, molecules/, events.jsonl, summary.json)"
    )
    finish(sm, run.root, as_json, human)
