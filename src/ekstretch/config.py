"""Typed, validated settings for the instrument and the digital twin.

Settings are pydantic models, loaded from TOML and overlaid in this order: built-in defaults,
an object preset (``bead190``, ``bead800``, ``bead930``, ``lambda``, ``t4``), the user's TOML
file, then command-line overrides. Every value is validated before anything runs: every
number finite and within physical bounds declared with its field, the camera able to deliver
the frame and exposure, the watchdog on; a bad value raises :class:`ConfigError` whose message
is one line naming the field, the value and the allowed range. :func:`validate_for_run` adds
the checks that need physics (the P gain against the predicted instability gain) or the
hardware profile; bounds and rationale are in ``docs/device.md`` ("Settings bounds").

Where each default comes from is documented in ``docs/device.md``. Tags used there:
[paper] the specification paper, [lit] literature, [est] our estimate/derivation.
"""

from __future__ import annotations

import copy
import hashlib
import json
import math
import os
import stat
import tomllib
import warnings
from pathlib import Path
from typing import Any, Literal

from pydantic import BaseModel, ConfigDict, Field, ValidationError, model_validator

KT_BOLTZMANN_J_PER_K = 1.380649e-23


class ConfigError(ValueError):
    """A setting is invalid; the one-line message names the field, the value and what is
    allowed."""


SettingsError = ConfigError
"""Alias: the one error type of settings validation (loading and :func:`validate_for_run`)."""

UNSTABLE_GAIN_FACTOR = 1.5
"""The P gain may be at most this multiple of the predicted instability gain
(:func:`instability_gain_V_per_um`) unless ``control.allow_unstable_gain`` is set."""

UNSTABLE_GAIN_FACTOR_ALLOWED = 10.0
"""With ``control.allow_unstable_gain`` the P gain is still bounded, by this multiple."""

MAX_WATCHDOG_S = 10.0
"""Longest time without a frame before the watchdog sets 0 V (watchdog_frames × frame_s), s."""

MAX_SOLVE_CELLS_PER_SIDE = 1000
"""Largest field-solve grid, cells per side (2·solve_half_extent_um/grid_um)."""


class _Model(BaseModel):
    model_config = ConfigDict(
        extra="forbid", validate_assignment=True, frozen=False, allow_inf_nan=False
    )


class GeometryConfig(_Model):
    """Cross-slot channel geometry, µm."""

    arm_width_um: float = Field(172.0, ge=5, le=5000, description="width of each arm [est]")
    arm_length_um: float = Field(
        5000.0, ge=100, le=100_000, description="centre to reservoir [est]"
    )
    depth_um: float = Field(2.0, ge=0.1, le=200, description="slit height [paper]")
    solve_half_extent_um: float = Field(
        400.0, gt=0, le=100_000, description="resolved part of the cross"
    )
    grid_um: float = Field(2.0, ge=0.1, le=100, description="finite-volume cell size")
    arm_resistance_factors: tuple[float, float, float, float] = Field(
        (1.0, 1.08, 1.0, 1.06),
        description="resistance multipliers of left, right, bottom, top arms [est]",
    )

    @model_validator(mode="after")
    def _check(self) -> GeometryConfig:
        if not self.arm_width_um / 2 < self.solve_half_extent_um <= self.arm_length_um:
            raise ValueError(
                f"solve_half_extent_um={self.solve_half_extent_um} must lie in "
                f"(arm_width_um/2, arm_length_um] = ({self.arm_width_um / 2}, "
                f"{self.arm_length_um}]"
            )
        if self.grid_um > self.arm_width_um / 4:
            raise ValueError(
                f"grid_um={self.grid_um} must be <= arm_width_um/4 = {self.arm_width_um / 4}"
            )
        cells = 2 * self.solve_half_extent_um / self.grid_um
        if cells > MAX_SOLVE_CELLS_PER_SIDE:
            raise ValueError(
                f"grid_um={self.grid_um} gives {cells:.0f} cells per side of the field solve; "
                f"allowed: 2*solve_half_extent_um/grid_um <= {MAX_SOLVE_CELLS_PER_SIDE} "
                f"(grid_um >= {2 * self.solve_half_extent_um / MAX_SOLVE_CELLS_PER_SIDE:g})"
            )
        for f in self.arm_resistance_factors:
            if not 0.1 <= f <= 10:
                raise ValueError(
                    f"arm_resistance_factors={list(self.arm_resistance_factors)}: each must lie "
                    "in [0.1, 10]"
                )
        return self


class ElectronicsConfig(_Model):
    """DAQ analog outputs and the high-voltage amplifier."""

    daq_max_V: float = Field(10.0, gt=0, le=20, description="DAQ output range upper limit [est]")
    amplifier_gain_V_per_V: float = Field(20.0, gt=0, le=1000, description="[est]")
    v_max_V: float = Field(
        200.0, gt=0, le=1000, description="electrode voltage limit [paper: ~200 V]"
    )
    slew_rate_V_per_us: float = Field(60.0, gt=0, le=10_000, description="[paper]")

    @model_validator(mode="after")
    def _check(self) -> ElectronicsConfig:
        reach = self.daq_max_V * self.amplifier_gain_V_per_V
        if self.v_max_V > reach + 1e-9:
            raise ValueError(
                f"v_max_V={self.v_max_V} exceeds what the amplifier can produce: "
                f"daq_max_V*amplifier_gain_V_per_V = {reach}"
            )
        return self


