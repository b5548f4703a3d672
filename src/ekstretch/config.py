"""Typed, validated settings for the instrument and the digital twin.

Settings are pydantic models, loaded from TOML and overlaid in this order: built-in defaults,
an object preset (``bead190``, ``bead800``, ``bead930``, ``lambda``, ``t4``), the user's TOML
file, then command-line overrides. Every value is validated before anything runs; a bad value
raises :class:`ConfigError` naming the field, the value and what is allowed.

Where each default comes from is documented in ``docs/device.md``. Tags used there:
[paper] the specification paper, [lit] literature, [est] our estimate/derivation.
"""

from __future__ import annotations

import copy
import tomllib
from pathlib import Path
from typing import Any, Literal

from pydantic import BaseModel, ConfigDict, Field, ValidationError, model_validator

KT_BOLTZMANN_J_PER_K = 1.380649e-23


class ConfigError(ValueError):
    """A setting is invalid; the message names the field, the value and what is allowed."""


class _Model(BaseModel):
    model_config = ConfigDict(extra="forbid", validate_assignment=True, frozen=False)


class GeometryConfig(_Model):
    """Cross-slot channel geometry, µm."""

    arm_width_um: float = Field(172.0, gt=0, description="width of each arm [est]")
    arm_length_um: float = Field(5000.0, gt=0, description="centre to reservoir [est]")
    depth_um: float = Field(2.0, gt=0, description="slit height [paper]")
    solve_half_extent_um: float = Field(400.0, gt=0, description="resolved part of the cross")
    grid_um: float = Field(2.0, gt=0, description="finite-volume cell size")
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
        if min(self.arm_resistance_factors) <= 0:
            raise ValueError(
                f"arm_resistance_factors={self.arm_resistance_factors} must all be > 0"
            )
        return self


class ElectronicsConfig(_Model):
    """DAQ analog outputs and the high-voltage amplifier."""

    daq_max_V: float = Field(10.0, gt=0, description="DAQ output range upper limit [est]")
    amplifier_gain_V_per_V: float = Field(20.0, gt=0, description="[est]")
    v_max_V: float = Field(200.0, gt=0, description="electrode voltage limit [paper: ~200 V]")
    slew_rate_V_per_us: float = Field(60.0, gt=0, description="[paper]")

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

    magnification: float = Field(60.0, gt=0, description="[paper]")
    camera_pixel_um: float = Field(11.0, gt=0, description="sensor pixel pitch [lit: Prime 95B]")
    psf_sigma_um: float = Field(
        0.30, gt=0, description="Gaussian PSF σ in the sample incl. slit defocus [est]"
    )
    background_photons_per_px_per_s: float = Field(
        100.0, ge=0, description="autofluorescence + stray light [est]"
    )
    photobleach_rate_per_s: float = Field(
        0.002, ge=0, description="per second of illumination [est]"
    )

    @property
    def pixel_um(self) -> float:
        """Pixel size in the sample plane, µm (11 µm / 60 = 0.183 µm)."""
        return self.camera_pixel_um / self.magnification


