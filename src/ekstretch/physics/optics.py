"""Fluorescence optics of the twin: emitters, point-spread function and motion blur.

Pure functions, arrays in and arrays out. The pipeline for one frame is::

    emitters_from_chains  (bead positions, µm)      -> point emitters (µm, photons)
    caller: µm -> px, K position samples per exposure
    render_expected       (K samples, px; photons)   -> expected photons per pixel
    camera.expose         (expected photons)         -> noisy uint16 frame

Pixel convention (used by :func:`render_expected`): pixel ``(col=i, row=j)`` covers
``[i, i + 1) × [j, j + 1)`` in px units, with x along columns and y along rows, so a point at
``(i + 0.5, j + 0.5)`` sits at that pixel's centre and the image spans ``[0, nx) × [0, ny)``.

PSF model: an isotropic 2-D Gaussian of standard deviation σ, integrated exactly over each
pixel (the separable difference of error functions), truncated at a window of ±4σ and
renormalised over that window so that an emitter whose window lies inside the image deposits
exactly its photons. See ``docs/physics-camera.md`` for the numbers and their sources.
"""

from __future__ import annotations

import math
from functools import lru_cache

import numpy as np
from numba import njit
from scipy.special import ndtr

#: Emission peak of YOYO-1 bound to DNA, µm [lit: 509 nm].
YOYO1_EMISSION_UM = 0.509
#: Numerical aperture of the 60X oil objective [lit: typical 60X/1.4 oil].
OBJECTIVE_NA = 1.4
#: Refractive index of immersion oil [lit: 1.515].
IMMERSION_INDEX = 1.515
#: Depth of the cross-slot channel, µm [paper].
SLIT_DEPTH_UM = 2.0
#: Half-width of the PSF window in units of σ.
PSF_WINDOW_SIGMAS = 4.0
#: Sub-pixel phases of the tabulated pixel-integrated PSF profile (see render_expected).
_PROFILE_PHASES = 256


def psf_sigma_um(
    wavelength_um: float, numerical_aperture: float, defocus_rms_um: float = 0.0
) -> float:
    """Standard deviation (µm) of a Gaussian approximation to the wide-field PSF.

    σ₀ = 0.21·λ/NA is the best-fit Gaussian to the in-focus paraxial wide-field Airy PSF
    (Zhang, Zerubia & Olivo-Marin 2007, Appl. Opt. 46:1819) [lit]; any extra Gaussian blur of
    rms ``defocus_rms_um`` (objects spread over the slit depth, see
    :func:`slit_defocus_rms_um`) is added in quadrature: σ = √(σ₀² + σ_extra²).
    For 60X/1.4 oil and YOYO-1 (0.509 µm): σ₀ ≈ 0.076 µm; in the 2 µm slit σ ≈ 0.136 µm
    (≈ 0.74 px at 0.183 µm/px), see :data:`DEFAULT_PSF_SIGMA_UM`.
    """
    for name, value in (
        ("wavelength_um", wavelength_um),
        ("numerical_aperture", numerical_aperture),
    ):
        if not (math.isfinite(value) and value > 0):
            raise ValueError(f"psf_sigma_um: {name} must be finite and > 0, got {value!r}")
    if not (math.isfinite(defocus_rms_um) and defocus_rms_um >= 0):
        raise ValueError(
            f"psf_sigma_um: defocus_rms_um must be finite and >= 0, got {defocus_rms_um!r}"
        )
    sigma0 = 0.21 * wavelength_um / numerical_aperture
    return math.hypot(sigma0, defocus_rms_um)


