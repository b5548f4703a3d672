"""Hardware profiles: which camera and which voltage outputs an instrument uses (TOML).

A profile names the Micro-Manager configuration and camera, the pixel size in the sample
plane, the NI-DAQ analog outputs and the high-voltage amplifier::

    name = "prime95b-ni"
    [camera]
    kind = "micromanager"
    config = "MMConfig_prime95b.cfg"      # relative to this file
    label = "Camera-1"
    sensor_pixel_um = 11.0
    magnification = 60.0
    [output]
    kind = "nidaqmx"
    v1_channel = "Dev1/ao0"
    v2_channel = "Dev1/ao1"
    daq_range_V = [-10.0, 10.0]
    amplifier_gain_V_per_V = 20.0
    v_max_V = 200.0

The built-in profile ``twin`` (``kind = "twin"`` for both) runs the digital twin through
pymmcore-plus in real time. Profiles are validated with pydantic before any device is
touched; a bad value raises :class:`ProfileError` naming the field, the value and what is
allowed. ``load_profile("twin")`` finds a built-in profile by name, anything else is a path.
"""

from __future__ import annotations

import math
import tomllib
from importlib import resources
from pathlib import Path
from typing import Literal

from pydantic import BaseModel, ConfigDict, Field, ValidationError, model_validator

from ekstretch.config import format_validation_error


class ProfileError(ValueError):
    """A hardware profile is missing or invalid; the message names field, value and rule."""


class _Model(BaseModel):
    model_config = ConfigDict(extra="forbid", frozen=True)


class CameraProfile(_Model):
    """The camera: a Micro-Manager device, or the twin's camera as a pymmcore-plus device.

    Attributes:
        kind: ``micromanager`` (a device from a Micro-Manager configuration) or ``twin``.
        config: Micro-Manager configuration file (``.cfg``); relative paths are relative to
            the profile file.
        label: camera device label in that configuration (default: the configuration's
            ``Core-Camera``).
        micromanager_path: Micro-Manager installation holding the device adapters (default:
            pymmcore-plus's discovery, ``mmcore install``).
        pixel_um: pixel size in the sample plane, µm; or give ``sensor_pixel_um`` and
            ``magnification``; or neither, to use Micro-Manager's pixel-size calibration.
        sensor_pixel_um: sensor pixel pitch, µm.
        magnification: total magnification onto the sensor.
        readout_s: time from the end of an exposure to the frame reaching the host, s
            (default: the camera's ``ReadoutTime`` property, else 0).
        buffer_mb: Micro-Manager circular-buffer size, MiB (default: Micro-Manager's).
        properties: device properties set at open (name → value), e.g. readout port.
    """

    kind: Literal["micromanager", "twin"] = "micromanager"
    config: Path | None = None
    label: str | None = None
    micromanager_path: Path | None = None
    pixel_um: float | None = Field(None, gt=0)
    sensor_pixel_um: float | None = Field(None, gt=0)
    magnification: float | None = Field(None, gt=0)
    readout_s: float | None = Field(None, ge=0, le=1.0)
    buffer_mb: int | None = Field(None, gt=0)
    properties: dict[str, str | int | float] = Field(default_factory=dict)

    @model_validator(mode="after")
    def _check(self) -> CameraProfile:
        if self.kind == "micromanager" and self.config is None:
            raise ValueError("config: a Micro-Manager configuration file (.cfg) is required "
                             "for kind = 'micromanager'")
        if self.kind == "twin" and self.config is not None:
            raise ValueError(f"config={str(self.config)!r}: the twin camera takes no "
                             "Micro-Manager configuration")
        optics = (self.sensor_pixel_um, self.magnification)
        if self.pixel_um is not None and any(v is not None for v in optics):
            raise ValueError("give either pixel_um or sensor_pixel_um + magnification, "
                             "not both")
        if (self.sensor_pixel_um is None) != (self.magnification is None):
            raise ValueError("sensor_pixel_um and magnification go together "
                             f"(got sensor_pixel_um={self.sensor_pixel_um}, "
                             f"magnification={self.magnification})")
        return self

    @property
    def sample_pixel_um(self) -> float | None:
        """Pixel size in the sample plane from the profile, µm (None: ask Micro-Manager)."""
        if self.pixel_um is not None:
            return self.pixel_um
        if self.sensor_pixel_um is not None and self.magnification is not None:
            return self.sensor_pixel_um / self.magnification
        return None