class OpticsConfig(_Model):
    """Objective, illumination and background."""

    magnification: float = Field(60.0, ge=1, le=500, description="[paper]")
    camera_pixel_um: float = Field(
        11.0, ge=0.5, le=100, description="sensor pixel pitch [lit: Prime 95B]"
    )
    psf_sigma_um: float = Field(
        0.30, ge=0.02, le=10, description="Gaussian PSF σ in the sample incl. slit defocus [est]"
    )
    background_photons_per_px_per_s: float = Field(
        100.0, ge=0, le=1e9, description="autofluorescence + stray light [est]"
    )
    photobleach_rate_per_s: float = Field(
        0.002, ge=0, le=1000, description="per second of illumination [est]"
    )

    @property
    def pixel_um(self) -> float:
        """Pixel size in the sample plane, µm (11 µm / 60 = 0.183 µm)."""
        return self.camera_pixel_um / self.magnification


class CameraConfig(_Model):
    """sCMOS camera (Photometrics Prime 95B–like)."""

    sensor_width_px: int = Field(1200, ge=64, le=8192, description="[lit]")
    sensor_height_px: int = Field(1200, ge=64, le=8192, description="[lit]")
    qe: float = Field(0.95, gt=0, le=1, description="quantum efficiency [lit]")
    read_noise_e: float = Field(1.6, ge=0, le=1000, description="[lit]")
    gain_e_per_adu: float = Field(
        1.25, ge=0.01, le=1000, description="[est] 16-bit ADC spans the 80 000 e⁻ full well"
    )
    offset_adu: float = Field(100.0, ge=0, le=60_000, description="[est]")
    bit_depth: int = Field(16, ge=8, le=16, description="[lit]")
    full_well_e: float = Field(80000.0, ge=100, le=1e8, description="[lit]")
    dark_current_e_per_px_per_s: float = Field(0.5, ge=0, le=1e6, description="[est]")
    hot_pixel_fraction: float = Field(2e-4, ge=0, le=0.01, description="[est]")
    hot_pixel_e_per_s: float = Field(200.0, ge=0, le=1e8, description="hot-pixel excess dark [est]")
    line_time_us: float = Field(20.0, ge=0.1, le=1000, description="rolling readout per row [lit]")
    min_exposure_us: float = Field(
        10.0, ge=0.1, le=1e6, description="shortest exposure the camera can do [est]"
    )
    transfer_MB_per_s: float = Field(400.0, ge=1, le=1e6, description="host transfer rate [est]")
    view_offset_um: tuple[float, float] = Field(
        (0.0, 0.0), description="device position of the sensor centre, µm [est]"
    )

    @model_validator(mode="after")
    def _check(self) -> CameraConfig:
        if self.offset_adu >= 2**self.bit_depth - 1:
            raise ValueError(
                f"offset_adu={self.offset_adu} must be < 2**bit_depth - 1 = "
                f"{2**self.bit_depth - 1}"
            )
        if max(abs(v) for v in self.view_offset_um) > 10_000:
            raise ValueError(
                f"view_offset_um={list(self.view_offset_um)}: each must lie in [-10000, 10000]"
            )
        return self

    def readout_s(self, n_rows: int) -> float:
        """Rolling readout time of an ROI of n_rows rows, s."""
        return n_rows * self.line_time_us * 1e-6

    def transfer_s(self, n_pixels: int) -> float:
        """Host transfer time of a 16-bit frame of n_pixels pixels, s."""
        return 2.0 * n_pixels / (self.transfer_MB_per_s * 1e6)


class DeviceConfig(_Model):
    """The whole instrument."""

    geometry: GeometryConfig = Field(default_factory=GeometryConfig)
    electronics: ElectronicsConfig = Field(default_factory=ElectronicsConfig)
    optics: OpticsConfig = Field(default_factory=OpticsConfig)
    camera: CameraConfig = Field(default_factory=CameraConfig)
    temperature_K: float = Field(293.15, gt=250, lt=380, description="[paper: room temp.]")
    viscosity_Pa_s: float = Field(1.0e-3, ge=1e-4, le=10, description="buffer viscosity [est]")

    @property
    def kT_pN_um(self) -> float:
        """Thermal energy, pN·µm."""
        return KT_BOLTZMANN_J_PER_K * self.temperature_K * 1e18


MAX_MOBILITY_UM2_PER_V_S = 2.0e5
"""Largest |mobility|, µm²/(V·s) (2×10⁻³ cm²/(V·s), above small ions in water)."""

MIN_MOBILITY_UM2_PER_V_S = 10.0
"""Smallest |mobility|, µm²/(V·s): below it no field of the device moves the object."""


class ObjectConfig(_Model):
    """The object to trap: a fluorescent bead or a DNA molecule."""

    name: str = Field("bead190", pattern=r"^[A-Za-z0-9_.+-]{1,64}$",
                      description="letters, digits, _ . + - (used in file names)")
    kind: Literal["bead", "dna"] = "bead"
    diameter_um: float = Field(0.19, ge=0.001, le=50, description="bead diameter [paper]")
    diffusion_um2_per_s: float = Field(
        2.0, gt=0, le=1000, description="in-plane (CoM) D [est]"
    )
    mobility_um2_per_V_s: float = Field(
        -17900.0,
        ge=-MAX_MOBILITY_UM2_PER_V_S,
        le=MAX_MOBILITY_UM2_PER_V_S,
        description="net electrokinetic mobility; negative moves towards higher potential [est]",
    )
    photons_per_s: float = Field(
        4.0e5, gt=0, le=1e12,
        description="detected-path photon rate (bead) or per kbp (DNA) [est]",
    )
    # DNA only
    base_pairs: int = Field(0, ge=0, le=10_000_000, description="[paper]")
    contour_length_um: float = Field(0.0, ge=0, le=5000, description="stained contour [lit/est]")
    persistence_length_um: float = Field(0.053, ge=0.001, le=100, description="[lit]")
    n_springs: int = Field(0, ge=0, le=200, description="bead-spring model springs [lit]")
    relaxation_time_s: float = Field(
        0.0, ge=0, le=10_000, description="⟨x²⟩ relaxation time [lit/est]"
    )
    broken_fraction: float = Field(0.0, ge=0, lt=1, description="fraction arriving broken")

    @model_validator(mode="after")
    def _check(self) -> ObjectConfig:
        if abs(self.mobility_um2_per_V_s) < MIN_MOBILITY_UM2_PER_V_S:
            raise ValueError(
                f"mobility_um2_per_V_s={self.mobility_um2_per_V_s}: |mobility| must lie in "
                f"[{MIN_MOBILITY_UM2_PER_V_S:g}, {MAX_MOBILITY_UM2_PER_V_S:g}] µm²/(V·s)"
            )
        if self.kind == "dna":
            for f in ("base_pairs", "contour_length_um", "n_springs", "relaxation_time_s"):
                if not getattr(self, f) > 0:
                    raise ValueError(f"{f}={getattr(self, f)} must be > 0 for a DNA object")
        return self

    @property
    def brightness_photons_per_s(self) -> float:
        """Total detected photon rate of an intact object, photons/s."""
        if self.kind == "dna":
            return self.photons_per_s * self.base_pairs / 1000.0
        return self.photons_per_s


