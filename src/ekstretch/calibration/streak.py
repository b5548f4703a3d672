"""Stagnation point from the paper's long-exposure streak image (pure cores, arrays in).

A long exposure of free objects at V1 = V2 — the sum of many frames — shows the hyperbolic
streamlines of the planar elongational flow. The summed intensity of an incompressible flow
carries no information about the stagnation point; the streak *orientations* do. The local
orientation comes from the structure tensor of the background-subtracted, smoothed image; the
orientation field of the flow, θ(x, y) = direction of (x − xs, −(y − ys)), is fitted to the
confident pixels in the doubled-angle representation (robust nonlinear least squares), with a
block-jackknife uncertainty over image tiles. Coordinates are image index px of the array
handed in (x = column, y = row, the centre of pixel ``[r, c]`` at ``(c, r)``).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
from scipy import ndimage, optimize

from ekstretch.calibration.record import CalibrationError
from ekstretch.tracking.cluster import check_frame

__all__ = ["OrientationField", "StreakFit", "fit_streak_stagnation", "streak_orientation"]

_MAD_TO_SIGMA = 1.4826

@dataclass(frozen=True)
class OrientationField:
    """Local streak orientation of an image (arrays shaped like the image).

    Attributes:
        cos2, sin2: doubled-angle unit vector of the streak direction θ (x = column,
            y = row; θ measured from +x towards +y).
        coherence: (λ1 − λ2)/(λ1 + λ2) of the structure tensor, 0 (isotropic) … 1 (one line).
        energy: λ1 + λ2, the smoothed squared gradient, ADU²/px².
        noise_energy: median energy that white noise of the image's robust noise level
            (1.4826·MAD of pixel differences / √2) gives through the same filters, ADU²/px².
    """

    cos2: np.ndarray
    sin2: np.ndarray
    coherence: np.ndarray
    energy: np.ndarray
    noise_energy: float


def streak_orientation(
    image: np.ndarray,
    *,
    derivative_sigma_px: float = 1.5,
    integration_sigma_px: float = 6.0,
    background_sigma_px: float = 20.0,
) -> OrientationField:
    """Structure-tensor orientation of the streaks of a long-exposure image.

    Steps: 3×3 median (hot pixels); subtract a Gaussian background of σ =
    ``background_sigma_px``; Gaussian derivatives Ix, Iy (σ = ``derivative_sigma_px``);
    J = G_σi * [[Ix², IxIy], [IxIy, Iy²]] (σi = ``integration_sigma_px``). The gradient is
    across a streak, so the streak's doubled angle is that of the gradient plus π.

    Args:
        image: 2-D long exposure (sum of frames), ADU.

    Raises:
        TypeError, ValueError: bad image or non-positive scales.
    """
    img = check_frame(image, "image").astype(np.float64)
    for name, v in (("derivative_sigma_px", derivative_sigma_px),
                    ("integration_sigma_px", integration_sigma_px),
                    ("background_sigma_px", background_sigma_px)):
        if not (math.isfinite(v) and v > 0):
            raise ValueError(f"{name} must be a finite number > 0 (px), got {v!r}")
    if not np.all(np.isfinite(img)):
        raise ValueError("image must be finite everywhere")
    # robust noise level from horizontal pixel differences (streak pixels are a minority)
    diff = (img[:, 1:] - img[:, :-1]).ravel() / math.sqrt(2.0)
    sigma_n = _MAD_TO_SIGMA * float(np.median(np.abs(diff - np.median(diff))))
    scales = (derivative_sigma_px, integration_sigma_px, background_sigma_px)
    cos2, sin2, coherence, energy = _structure_tensor(img, *scales)
    # energy of white noise of that level through the same pipeline (median → background →
    # derivative → integration), measured on a fixed 128×128 noise patch
    noise = np.random.default_rng(0).normal(0.0, 1.0, (128, 128))
    noise_energy = sigma_n**2 * float(np.median(_structure_tensor(noise, *scales)[3]))
    return OrientationField(cos2, sin2, coherence, energy, noise_energy)


def _structure_tensor(img: np.ndarray, sigma_d: float, sigma_i: float, sigma_bg: float):
    """(cos2, sin2, coherence, energy) of the streak direction; see streak_orientation."""
    img = ndimage.median_filter(img, size=3, mode="reflect")
    img = img - ndimage.gaussian_filter(img, sigma_bg, mode="reflect")
    ix = ndimage.gaussian_filter(img, sigma_d, order=(0, 1), mode="reflect")
    iy = ndimage.gaussian_filter(img, sigma_d, order=(1, 0), mode="reflect")
    jxx = ndimage.gaussian_filter(ix * ix, sigma_i, mode="reflect")
    jyy = ndimage.gaussian_filter(iy * iy, sigma_i, mode="reflect")
    jxy = ndimage.gaussian_filter(ix * iy, sigma_i, mode="reflect")
    energy = jxx + jyy
    aniso = np.hypot(jxx - jyy, 2.0 * jxy)
    safe = np.where(aniso > 0, aniso, 1.0)
    cos2 = np.where(aniso > 0, -(jxx - jyy) / safe, 1.0)
    sin2 = np.where(aniso > 0, -2.0 * jxy / safe, 0.0)
    coherence = np.where(energy > 0, aniso / np.where(energy > 0, energy, 1.0), 0.0)
    return cos2, sin2, coherence, energy


@dataclass(frozen=True)
class StreakFit:
    """Stagnation point fitted to a streak image, image index px.

    Attributes:
        x_px, y_px: stagnation point (column, row).
        sigma_x_px, sigma_y_px: block-jackknife standard errors, px.
        n_pixels: confident sample pixels used in the final fit.
        rms_angle_rad: robust RMS of the orientation residuals, rad.
    """

    x_px: float
    y_px: float
    sigma_x_px: float
    sigma_y_px: float
    n_pixels: int
    rms_angle_rad: float


def _model_doubled(px: np.ndarray, py: np.ndarray, p: np.ndarray):
    """Doubled-angle unit vector (cos 2θ, sin 2θ) of the direction (x − xs, −(y − ys)),
    ``p = (xs, ys)``."""
    dx, dy = px - p[0], py - p[1]
    r2 = dx * dx + dy * dy
    r2 = np.where(r2 > 0, r2, 1.0)
    return (dx * dx - dy * dy) / r2, -2.0 * dx * dy / r2


def _line_intersection(px, py, cos2, sin2, w) -> tuple[float, float]:
    """Weighted least-squares point closest to the lines through each pixel along the
    direction from the stagnation point (angle α = −θ)."""
    theta = 0.5 * np.arctan2(sin2, cos2)
    nx, ny = np.sin(theta), np.cos(theta)  # normal of the line of direction (cosθ, −sinθ)
    a = np.array([[np.sum(w * nx * nx), np.sum(w * nx * ny)],
                  [np.sum(w * nx * ny), np.sum(w * ny * ny)]])
    c = nx * px + ny * py
    b = np.array([np.sum(w * nx * c), np.sum(w * ny * c)])
    sol = np.linalg.solve(a, b)
    return float(sol[0]), float(sol[1])


def _fit_orientation(px, py, cos2, sin2, w, p0, min_radius_px, max_radius_px, f_scale):
    """Robust doubled-angle fit from parameters p0; returns (p, residual norms, mask used)."""
    p = np.asarray(p0, dtype=np.float64)
    keep = np.ones(px.shape, dtype=bool)
    r_max = math.inf if max_radius_px is None else max_radius_px
    for _ in range(5):
        r = np.hypot(px - p[0], py - p[1])
        keep = (r > min_radius_px) & (r <= r_max)
        if keep.sum() < 10:
            raise CalibrationError("too few confident streak pixels away from the centre")
        sw = np.sqrt(w[keep])
        qx, qy, c2, s2 = px[keep], py[keep], cos2[keep], sin2[keep]

        def resid(q, qx=qx, qy=qy, c2=c2, s2=s2, sw=sw):
            mc, ms = _model_doubled(qx, qy, q)
            return np.concatenate([sw * (c2 - mc), sw * (s2 - ms)])

        sol = optimize.least_squares(resid, p, loss="soft_l1", f_scale=f_scale,
                                     x_scale=10.0)
        moved = math.hypot(sol.x[0] - p[0], sol.x[1] - p[1])
        p = sol.x
        if moved < 1e-3:
            break
    mc, ms = _model_doubled(px, py, p)
    res = np.hypot(cos2 - mc, sin2 - ms)
    return p, res, keep


def fit_streak_stagnation(
    image: np.ndarray,
    *,
    derivative_sigma_px: float = 1.5,
    integration_sigma_px: float = 3.0,
    background_sigma_px: float = 20.0,
    min_coherence: float = 0.3,
    min_snr: float = 5.0,
    min_radius_px: float = 40.0,
    max_radius_px: float | None = None,
    initial_px: tuple[float, float] | None = None,
    n_blocks: int = 4,
) -> StreakFit:
    """Stagnation point of a planar elongational flow from its long-exposure streak image.

    Sample pixels on a grid of stride ≈ σi (away from a border of 2σi + 2σd), keep those
    with coherence ≥ ``min_coherence`` and energy ≥ ``min_snr`` × the white-noise energy,
    weight them by coherence · E/(E + min_snr·E_noise), start from the weighted intersection of
    the lines each pixel's orientation implies (the streak angle θ at (x, y) points along
    (x − xs, −(y − ys)), so the direction to the centre is at −θ), then minimise
    Σ w·|m − f(xs, ys)|² with a soft-L1 loss, where m and f are the measured and model
    doubled-angle vectors and pixels within ``min_radius_px`` of the estimate are left out
    (the model is singular there and Brownian motion dominates), as are pixels beyond
    ``max_radius_px`` (None: none) if given. The standard errors come
    from a leave-one-tile-out jackknife over ``n_blocks × n_blocks`` tiles.

    Args:
        image: 2-D long exposure at V1 = V2, ADU (any constant offset is removed).
        initial_px: optional start (x, y); default the line-intersection estimate.

    Raises:
        CalibrationError: too few confident streak pixels, or the fit leaves the image.
    """
    of = streak_orientation(image, derivative_sigma_px=derivative_sigma_px,
                            integration_sigma_px=integration_sigma_px,
                            background_sigma_px=background_sigma_px)
    ny, nx = of.energy.shape
    stride = max(1, int(round(integration_sigma_px)))
    margin = int(math.ceil(2 * integration_sigma_px + 2 * derivative_sigma_px))
    if nx <= 2 * margin + 4 or ny <= 2 * margin + 4:
        raise CalibrationError(f"image {nx}×{ny} px is too small for σi={integration_sigma_px}")
    rows, cols = np.mgrid[margin:ny - margin:stride, margin:nx - margin:stride]
    rows, cols = rows.ravel(), cols.ravel()
    coh, en = of.coherence[rows, cols], of.energy[rows, cols]
    e_ref = min_snr * max(of.noise_energy, 1e-300)
    ok = (coh >= min_coherence) & (en >= e_ref)
    if ok.sum() < 20:
        raise CalibrationError(
            f"only {int(ok.sum())} confident streak pixels (coherence >= {min_coherence}, "
            f"energy >= {min_snr}× noise): too few particles or too short an exposure"
        )
    px, py = cols[ok].astype(np.float64), rows[ok].astype(np.float64)
    c2, s2 = of.cos2[rows[ok], cols[ok]], of.sin2[rows[ok], cols[ok]]
    w = coh[ok] * en[ok] / (en[ok] + e_ref)
    if initial_px is None:
        x0, y0 = _line_intersection(px, py, c2, s2, w)
        # refine the start with angle-like weights (1/r²) a few times
        for _ in range(3):
            r2 = np.maximum((px - x0) ** 2 + (py - y0) ** 2, min_radius_px**2)
            x0, y0 = _line_intersection(px, py, c2, s2, w / r2)
    else:
        x0, y0 = (float(v) for v in initial_px)
    if not (0 <= x0 < nx and 0 <= y0 < ny):
        x0, y0 = nx / 2, ny / 2
    pfit, res, keep = _fit_orientation(px, py, c2, s2, w, [x0, y0], min_radius_px,
                                       max_radius_px, 0.3)
    xs, ys = float(pfit[0]), float(pfit[1])
    if not (-0.5 <= xs < nx - 0.5 and -0.5 <= ys < ny - 0.5):
        raise CalibrationError(f"streak fit left the image: ({xs:.1f}, {ys:.1f}) px")
    used = keep
    # robust angular RMS: |m − f| = 2|sin Δθ|
    dtheta = np.arcsin(np.clip(res[used] / 2, 0, 1))
    rms = float(_MAD_TO_SIGMA * np.median(dtheta))
    # block jackknife over tiles
    bx = np.minimum((px * n_blocks / nx).astype(int), n_blocks - 1)
    by = np.minimum((py * n_blocks / ny).astype(int), n_blocks - 1)
    block = by * n_blocks + bx
    est = []
    for b in np.unique(block):
        m = block != b
        if m.sum() < 10:
            continue
        try:
            pb = _fit_orientation(px[m], py[m], c2[m], s2[m], w[m], pfit, min_radius_px,
                                  max_radius_px, 0.3)[0]
        except CalibrationError:
            continue
        est.append((pb[0], pb[1]))
    if len(est) >= 2:
        e = np.array(est)
        k = len(e)
        var = (k - 1) / k * np.sum((e - e.mean(axis=0)) ** 2, axis=0)
        sx, sy = (float(v) for v in np.sqrt(var))
    else:
        sx = sy = float("nan")
    return StreakFit(xs, ys, sx, sy, int(used.sum()), rms)


