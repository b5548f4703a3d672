"""Electric field sampled on a regular grid, and its fast interpolation.

A :class:`FieldGrid` holds the electric field produced by one volt on each of the two driven
reservoirs (V1 on the left, V2 on the right; the two compressional reservoirs grounded). By
superposition the velocity of an object of signed net electrokinetic mobility ``mu`` is::

    u(x, y) = mu * (V1 * E[0](x, y) + V2 * E[1](x, y))

Units: positions in µm, fields in V/µm per applied volt, mobility in µm²/(V·s), so velocities
come out in µm/s. Coordinates are *device* coordinates: origin at the geometric centre of the
cross, x along the elongational (left–right) axis, y along the compressional axis.

A negative mobility means the object moves towards the higher potential (DNA electrophoresis);
with V1, V2 > 0 and grounded compressional arms such an object enters along y and leaves along
x, which is the geometry of the paper.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from numba import njit


@dataclass(frozen=True)
class FieldGrid:
    """Field per unit volt on a regular grid.

    Attributes:
        x0_um, y0_um: device coordinates of grid node (0, 0), µm.
        h_um: node spacing, µm.
        e: float64 array of shape (2, 2, ny, nx): ``e[r, c, j, i]`` is component c (0 = x,
            1 = y) of the field in V/µm at node (x0 + i·h, y0 + j·h) for 1 V on reservoir r
            (0 = left/V1, 1 = right/V2).
    """

    x0_um: float
    y0_um: float
    h_um: float
    e: np.ndarray

    def __post_init__(self) -> None:
        if self.e.ndim != 4 or self.e.shape[:2] != (2, 2):
            raise ValueError(f"FieldGrid.e must have shape (2, 2, ny, nx), got {self.e.shape}")
        if not self.h_um > 0:
            raise ValueError(f"FieldGrid.h_um must be > 0, got {self.h_um}")

    @property
    def extent_um(self) -> tuple[float, float, float, float]:
        """(x_min, x_max, y_min, y_max) of the grid in µm."""
        ny, nx = self.e.shape[2:]
        return (
            self.x0_um,
            self.x0_um + (nx - 1) * self.h_um,
            self.y0_um,
            self.y0_um + (ny - 1) * self.h_um,
        )

    def velocity(
        self, x_um: np.ndarray, y_um: np.ndarray, v1: float, v2: float, mobility: float
    ) -> tuple[np.ndarray, np.ndarray]:
        """Velocity (µm/s) at points (µm) for electrode voltages v1, v2 (V)."""
        x = np.ascontiguousarray(x_um, dtype=np.float64).ravel()
        y = np.ascontiguousarray(y_um, dtype=np.float64).ravel()
        ux = np.empty_like(x)
        uy = np.empty_like(x)
        velocity_at(
            x, y, self.e, self.x0_um, self.y0_um, self.h_um, v1, v2, mobility, ux, uy
        )
        shape = np.shape(x_um)
        return ux.reshape(shape), uy.reshape(shape)


def linear_field_grid(
    strain_rate_per_V: float,
    drift_per_V: float,
    half_extent_um: float = 200.0,
    h_um: float = 1.0,
) -> FieldGrid:
    """An ideal planar elongational field, for tests and analytic comparisons.

    For a unit mobility (mobility = 1 µm²/(V·s)) the velocity is
    ``u = strain_rate_per_V·(V1+V2)/2·x − drift_per_V·(V1−V2)/2``,
    ``v = −strain_rate_per_V·(V1+V2)/2·y``: strain rate per volt of Vs = (V1+V2)/2 and drift
    per volt of (V1−V2)/2 (towards −x when V1 > V2, the paper's restoring convention).
    """
    n = int(round(2 * half_extent_um / h_um)) + 1
    c = np.linspace(-half_extent_um, half_extent_um, n)
    xx, yy = np.meshgrid(c, c)
    e = np.empty((2, 2, n, n))
    # reservoir 1 (left, V1): half of the strain term, drift towards -x
    e[0, 0] = 0.5 * strain_rate_per_V * xx - 0.5 * drift_per_V
    e[0, 1] = -0.5 * strain_rate_per_V * yy
    e[1, 0] = 0.5 * strain_rate_per_V * xx + 0.5 * drift_per_V
    e[1, 1] = -0.5 * strain_rate_per_V * yy
    return FieldGrid(-half_extent_um, -half_extent_um, h_um, e)


@njit(cache=True, inline="always")
def _interp(e, r, c, fx, fy, i, j):
    return (
        (1.0 - fx) * (1.0 - fy) * e[r, c, j, i]
        + fx * (1.0 - fy) * e[r, c, j, i + 1]
        + (1.0 - fx) * fy * e[r, c, j + 1, i]
        + fx * fy * e[r, c, j + 1, i + 1]
    )


@njit(cache=True)
def velocity_at_point(e, x0, y0, h, v1, v2, mobility, x, y):
    """Bilinear interpolation of the velocity (µm/s) at one point (µm); clamps to the grid."""
    ny = e.shape[2]
    nx = e.shape[3]
    gx = (x - x0) / h
    gy = (y - y0) / h
    if gx < 0.0:
        gx = 0.0
    elif gx > nx - 1.000001:
        gx = nx - 1.000001
    if gy < 0.0:
        gy = 0.0
    elif gy > ny - 1.000001:
        gy = ny - 1.000001
    i = int(gx)
    j = int(gy)
    fx = gx - i
    fy = gy - j
    ux = mobility * (v1 * _interp(e, 0, 0, fx, fy, i, j) + v2 * _interp(e, 1, 0, fx, fy, i, j))
    uy = mobility * (v1 * _interp(e, 0, 1, fx, fy, i, j) + v2 * _interp(e, 1, 1, fx, fy, i, j))
    return ux, uy


@njit(cache=True)
def velocity_at(x, y, e, x0, y0, h, v1, v2, mobility, ux, uy):
    """Velocities (µm/s) at many points, written into ux, uy."""
    for k in range(x.shape[0]):
        a, b = velocity_at_point(e, x0, y0, h, v1, v2, mobility, x[k], y[k])
        ux[k] = a
        uy[k] = b