class CameraConfig(_Model):
    """sCMOS camera (Photometrics Prime 95B–like)."""

    sensor_width_px: int = Field(1200, gt=0, description="[lit]")
    sensor_height_px: int = Field(1200, gt=0, description="[lit]")
    qe: float = Field(0.95, gt=0, le=1, description="quantum efficiency [lit]")
    read_noise_e: float = Field(1.6, ge=0, description="[lit]")
    gain_e_per_adu: float = Field(
        1.25, gt=0, description="[est] 16-bit ADC spans the 80 000 e⁻ full well"
    )
    offset_adu: float = Field(100.0, ge=0, description="[est]")
    bit_depth: int = Field(16, ge=8, le=16, description="[lit]")
    full_well_e: float = Field(80000.0, gt=0, description="[lit]")
    dark_current_e_per_px_per_s: float = Field(0.5, ge=0, description="[est]")
    hot_pixel_fraction: float = Field(2e-4, ge=0, le=0.01, description="[est]")
    hot_pixel_e_per_s: float = Field(200.0, ge=0, description="hot-pixel excess dark [est]")
    line_time_us: float = Field(20.0, gt=0, description="rolling readout per row [lit]")
    transfer_MB_per_s: float = Field(400.0, gt=0, description="host transfer rate [est]")
    view_offset_um: tuple[float, float] = Field(
        (0.0, 0.0), description="device position of the sensor centre, µm [est]"
    )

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
    viscosity_Pa_s: float = Field(1.0e-3, gt=0, description="buffer viscosity [est]")

    @property
    def kT_pN_um(self) -> float:
        """Thermal energy, pN·µm."""
        return KT_BOLTZMANN_J_PER_K * self.temperature_K * 1e18


class ObjectConfig(_Model):
    """The object to trap: a fluorescent bead or a DNA molecule."""

    name: str = "bead190"
    kind: Literal["bead", "dna"] = "bead"
    diameter_um: float = Field(0.19, gt=0, description="bead diameter [paper]")
    diffusion_um2_per_s: float = Field(2.0, gt=0, description="in-plane (CoM) D [est]")
    mobility_um2_per_V_s: float = Field(
        -17900.0,
        description="net electrokinetic mobility; negative moves towards higher potential [est]",
    )
    photons_per_s: float = Field(
        4.0e5, gt=0, description="detected-path photon rate (bead) or per kbp (DNA) [est]"
    )
    # DNA only
    base_pairs: int = Field(0, ge=0, description="[paper]")
    contour_length_um: float = Field(0.0, ge=0, description="stained contour [lit/est]")
    persistence_length_um: float = Field(0.053, gt=0, description="[lit]")
    n_springs: int = Field(0, ge=0, description="bead-spring model springs [lit]")
    relaxation_time_s: float = Field(0.0, ge=0, description="⟨x²⟩ relaxation time [lit/est]")
    broken_fraction: float = Field(0.0, ge=0, lt=1, description="fraction arriving broken")

    @model_validator(mode="after")
    def _check(self) -> ObjectConfig:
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
        0.02, ge=0, description="sets the inflow rate from the two compressional inlets [est]"
    )
    mixture: dict[str, float] = Field(
        default_factory=dict,
        description="preset name → relative abundance (empty: the object preset only)",
    )
    max_objects: int = Field(12, gt=0, description="cap on simultaneously simulated objects")


class TimingConfig(_Model):
    """Camera timing and the simulator's time step, s."""

    frame_s: float = Field(0.035, gt=0, description="frame period [est from paper Fig. 4]")
    exposure_s: float = Field(0.035, gt=0, description="exposure ≤ frame (LED strobe)")
    dt_s: float = Field(5e-4, gt=0, description="Brownian dynamics step")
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
        if self.dt_s > 5e-3:
            raise ValueError(f"dt_s={self.dt_s} is unphysical: must be <= 0.005 s")
        return self


