"""Calibration protocols: stagnation point, strain rate per volt and drift per volt.

Two methods. On an instrument with the sample in it (no tracers, one object at a time):
:func:`calibrate_instrument` / :class:`InstrumentPlan` (the run-engine protocols of
:mod:`ekstretch.protocols.calibrate_instrument`: streak image + one held object). On the twin
with a dense tracer sample: :func:`run_calibration` (this module; tracer velocimetry), used
by :func:`calibrate_twin`. :func:`truth_calibration` gives the twin's exact values.

The tracer-velocimetry protocol:

Runs over the :class:`~ekstretch.hardware.base.Camera` and
:class:`~ekstretch.hardware.base.VoltageOutput` interfaces, so the same code drives the twin
and a real microscope. Sequence (all at Vs = ``plan.voltage_V`` unless stated)::

    fill      V1 = V2 = Vs, wait ``fill_s`` (free particles spread over the field)
    streak    long exposure = sum of the frames of ``streak_s`` (the paper's method)
    movie 0   velocimetry movie at V1 = V2 = Vs, ``movie_s``
    movie +d  V1 = Vs + d, V2 = Vs − d, ``step_s``
    movie −d  V1 = Vs − d, V2 = Vs + d, ``step_s``
    zero      outputs to 0 V (also on any error: try/finally)

Frames of the movies are reduced to particle centroids as they arrive (no frame is kept).
Analysis: streak fit → (a); one joint flow fit over the three movies → stagnation point,
ε̇ and the per-movie x offsets (b, c). The final stagnation point is the inverse-variance
mean of (a) and (b), its error inflated by the Birge ratio when they disagree; if one method
fails the other is used alone (``Calibration.method`` says which).
"""

from __future__ import annotations

import copy
import datetime as _dt
import math
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import pandas as pd

from ekstretch import __version__
from ekstretch.calibration import (
    Calibration,
    CalibrationError,
    FlowFit,
    StreakFit,
    VelocitySamples,
    combine_estimates,
    detect_particles,
    drift_per_volt,
    fit_flow,
    fit_streak_stagnation,
    link_tracks,
    velocity_samples,
)
from ekstretch.clock import Clock
from ekstretch.config import Settings
from ekstretch.hardware.base import Camera, VoltageOutput
from ekstretch.protocols.calibrate_instrument import InstrumentPlan, calibrate_instrument

__all__ = [
    "CalibrationPlan",
    "InstrumentPlan",
    "ProgressCallback",
    "analyse_calibration",
    "calibrate_instrument",
    "calibrate_twin",
    "run_calibration",
    "truth_calibration",
    "twin_tracer_settings",
    "write_truth_calibration",
]

ProgressCallback = Callable[[str, float], None]
"""``progress(stage, fraction_done)``; stages: fill, streak, movie 0, movie +d, movie -d,
analysis, done."""

#: tracer concentration for calibration in the twin, pM (≈ 45 particles in a 110 µm field)
TWIN_TRACER_CONCENTRATION_PM = 3.0
TWIN_TRACER_MAX_OBJECTS = 400


