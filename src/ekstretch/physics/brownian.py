"""Brownian dynamics of free beads in the electrokinetic field, and slit-hindered diffusion.

Beads move by Euler–Maruyama in the in-plane (x, y) coordinates, µm and s::

    x ← x + u(x)·dt + √(2·D·dt)·N(0, 1)

with the electrokinetic velocity ``u`` interpolated from a
:class:`~ekstretch.physics.fieldgrid.FieldGrid` (µm/s). The slit (2 µm tall) confines z; its
only effect here is the wall-hindered in-plane diffusion coefficient, see
:func:`hindered_diffusion`.

Randomness: every kernel takes a ``numpy.random.Generator`` and draws from it inside numba,
advancing its state. Two runs started from ``np.random.default_rng(seed)`` with the same calls
give identical results.
"""

from __future__ import annotations

import math

import numpy as np
from numba import njit

from ekstretch.physics.fieldgrid import FieldGrid, velocity_at_point

BOLTZMANN_PN_UM_PER_K = 1.380649e-5
"""Boltzmann constant in pN·µm/K (1.380649e-23 J/K)."""

WATER_VISCOSITY_20C_PA_S = 1.0016e-3
"""Dynamic viscosity of water at 20 °C, Pa·s."""

DEFAULT_TEMPERATURE_K = 293.15


def thermal_energy_pN_um(temperature_K: float = DEFAULT_TEMPERATURE_K) -> float:
    """k_B·T in pN·µm (4.047e-3 at 293.15 K)."""
    if not temperature_K > 0:
        raise ValueError(f"temperature must be > 0 K, got {temperature_K}")
    return BOLTZMANN_PN_UM_PER_K * temperature_K


def stokes_einstein_diffusion(
    radius_um: float,
    temperature_K: float = DEFAULT_TEMPERATURE_K,
    viscosity_Pa_s: float = WATER_VISCOSITY_20C_PA_S,
) -> float:
    """Free-solution diffusion coefficient kT/(6πηa) of a sphere of radius a, µm²/s."""
    if not radius_um > 0:
        raise ValueError(f"radius must be > 0 µm, got {radius_um}")
    if not viscosity_Pa_s > 0:
        raise ValueError(f"viscosity must be > 0 Pa·s, got {viscosity_Pa_s}")
    # kT [pN·µm = 1e-18 J] / (η [Pa·s] · a [µm = 1e-6 m]) = 1e-12 m²/s = 1 µm²/s
    return thermal_energy_pN_um(temperature_K) / (6.0 * math.pi * viscosity_Pa_s * radius_um)


def faxen_parallel_factor(radius_um: float, wall_distance_um: float) -> float:
    """Faxén's factor D_∥/D₀ for motion parallel to one plane wall.

    ``1 − 9/16·s + 1/8·s³ − 45/256·s⁴ − 1/16·s⁵`` with ``s = a/z``, z the distance from the
    sphere's centre to the wall (Happel & Brenner 1965, eq. 7-4.28). Accurate for s ≲ 0.5.
    """
    if not 0 < radius_um < wall_distance_um:
        raise ValueError(
            f"need 0 < radius ({radius_um} µm) < wall distance ({wall_distance_um} µm)"
        )
    s = radius_um / wall_distance_um
    return 1.0 - 9.0 / 16.0 * s + s**3 / 8.0 - 45.0 / 256.0 * s**4 - s**5 / 16.0


def hindered_diffusion(
    radius_um: float,
    slit_height_um: float,
    temperature_K: float = DEFAULT_TEMPERATURE_K,
    viscosity_Pa_s: float = WATER_VISCOSITY_20C_PA_S,
) -> float:
    """In-plane diffusion coefficient (µm²/s) of a sphere at the mid-plane of a slit.

    Linear superposition of the two walls' extra drag (Oseen superposition approximation, as
    used e.g. by Faucheux & Libchaber 1994 and Dufresne et al. 2001)::

        D₀ / D = 1/f(a/z₁) + 1/f(a/z₂) − 1,    z₁ = z₂ = h/2

    with f Faxén's single-wall parallel factor (:func:`faxen_parallel_factor`) and D₀ the
    Stokes–Einstein value. A 190 nm bead (a = 95 nm) in a 2 µm slit of water at 20 °C:
    D₀ = 2.26 µm²/s, D = 2.03 µm²/s.
    """
    if not slit_height_um > 2.0 * radius_um:
        raise ValueError(
            f"slit height ({slit_height_um} µm) must exceed the bead diameter ({2 * radius_um} µm)"
        )
    d0 = stokes_einstein_diffusion(radius_um, temperature_K, viscosity_Pa_s)
    f = faxen_parallel_factor(radius_um, 0.5 * slit_height_um)
    return d0 / (2.0 / f - 1.0)