class TrackingConfig(_Model):
    """Image processing."""

    threshold_adu: float | None = Field(None, description="None: automatic from background")
    threshold_sigma: float = Field(5.0, gt=0, description="auto threshold, robust sigmas")
    neighborhood: int = Field(5, ge=3, le=15, description="[paper: 5x5]")
    min_density: int = Field(6, ge=1, description="[paper: 6]")
    roi_px: int = Field(128, ge=16, le=1200, description="tracking ROI side")
    search_px: int = Field(600, ge=64, le=1200, description="search frame side")
    exclude_band_um: float = Field(6.0, ge=0, description="half-height of excluded band")
    min_intensity: float = Field(0.0, ge=0, description="screen: minimum total intensity, ADU")
    jump_um: float = Field(8.0, gt=0, description="loss: max jump between frames")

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
    gain_V_per_um: float = Field(1.1, ge=0, description="proportional gain [paper]")
    stretch_voltage_V: float = Field(20.0, ge=0, description="Vs = (V1+V2)/2 [paper]")
    timing: Literal["asap", "frame"] = "asap"
    processing_s: float = Field(
        5e-5, ge=0, description="tracking+control time charged on the virtual clock [est]"
    )
    watchdog_frames: float = Field(5.0, gt=1, description="no frame for this many → 0 V")
    predictive_meas_noise_um: float = Field(
        0.03, ge=0, description="predictive: RMS localisation error of the tracked x, µm [est]"
    )
    predictive_adapt: bool = Field(True, description="predictive: follow ε̇ and drift changes")
    predictive_adapt_rate_per_sqrt_s: float = Field(
        0.05, ge=0, description="predictive: relative random walk of ε̇ and drift, 1/√s [est]"
    )
    predictive_coast_frames: int = Field(
        3, ge=0, description="predictive: frames steered on the prediction while lost"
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
    seed: int = Field(0, ge=0)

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
        return self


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


def format_validation_error(err: ValidationError) -> str:
    """One line per problem: ``field.path = value: what is allowed``."""
    lines = []
    for e in err.errors():
        loc = ".".join(str(p) for p in e["loc"])
        msg = e["msg"].removeprefix("Value error, ")
        if e["type"] == "extra_forbidden":
            msg = "unknown setting (check the spelling; see `ekstretch config show`)"
        value = e.get("input")
        shown = "" if isinstance(value, dict) else f" = {value!r}"
        lines.append(f"{loc or 'settings'}{shown}: {msg}")
    return "invalid settings:\n  " + "\n  ".join(lines)


def preset_names() -> list[str]:
    """Names of the built-in object presets."""
    return sorted(PRESETS)


def load_settings(
    preset: str | None = None,
    toml_path: str | Path | None = None,
    overrides: dict[str, Any] | None = None,
) -> Settings:
    """Build validated settings: defaults ← preset ← TOML file ← overrides.

    ``overrides`` is a nested dict (``{"control": {"gain_V_per_um": 2.0}}``); a TOML file may
    itself name a preset with a top-level ``preset = "t4"`` (the argument wins).

    Raises:
        ConfigError: unknown preset, unreadable or malformed TOML, or any invalid value.
    """
    data: dict[str, Any] = {}
    file_data: dict[str, Any] = {}
    if toml_path is not None:
        path = Path(toml_path)
        try:
            file_data = tomllib.loads(path.read_text())
        except FileNotFoundError:
            raise ConfigError(f"settings file not found: {path}") from None
        except tomllib.TOMLDecodeError as exc:
            raise ConfigError(f"malformed TOML in {path}: {exc}") from None
        except OSError as exc:
            raise ConfigError(f"cannot read settings file {path}: {exc}") from None
    file_preset = file_data.pop("preset", None)
    name = preset or file_preset or DEFAULT_PRESET
    if name not in PRESETS:
        raise ConfigError(f"unknown preset {name!r}; allowed: {', '.join(preset_names())}")
    data = _deep_update(data, PRESETS[name])
    data = _deep_update(data, file_data)
    if overrides:
        data = _deep_update(data, overrides)
    try:
        return Settings.model_validate(data)
    except ValidationError as err:
        raise ConfigError(format_validation_error(err)) from None


def settings_for_preset(name: str, base: Settings) -> ObjectConfig:
    """The object settings of another preset (for mixtures), validated."""
    if name not in PRESETS:
        raise ConfigError(f"unknown preset {name!r}; allowed: {', '.join(preset_names())}")
    merged = _deep_update(ObjectConfig().model_dump(), PRESETS[name]["object"])
    try:
        return ObjectConfig.model_validate(merged)
    except ValidationError as err:  # pragma: no cover - presets are tested
        raise ConfigError(format_validation_error(err)) from None