class OutputProfile(_Model):
    """The electrode voltages: two NI-DAQ analog outputs driving a high-voltage amplifier.

    Attributes:
        kind: ``nidaqmx`` or ``twin`` (the twin's amplifier, limits from the settings).
        v1_channel, v2_channel: physical channels for V1 (left) and V2 (right).
        daq_range_V: (min, max) output range of the DAQ channels, DAQ volts.
        amplifier_gain_V_per_V: electrode volts per DAQ volt.
        v_max_V: electrode voltage limit, V (the lower limit is 0 V).
        write_timeout_s: timeout of one single-sample write, s.
    """

    kind: Literal["nidaqmx", "twin"] = "nidaqmx"
    v1_channel: str = Field("Dev1/ao0", min_length=1)
    v2_channel: str = Field("Dev1/ao1", min_length=1)
    daq_range_V: tuple[float, float] = (-10.0, 10.0)
    amplifier_gain_V_per_V: float = Field(20.0, gt=0)
    v_max_V: float = Field(200.0, gt=0)
    write_timeout_s: float = Field(1.0, gt=0, le=60)

    @model_validator(mode="after")
    def _check(self) -> OutputProfile:
        lo, hi = self.daq_range_V
        if not (math.isfinite(lo) and math.isfinite(hi) and lo <= 0.0 < hi):
            raise ValueError(f"daq_range_V={list(self.daq_range_V)} must be [min, max] with "
                             "min <= 0 < max (0 V must be reachable)")
        need = self.v_max_V / self.amplifier_gain_V_per_V
        if need > hi * (1 + 1e-9):
            raise ValueError(
                f"v_max_V={self.v_max_V} needs {need:g} DAQ volts at amplifier_gain_V_per_V="
                f"{self.amplifier_gain_V_per_V}, beyond daq_range_V max {hi}"
            )
        if self.kind == "nidaqmx" and self.v1_channel == self.v2_channel:
            raise ValueError(f"v1_channel and v2_channel are both {self.v1_channel!r}; they "
                             "must be different channels")
        return self


class HardwareProfile(_Model):
    """A whole instrument: camera and voltage outputs."""

    name: str = Field(..., min_length=1)
    description: str = ""
    camera: CameraProfile
    output: OutputProfile = Field(default_factory=OutputProfile)

    @model_validator(mode="after")
    def _check(self) -> HardwareProfile:
        if (self.camera.kind == "twin") != (self.output.kind == "twin"):
            raise ValueError(
                f"camera.kind={self.camera.kind!r} with output.kind={self.output.kind!r}: the "
                "twin's camera only sees the twin's voltages; use 'twin' for both or neither"
            )
        return self

    @property
    def is_twin(self) -> bool:
        """Whether this profile runs the digital twin."""
        return self.camera.kind == "twin"


def builtin_profiles() -> list[str]:
    """Names of the profiles shipped with ekstretch (``hardware/profiles/*.toml``)."""
    folder = resources.files("ekstretch.hardware") / "profiles"
    return sorted(p.name[:-5] for p in folder.iterdir() if p.name.endswith(".toml"))


def load_profile(name_or_path: str | Path) -> HardwareProfile:
    """A validated hardware profile: a built-in name (``twin``) or a TOML file path.

    Relative ``camera.config`` paths are resolved against the profile file's folder.

    Raises:
        ProfileError: unknown name, unreadable or malformed file, or an invalid value.
    """
    text: str
    base: Path | None
    key = str(name_or_path)
    if key in builtin_profiles():
        res = resources.files("ekstretch.hardware") / "profiles" / f"{key}.toml"
        text, base, source = res.read_text(), None, f"built-in profile {key!r}"
    else:
        path = Path(name_or_path)
        try:
            text = path.read_text()
        except FileNotFoundError:
            raise ProfileError(
                f"hardware profile {key!r} not found: not a file, and not a built-in profile "
                f"(built-in: {', '.join(builtin_profiles())})"
            ) from None
        except OSError as exc:
            raise ProfileError(f"cannot read hardware profile {path}: {exc}") from None
        base, source = path.resolve().parent, str(path)
    try:
        data = tomllib.loads(text)
    except tomllib.TOMLDecodeError as exc:
        raise ProfileError(f"malformed TOML in {source}: {exc}") from None
    try:
        prof = HardwareProfile.model_validate(data)
    except ValidationError as err:
        msg = format_validation_error(err).replace("invalid settings:", f"invalid {source}:")
        raise ProfileError(msg) from None
    cfg = prof.camera.config
    if cfg is not None and base is not None and not cfg.is_absolute():
        cam = prof.camera.model_copy(update={"config": base / cfg})
        prof = prof.model_copy(update={"camera": cam})
    return prof
