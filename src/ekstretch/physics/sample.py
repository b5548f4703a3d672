"""Sample inflow: molecules or beads entering from the two compressional inlets.

Arrivals are a Poisson process whose rate is the concentration times the volumetric flux of
objects through the inlet cross-section, so it scales with the applied voltages (no field, no
inflow). Entry positions across the arm are drawn in proportion to the local inflow velocity.
Everything here is pure given a ``numpy.random.Generator``.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from ekstretch.physics.fieldgrid import FieldGrid

AVOGADRO = 6.02214076e23


def molecules_per_um3(concentration_pM: float) -> float:
    """Number density for a molar concentration in pM, molecules/µm³."""
    return concentration_pM * 1e-12 * AVOGADRO / 1e15


@dataclass(frozen=True)
class Inlets:
    """Inflow geometry of the two compressional arms.

    Attributes:
        y_spawn_um: |y| (device coords) where objects enter, outside the field of view.
        x_um: sample points across the arm, µm.
        vy_per_V: inward speed per volt on (V1, V2) at those points for unit |mobility|, shape
            (2 reservoirs, 2 inlets [bottom, top], n), µm/s per (V · µm²/(V·s)).
        depth_um: slit height, µm.
    """

    y_spawn_um: float
    x_um: np.ndarray
    vy_per_V: np.ndarray
    depth_um: float

    @classmethod
    def from_field(
        cls, grid: FieldGrid, arm_width_um: float, depth_um: float, y_spawn_um: float
    ) -> Inlets:
        """Sample the inlet velocity profile from a field grid."""
        half = arm_width_um / 2
        x = np.linspace(-half, half, 65)[1:-1]
        v = np.zeros((2, 2, x.size))
        for inlet, ys in enumerate((-y_spawn_um, y_spawn_um)):
            y = np.full_like(x, ys)
            for r, (a, b) in enumerate(((1.0, 0.0), (0.0, 1.0))):
                _, uy = grid.velocity(x, y, a, b, -1.0)
                v[r, inlet] = uy * (-np.sign(ys))  # positive = towards the centre
        return cls(y_spawn_um, x, v, depth_um)

    def rates_per_s(self, v1: float, v2: float, mobility_abs: float, density_per_um3: float):
        """Arrival rate through (bottom, top) inlets and the inward speed profiles."""
        speed = mobility_abs * (v1 * self.vy_per_V[0] + v2 * self.vy_per_V[1])
        speed = np.clip(speed, 0.0, None)
        dx = self.x_um[1] - self.x_um[0]
        rates = density_per_um3 * self.depth_um * speed.sum(axis=1) * dx
        return rates, speed

    def draw_arrivals(
        self,
        rng: np.random.Generator,
        duration_s: float,
        v1: float,
        v2: float,
        mobility_abs: float,
        density_per_um3: float,
    ) -> np.ndarray:
        """Entry points (k, 2) in device µm of the objects arriving within duration_s."""
        rates, speed = self.rates_per_s(v1, v2, mobility_abs, density_per_um3)
        out = []
        for inlet in range(2):
            k = rng.poisson(rates[inlet] * duration_s)
            if k:
                out.append(self.entry_points(rng, inlet, k, speed))
        return np.concatenate(out) if out else np.zeros((0, 2))

    def entry_points(
        self, rng: np.random.Generator, inlet: int, k: int, speed: np.ndarray
    ) -> np.ndarray:
        """Entry points (k, 2), device µm, of k arrivals through inlet 0 (bottom) or 1 (top),
        spread across the arm in proportion to the inward speed profile ``speed[inlet]``."""
        ys = (-self.y_spawn_um, self.y_spawn_um)[inlet]
        p = speed[inlet] / speed[inlet].sum()
        dx = self.x_um[1] - self.x_um[0]
        xs = rng.choice(self.x_um, size=k, p=p) + rng.uniform(-dx / 2, dx / 2, size=k)
        return np.column_stack([xs, np.full(k, ys)])