class SampleConfig(_Model):
    """Molecules or beads flowing through the device."""

    concentration_pM: float = Field(
        0.02, ge=0, le=1000,
        description="sets the inflow rate from the two compressional inlets [est]",
    )
    mixture: dict[str, float] = Field(
        default_factory=dict,
        description="preset name → relative abundance (empty: the object preset only)",
    )
    max_objects: int = Field(
        12, ge=1, le=1000, description="cap on simultaneously simulated objects"
    )

    @model_validator(mode="after")
    def _check(self) -> SampleConfig:
        for name, w in self.mixture.items():
            if not 0 <= w <= 1e6:
                raise ValueError(f"mixture[{name!r}]={w}: abundances must lie in [0, 1e6]")
        if self.mixture and not sum(self.mixture.values()) > 0:
            raise ValueError(f"mixture={self.mixture}: at least one abundance must be > 0")
        return self


class TimingConfig(_Model):
    """Camera timing and the simulator's time step, s."""

    frame_s: float = Field(
        0.035, ge=1e-3, le=1.0, description="frame period [est from paper Fig. 4]"
    )
    exposure_s: float = Field(
        0.035, ge=1e-7, le=1.0, description="exposure ≤ frame (LED strobe)"
    )
    dt_s: float = Field(5e-4, ge=1e-6, le=5e-3, description="Brownian dynamics step")
    blur_samples: int = Field(8, ge=1, le=64, description="position samples per exposure")

    @model_validator(mode="after")
    def _check(self) -> TimingConfig:
        if self.exposure_s > self.frame_s * (1 + 1e-9):
            raise ValueError(
                f"exposure_s={self.exposure_s} must be <= frame_s={self.frame_s}"
            )
        if self.dt_s > self.frame_s / 4:
            raise ValueError(
                f"dt_s={self.dt_s} is unphysical: it must be <= frame_s/4 = {self.frame_s / 4}"
            )
        return self


class TrackingConfig(_Model):
    """Image processing."""

    threshold_adu: float | None = Field(
        None, ge=0, le=1e7, description="None: automatic from background"
    )
    threshold_sigma: float = Field(5.0, gt=0, le=1000, description="auto threshold, robust sigmas")
    neighborhood: int = Field(5, ge=3, le=15, description="[paper: 5x5]")
    min_density: int = Field(6, ge=1, description="[paper: 6]")
    roi_px: int = Field(128, ge=16, le=1200, description="tracking ROI side")
    search_px: int = Field(600, ge=64, le=1200, description="search frame side")
    exclude_band_um: float = Field(6.0, ge=0, le=1000, description="half-height of excluded band")
    min_intensity: float = Field(
        0.0, ge=0, le=1e15, description="screen: minimum total intensity, ADU"
    )
    jump_um: float = Field(8.0, gt=0, le=1000, description="loss: max jump between frames")

    @model_validator(mode="after")
    def _check(self) -> TrackingConfig:
        if self.neighborhood % 2 == 0:
            raise ValueError(f"neighborhood={self.neighborhood} must be odd")
        if self.min_density >= self.neighborhood**2:
            raise ValueError(
                f"min_density={self.min_density} must be < neighborhood² = "
                f"{self.neighborhood**2}"
            )
        return self


class ControlConfig(_Model):
    """Feedback."""

    controller: Literal["proportional", "predictive"] = "proportional"
    gain_V_per_um: float = Field(
        1.1, ge=0, le=1e6,
        description="proportional gain [paper]; ≤ 1.5× the predicted instability gain",
    )
    allow_unstable_gain: bool = Field(
        False,
        description="allow a P gain up to 10× (not 1.5×) the predicted instability gain",
    )
    stretch_voltage_V: float = Field(20.0, ge=0, le=1000, description="Vs = (V1+V2)/2 [paper]")
    timing: Literal["asap", "frame"] = "asap"
    processing_s: float = Field(
        5e-5, ge=0, le=0.1,
        description="tracking+control time charged on the virtual clock [est]",
    )
    watchdog_frames: float = Field(
        5.0, ge=1, le=1000, description="no frame for this many → 0 V (always on)"
    )
    camera_rearms: int = Field(
        3, ge=0, le=100,
        description="camera timeouts re-armed (outputs at 0 V meanwhile) before a run stops",
    )
    predictive_meas_noise_um: float = Field(
        0.03, ge=0, le=10,
        description="predictive: RMS localisation error of the tracked x, µm [est]",
    )
    predictive_adapt: bool = Field(True, description="predictive: follow ε̇ and drift changes")
    predictive_adapt_rate_per_sqrt_s: float = Field(
        0.05, ge=0, le=10,
        description="predictive: relative random walk of ε̇ and drift, 1/√s [est]",
    )
    predictive_coast_frames: int = Field(
        3, ge=0, le=1000, description="predictive: frames steered on the prediction while lost"
    )
    predictive_gain_scale: float = Field(
        1.0, gt=0, le=1.5, description="predictive: fraction of the predicted offset cancelled"
    )