def slit_defocus_rms_um(
    slit_depth_um: float,
    wavelength_um: float,
    numerical_aperture: float,
    immersion_index: float = IMMERSION_INDEX,
) -> float:
    """Extra blur (µm, rms) of an object spread uniformly over a slit focused at mid-depth.

    Model [est]: the Gaussian width grows with defocus z as σ(z) = σ₀·√(1 + (z/d)²) (the
    form used to calibrate 3-D localisation, Huang et al. 2008, Science 319:810), with the
    wide-field depth of field d = λ·n/NA² (≈ 0.39 µm for 60X/1.4 oil at 0.509 µm). Averaging
    σ² over z uniform in ±h/2 gives the extra variance σ₀²·⟨z²⟩/d² with ⟨z²⟩ = h²/12, so
    the second moment of the time-averaged image is matched. ≈ 0.112 µm for the 2 µm slit.
    """
    if not (math.isfinite(slit_depth_um) and slit_depth_um >= 0):
        raise ValueError(
            f"slit_defocus_rms_um: slit_depth_um must be finite and >= 0, got {slit_depth_um!r}"
        )
    if not (math.isfinite(immersion_index) and immersion_index >= 1):
        raise ValueError(
            f"slit_defocus_rms_um: immersion_index must be >= 1, got {immersion_index!r}"
        )
    sigma0 = psf_sigma_um(wavelength_um, numerical_aperture)
    depth_of_field_um = wavelength_um * immersion_index / numerical_aperture**2
    z_rms_um = slit_depth_um / math.sqrt(12.0)
    return sigma0 * z_rms_um / depth_of_field_um


#: Default PSF σ (µm): 60X/1.4 oil, YOYO-1 emission, 2 µm slit [est] ≈ 0.136 µm.
DEFAULT_PSF_SIGMA_UM = psf_sigma_um(
    YOYO1_EMISSION_UM,
    OBJECTIVE_NA,
    slit_defocus_rms_um(SLIT_DEPTH_UM, YOYO1_EMISSION_UM, OBJECTIVE_NA),
)


def photobleach(
    brightness: float | np.ndarray, rate_per_s: float, exposure_s: float
) -> float | np.ndarray:
    """Brightness after ``exposure_s`` of illumination: ``brightness · exp(−rate · t)``.

    The LED is strobed with the exposure, so only illuminated time bleaches; pass the
    exposure time of one frame (or the summed exposure of several). ``rate_per_s`` ≥ 0 is
    the first-order bleaching rate (1/s) under the current illumination.
    """
    if not (math.isfinite(rate_per_s) and rate_per_s >= 0):
        raise ValueError(f"photobleach: rate_per_s must be finite and >= 0, got {rate_per_s!r}")
    if not (math.isfinite(exposure_s) and exposure_s >= 0):
        raise ValueError(f"photobleach: exposure_s must be finite and >= 0, got {exposure_s!r}")
    return brightness * math.exp(-rate_per_s * exposure_s)


# --------------------------------------------------------------------------------------------
# Emitters along bead-spring chains


@njit(cache=True)
def _count_emitters(bead_xy, chain_start, spacing):
    n_chains = chain_start.shape[0] - 1
    total = 0
    for c in range(n_chains):
        b0 = chain_start[c]
        b1 = chain_start[c + 1]
        if b1 - b0 == 1:
            total += 1
        for b in range(b0, b1 - 1):
            dx = bead_xy[b + 1, 0] - bead_xy[b, 0]
            dy = bead_xy[b + 1, 1] - bead_xy[b, 1]
            total += max(1, int(math.ceil(math.sqrt(dx * dx + dy * dy) / spacing)))
    return total


