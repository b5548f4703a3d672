"""Finite-volume Laplace solution of the cross-slot channel.

The channel is a plus-shaped slit of uniform depth: four arms of width ``arm_width_um`` that run
``arm_length_um`` from the centre of the cross to their reservoirs. The potential obeys
Laplace's equation with insulating walls (zero normal current). Only the central part of the
cross is resolved on the grid (``solve_half_extent_um`` from the centre); the rest of each arm,
where the field is uniform, is an exact 1-D resistor, which enters as a Robin condition on the
truncated end. Each arm's resistance can be scaled (``arm_resistance_factors``: left, right,
bottom, top) — an asymmetry of a percent moves the stagnation point off the geometric centre by
a few µm, as in a real hand-made device.

By superposition the potential is ``φ = V1·ψ_left + V2·ψ_right`` (the compressional reservoirs
are grounded). The solution is computed once per geometry, kept in memory and cached on disk
(``$EKSTRETCH_CACHE_DIR`` or ``~/.cache/ekstretch``).

Units: µm and V; fields in V/µm per applied volt.
"""

from __future__ import annotations

import hashlib
import json
import os
from dataclasses import asdict, dataclass
from functools import lru_cache
from pathlib import Path

import numpy as np
import scipy.sparse as sp
import scipy.sparse.linalg as spla
from scipy import ndimage

from ekstretch.physics.fieldgrid import FieldGrid

_CACHE_VERSION = 1


@dataclass(frozen=True)
class CrossSlotGeometry:
    """Geometry of the cross-slot (all lengths in µm).

    Attributes:
        arm_width_um: width of each arm.
        arm_length_um: distance from the centre of the cross to each reservoir.
        solve_half_extent_um: half-size of the resolved region (the rest of each arm is a 1-D
            resistor); must exceed arm_width/2 and not exceed arm_length.
        grid_um: finite-volume cell size.
        arm_resistance_factors: multipliers of the unresolved resistance of the left, right,
            bottom and top arms (1 = nominal).
    """

    arm_width_um: float = 200.0
    arm_length_um: float = 5000.0
    solve_half_extent_um: float = 500.0
    grid_um: float = 2.0
    arm_resistance_factors: tuple[float, float, float, float] = (1.0, 1.0, 1.0, 1.0)

    def __post_init__(self) -> None:
        if not self.arm_width_um > 0:
            raise ValueError(f"arm_width_um must be > 0, got {self.arm_width_um}")
        if not self.grid_um > 0 or self.grid_um > self.arm_width_um / 4:
            raise ValueError(
                f"grid_um must be in (0, arm_width_um/4], got {self.grid_um}"
            )
        if not (self.arm_width_um / 2 < self.solve_half_extent_um <= self.arm_length_um):
            raise ValueError(
                "solve_half_extent_um must lie in (arm_width_um/2, arm_length_um], got "
                f"{self.solve_half_extent_um}"
            )
        if len(self.arm_resistance_factors) != 4 or min(self.arm_resistance_factors) <= 0:
            raise ValueError(
                "arm_resistance_factors must be four positive numbers (left, right, bottom, "
                f"top), got {self.arm_resistance_factors}"
            )

    def key(self) -> str:
        """A stable hash of the geometry, for caching."""
        blob = json.dumps({"v": _CACHE_VERSION, **asdict(self)}, sort_keys=True)
        return hashlib.sha256(blob.encode()).hexdigest()[:16]


def _cache_dir() -> Path:
    root = os.environ.get("EKSTRETCH_CACHE_DIR")
    return Path(root) if root else Path.home() / ".cache" / "ekstretch"


def _solve(geom: CrossSlotGeometry) -> tuple[np.ndarray, np.ndarray, float]:
    """Solve for the unit potentials of the left and right reservoirs.

    Returns (psi, mask, x0): psi of shape (2, n, n) at cell centres (NaN outside the channel),
    the channel mask, and the device coordinate of the first cell centre (same in x and y).
    """
    h = geom.grid_um
    n_half = int(round(geom.solve_half_extent_um / h))
    n = 2 * n_half
    x0 = -n_half * h + h / 2
    c = x0 + h * np.arange(n)
    xx, yy = np.meshgrid(c, c)
    half_w = geom.arm_width_um / 2
    mask = (np.abs(yy) < half_w) | (np.abs(xx) < half_w)
    idx = -np.ones((n, n), dtype=np.int64)
    idx[mask] = np.arange(mask.sum())
    m = int(mask.sum())

    rows: list[np.ndarray] = []
    cols: list[np.ndarray] = []
    vals: list[np.ndarray] = []
    diag = np.zeros(m)
    # interior faces between neighbouring channel cells: unit conductance (face h / distance h)
    for axis in (0, 1):
        a = idx[:-1, :] if axis == 0 else idx[:, :-1]
        b = idx[1:, :] if axis == 0 else idx[:, 1:]
        ok = (a >= 0) & (b >= 0)
        ia, ib = a[ok], b[ok]
        rows += [ia, ib]
        cols += [ib, ia]
        vals += [-np.ones(ia.size), -np.ones(ib.size)]
        np.add.at(diag, ia, 1.0)
        np.add.at(diag, ib, 1.0)
    # truncated arm ends: conductance h / (h/2 + l_eff) to the reservoir
    remaining = geom.arm_length_um - geom.solve_half_extent_um
    rhs = np.zeros((2, m))
    ends = {
        0: idx[:, 0],  # left
        1: idx[:, -1],  # right
        2: idx[0, :],  # bottom (y = -)
        3: idx[-1, :],  # top
    }
    for arm, cells in ends.items():
        cells = cells[cells >= 0]
        g = h / (h / 2 + remaining * geom.arm_resistance_factors[arm])
        diag[cells] += g
        if arm < 2:
            rhs[arm, cells] += g  # 1 V on this reservoir
    rows.append(np.arange(m))
    cols.append(np.arange(m))
    vals.append(diag)
    mat = sp.csc_matrix(
        (np.concatenate(vals), (np.concatenate(rows), np.concatenate(cols))), shape=(m, m)
    )
    lu = spla.splu(mat)
    psi = np.full((2, n, n), np.nan)
    for r in range(2):
        psi[r][mask] = lu.solve(rhs[r])
    return psi, mask, x0