class Settings(_Model):
    """Everything a run needs."""

    device: DeviceConfig = Field(default_factory=DeviceConfig)
    object: ObjectConfig = Field(default_factory=ObjectConfig)
    sample: SampleConfig = Field(default_factory=SampleConfig)
    timing: TimingConfig = Field(default_factory=TimingConfig)
    tracking: TrackingConfig = Field(default_factory=TrackingConfig)
    control: ControlConfig = Field(default_factory=ControlConfig)
    seed: int = Field(0, ge=0, le=2**63 - 1)

    @model_validator(mode="after")
    def _check(self) -> Settings:
        vmax = self.device.electronics.v_max_V
        if self.control.stretch_voltage_V > vmax:
            raise ValueError(
                f"control.stretch_voltage_V={self.control.stretch_voltage_V} exceeds the "
                f"amplifier limit device.electronics.v_max_V={vmax}"
            )
        for name in self.sample.mixture:
            if name not in PRESETS:
                raise ValueError(
                    f"sample.mixture names unknown preset {name!r}; known: {sorted(PRESETS)}"
                )
        _check_camera_timing(self)
        wd_s = self.control.watchdog_frames * self.timing.frame_s
        if wd_s > MAX_WATCHDOG_S:
            raise ValueError(
                f"control.watchdog_frames={self.control.watchdog_frames:g} × timing.frame_s="
                f"{self.timing.frame_s:g} s = {wd_s:g} s without a frame before 0 V; allowed: "
                f"<= {MAX_WATCHDOG_S:g} s (watchdog_frames <= "
                f"{MAX_WATCHDOG_S / self.timing.frame_s:g})"
            )
        return self


def _check_camera_timing(s: Settings) -> None:
    """Frame and exposure times the camera can do, and ROIs that fit on the sensor."""
    cam, t, tr = s.device.camera, s.timing, s.tracking
    side = min(cam.sensor_width_px, cam.sensor_height_px)
    for key in ("roi_px", "search_px"):
        px = getattr(tr, key)
        if px > side:
            raise ValueError(
                f"tracking.{key}={px} exceeds the sensor ({cam.sensor_width_px} × "
                f"{cam.sensor_height_px} px); allowed: <= {side}"
            )
    min_exp = cam.min_exposure_us * 1e-6
    if t.exposure_s < min_exp * (1 - 1e-9):
        raise ValueError(
            f"timing.exposure_s={t.exposure_s:g} is shorter than the camera can do; allowed: "
            f"device.camera.min_exposure_us*1e-6 = {min_exp:g} <= exposure_s <= frame_s"
        )
    read_search = cam.readout_s(tr.search_px)
    if read_search > t.frame_s * (1 + 1e-9):
        raise ValueError(
            f"timing.frame_s={t.frame_s:g} is shorter than the readout of tracking.search_px="
            f"{tr.search_px} rows ({tr.search_px} × {cam.line_time_us:g} µs = "
            f"{read_search * 1e3:.3g} ms); allowed: frame_s >= {read_search:g} (or fewer rows)"
        )
    cycle = cam.readout_s(tr.roi_px) + cam.transfer_s(tr.roi_px**2) + s.control.processing_s
    if cycle > t.frame_s * (1 + 1e-9):
        raise ValueError(
            f"timing.frame_s={t.frame_s:g} is shorter than readout + transfer + processing of "
            f"the tracking.roi_px={tr.roi_px} ROI ({cycle * 1e3:.3g} ms); allowed: frame_s >= "
            f"{cycle:g} (or a smaller roi_px)"
        )
    steps = t.frame_s / t.dt_s
    if steps > 20_000:
        raise ValueError(
            f"timing.dt_s={t.dt_s:g} gives {steps:.0f} simulation steps per frame; allowed: "
            f"dt_s >= frame_s/20000 = {t.frame_s / 20_000:g}"
        )


def _dna(
    name: str, bp: int, contour: float, springs: int, tau: float, d: float, roi_px: int
) -> dict:
    return {
        "object": {
            "name": name,
            "kind": "dna",
            "base_pairs": bp,
            "contour_length_um": contour,
            "n_springs": springs,
            "relaxation_time_s": tau,
            "diffusion_um2_per_s": d,
            "persistence_length_um": 0.07,
            "mobility_um2_per_V_s": -17900.0,
            "photons_per_s": 1.0e4,
            "broken_fraction": 0.15,
        },
        "timing": {"frame_s": 0.05, "exposure_s": 0.05, "dt_s": 1e-3},
        "control": {"gain_V_per_um": 2.2},
        "tracking": {"min_intensity": 0.0, "roi_px": roi_px},
    }