@njit(cache=True)
def _fill_emitters(bead_xy, chain_start, photons_per_chain, spacing, out_xy, out_ph):
    n_chains = chain_start.shape[0] - 1
    e = 0
    for c in range(n_chains):
        b0 = chain_start[c]
        b1 = chain_start[c + 1]
        if b1 - b0 == 1:
            out_xy[e, 0] = bead_xy[b0, 0]
            out_xy[e, 1] = bead_xy[b0, 1]
            out_ph[e] = photons_per_chain[c]
            e += 1
            continue
        if b1 - b0 < 1:
            continue
        per_segment = photons_per_chain[c] / (b1 - b0 - 1)
        for b in range(b0, b1 - 1):
            x0 = bead_xy[b, 0]
            y0 = bead_xy[b, 1]
            dx = bead_xy[b + 1, 0] - x0
            dy = bead_xy[b + 1, 1] - y0
            k = max(1, int(math.ceil(math.sqrt(dx * dx + dy * dy) / spacing)))
            w = per_segment / k
            for p in range(k):
                t = (p + 0.5) / k
                out_xy[e, 0] = x0 + t * dx
                out_xy[e, 1] = y0 + t * dy
                out_ph[e] = w
                e += 1


def emitters_from_chains(
    bead_xy_um: np.ndarray,
    chain_start: np.ndarray,
    photons_per_chain: np.ndarray,
    spacing_um: float,
) -> tuple[np.ndarray, np.ndarray]:
    """Point emitters (µm, photons) that draw bead-spring chains as uniformly dyed contours.

    Chain ``c`` is beads ``chain_start[c] : chain_start[c + 1]`` of ``bead_xy_um`` (n, 2).
    Dye density is uniform along the contour, so each of a chain's springs carries an equal
    share of ``photons_per_chain[c]``; a spring of current length ℓ is drawn as
    k = max(1, ⌈ℓ/spacing⌉) equal points at the midpoints of k equal sub-segments. A
    compressed spring thus concentrates its photons and a stretched one spreads them; a
    one-bead chain is one point with all the chain's photons; an empty chain emits nothing.
    Choose ``spacing_um`` ≤ ~0.5 px (≈ 0.09 µm at 0.183 µm/px) so the points blend into a
    line under the PSF. Returns ``(xy_um (m, 2) float64, photons (m,) float64)``.
    """
    xy = np.ascontiguousarray(bead_xy_um, dtype=np.float64)
    starts = np.ascontiguousarray(chain_start, dtype=np.int64)
    photons = np.ascontiguousarray(photons_per_chain, dtype=np.float64)
    if xy.ndim != 2 or xy.shape[1] != 2:
        raise ValueError(f"emitters_from_chains: bead_xy_um must be (n, 2), got {xy.shape}")
    if starts.ndim != 1 or starts.shape[0] < 1:
        raise ValueError(
            f"emitters_from_chains: chain_start must be 1-D with n_chains + 1 entries, "
            f"got shape {starts.shape}"
        )
    if starts[0] != 0 or starts[-1] != xy.shape[0] or np.any(np.diff(starts) < 0):
        raise ValueError(
            "emitters_from_chains: chain_start must be non-decreasing from 0 to n_beads "
            f"({xy.shape[0]}), got {starts.tolist()}"
        )
    if photons.shape != (starts.shape[0] - 1,):
        raise ValueError(
            f"emitters_from_chains: photons_per_chain must have shape ({starts.shape[0] - 1},), "
            f"got {photons.shape}"
        )
    if not (math.isfinite(spacing_um) and spacing_um > 0):
        raise ValueError(
            f"emitters_from_chains: spacing_um must be finite and > 0, got {spacing_um!r}"
        )
    if not np.all(np.isfinite(xy)):
        raise ValueError("emitters_from_chains: bead_xy_um contains non-finite values")
    m = _count_emitters(xy, starts, spacing_um)
    out_xy = np.empty((m, 2))
    out_ph = np.empty(m)
    _fill_emitters(xy, starts, photons, spacing_um, out_xy, out_ph)
    return out_xy, out_ph


# --------------------------------------------------------------------------------------------
# Rendering


def _profile_half_width(psf_sigma_px: float) -> int:
    return max(1, int(math.ceil(PSF_WINDOW_SIGMAS * psf_sigma_px)))


