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

The outputs can instead be two Micro-Manager signal-output (DA) devices (``[output] kind =
"micromanager"``, :mod:`ekstretch.hardware.mm_output`), from a configuration file or loaded
directly from an adapter::

    [output]
    kind = "micromanager"
    adapter = "DemoCamera"                # device adapter module (or config = "da.cfg")
    v1_channel = "D-DA"                   # device name in the adapter (label in config)
    v2_channel = "D-DA2"
    daq_range_V = [0.0, 10.0]
    amplifier_gain_V_per_V = 20.0
    v_max_V = 200.0

A camera may likewise be loaded directly (``adapter`` + ``device`` instead of ``config``).
Device adapters are searched in ``micromanager_path``, else the folder in the environment
variable ``MICROMANAGER_PATH``, else pymmcore-plus's discovery (``mmcore install``).

``camera.roi_mode`` chooses how ROI changes reach the camera: ``software`` (default) keeps
one hardware ROI (``search_roi``, default the whole sensor) running and crops the requested
ROI from each frame, so an ROI change never stops the sequence; ``hardware`` sets the
camera's ROI (a sequence restart per change, but only the ROI is read out).

The built-in profile ``twin`` (``kind = "twin"`` for both) runs the digital twin through
pymmcore-plus in real time; ``demo`` runs Micro-Manager's DemoCamera adapter (camera
``DCam``, outputs ``D-DA``/``D-DA2``) on the real C++ core. Profiles are validated with
pydantic before any device is touched; a bad value raises :class:`ProfileError` naming the
field, the value and what is allowed. ``load_profile("twin")`` finds a built-in profile by
name, anything else is a path.
"""

from __future__ import annotations

import math
import os
import tomllib
from importlib import resources
from pathlib import Path
from typing import Any, Literal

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
        adapter, device: instead of ``config``, load the camera directly: device adapter
            module (e.g. ``DemoCamera``) and device name in it (e.g. ``DCam``).
        label: camera device label in that configuration (default: the configuration's
            ``Core-Camera``; ``Camera`` for a directly loaded device).
        micromanager_path: Micro-Manager installation holding the device adapters (default:
            the ``MICROMANAGER_PATH`` environment variable, else pymmcore-plus's discovery,
            ``mmcore install``).
        roi_mode: ``software`` (one fixed hardware ROI, software crops: no sequence restart
            per ROI change) or ``hardware`` (the camera's ROI, a restart per change).
        search_roi: (x0, y0, width, height), sensor px: the fixed hardware ROI of the
            software mode (default: the whole sensor); it must cover the search field.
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
    adapter: str | None = Field(None, min_length=1)
    device: str | None = Field(None, min_length=1)
    label: str | None = None
    micromanager_path: Path | None = None
    roi_mode: Literal["software", "hardware"] = "software"
    search_roi: tuple[int, int, int, int] | None = None
    pixel_um: float | None = Field(None, gt=0)
    sensor_pixel_um: float | None = Field(None, gt=0)
    magnification: float | None = Field(None, gt=0)
    readout_s: float | None = Field(None, ge=0, le=1.0)
    buffer_mb: int | None = Field(None, gt=0)
    properties: dict[str, str | int | float] = Field(default_factory=dict)

    @model_validator(mode="after")
    def _check(self) -> CameraProfile:
        _check_source(self.kind, self.config, self.adapter, "device", self.device)
        if self.kind == "twin" and self.config is not None:
            raise ValueError(f"config={str(self.config)!r}: the twin camera takes no "
                             "Micro-Manager configuration")
        if self.search_roi is not None:
            x0, y0, w, h = self.search_roi
            if x0 < 0 or y0 < 0 or w <= 0 or h <= 0:
                raise ValueError(f"search_roi={list(self.search_roi)} must be [x0, y0, width, "
                                 "height] with x0, y0 >= 0 and width, height > 0")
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
    """The electrode voltages: two analog outputs driving a high-voltage amplifier.

    Attributes:
        kind: ``nidaqmx`` (NI-DAQmx analog outputs), ``micromanager`` (two Micro-Manager
            signal-output devices) or ``twin`` (the twin's amplifier, limits from the
            settings).
        v1_channel, v2_channel: V1 (left) and V2 (right): NI-DAQ physical channels
            (default ``Dev1/ao0``, ``Dev1/ao1``); for ``micromanager`` the DA device's label
            in ``config``, or its device name in ``adapter`` (required).
        config: ``micromanager``: Micro-Manager configuration file holding the two DA
            devices (relative to the profile file); or give ``adapter``.
        adapter: ``micromanager``: device adapter module to load the two devices from.
        micromanager_path: ``micromanager``: folder of the device adapters (default: the
            ``MICROMANAGER_PATH`` environment variable, else pymmcore-plus's discovery).
        voltage_property: ``micromanager``: the DA device property that sets its output,
            DAQ volts (``Voltage`` for DemoCamera and NIDAQHub, ``Volts`` for Arduino).
        daq_range_V: (min, max) output range of the DAQ channels, DAQ volts.
        amplifier_gain_V_per_V: electrode volts per DAQ volt.
        v_max_V: electrode voltage limit, V (the lower limit is 0 V).
        write_timeout_s: timeout of one single-sample write, s.
    """

    kind: Literal["nidaqmx", "micromanager", "twin"] = "nidaqmx"
    v1_channel: str = Field("Dev1/ao0", min_length=1)
    v2_channel: str = Field("Dev1/ao1", min_length=1)
    config: Path | None = None
    adapter: str | None = Field(None, min_length=1)
    micromanager_path: Path | None = None
    voltage_property: str = Field("Voltage", min_length=1)
    daq_range_V: tuple[float, float] = (-10.0, 10.0)
    amplifier_gain_V_per_V: float = Field(20.0, gt=0)
    v_max_V: float = Field(200.0, gt=0)
    write_timeout_s: float = Field(1.0, gt=0, le=60)

    @model_validator(mode="before")
    @classmethod
    def _channels_named(cls, data: Any) -> Any:
        if isinstance(data, dict) and data.get("kind") == "micromanager":
            for key in ("v1_channel", "v2_channel"):
                if key not in data:
                    raise ValueError(f"{key}: name the Micro-Manager DA device (label in "
                                     "config, or device name in adapter, e.g. 'D-DA')")
        return data

    @model_validator(mode="after")
    def _check(self) -> OutputProfile:
        if self.kind == "micromanager":
            _check_source(self.kind, self.config, self.adapter, None, None)
        elif self.config is not None or self.adapter is not None:
            raise ValueError(f"config/adapter name Micro-Manager devices; kind={self.kind!r} "
                             "takes none")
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
        if self.kind != "twin" and self.v1_channel == self.v2_channel:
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


def _check_source(kind: str, config: Path | None, adapter: str | None, dev_field: str | None,
                  device: str | None) -> None:
    """A Micro-Manager device comes from a configuration file or an adapter, not both."""
    if kind != "micromanager":
        if adapter is not None or device is not None:
            raise ValueError(f"adapter/device: kind={kind!r} loads no Micro-Manager device")
        return
    if config is None and adapter is None:
        raise ValueError("config: a Micro-Manager configuration file (.cfg) is required "
                         "for kind = 'micromanager' (or give adapter"
                         + (f" + {dev_field}" if dev_field else "") + ")")
    if config is not None and adapter is not None:
        raise ValueError("give either config or adapter, not both")
    if dev_field is not None and (adapter is None) != (device is None):
        raise ValueError(f"adapter and {dev_field} go together (got adapter={adapter!r}, "
                         f"{dev_field}={device!r})")


def adapter_search_path(configured: Path | None) -> str | None:
    """Where to look for device adapters: the profile's path, else ``MICROMANAGER_PATH``,
    else None (pymmcore-plus's discovery)."""
    if configured is not None:
        return str(configured)
    env = os.environ.get("MICROMANAGER_PATH")
    return env or None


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
    if base is not None:
        for part in ("camera", "output"):
            sub = getattr(prof, part)
            cfg = sub.config
            if cfg is not None and not cfg.is_absolute():
                prof = prof.model_copy(update={part: sub.model_copy(update={"config": base / cfg})})
    return prof


def open_output(profile: OutputProfile) -> Any:
    """Open the voltage outputs of a (non-twin) output profile, at 0 V.

    ``nidaqmx``: :class:`~ekstretch.hardware.nidaq.NIDaqVoltageOutput`; ``micromanager``:
    :class:`~ekstretch.hardware.mm_output.MMVoltageOutput`.

    Raises:
        HardwareError: the backend's package, driver or device is missing or refuses.
        ValueError: ``kind = "twin"`` (the twin's output opens with the twin).
    """
    if profile.kind == "nidaqmx":
        from ekstretch.hardware.nidaq import NIDaqVoltageOutput

        return NIDaqVoltageOutput(profile)
    if profile.kind == "micromanager":
        from ekstretch.hardware.mm_output import MMVoltageOutput

        return MMVoltageOutput(profile)
    raise ValueError(f"output.kind={profile.kind!r}: the twin's outputs open with the twin")