# λ: 48.5 kbp, T4: 165.6 kbp [paper]; stained contour 0.34 nm/bp × ~1.3 [lit]; τ ∝ L^1.65 with
# τ_λ = 0.8 s [est] (Perkins 1994 scaling); D ∝ L^-0.6 from λ 0.40 µm²/s [est].
_TAU_LAMBDA_S = 0.8
_L_LAMBDA, _L_T4 = 21.4, 73.2
PRESETS: dict[str, dict[str, Any]] = {
    "bead190": {
        "object": {"name": "bead190", "kind": "bead", "diameter_um": 0.19,
                   "diffusion_um2_per_s": 2.0, "photons_per_s": 4.0e5},
        "timing": {"frame_s": 0.035, "exposure_s": 0.005},
        "control": {"gain_V_per_um": 1.1},
    },
    "bead800": {
        "object": {"name": "bead800", "kind": "bead", "diameter_um": 0.8,
                   "diffusion_um2_per_s": 0.42, "photons_per_s": 4.0e6},
        "timing": {"frame_s": 0.02, "exposure_s": 0.005},
    },
    "bead930": {
        "object": {"name": "bead930", "kind": "bead", "diameter_um": 0.93,
                   "diffusion_um2_per_s": 0.36, "photons_per_s": 5.0e6},
        "timing": {"frame_s": 0.02, "exposure_s": 0.005},
    },
    "lambda": _dna("lambda", 48_502, _L_LAMBDA, 10, _TAU_LAMBDA_S, 0.40, 192),
    "t4": _dna(
        "t4", 165_648, _L_T4, 30, _TAU_LAMBDA_S * (_L_T4 / _L_LAMBDA) ** 1.65,
        0.40 * (_L_T4 / _L_LAMBDA) ** -0.6, 448,
    ),
}
DEFAULT_PRESET = "bead190"


def _deep_update(base: dict, extra: dict) -> dict:
    out = copy.deepcopy(base)
    for k, v in extra.items():
        if isinstance(v, dict) and isinstance(out.get(k), dict):
            out[k] = _deep_update(out[k], v)
        else:
            out[k] = copy.deepcopy(v)
    return out


# ---------------------------------------------------------------------------------------------
# One-line error messages
# ---------------------------------------------------------------------------------------------

_MAX_ERRORS_SHOWN = 4
_RANGE_ERRORS = {"greater_than", "greater_than_equal", "less_than", "less_than_equal"}
_MAX_VALUE_CHARS = 60


def one_line(text: str) -> str:
    """``text`` with every line break and other non-printable character escaped (``\\n``,
    ``\\x85`` …), so that a message built from user input stays on one line."""
    if text.isprintable():
        return text
    return "".join(c if c.isprintable() else c.encode("unicode_escape").decode("ascii")
                   for c in text)


def _show_value(value: Any) -> str:
    if isinstance(value, float) and math.isfinite(value):
        value = float(f"{value:.12g}")  # 1e-09, not 9.999999999999999e-10 from 1e-6 ms
    text = repr(value)
    if len(text) > _MAX_VALUE_CHARS:
        text = text[: _MAX_VALUE_CHARS - 1] + "…"
    return one_line(text)


def _loc_text(loc: tuple[Any, ...]) -> str:
    parts = []
    for p in loc:
        if isinstance(p, int):
            parts.append(f"[{p}]")
            continue
        s = str(p)
        s = s if s.isidentifier() else repr(s)
        parts.append(("." if parts else "") + s)
    return one_line("".join(parts)) or "settings"


def _field_info(loc: tuple[Any, ...]) -> Any:
    """The pydantic FieldInfo of the settings field at ``loc`` (None if not a scalar field)."""
    cls: type[BaseModel] = Settings
    for i, part in enumerate(loc):
        if not isinstance(part, str):
            return None
        info = cls.model_fields.get(part)
        if info is None:
            return None
        ann = info.annotation
        if isinstance(ann, type) and issubclass(ann, BaseModel):
            cls = ann
            continue
        return info if i == len(loc) - 1 else None
    return None


def allowed_range(loc: tuple[str | int, ...]) -> str | None:
    """``'lo <= name <= hi'`` for the settings field at ``loc`` (e.g. ``("timing",
    "frame_s")``), from its declared bounds; None if the field has none."""
    info = _field_info(loc)
    if info is None:
        return None
    lo = hi = ""
    for m in info.metadata:
        if getattr(m, "gt", None) is not None:
            lo = f"{m.gt:g} < "
        if getattr(m, "ge", None) is not None:
            lo = f"{m.ge:g} <= "
        if getattr(m, "lt", None) is not None:
            hi = f" < {m.lt:g}"
        if getattr(m, "le", None) is not None:
            hi = f" <= {m.le:g}"
    if not (lo or hi):
        return None
    return f"{lo}{loc[-1]}{hi}"


def format_validation_error(err: ValidationError) -> str:
    """All problems on one line: ``invalid settings: field.path = value: what is allowed; …``
    (at most four shown, then how many more)."""
    parts = []
    errors = err.errors()
    for e in errors[:_MAX_ERRORS_SHOWN]:
        loc = tuple(e["loc"])
        msg = e["msg"].removeprefix("Value error, ")
        if e["type"] == "extra_forbidden":
            msg = "unknown setting (check the spelling; see `ekstretch config show`)"
        rng = allowed_range(loc) if e["type"] != "extra_forbidden" else None
        if e["type"] == "finite_number":
            msg = "not a finite number" + (f"; allowed: {rng}" if rng else "")
        elif e["type"] in _RANGE_ERRORS and rng is not None:
            msg = f"out of range; allowed: {rng}"
        elif rng is not None:
            msg += f"; allowed: {rng}"
        value = e.get("input")
        shown = "" if isinstance(value, dict) else f" = {_show_value(value)}"
        parts.append(f"{_loc_text(loc)}{shown}: {one_line(msg)}")
    more = len(errors) - _MAX_ERRORS_SHOWN
    tail = f"; and {more} more" if more > 0 else ""
    return "invalid settings: " + "; ".join(parts) + tail


def preset_names() -> list[str]:
    """Names of the built-in object presets."""
    return sorted(PRESETS)


# ---------------------------------------------------------------------------------------------
# Loading
# ---------------------------------------------------------------------------------------------

MAX_SETTINGS_FILE_BYTES = 1 << 20
"""Largest settings file read, bytes (1 MiB)."""

_MAX_DEPTH = 12