@lru_cache(maxsize=32)
def _profile_table(psf_sigma_px: float) -> np.ndarray:
    """Pixel-integrated, window-normalised 1-D Gaussian profiles at sub-pixel phases.

    Row q is for an emitter at fractional position f = q/Q inside its pixel; entry t is the
    fraction of its photons in pixel offset t − W (W = ⌈4σ⌉) from that pixel, i.e. the
    Gaussian integrated over [t − W − f, t − W + 1 − f), divided by its integral over the
    whole (2W + 1)-pixel window. Each row sums to 1.
    """
    w = _profile_half_width(psf_sigma_px)
    f = np.arange(_PROFILE_PHASES + 1, dtype=np.float64) / _PROFILE_PHASES
    edges = np.arange(-w, w + 2, dtype=np.float64)[None, :] - f[:, None]
    cdf = ndtr(edges / psf_sigma_px)
    table = np.diff(cdf, axis=1) / (cdf[:, -1] - cdf[:, 0])[:, None]
    table.setflags(write=False)
    return table


@njit(cache=True)
def _splat(xy, photons, table, n_phases, half_width, img):
    """Add the samples' PSF windows to img; returns the range [row_lo, row_hi) of the rows
    written (0, 0 if none)."""
    row_lo = img.shape[0]
    row_hi = 0
    n_samples = xy.shape[0]
    m = xy.shape[1]
    ny, nx = img.shape
    n = 2 * half_width + 1
    px = np.empty(n)
    py = np.empty(n)
    flat = img.reshape(ny * nx)
    inv_k = 1.0 / n_samples
    for e in range(m):  # emitter-major: an emitter's samples are close, so cache-friendly
        w = photons[e] * inv_k
        if w == 0.0:
            continue
        for k in range(n_samples):
            x = xy[k, e, 0]
            y = xy[k, e, 1]
            fx = math.floor(x)
            fy = math.floor(y)
            ix = int(fx) - half_width
            iy = int(fy) - half_width
            if ix + n <= 0 or ix >= nx or iy + n <= 0 or iy >= ny:
                continue
            # linear interpolation between tabulated sub-pixel phases
            ux = (x - fx) * n_phases
            qx = min(int(ux), n_phases - 1)
            rx = ux - qx
            uy = (y - fy) * n_phases
            qy = min(int(uy), n_phases - 1)
            ry = uy - qy
            for t in range(n):
                px[t] = table[qx, t] + rx * (table[qx + 1, t] - table[qx, t])
                py[t] = w * (table[qy, t] + ry * (table[qy + 1, t] - table[qy, t]))
            a0 = max(0, -ix)
            a1 = min(n, nx - ix)
            b0 = max(0, -iy)
            b1 = min(n, ny - iy)
            span = a1 - a0
            pxs = px[a0:a1]
            if iy + b0 < row_lo:
                row_lo = iy + b0
            if iy + b1 > row_hi:
                row_hi = iy + b1
            for b in range(b0, b1):
                v = py[b]
                start = (iy + b) * nx + ix + a0
                row = flat[start : start + span]
                for a in range(span):
                    row[a] += v * pxs[a]
    if row_hi <= row_lo:
        return 0, 0
    return row_lo, row_hi


@njit(cache=True)
def _splat_finite(xy, photons, table, n_phases, half_width, img):
    """:func:`_splat` if every position and photon count is finite, else (−1, −1) and nothing
    is rendered."""
    for k in range(xy.shape[0]):
        for e in range(xy.shape[1]):
            if not (math.isfinite(xy[k, e, 0]) and math.isfinite(xy[k, e, 1])):
                return -1, -1
    for e in range(photons.shape[0]):
        if not math.isfinite(photons[e]):
            return -1, -1
    return _splat(xy, photons, table, n_phases, half_width, img)