@dataclass(frozen=True)
class CalibrationPlan:
    """What the calibration acquires (V, s, µm). Defaults take ≈ 29 s of device time.

    Attributes:
        voltage_V: stretching voltage Vs = (V1 + V2)/2 of all images, V.
        step_V: d of the drift step test (V1 = Vs ± d, V2 = Vs ∓ d), V.
        fill_s: wait at Vs before imaging, s.
        streak_s: long-exposure duration (sum of frames), s.
        movie_s: velocimetry movie at V1 = V2, s.
        step_s: each of the two step movies, s.
        roi_px: square ROI side centred on the sensor, px (None: settings.tracking.search_px).
        frame_s: camera frame period, s (None: settings.timing.frame_s).
        exposure_s: exposure of the movie frames, s (None: settings.timing.exposure_s); the
            streak frames are always exposed for the whole frame period (continuous).
        settle_frames: frames discarded after each voltage change.
        search_range_um: trackpy search range, µm.
        fit_radius_um: velocity vectors farther than this from the centre are not fitted, µm.
        min_track_frames: shortest track used, frames.
        min_tracks: fewer tracks in the flow fit → CalibrationError (too few tracers).
        max_sigma_um: a stagnation-point standard error above this → CalibrationError, µm.
        timeout_s: camera frame timeout, s.
    """

    voltage_V: float = 100.0
    step_V: float = 10.0
    fill_s: float = 5.0
    streak_s: float = 6.0
    movie_s: float = 8.0
    step_s: float = 5.0
    roi_px: int | None = None
    frame_s: float | None = None
    exposure_s: float | None = None
    settle_frames: int = 1
    search_range_um: float = 6.0
    fit_radius_um: float = 40.0
    min_track_frames: int = 5
    min_tracks: int = 30
    max_sigma_um: float = 1.0
    timeout_s: float = 2.0

    @property
    def device_time_s(self) -> float:
        """Acquisition time on the device clock, s (without settle frames)."""
        return self.fill_s + self.streak_s + self.movie_s + 2 * self.step_s

    def check(self, v_max_V: float) -> None:
        """Raise ValueError for voltages outside [0, v_max_V] or non-positive durations."""
        vs, d = self.voltage_V, self.step_V
        if not (math.isfinite(vs) and vs > 0):
            raise ValueError(f"voltage_V must be > 0, got {vs!r}")
        if not (math.isfinite(d) and d > 0):
            raise ValueError(f"step_V must be > 0, got {d!r}")
        if vs + d > v_max_V or vs - d < 0:
            raise ValueError(
                f"voltage_V={vs} with step_V={d} needs electrode voltages {vs - d:g}…{vs + d:g} V"
                f" inside [0, {v_max_V:g}] V"
            )
        for name in ("streak_s", "movie_s", "step_s"):
            if not getattr(self, name) > 0:
                raise ValueError(f"{name} must be > 0, got {getattr(self, name)!r}")
        if not self.fill_s >= 0:
            raise ValueError(f"fill_s must be >= 0, got {self.fill_s!r}")


def twin_tracer_settings(
    settings: Settings,
    concentration_pM: float = TWIN_TRACER_CONCENTRATION_PM,
    max_objects: int = TWIN_TRACER_MAX_OBJECTS,
) -> Settings:
    """A copy of ``settings`` with enough free particles for calibration in the twin
    (sample concentration and object cap raised, never lowered)."""
    s = copy.deepcopy(settings)
    s.sample.concentration_pM = max(s.sample.concentration_pM, concentration_pM)
    s.sample.max_objects = max(s.sample.max_objects, max_objects)
    return s