def _depth(obj: Any, limit: int) -> int:
    """Nesting depth of dicts/lists, counted up to ``limit + 1`` (no deep recursion)."""
    stack = [(obj, 1)]
    deepest = 0
    while stack:
        o, d = stack.pop()
        if d > limit:
            return d
        deepest = max(deepest, d)
        if isinstance(o, dict):
            stack.extend((v, d + 1) for v in o.values())
        elif isinstance(o, list | tuple):
            stack.extend((v, d + 1) for v in o)
    return deepest


def read_settings_file(path: str | Path) -> dict[str, Any]:
    """The table of a TOML settings file.

    Raises:
        ConfigError: missing, not a regular file, larger than 1 MiB, not UTF-8, malformed TOML
            or nested too deeply — one line naming the file.
    """
    path = Path(path)
    name = one_line(str(path))
    try:
        st = path.stat()
    except FileNotFoundError:
        raise ConfigError(f"settings file not found: {name}") from None
    except (OSError, ValueError) as exc:
        raise ConfigError(f"cannot read settings file {name}: {one_line(str(exc))}") from None
    if not stat.S_ISREG(st.st_mode):
        raise ConfigError(f"settings file {name} is not a regular file")
    if st.st_size > MAX_SETTINGS_FILE_BYTES:
        raise ConfigError(f"settings file {name} is {st.st_size} bytes; allowed: at most "
                          f"{MAX_SETTINGS_FILE_BYTES} (1 MiB)")
    try:
        with path.open("rb") as fh:
            raw = fh.read(MAX_SETTINGS_FILE_BYTES + 1)
    except OSError as exc:
        raise ConfigError(f"cannot read settings file {name}: {one_line(str(exc))}") from None
    if len(raw) > MAX_SETTINGS_FILE_BYTES:
        raise ConfigError(f"settings file {name} is larger than {MAX_SETTINGS_FILE_BYTES} bytes")
    try:
        text = raw.decode("utf-8")
    except UnicodeDecodeError as exc:
        raise ConfigError(
            f"settings file {name} is not UTF-8 text (byte {raw[exc.start]:#04x} at offset "
            f"{exc.start}); save it as UTF-8"
        ) from None
    return parse_settings_toml(text, name)


def parse_settings_toml(text: str, source: str = "settings") -> dict[str, Any]:
    """Parse TOML settings text; a malformed or too deeply nested text raises ConfigError."""
    try:
        data = tomllib.loads(text)
    except tomllib.TOMLDecodeError as exc:
        raise ConfigError(f"malformed TOML in {source}: {one_line(str(exc))}") from None
    except RecursionError:
        raise ConfigError(f"malformed TOML in {source}: nested too deeply") from None
    if _depth(data, _MAX_DEPTH) > _MAX_DEPTH:
        raise ConfigError(f"{source}: tables or arrays nested deeper than {_MAX_DEPTH} levels")
    return data


def load_settings(
    preset: str | None = None,
    toml_path: str | Path | None = None,
    overrides: dict[str, Any] | None = None,
) -> Settings:
    """Build validated settings: defaults ← preset ← TOML file ← overrides.

    ``overrides`` is a nested dict (``{"control": {"gain_V_per_um": 2.0}}``); a TOML file may
    itself name a preset with a top-level ``preset = "t4"`` (the argument wins).

    Raises:
        ConfigError: unknown preset, unreadable, non-UTF-8 or malformed TOML, or any invalid
            value (one line naming field, value and allowed range).
    """
    file_data: dict[str, Any] = {}
    if toml_path is not None:
        file_data = read_settings_file(toml_path)
    file_preset = file_data.pop("preset", None)
    if file_preset is not None and not isinstance(file_preset, str):
        raise ConfigError(f"preset = {_show_value(file_preset)} in {one_line(str(toml_path))}: "
                          f"must be a name; allowed: {', '.join(preset_names())}")
    name = preset or file_preset or DEFAULT_PRESET
    if not isinstance(name, str) or name not in PRESETS:
        raise ConfigError(f"unknown preset {_show_value(name)}; allowed: "
                          f"{', '.join(preset_names())}")
    if overrides and _depth(overrides, _MAX_DEPTH) > _MAX_DEPTH:
        raise ConfigError(f"settings overrides nested deeper than {_MAX_DEPTH} levels")
    data = _deep_update(PRESETS[name], file_data)
    if overrides:
        data = _deep_update(data, overrides)
    try:
        return Settings.model_validate(data)
    except ValidationError as err:
        raise ConfigError(format_validation_error(err)) from None


def settings_for_preset(name: str, base: Settings | None = None) -> ObjectConfig:
    """The object settings of another preset (for mixtures), validated.

    ``base`` (the run's settings) is accepted for the callers' symmetry and not used: a
    preset's object settings do not depend on the run's."""
    if name not in PRESETS:
        raise ConfigError(f"unknown preset {name!r}; allowed: {', '.join(preset_names())}")
    merged = _deep_update(ObjectConfig().model_dump(), PRESETS[name]["object"])
    try:
        return ObjectConfig.model_validate(merged)
    except ValidationError as err:  # pragma: no cover - presets are tested
        raise ConfigError(format_validation_error(err)) from None


# ---------------------------------------------------------------------------------------------
# Checks before a run: the P gain against the predicted instability, the hardware's limits
# ---------------------------------------------------------------------------------------------

_COEFF_CACHE: dict[str, tuple[float, float]] = {}
_COEFF_CACHE_VERSION = 1