def _field_from_potential(psi: np.ndarray, mask: np.ndarray, h: float) -> np.ndarray:
    """E = −∇ψ at cell centres (one-sided next to walls), extended outside the channel by
    nearest-neighbour filling so interpolation near walls stays finite."""
    n = psi.shape[-1]
    e = np.zeros((2, 2, n, n))
    for r in range(2):
        p = psi[r]
        for comp, axis in ((0, 1), (1, 0)):
            fwd = np.full_like(p, np.nan)
            bwd = np.full_like(p, np.nan)
            if axis == 1:
                fwd[:, :-1] = (p[:, 1:] - p[:, :-1]) / h
                bwd[:, 1:] = fwd[:, :-1]
            else:
                fwd[:-1, :] = (p[1:, :] - p[:-1, :]) / h
                bwd[1:, :] = fwd[:-1, :]
            both = np.isfinite(fwd) & np.isfinite(bwd)
            grad = np.where(both, 0.5 * (fwd + bwd), np.where(np.isfinite(fwd), fwd, bwd))
            grad = np.where(np.isfinite(grad), grad, 0.0)
            e[r, comp] = -grad
    # fill outside the channel with the nearest channel value
    _, (iy, ix) = ndimage.distance_transform_edt(~mask, return_indices=True)
    e = e[:, :, iy, ix]
    return e


@lru_cache(maxsize=8)
def solve_field(geom: CrossSlotGeometry) -> FieldGrid:
    """The field grid of a geometry: from memory, the disk cache, or a fresh solve."""
    path = _cache_dir() / f"field-{geom.key()}.npz"
    if path.exists():
        try:
            with np.load(path) as z:
                return FieldGrid(float(z["x0"]), float(z["x0"]), geom.grid_um, z["e"].copy())
        except (OSError, KeyError, ValueError):
            pass  # unreadable cache: solve again and overwrite
    psi, mask, x0 = _solve(geom)
    # C order, as a loaded cache file has it (the kernels then see one array layout)
    e = np.ascontiguousarray(_field_from_potential(psi, mask, geom.grid_um))
    try:
        path.parent.mkdir(parents=True, exist_ok=True)
        tmp = path.with_suffix(".tmp.npz")
        np.savez_compressed(tmp, e=e, x0=x0)
        os.replace(tmp, path)
    except OSError:
        pass  # a read-only home is not an error; the solution stays in memory
    return FieldGrid(x0, x0, geom.grid_um, e)


@dataclass(frozen=True)
class LinearFieldCoefficients:
    """The field near the stagnation point, per volt (mobility 1 µm²/(V·s)).

    Attributes:
        strain_rate_per_V: ε̇ per volt of Vs = (V1+V2)/2, 1/(s·V) (times |mobility|).
        drift_per_V: |u_x| per volt of (V1−V2)/2 at the stagnation point, µm/(s·V).
        stagnation_x_um, stagnation_y_um: stagnation point for V1 = V2, device coords, µm.
    """

    strain_rate_per_V: float
    drift_per_V: float
    stagnation_x_um: float
    stagnation_y_um: float


def linear_coefficients(grid: FieldGrid) -> LinearFieldCoefficients:
    """Strain rate, drift and stagnation point of a field grid, for unit |mobility|.

    Found numerically from the grid (the stagnation point by Newton iteration on the
    interpolated velocity for V1 = V2 = 1 V), so it includes any asymmetry.
    """
    xs, ys = 0.0, 0.0
    d = grid.h_um
    for _ in range(20):
        ux, uy = grid.velocity(np.array([xs, xs + d, xs]), np.array([ys, ys, ys + d]), 1, 1, 1)
        jxx = (ux[1] - ux[0]) / d
        jyy = (uy[2] - uy[0]) / d
        step_x = ux[0] / jxx
        step_y = uy[0] / jyy
        xs -= step_x
        ys -= step_y
        if abs(step_x) < 1e-9 and abs(step_y) < 1e-9:
            break
    ux, _ = grid.velocity(np.array([xs - d, xs + d]), np.array([ys, ys]), 1, 1, 1)
    # Vs = 1 V (V1 = V2 = 1): strain rate = du/dx
    strain = abs((ux[1] - ux[0]) / (2 * d))
    # (V1 - V2)/2 = 1 V, Vs = 0: V1 = 1, V2 = -1
    udrift, _ = grid.velocity(np.array([xs]), np.array([ys]), 1, -1, 1)
    return LinearFieldCoefficients(float(strain), float(abs(udrift[0])), float(xs), float(ys))