def render_expected(
    xy_px_samples: np.ndarray,
    photons: np.ndarray,
    shape: tuple[int, int],
    psf_sigma_px: float,
    out: np.ndarray | None = None,
    *,
    accumulate: bool = False,
) -> np.ndarray:
    """Expected photons per pixel (float64, ``shape = (ny, nx)``) from blurred point emitters.

    ``xy_px_samples`` (K, m, 2) holds K positions of each of m emitters spread over the
    exposure, in px with the pixel convention of this module (pixel (i, j) covers
    [i, i+1) × [j, j+1); x = column, y = row; (i + 0.5, j + 0.5) is its centre). Each sample
    carries ``photons[e] / K`` (motion blur is the average over samples). Each sample is a
    Gaussian of σ = ``psf_sigma_px`` integrated over the pixels of a (2W+1)² window,
    W = ⌈4σ⌉, centred on the pixel containing it and renormalised over that window; windows
    are clipped at the image edges (the photons falling outside are lost) and samples whose
    window misses the image are skipped. The integrated profile is tabulated at 256
    sub-pixel phases and linearly interpolated (error ≲ 1e-5 of an emitter's photons per
    pixel at σ ≥ 0.7 px; photon totals are exact). ``out`` (float64, C-contiguous, ``shape``)
    is overwritten, or added to when ``accumulate`` is true.
    """
    xy = np.ascontiguousarray(xy_px_samples, dtype=np.float64)
    ph = np.ascontiguousarray(photons, dtype=np.float64)
    if xy.ndim != 3 or xy.shape[2] != 2 or xy.shape[0] < 1:
        raise ValueError(
            f"render_expected: xy_px_samples must be (K >= 1, m, 2), got {xy.shape}"
        )
    if ph.shape != (xy.shape[1],):
        raise ValueError(
            f"render_expected: photons must have shape ({xy.shape[1]},), got {ph.shape}"
        )
    ny, nx = (int(v) for v in shape)
    if ny < 1 or nx < 1:
        raise ValueError(f"render_expected: shape must be positive (ny, nx), got {shape!r}")
    if not (math.isfinite(psf_sigma_px) and psf_sigma_px > 0):
        raise ValueError(
            f"render_expected: psf_sigma_px must be finite and > 0, got {psf_sigma_px!r}"
        )
    if not np.all(np.isfinite(xy)):
        raise ValueError("render_expected: xy_px_samples contains non-finite positions")
    if not np.all(np.isfinite(ph)):
        raise ValueError("render_expected: photons contains non-finite values")
    if out is None:
        img = np.zeros((ny, nx))
    else:
        if out.shape != (ny, nx) or out.dtype != np.float64 or not out.flags.c_contiguous:
            raise ValueError(
                f"render_expected: out must be C-contiguous float64 of shape {(ny, nx)}, "
                f"got {out.dtype} {out.shape}"
            )
        img = out
        if not accumulate:
            img.fill(0.0)
    sigma = float(psf_sigma_px)
    table = _profile_table(sigma)
    _splat(xy, ph, table, _PROFILE_PHASES, _profile_half_width(sigma), img)
    return img


def render_expected_into(
    xy_px_samples: np.ndarray, photons: np.ndarray, img: np.ndarray, psf_sigma_px: float
) -> tuple[int, int]:
    """:func:`render_expected` adding into ``img`` without its argument checks, for callers
    that pass float64 C-contiguous ``xy_px_samples`` (K ≥ 1, m, 2), ``photons`` (m,) and
    ``img`` (ny, nx) (the simulated microscope, once per frame). Non-finite positions or
    photons still raise ValueError (nothing is rendered then). Returns the range
    [row_lo, row_hi) of the rows written, so that a reused image can be re-zeroed cheaply."""
    sigma = float(psf_sigma_px)
    lo, hi = _splat_finite(xy_px_samples, photons, _profile_table(sigma), _PROFILE_PHASES,
                           _profile_half_width(sigma), img)
    if lo < 0:
        raise ValueError("render_expected: non-finite emitter positions or photons")
    return lo, hi