def _geometry_coefficients(g: GeometryConfig) -> tuple[float, float]:
    """(drift, strain rate) per volt for unit mobility: from memory, a small JSON cache next
    to the field cache (so a refusal needs neither scipy.sparse nor numba), or the solve."""
    geom = {"arm_width_um": g.arm_width_um, "arm_length_um": g.arm_length_um,
            "solve_half_extent_um": g.solve_half_extent_um, "grid_um": g.grid_um,
            "arm_resistance_factors": list(g.arm_resistance_factors)}
    blob = json.dumps({"v": _COEFF_CACHE_VERSION, **geom}, sort_keys=True)
    key = hashlib.sha256(blob.encode()).hexdigest()[:16]
    if key in _COEFF_CACHE:
        return _COEFF_CACHE[key]
    root = os.environ.get("EKSTRETCH_CACHE_DIR")  # the same folder as physics.field's cache
    path = (Path(root) if root else Path.home() / ".cache" / "ekstretch") / f"coeffs-{key}.json"
    try:
        d = json.loads(path.read_text())
        drift, strain = float(d["drift_per_V"]), float(d["strain_rate_per_V"])
        if d.get("geometry") == geom and math.isfinite(drift) and drift > 0 \
                and math.isfinite(strain):
            _COEFF_CACHE[key] = (drift, strain)
            return drift, strain
    except (OSError, ValueError, KeyError, TypeError):
        pass  # no or unreadable cache: compute
    from ekstretch.physics.field import CrossSlotGeometry, linear_coefficients, solve_field

    lc = linear_coefficients(solve_field(CrossSlotGeometry(
        g.arm_width_um, g.arm_length_um, g.solve_half_extent_um, g.grid_um,
        g.arm_resistance_factors)))
    _COEFF_CACHE[key] = (lc.drift_per_V, lc.strain_rate_per_V)
    try:
        path.parent.mkdir(parents=True, exist_ok=True)
        tmp = path.with_name(f"{path.name}.{os.getpid()}.tmp")
        tmp.write_text(json.dumps({"geometry": geom, "drift_per_V": lc.drift_per_V,
                                   "strain_rate_per_V": lc.strain_rate_per_V}))
        os.replace(tmp, path)
    except OSError:
        pass  # a read-only cache is not an error
    return _COEFF_CACHE[key]


def predicted_field_coefficients(settings: Settings) -> tuple[float, float]:
    """``(drift µm/(s·V), strain rate 1/(s·V))`` the device's field gives this object: drift
    along x per volt of (V1−V2)/2 and strain rate per volt of Vs = (V1+V2)/2, from the
    Laplace solution of the configured geometry (:mod:`ekstretch.physics.field`, the same
    numbers as the twin's) × |mobility|."""
    drift, strain = _geometry_coefficients(settings.device.geometry)
    mu = abs(settings.object.mobility_um2_per_V_s)
    return drift * mu, strain * mu


def _loop_delay_s(settings: Settings, timing: str) -> float:
    """Delay from the end of an exposure to the new voltages (as the loop and the tuning)."""
    if timing == "frame":
        return settings.timing.frame_s
    cam = settings.device.camera
    roi = settings.tracking.roi_px
    delay = cam.readout_s(roi) + cam.transfer_s(roi * roi) + settings.control.processing_s
    return min(delay, settings.timing.frame_s)


def instability_gain_V_per_um(
    settings: Settings,
    timing: str | None = None,
    *,
    vs_V: float | None = None,
    drift_um_per_s_per_V: float | None = None,
    strain_rate_per_s_per_V: float | None = None,
) -> float:
    """The P gain (V/µm) above which the camera trap is predicted to be unstable.

    The exact stationary theory of the P trap
    (:func:`ekstretch.control.tuning.proportional_sigma_theory`: strain, exposure averaging and
    the actuation delay of ``timing`` — one frame for ``"frame"``, readout + transfer +
    processing of the ROI for ``"asap"``) is stable on one interval of gains; this is its
    upper end, found by bisection (relative precision 1e-6). Drift and strain rate default to
    the twin's prediction for the configured device and object
    (:func:`predicted_field_coefficients`); pass calibrated values to check against the
    instrument. Where no gain is stable (ε̇·tₛ too large) the delay-one-frame limit
    ``κ = ε̇/(e^{ε̇tₛ} − 1)`` is returned.
    """
    from ekstretch.control.tuning import proportional_sigma_theory

    timing = settings.control.timing if timing is None else timing
    if timing not in ("asap", "frame"):
        raise ConfigError(f"control.timing = {_show_value(timing)}: allowed 'asap' or 'frame'")
    vs = settings.control.stretch_voltage_V if vs_V is None else float(vs_V)
    c_pred, k_pred = predicted_field_coefficients(settings)
    c = c_pred if drift_um_per_s_per_V is None else float(drift_um_per_s_per_V)
    k = k_pred if strain_rate_per_s_per_V is None else float(strain_rate_per_s_per_V)
    if not (math.isfinite(c) and c > 0 and math.isfinite(k) and math.isfinite(vs)):
        raise ConfigError(f"drift_um_per_s_per_V = {c!r}, strain rate per V = {k!r}, "
                          f"Vs = {vs!r}: need a finite drift > 0 and a finite strain rate")
    eps = abs(k) * vs
    ts, te = settings.timing.frame_s, settings.timing.exposure_s
    delay = _loop_delay_s(settings, timing)

    def stable(g: float) -> bool:
        with warnings.catch_warnings():  # near the boundary the Lyapunov solve is singular
            warnings.simplefilter("ignore")
            return math.isfinite(proportional_sigma_theory(g, c, eps, 1.0, ts, te, delay)[0])

    g_ref = 1.0 / (c * ts)
    n = 60
    grid = [g_ref * 1e-3 * (2e4 ** (i / (n - 1))) for i in range(n)]
    ok = [stable(g) for g in grid]
    if not any(ok):
        z = eps * ts
        return float(g_ref * (1.0 if z < 1e-8 else z / math.expm1(z)))
    last = max(i for i, v in enumerate(ok) if v)
    if last == n - 1:
        return float(grid[-1])
    lo, hi = float(grid[last]), float(grid[last + 1])
    while hi - lo > 1e-6 * hi:
        mid = 0.5 * (lo + hi)
        lo, hi = (mid, hi) if stable(mid) else (lo, mid)
    return lo