def _centred_roi(camera: Camera, side: int) -> tuple[int, int, int, int]:
    h, w = camera.sensor_shape
    side = int(min(side, h, w))
    return ((w - side) // 2, (h - side) // 2, side, side)


def run_calibration(
    camera: Camera,
    output: VoltageOutput,
    clock: Clock,
    settings: Settings,
    plan: CalibrationPlan | None = None,
    progress: ProgressCallback | None = None,
) -> Calibration:
    """Acquire and analyse a calibration; outputs are at 0 V when this returns or raises.

    Args:
        camera, output: the devices (sim or real).
        clock: the loop's clock (virtual for the twin); used for the fill wait.
        settings: validated settings (camera timing, tracking sizes).
        plan: durations and voltages (defaults: :class:`CalibrationPlan`).
        progress: optional ``progress(stage, fraction)`` callback.

    Raises:
        ValueError: the plan's voltages exceed the output's range.
        CalibrationError: the velocimetry failed, too few tracks (``plan.min_tracks``), a
            stagnation-point error above ``plan.max_sigma_um``, or no positive drift.
        HardwareError: a device failed (outputs are zeroed first).
    """
    plan = plan or CalibrationPlan()
    plan.check(output.v_max_V)
    report = progress or (lambda stage, frac: None)
    frame_s = plan.frame_s or settings.timing.frame_s
    exposure_s = plan.exposure_s or min(settings.timing.exposure_s, frame_s)
    roi = _centred_roi(camera, plan.roi_px or settings.tracking.search_px)
    pixel_um = float(camera.pixel_um)
    vs, d = plan.voltage_V, plan.step_V
    segments = [(0, 0.0, plan.movie_s, "movie 0"), (1, d, plan.step_s, "movie +d"),
                (2, -d, plan.step_s, "movie -d")]
    detections: dict[int, pd.DataFrame] = {}
    times: dict[int, dict[int, float]] = {}
    try:
        output.zero()
        camera.stop_sequence()
        camera.set_roi(*roi)
        camera.set_exposure(frame_s, frame_s)
        output.write(vs, vs)
        report("fill", 0.0)
        clock.sleep_until(clock.now() + plan.fill_s)
        report("streak", 0.0)
        streak = _long_exposure(camera, plan, frame_s, report)
        camera.set_exposure(exposure_s, frame_s)
        for group, dv, duration, stage in segments:
            report(stage, 0.0)
            output.write(vs + dv, vs - dv)
            det, tt = _movie(camera, plan, frame_s, duration, stage, report)
            detections[group], times[group] = det, tt
    finally:
        output.zero()
        camera.stop_sequence()
    report("analysis", 0.0)
    cal = analyse_calibration(
        streak, detections, times, {0: 0.0, 1: d, 2: -d}, roi=roi, pixel_um=pixel_um,
        plan=plan, frame_s=frame_s, exposure_s=exposure_s,
    )
    report("done", 1.0)
    return cal


def _long_exposure(camera: Camera, plan: CalibrationPlan, frame_s: float,
                   report: ProgressCallback) -> np.ndarray:
    """Sum of the frames of ``plan.streak_s`` (float64, ADU): the long exposure."""
    n = max(1, int(round(plan.streak_s / frame_s)))
    camera.start_sequence()
    for _ in range(plan.settle_frames):
        camera.next_frame(plan.timeout_s)
    acc = camera.next_frame(plan.timeout_s).image.astype(np.float64)
    for k in range(1, n):
        acc += camera.next_frame(plan.timeout_s).image
        if k % 20 == 0:
            report("streak", k / n)
    camera.stop_sequence()
    return acc


def _movie(camera: Camera, plan: CalibrationPlan, frame_s: float, duration_s: float,
           stage: str, report: ProgressCallback) -> tuple[pd.DataFrame, dict[int, float]]:
    """Particle centroids of a movie (x, y in frame index px; frame number) and the
    mid-exposure time of each frame."""
    n = max(2, int(round(duration_s / frame_s)))
    camera.start_sequence()
    for _ in range(plan.settle_frames):
        camera.next_frame(plan.timeout_s)
    xs, ys, fs = [], [], []
    times: dict[int, float] = {}
    for k in range(n):
        fr = camera.next_frame(plan.timeout_s)
        x, y, _ = detect_particles(fr.image)
        xs.append(x)
        ys.append(y)
        fs.append(np.full(x.size, fr.frame_number, dtype=np.int64))
        times[fr.frame_number] = fr.t_exposure_end_s - 0.5 * fr.exposure_s
        if k % 20 == 0:
            report(stage, k / n)
    camera.stop_sequence()
    det = pd.DataFrame({"x": np.concatenate(xs), "y": np.concatenate(ys),
                        "frame": np.concatenate(fs)})
    return det, times


def analyse_calibration(
    streak: np.ndarray,
    detections: dict[int, pd.DataFrame],
    frame_times_s: dict[int, dict[int, float]],
    step_V: dict[int, float],
    *,
    roi: tuple[int, int, int, int],
    pixel_um: float,
    plan: CalibrationPlan,
    frame_s: float,
    exposure_s: float,
) -> Calibration:
    """Turn the acquired data into a :class:`Calibration` (see the module docstring).

    ``detections[g]`` are the centroids of movie g (frame index px), ``step_V[g]`` its
    (V1 − V2)/2; group 0 is the movie at V1 = V2.
    """
    ox, oy = roi[0] + 0.5, roi[1] + 0.5  # frame index → sensor px
    streak_fit: StreakFit | None = None
    notes: dict[str, str] = {}
    try:
        streak_fit = fit_streak_stagnation(streak)
    except CalibrationError as exc:
        notes["streak_error"] = str(exc)
    parts: list[VelocitySamples] = []
    offset = 0
    search_px = plan.search_range_um / pixel_um
    for g, det in sorted(detections.items()):
        tracks = link_tracks(det, search_px, min_length=plan.min_track_frames)
        if tracks.empty:
            continue
        vel = velocity_samples(tracks, frame_times_s[g], group=g, track_offset=offset)
        offset += int(tracks["particle"].max()) + 1
        parts.append(vel)
    samples = VelocitySamples.concatenate(parts)
    centre = (streak_fit.x_px, streak_fit.y_px) if streak_fit is not None else None
    flow: FlowFit = fit_flow(samples, center_px=centre,
                             max_radius_px=plan.fit_radius_um / pixel_um)
    if flow.n_tracks < plan.min_tracks:
        raise CalibrationError(
            f"only {flow.n_tracks} particle tracks (need {plan.min_tracks}): too few free "
            "tracer particles in the field (raise their concentration or the movie duration)"
        )
    drift, drift_se = drift_per_volt(flow, step_V, pixel_um)
    if not drift > 0:
        raise CalibrationError(
            f"the step test gave a drift of {drift:.3g} µm/(s·V): V1 > V2 should move objects "
            "towards −x (check the electrode wiring)"
        )
    est_x = [(flow.x_px, flow.sigma_x_px)]
    est_y = [(flow.y_px, flow.sigma_y_px)]
    method = "velocimetry"
    if streak_fit is not None and math.isfinite(streak_fit.sigma_x_px):
        est_x.append((streak_fit.x_px, streak_fit.sigma_x_px))
        est_y.append((streak_fit.y_px, streak_fit.sigma_y_px))
        method = "streak+velocimetry"
    x, sx, birge_x = combine_estimates(est_x)
    y, sy, birge_y = combine_estimates(est_y)
    if max(sx, sy) * pixel_um > plan.max_sigma_um:
        raise CalibrationError(
            f"stagnation point uncertain by ({sx * pixel_um:.2g}, {sy * pixel_um:.2g}) µm "
            f"(limit {plan.max_sigma_um:g} µm): more tracers or a longer movie needed"
        )
    vs = plan.voltage_V
    return Calibration(
        stagnation_px=(x + ox, y + oy),
        stagnation_sigma_px=(sx, sy),
        pixel_um=pixel_um,
        strain_rate_per_s_per_V=flow.strain_rate_per_s / vs,
        drift_um_per_s_per_V=drift,
        voltage_V=vs,
        method=method,
        n_tracks=flow.n_tracks,
        timestamp=_dt.datetime.now(_dt.UTC).isoformat(timespec="seconds"),
        software_version=__version__,
        strain_rate_sigma_per_s_per_V=flow.sigma_strain_rate_per_s / vs,
        drift_sigma_um_per_s_per_V=drift_se,
        step_V=plan.step_V,
        n_vectors=flow.n_vectors,
        roi=(int(roi[0]), int(roi[1]), int(roi[2]), int(roi[3])),
        frame_s=frame_s,
        exposure_s=exposure_s,
        streak_px=None if streak_fit is None else (streak_fit.x_px + ox, streak_fit.y_px + oy),
        streak_sigma_px=None if streak_fit is None else (streak_fit.sigma_x_px,
                                                          streak_fit.sigma_y_px),
        velocimetry_px=(flow.x_px + ox, flow.y_px + oy),
        velocimetry_sigma_px=(flow.sigma_x_px, flow.sigma_y_px),
        extra={
            "strain_rate_per_s": flow.strain_rate_per_s,
            "n_outliers": flow.n_outliers,
            "velocity_noise_um_per_s": flow.noise_px_per_s * pixel_um,
            "birge_ratio_xy": [birge_x, birge_y],
            "streak_pixels": 0 if streak_fit is None else streak_fit.n_pixels,
            "streak_rms_angle_rad": None if streak_fit is None else streak_fit.rms_angle_rad,
            "offsets_um_per_s": {str(g): [u * pixel_um, v * pixel_um]
                                 for g, (u, v) in flow.offsets_px_per_s.items()},
            "step_V_by_movie": {str(g): dv for g, dv in step_V.items()},
            **notes,
        },
    )


def tracer_settings_for(settings: Settings) -> Settings:
    """Settings of a tracer sample for calibrating the twin before an experiment.

    The device (field, camera, electronics) is the experiment's, so the calibration transfers.
    Bead experiments calibrate on their own beads at a raised concentration. DNA experiments
    calibrate on 190 nm tracer beads given the DNA's electrokinetic mobility — the strain rate
    and drift scale with mobility, so equal mobility gives the DNA's numbers, and simulating
    hundreds of free chains for a streak image would cost minutes. (On a real device, calibrate
    with the sample itself or with tracers of known, equal mobility.)
    """
    from ekstretch.config import settings_for_preset

    s = copy.deepcopy(settings)
    if s.object.kind == "dna":
        bead = settings_for_preset("bead190", s)
        s.object = bead.model_copy(update={"mobility_um2_per_V_s": s.object.mobility_um2_per_V_s})
        s.sample.mixture = {}
    return twin_tracer_settings(s)


def calibrate_twin(settings: Settings, progress: ProgressCallback | None = None) -> Calibration:
    """Calibrate a fresh twin of the same device loaded with tracers (see tracer_settings_for);
    outputs at 0 V on every exit."""
    from ekstretch.protocols.backend import make_instrument

    cal_settings = tracer_settings_for(settings)
    ins = make_instrument(cal_settings, "sim")
    try:
        return run_calibration(ins.camera, ins.output, ins.clock, cal_settings, progress=progress)
    finally:
        ins.close()


def truth_calibration(microscope: Any) -> Calibration:
    """The twin's exact calibration: its true stagnation point and field coefficients for the
    configured object's mobility. For simulations that skip the calibration run (tests,
    benchmarks, teaching); a real instrument is always calibrated by measurement."""
    mu = abs(microscope.settings.object.mobility_um2_per_V_s)
    c = microscope.field_coefficients
    return Calibration(
        stagnation_px=tuple(microscope.stagnation_px), stagnation_sigma_px=(0.0, 0.0),
        pixel_um=microscope.pixel_um, strain_rate_per_s_per_V=c.strain_rate_per_V * mu,
        drift_um_per_s_per_V=c.drift_per_V * mu, voltage_V=0.0, method="truth", n_tracks=0,
        timestamp=_dt.datetime.now(_dt.UTC).isoformat(timespec="seconds"),
        software_version=__version__,
    )


def write_truth_calibration(
    path: str | Path, settings: Settings | str, **overrides: Any
) -> Path:
    """Write the twin's exact calibration to ``path`` for ``settings`` (or a preset name plus
    ``load_settings`` overrides, e.g. ``seed=3``)."""
    from ekstretch.config import load_settings
    from ekstretch.physics.microscope import SimulatedMicroscope

    if isinstance(settings, str):
        settings = load_settings(settings, overrides=overrides)
    return truth_calibration(SimulatedMicroscope(settings, inflow=False)).to_json(path)
