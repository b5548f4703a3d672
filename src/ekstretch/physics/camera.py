"""sCMOS sensor model of the twin (Teledyne Photometrics Prime 95B-like) and camera timing.

Pure functions: arrays in, arrays out; all randomness comes from the caller's
:class:`numpy.random.Generator`. Per pixel, :func:`expose` draws::

    electrons = min(Poisson(QE·(signal + background) + (dark + hot)·t), full well)
    ADU       = clip(rint((electrons + read_noise_e·N(0, 1)) / gain + offset), 0, 2^bits − 1)

and :func:`photon_transfer_expectation` gives the matching analytic mean and variance.
Default numbers and their sources are listed in ``docs/physics-camera.md``.

Sampling (for speed; exact in distribution): one :meth:`numpy.random.Generator.integers`
call per frame seeds an in-kernel xoshiro256** stream. Pixels that receive no signal and are
not hot all share one ADU distribution (Poisson background convolved with read noise,
clipped and rounded), which is tabulated once per parameter set and sampled by guide-table
inversion with one uniform per pixel; every other pixel gets an explicit Poisson draw
(inversion for λ < 10, Hörmann's PTRS otherwise) plus a Gaussian read-noise draw.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from functools import lru_cache

import numpy as np
from numba import njit

#: Prime 95B row (line) time, µs: 1/(41 fps) / 1200 rows ≈ 20.3 µs per row [est from lit fps].
PRIME95B_LINE_TIME_US = 1.0e6 / 41.0 / 1200.0


@dataclass(frozen=True)
class SensorModel:
    """Parameters of an sCMOS sensor; defaults describe a Prime 95B in 16-bit mode.

    Attributes:
        qe: quantum efficiency at the emission wavelength, 0–1 (0.95: datasheet peak, ≈ at
            510–550 nm [lit]).
        read_noise_e: rms read noise, e⁻ (1.8 rms; 1.6 median [lit]).
        gain_e_per_adu: conversion gain, e⁻/ADU (1.25 [est]: full well just below ADC max).
        offset_adu: bias added to every pixel, ADU (100 [est]; typical Photometrics bias).
        bit_depth: ADC bits, 1–16 (16 [lit]).
        full_well_e: full-well capacity, e⁻ (80 000 in 16-bit combined-gain mode [lit]).
        dark_current_e_per_px_per_s: mean dark current, e⁻/px/s (0.55 at −10 °C [lit]).
        hot_pixel_fraction: fraction of sensor pixels with excess dark current (5e-4 [est]).
        hot_pixel_e_per_s: mean excess dark current of a hot pixel, e⁻/s; individual hot
            pixels draw theirs from an exponential distribution with this mean (200 [est]).
        seed_pattern: seed of the fixed hot-pixel pattern (same sensor ⇒ same hot pixels).
        sensor_shape: full sensor size (rows, columns), px (1200 × 1200 [lit]).
    """

    qe: float = 0.95
    read_noise_e: float = 1.8
    gain_e_per_adu: float = 1.25
    offset_adu: float = 100.0
    bit_depth: int = 16
    full_well_e: float = 80_000.0
    dark_current_e_per_px_per_s: float = 0.55
    hot_pixel_fraction: float = 5e-4
    hot_pixel_e_per_s: float = 200.0
    seed_pattern: int = 95
    sensor_shape: tuple[int, int] = (1200, 1200)

    def __post_init__(self) -> None:
        def bad(name: str, allowed: str) -> ValueError:
            return ValueError(
                f"SensorModel.{name} = {getattr(self, name)!r} is invalid: must be {allowed}"
            )

        def finite(name: str) -> float:
            value = getattr(self, name)
            if isinstance(value, bool) or not isinstance(value, int | float):
                raise bad(name, "a real number")
            if not math.isfinite(value):
                raise bad(name, "finite")
            return float(value)

        if not 0.0 < finite("qe") <= 1.0:
            raise bad("qe", "in (0, 1]")
        if finite("read_noise_e") < 0.0:
            raise bad("read_noise_e", ">= 0 e-")
        if finite("gain_e_per_adu") <= 0.0:
            raise bad("gain_e_per_adu", "> 0 e-/ADU")
        if isinstance(self.bit_depth, bool) or not isinstance(self.bit_depth, int | np.integer):
            raise bad("bit_depth", "an integer in 1..16")
        if not 1 <= self.bit_depth <= 16:
            raise bad("bit_depth", "an integer in 1..16")
        if not 0.0 <= finite("offset_adu") < 2**self.bit_depth - 1:
            raise bad("offset_adu", f"in [0, {2**self.bit_depth - 1}) ADU for this bit_depth")
        if finite("full_well_e") < 1.0:
            raise bad("full_well_e", ">= 1 e-")
        if finite("dark_current_e_per_px_per_s") < 0.0:
            raise bad("dark_current_e_per_px_per_s", ">= 0 e-/px/s")
        if not 0.0 <= finite("hot_pixel_fraction") <= 1.0:
            raise bad("hot_pixel_fraction", "in [0, 1]")
        if finite("hot_pixel_e_per_s") < 0.0:
            raise bad("hot_pixel_e_per_s", ">= 0 e-/s")
        seed = self.seed_pattern
        if isinstance(seed, bool) or not isinstance(seed, int | np.integer) or seed < 0:
            raise bad("seed_pattern", "a non-negative integer")
        shape = self.sensor_shape
        if (
            not isinstance(shape, tuple)
            or len(shape) != 2
            or not all(isinstance(v, int | np.integer) and not isinstance(v, bool) for v in shape)
            or min(shape) < 1
        ):
            raise bad("sensor_shape", "a tuple (rows, columns) of positive integers")

    @property
    def max_adu(self) -> int:
        """Largest ADC code, 2^bit_depth − 1."""
        return 2**self.bit_depth - 1


@lru_cache(maxsize=16)
def hot_pixel_map(sensor: SensorModel) -> tuple[np.ndarray, np.ndarray]:
    """Fixed hot-pixel pattern of the full sensor: ``(flat_index, excess_e_per_s)``.

    ``flat_index`` (int64, sorted) is ``row · n_columns + column`` on the full sensor; the
    pattern depends only on the sensor's shape, hot-pixel parameters and ``seed_pattern``
    (``round(fraction · n_pixels)`` pixels chosen without replacement, exponential excess
    dark current). Arrays are read-only.
    """
    n_rows, n_cols = sensor.sensor_shape
    n_pixels = n_rows * n_cols
    n_hot = int(round(sensor.hot_pixel_fraction * n_pixels))
    pattern_rng = np.random.default_rng(sensor.seed_pattern)
    index = np.sort(pattern_rng.choice(n_pixels, size=n_hot, replace=False)).astype(np.int64)
    rate = pattern_rng.exponential(sensor.hot_pixel_e_per_s, size=n_hot)
    index.setflags(write=False)
    rate.setflags(write=False)
    return index, rate


@lru_cache(maxsize=64)
def _roi_hot_pixels(
    sensor: SensorModel, x0: int, y0: int, nx: int, ny: int, exposure_s: float
) -> tuple[np.ndarray, np.ndarray]:
    """The hot pixels inside an ROI: flat ROI index (sorted, row-major) and excess electrons
    over the exposure; read-only, cached (an ROI and exposure are reused frame after frame)."""
    hot_flat, hot_rate = hot_pixel_map(sensor)
    hot_row, hot_col = np.divmod(hot_flat, sensor.sensor_shape[1])
    inside = (hot_row >= y0) & (hot_row < y0 + ny) & (hot_col >= x0) & (hot_col < x0 + nx)
    hot_index = (hot_row[inside] - y0) * nx + (hot_col[inside] - x0)  # sorted: row-major
    hot_lam = hot_rate[inside] * exposure_s
    hot_index.setflags(write=False)
    hot_lam.setflags(write=False)
    return hot_index, hot_lam


# --------------------------------------------------------------------------------------------
# Random numbers inside numba kernels: xoshiro256** (Blackman & Vigna 2018)

_U64_MASK = (1 << 64) - 1


@njit(cache=True, inline="always")
def _rotl(x, k):
    return (x << np.uint64(k)) | (x >> np.uint64(64 - k))


@njit(cache=True, inline="always")
def _next_u64(s):
    result = _rotl(s[1] * np.uint64(5), 7) * np.uint64(9)
    t = s[1] << np.uint64(17)
    s[2] ^= s[0]
    s[3] ^= s[1]
    s[1] ^= s[2]
    s[0] ^= s[3]
    s[2] ^= t
    s[3] = _rotl(s[3], 45)
    return result


@njit(cache=True, inline="always")
def _uniform(s):
    """Uniform on [0, 1) with 53 random bits."""
    return np.float64(_next_u64(s) >> np.uint64(11)) * (1.0 / 9007199254740992.0)


@njit(cache=True)
def _normal(s, spare):
    """Standard normal (Marsaglia polar method); ``spare`` = [has_spare, value]."""
    if spare[0] != 0.0:
        spare[0] = 0.0
        return spare[1]
    while True:
        u = 2.0 * _uniform(s) - 1.0
        v = 2.0 * _uniform(s) - 1.0
        r2 = u * u + v * v
        if 0.0 < r2 < 1.0:
            f = math.sqrt(-2.0 * math.log(r2) / r2)
            spare[0] = 1.0
            spare[1] = v * f
            return u * f


@njit(cache=True)
def _poisson(s, lam):
    """Poisson(lam): inversion for lam < 10, PTRS (Hörmann 1993, as in numpy) otherwise."""
    if lam <= 0.0:
        return 0.0
    if lam < 10.0:
        u = _uniform(s)
        p = math.exp(-lam)
        cdf = p
        k = 0
        while u > cdf and k < 400:
            k += 1
            p *= lam / k
            cdf += p
        return float(k)
    slam = math.sqrt(lam)
    loglam = math.log(lam)
    b = 0.931 + 2.53 * slam
    a = -0.059 + 0.02483 * b
    invalpha = 1.1239 + 1.1328 / (b - 3.4)
    vr = 0.9277 - 3.6224 / (b - 2.0)
    while True:
        u = _uniform(s) - 0.5
        v = _uniform(s)
        us = 0.5 - abs(u)
        k = np.floor((2.0 * a / us + b) * u + lam + 0.43)
        if us >= 0.07 and v <= vr:
            return k
        if k < 0.0 or (us < 0.013 and v > us):
            continue
        if (math.log(v) + math.log(invalpha) - math.log(a / (us * us) + b)) <= (
            -lam + k * loglam - math.lgamma(k + 1.0)
        ):
            return k


# --------------------------------------------------------------------------------------------
# Tabulated ADU distribution of signal-free pixels


@njit(cache=True)
def _background_cdf(lam, full_well, read_sigma, gain, offset, max_code):
    """CDF over ADU codes of clip(rint((min(Poisson(lam), fw) + σN)/g + offset)).

    Returns (first_code, cdf) with cdf[-1] == 1; codes outside carry < ~1e-18.
    """
    # electrons: Poisson pmf on [n_lo, n_hi], tails beyond ±(10√λ + 10) are < 1e-20
    if lam > 0.0:
        spread = 10.0 * math.sqrt(lam) + 10.0
        n_lo = max(0, int(math.floor(lam - spread)))
        n_hi = int(math.ceil(lam + spread))
    else:
        n_lo = 0
        n_hi = 0
    fw = int(math.floor(full_well))
    nn = n_hi - n_lo + 1
    pmf = np.zeros(nn)
    for i in range(nn):
        n = n_lo + i
        if lam > 0.0:
            pmf[i] = math.exp(n * math.log(lam) - lam - math.lgamma(n + 1.0))
        else:
            pmf[i] = 1.0
    pmf /= pmf.sum()
    # full-well clip: merge all mass at n >= fw into n = fw
    if n_hi > fw:
        if n_lo >= fw:
            n_lo = fw
            pmf = np.ones(1)
        else:
            keep = fw - n_lo + 1
            clipped = pmf[keep - 1 :].sum()
            pmf = pmf[:keep].copy()
            pmf[keep - 1] = clipped
        n_hi = n_lo + pmf.shape[0] - 1
        nn = pmf.shape[0]
    if read_sigma == 0.0:
        first = int(min(max(np.rint(n_lo / gain + offset), 0.0), max_code))
        last = int(min(max(np.rint(n_hi / gain + offset), 0.0), max_code))
        probs = np.zeros(last - first + 1)
        for i in range(nn):
            code = int(min(max(np.rint((n_lo + i) / gain + offset), 0.0), max_code))
            probs[code - first] += pmf[i]
        cdf = np.cumsum(probs)
        cdf[-1] = 1.0
        return first, cdf
    band = 9.0 * read_sigma  # Φ(−9) ≈ 1e-19
    first = int(min(max(math.floor((n_lo - band) / gain + offset) - 1.0, 0.0), max_code))
    last = int(min(max(math.ceil((n_hi + band) / gain + offset) + 1.0, 0.0), max_code))
    prefix = np.zeros(nn + 1)
    for i in range(nn):
        prefix[i + 1] = prefix[i] + pmf[i]
    cdf = np.empty(last - first + 1)
    inv_s = 1.0 / (math.sqrt(2.0) * read_sigma)
    for c in range(first, last):
        edge = (c + 0.5 - offset) * gain  # electrons + read noise below this give code <= c
        lo = int(math.ceil(edge - band)) - n_lo
        hi = int(math.floor(edge + band)) - n_lo
        lo_c = min(max(lo, 0), nn)
        hi_c = min(max(hi, -1), nn - 1)
        total = prefix[lo_c]  # Φ ≈ 1 for n below the band
        for i in range(lo_c, hi_c + 1):
            total += pmf[i] * 0.5 * math.erfc((n_lo + i - edge) * inv_s)
        cdf[c - first] = total
    cdf[-1] = 1.0
    return first, cdf


@njit(cache=True)
def _guide_table(cdf):
    m = 16 * cdf.shape[0]
    guide = np.empty(m, dtype=np.int64)
    k = 0
    for i in range(m):
        while cdf[k] <= i / m:
            k += 1
        guide[i] = k
    return guide


@lru_cache(maxsize=64)
def _background_table(
    lam: float, full_well: float, read_sigma: float, gain: float, offset: float, max_code: int
) -> tuple[int, np.ndarray, np.ndarray]:
    first, cdf = _background_cdf(lam, full_well, read_sigma, gain, offset, max_code)
    guide = _guide_table(cdf)
    cdf.setflags(write=False)
    guide.setflags(write=False)
    return first, cdf, guide


# --------------------------------------------------------------------------------------------
# Exposure


@njit(cache=True)
def _expose_kernel(
    expected, lam_bg, qe, hot_index, hot_lam, first_code, cdf, guide, full_well,
    read_sigma, gain, offset, max_code, state, out,
):  # fmt: skip
    flat_in = expected.reshape(expected.size)
    flat_out = out.reshape(out.size)
    n_guide = guide.shape[0]
    n_hot = hot_index.shape[0]
    spare = np.zeros(2)
    inv_gain = 1.0 / gain
    fw = np.floor(full_well)
    next_hot = hot_index[0] if n_hot else -1
    h = 0
    # xoshiro256** state kept in locals on the fast path (synced around the slow path)
    s0, s1, s2, s3 = state[0], state[1], state[2], state[3]
    for p in range(flat_in.shape[0]):
        signal = flat_in[p]
        if signal == 0.0 and p != next_hot:
            r = _rotl(s1 * np.uint64(5), 7) * np.uint64(9)
            t = s1 << np.uint64(17)
            s2 ^= s0
            s3 ^= s1
            s1 ^= s2
            s0 ^= s3
            s2 ^= t
            s3 = _rotl(s3, 45)
            u = np.float64(r >> np.uint64(11)) * (1.0 / 9007199254740992.0)
            k = guide[int(u * n_guide)]
            while cdf[k] <= u:
                k += 1
            flat_out[p] = first_code + k
            continue
        if not (signal >= 0.0 and signal < np.inf):
            state[0], state[1], state[2], state[3] = s0, s1, s2, s3
            return p  # invalid input at flat index p
        lam = lam_bg + qe * signal
        if p == next_hot:
            lam += hot_lam[h]
            h += 1
            next_hot = hot_index[h] if h < n_hot else -1
        state[0], state[1], state[2], state[3] = s0, s1, s2, s3
        electrons = min(_poisson(state, lam), fw)
        value = (electrons + read_sigma * _normal(state, spare)) * inv_gain + offset
        s0, s1, s2, s3 = state[0], state[1], state[2], state[3]
        flat_out[p] = min(max(np.rint(value), 0.0), max_code)
    state[0], state[1], state[2], state[3] = s0, s1, s2, s3
    return -1


def expose(
    expected_photons: np.ndarray,
    sensor: SensorModel,
    exposure_s: float,
    rng: np.random.Generator,
    background_photons_per_px: float = 0.0,
    roi_origin: tuple[int, int] = (0, 0),
    out: np.ndarray | None = None,
) -> np.ndarray:
    """One noisy uint16 frame (ADU) from expected photons per pixel over the exposure.

    ``expected_photons`` (ny, nx) are photons reaching each pixel during ``exposure_s``
    (e.g. from :func:`ekstretch.physics.optics.render_expected`); a uniform
    ``background_photons_per_px`` is added (keep uniform background here rather than in the
    image: signal-free pixels take the fast tabulated path). ``roi_origin = (x0, y0)`` is the
    ROI's first column and first row on the full sensor (camera convention, x = columns), so
    hot pixels stay at the same physical pixels whatever the ROI. ``rng`` advances by one
    ``integers`` call of 4 draws. ``out`` (uint16, C-contiguous, (ny, nx)) is overwritten.
    """
    img = np.ascontiguousarray(expected_photons, dtype=np.float64)
    if img.ndim != 2:
        raise ValueError(f"expose: expected_photons must be 2-D (ny, nx), got {img.shape}")
    if not (math.isfinite(exposure_s) and exposure_s >= 0):
        raise ValueError(f"expose: exposure_s must be finite and >= 0, got {exposure_s!r}")
    if not (math.isfinite(background_photons_per_px) and background_photons_per_px >= 0):
        raise ValueError(
            "expose: background_photons_per_px must be finite and >= 0, "
            f"got {background_photons_per_px!r}"
        )
    ny, nx = img.shape
    x0, y0 = (int(v) for v in roi_origin)
    rows, cols = sensor.sensor_shape
    if x0 < 0 or y0 < 0 or x0 + nx > cols or y0 + ny > rows:
        raise ValueError(
            f"expose: ROI at (x0, y0) = {(x0, y0)} with (ny, nx) = {(ny, nx)} does not fit the "
            f"sensor (rows, columns) = {sensor.sensor_shape}"
        )
    if out is None:
        out = np.empty((ny, nx), dtype=np.uint16)
    elif out.shape != (ny, nx) or out.dtype != np.uint16 or not out.flags.c_contiguous:
        raise ValueError(
            f"expose: out must be C-contiguous uint16 of shape {(ny, nx)}, "
            f"got {out.dtype} {out.shape}"
        )

    hot_index, hot_lam = _roi_hot_pixels(sensor, x0, y0, nx, ny, float(exposure_s))

    lam_bg = (
        sensor.qe * background_photons_per_px + sensor.dark_current_e_per_px_per_s * exposure_s
    )
    first_code, cdf, guide = _background_table(
        float(lam_bg),
        float(sensor.full_well_e),
        float(sensor.read_noise_e),
        float(sensor.gain_e_per_adu),
        float(sensor.offset_adu),
        sensor.max_adu,
    )
    if type(rng.bit_generator) is np.random.PCG64:
        # the same 4 draws as the integers() call below (for the full uint64 range numpy
        # returns next_uint64, which is PCG64's raw output), ~10x cheaper
        state = rng.bit_generator.random_raw(4)
    else:
        state = rng.integers(0, _U64_MASK, size=4, dtype=np.uint64, endpoint=True)
    if not state.any():
        state[0] = 1  # xoshiro's state must not be all zero
    bad = _expose_kernel(
        img, float(lam_bg), float(sensor.qe), hot_index, hot_lam, first_code, cdf, guide,
        float(sensor.full_well_e), float(sensor.read_noise_e), float(sensor.gain_e_per_adu),
        float(sensor.offset_adu), float(sensor.max_adu), state, out,
    )  # fmt: skip
    if bad >= 0:
        row, col = divmod(int(bad), nx)
        raise ValueError(
            f"expose: expected_photons must be finite and >= 0, got {img[row, col]!r} at "
            f"(row, column) = {(row, col)}"
        )
    return out


def photon_transfer_expectation(
    mean_photons: float | np.ndarray, sensor: SensorModel, exposure_s: float
) -> tuple[float | np.ndarray, float | np.ndarray]:
    """Analytic mean and variance (ADU, ADU²) of a normal (not hot) unsaturated pixel.

    With e = QE·N + dark·t electrons (N = mean photons in the exposure), g the gain and
    σ_r the read noise: mean = offset + e/g; var = e/g² + σ_r²/g² + 1/12 (uniform
    quantisation, valid once the total noise is ≳ 0.5 ADU). Ignores full-well and ADC clipping.
    """
    electrons = sensor.qe * np.asarray(mean_photons, dtype=np.float64) + (
        sensor.dark_current_e_per_px_per_s * exposure_s
    )
    g = sensor.gain_e_per_adu
    mean = sensor.offset_adu + electrons / g
    var = electrons / g**2 + (sensor.read_noise_e / g) ** 2 + 1.0 / 12.0
    if np.ndim(mean) == 0:
        return float(mean), float(var)
    return mean, var


# --------------------------------------------------------------------------------------------
# Timing


def readout_time_s(n_rows: int, line_time_us: float = PRIME95B_LINE_TIME_US) -> float:
    """Rolling-shutter readout time (s) of an ROI ``n_rows`` tall: ``n_rows · line_time``.

    Default line time ≈ 20.3 µs/row (Prime 95B: 1200 rows at 41 fps, 16-bit) [est from lit],
    so a 600-row ROI reads in ≈ 12.2 ms (≈ 82 fps) and the full sensor in ≈ 24.4 ms.
    """
    if isinstance(n_rows, bool) or not isinstance(n_rows, int | np.integer) or n_rows < 1:
        raise ValueError(f"readout_time_s: n_rows must be a positive integer, got {n_rows!r}")
    if not (math.isfinite(line_time_us) and line_time_us > 0):
        raise ValueError(
            f"readout_time_s: line_time_us must be finite and > 0, got {line_time_us!r}"
        )
    return int(n_rows) * line_time_us * 1e-6


@dataclass(frozen=True)
class FrameTiming:
    """Validated camera timing of one frame, s (build with :func:`frame_timing`).

    Attributes:
        exposure_s: illuminated integration time per frame.
        frame_s: frame period (1/fps).
        readout_s: rolling readout of the ROI (see :func:`readout_time_s`).
        transfer_s: transfer of a read-out frame to host memory.
    """

    exposure_s: float
    frame_s: float
    readout_s: float
    transfer_s: float

    @property
    def latency_asap_s(self) -> float:
        """End of exposure → frame in host memory: readout + transfer."""
        return self.readout_s + self.transfer_s

    @property
    def age_at_arrival_s(self) -> float:
        """Mid-exposure (mean time of the measured position) → frame in host memory."""
        return 0.5 * self.exposure_s + self.latency_asap_s

    @property
    def dead_time_s(self) -> float:
        """Part of each frame period not integrating light: frame − exposure."""
        return self.frame_s - self.exposure_s

    @property
    def fps(self) -> float:
        """Frame rate, 1/s."""
        return 1.0 / self.frame_s


def frame_timing(
    exposure_s: float, frame_s: float, readout_s: float, transfer_s: float = 0.0
) -> FrameTiming:
    """Check camera timing and return a :class:`FrameTiming`.

    Requires 0 < exposure ≤ frame, readout ≥ 0, transfer ≥ 0 and frame ≥ readout (a rolling
    shutter reads continuously, so one frame cannot be shorter than its readout).
    """
    for name, value in (
        ("exposure_s", exposure_s),
        ("frame_s", frame_s),
        ("readout_s", readout_s),
        ("transfer_s", transfer_s),
    ):
        if not math.isfinite(value) or value < 0:
            raise ValueError(f"frame_timing: {name} must be finite and >= 0, got {value!r}")
    if exposure_s <= 0:
        raise ValueError(f"frame_timing: exposure_s must be > 0, got {exposure_s!r}")
    if exposure_s > frame_s:
        raise ValueError(
            f"frame_timing: exposure_s = {exposure_s!r} exceeds frame_s = {frame_s!r}"
        )
    if frame_s < readout_s:
        raise ValueError(
            f"frame_timing: frame_s = {frame_s!r} is shorter than the ROI readout "
            f"readout_s = {readout_s!r}; the minimum frame time is the readout time"
        )
    return FrameTiming(float(exposure_s), float(frame_s), float(readout_s), float(transfer_s))