def gain_limit_V_per_um(settings: Settings, timing: str | None = None, **kwargs: Any
                        ) -> tuple[float, float]:
    """``(largest allowed P gain, predicted instability gain)``, V/µm: the allowed gain is
    :data:`UNSTABLE_GAIN_FACTOR` (1.5) × the instability gain, or
    :data:`UNSTABLE_GAIN_FACTOR_ALLOWED` (10) × with ``control.allow_unstable_gain``.
    ``kwargs`` go to :func:`instability_gain_V_per_um`."""
    g_star = instability_gain_V_per_um(settings, timing, **kwargs)
    factor = (UNSTABLE_GAIN_FACTOR_ALLOWED if settings.control.allow_unstable_gain
              else UNSTABLE_GAIN_FACTOR)
    return factor * g_star, g_star


def check_gain(settings: Settings, gain_V_per_um: float, timing: str | None = None,
               **kwargs: Any) -> None:
    """Refuse a P gain above :func:`gain_limit_V_per_um` (ConfigError, one line with the
    value, the predicted instability gain and the allowed range)."""
    timing = settings.control.timing if timing is None else timing
    g = gain_V_per_um
    if not (isinstance(g, int | float) and math.isfinite(g) and g >= 0):
        raise ConfigError(f"control.gain_V_per_um = {_show_value(g)}: must be a finite number "
                          ">= 0 V/µm")
    limit, g_star = gain_limit_V_per_um(settings, timing, **kwargs)
    if g <= limit:
        return
    vs = settings.control.stretch_voltage_V if kwargs.get("vs_V") is None else kwargs["vs_V"]
    why = (f"{settings.timing.frame_s * 1e3:g} ms frames, {timing} timing, Vs = {vs:g} V")
    if settings.control.allow_unstable_gain:
        raise ConfigError(
            f"control.gain_V_per_um = {g:g}: above {UNSTABLE_GAIN_FACTOR_ALLOWED:g} × the "
            f"predicted instability gain {g_star:.3g} V/µm ({why}), even with "
            f"allow_unstable_gain; allowed: 0 <= gain_V_per_um <= {limit:.3g}"
        )
    raise ConfigError(
        f"control.gain_V_per_um = {g:g}: above {UNSTABLE_GAIN_FACTOR:g} × the predicted "
        f"instability gain {g_star:.3g} V/µm ({why}); allowed: 0 <= gain_V_per_um <= "
        f"{limit:.3g} (or set control.allow_unstable_gain / --allow-unstable-gain, up to "
        f"{UNSTABLE_GAIN_FACTOR_ALLOWED * g_star:.3g})"
    )


def validate_for_run(
    settings: Settings,
    timing: str | None = None,
    *,
    gain_V_per_um: float | None = None,
    vs_V: float | None = None,
    hardware: Any = None,
    drift_um_per_s_per_V: float | None = None,
    strain_rate_per_s_per_V: float | None = None,
) -> None:
    """Check settings before anything is touched; raise :class:`ConfigError` (one line naming
    field, value and allowed range) if they could hurt or cannot run.

    * every value again, including assignments made after loading (all finite, in bounds);
    * ``timing`` (default ``settings.control.timing``) is ``asap`` or ``frame``;
    * the P gain (``gain_V_per_um``, default ``control.gain_V_per_um``) is at most 1.5 × the
      predicted instability gain for this timing, frame, exposure, strain rate and drift
      (10 × with ``control.allow_unstable_gain``), see :func:`check_gain`;
    * Vs (``vs_V``, default ``control.stretch_voltage_V``) within [0, v_max_V];
    * with a hardware profile (``hardware``, a
      :class:`~ekstretch.hardware.profile.HardwareProfile`) driving real outputs:
      ``v_max_V`` and Vs within the amplifier's rating ``output.v_max_V``, and the frame
      no shorter than the camera's ``readout_s``.

    Takes ~0.3 s the first time per geometry (the field solve, cached on disk), ms after.
    """
    try:
        settings = Settings.model_validate(settings.model_dump())
    except ValidationError as err:
        raise ConfigError(format_validation_error(err)) from None
    timing = settings.control.timing if timing is None else timing
    if timing not in ("asap", "frame"):
        raise ConfigError(f"timing = {_show_value(timing)}: allowed 'asap' or 'frame'")
    vmax = settings.device.electronics.v_max_V
    vs = settings.control.stretch_voltage_V if vs_V is None else vs_V
    if not (isinstance(vs, int | float) and math.isfinite(vs) and 0 <= vs <= vmax):
        raise ConfigError(f"stretch voltage Vs = {_show_value(vs)}: allowed 0 <= Vs <= "
                          f"device.electronics.v_max_V = {vmax:g} V")
    if hardware is not None and not getattr(hardware, "is_twin", True):
        rating = float(hardware.output.v_max_V)
        if vmax > rating:
            raise ConfigError(
                f"device.electronics.v_max_V = {vmax:g}: above the amplifier rating of hardware "
                f"profile {hardware.name!r}; allowed: v_max_V <= output.v_max_V = {rating:g}"
            )
        readout = hardware.camera.readout_s
        if readout is not None and readout > settings.timing.frame_s:
            raise ConfigError(
                f"timing.frame_s = {settings.timing.frame_s:g}: shorter than the camera readout "
                f"of profile {hardware.name!r}; allowed: frame_s >= camera.readout_s = "
                f"{readout:g}"
            )
    gain = settings.control.gain_V_per_um if gain_V_per_um is None else gain_V_per_um
    check_gain(settings, gain, timing, vs_V=float(vs),
               drift_um_per_s_per_V=drift_um_per_s_per_V,
               strain_rate_per_s_per_V=strain_rate_per_s_per_V)