@njit(cache=True)
def step_beads_kernel(pos, diffusion, mobility, e, x0, y0, h, v1, v2, dt, n_steps, rng):
    """Numba kernel behind :func:`step_beads`; callable from other numba code.

    ``pos`` (n, 2) is updated in place; ``e, x0, y0, h`` are ``FieldGrid.e, .x0_um, .y0_um,
    .h_um``; ``rng`` is a ``numpy.random.Generator``. Each bead is advanced through all its
    steps before the next bead (the draw order is part of the deterministic contract).
    """
    for k in range(pos.shape[0]):
        amp = math.sqrt(2.0 * diffusion[k] * dt)
        mu = mobility[k]
        x = pos[k, 0]
        y = pos[k, 1]
        for _ in range(n_steps):
            ux, uy = velocity_at_point(e, x0, y0, h, v1, v2, mu, x, y)
            x += ux * dt + amp * rng.standard_normal()
            y += uy * dt + amp * rng.standard_normal()
        pos[k, 0] = x
        pos[k, 1] = y


def step_beads(
    pos: np.ndarray,
    diffusion: np.ndarray,
    mobility: np.ndarray,
    field: FieldGrid,
    v1: float,
    v2: float,
    dt: float,
    n_steps: int,
    rng: np.random.Generator,
) -> None:
    """Advance free beads by ``n_steps`` Euler–Maruyama steps of ``dt`` seconds, in place.

    Args:
        pos: (n, 2) float64 C-contiguous positions, µm; overwritten with the new positions.
        diffusion: (n,) in-plane diffusion coefficients, µm²/s.
        mobility: (n,) signed electrokinetic mobilities, µm²/(V·s).
        field: field per unit volt; the velocity is ``mobility·(v1·E₁ + v2·E₂)``.
        v1, v2: electrode voltages, V (held constant over the call).
        dt: time step, s. Keep ``ε̇·dt ≪ 1`` for the local strain rate ε̇.
        n_steps: number of steps.
        rng: random generator; its state is advanced.
    """
    n = _check_positions(pos)
    diffusion = _per_object(diffusion, n, "diffusion")
    mobility = _per_object(mobility, n, "mobility")
    if np.any(diffusion < 0):
        raise ValueError("diffusion coefficients must be >= 0")
    if not dt > 0:
        raise ValueError(f"dt must be > 0, got {dt}")
    if n_steps < 0:
        raise ValueError(f"n_steps must be >= 0, got {n_steps}")
    step_beads_kernel(
        pos,
        diffusion,
        mobility,
        field.e,
        float(field.x0_um),
        float(field.y0_um),
        float(field.h_um),
        float(v1),
        float(v2),
        float(dt),
        int(n_steps),
        rng,
    )


def _check_positions(pos: np.ndarray) -> int:
    if not (
        isinstance(pos, np.ndarray)
        and pos.dtype == np.float64
        and pos.ndim == 2
        and pos.shape[1] == 2
        and pos.flags.c_contiguous
        and pos.flags.writeable
    ):
        raise ValueError("pos must be a writeable C-contiguous float64 array of shape (n, 2)")
    return pos.shape[0]


def _per_object(values: np.ndarray | float, n: int, name: str) -> np.ndarray:
    arr = np.ascontiguousarray(np.broadcast_to(np.asarray(values, dtype=np.float64), (n,)))
    if not np.all(np.isfinite(arr)):
        raise ValueError(f"{name} must be finite")
    return arr
