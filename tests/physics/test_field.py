"""Validation of the cross-slot Laplace solution against independent checks.

Checks that do not reuse the solver's own formulas: superposition and the structure of the
field near the centre (PHYSICS.md, "field"), the discrete Laplace equation recomputed cell by
cell, current conservation through cross-sections, the four-fold symmetry (ψ = 1/4 at the
centre), the 1-D resistor deep in an arm, the sign of the stagnation-point shift of an
asymmetric device, grid convergence and the on-disk cache.
"""

from __future__ import annotations

import numpy as np
import pytest

from ekstretch.physics import field as field_mod
from ekstretch.physics.field import (
    CrossSlotGeometry,
    _field_from_potential,
    _solve,
    linear_coefficients,
    solve_field,
)
from ekstretch.physics.fieldgrid import FieldGrid, linear_field_grid

W, L, S = 172.0, 5000.0, 400.0  # the default device: arm width, arm length, resolved extent


def _geom(factors=(1.0, 1.0, 1.0, 1.0), grid_um=2.0, **kw) -> CrossSlotGeometry:
    args = {"arm_width_um": W, "arm_length_um": L, "solve_half_extent_um": S}
    args.update(kw)
    return CrossSlotGeometry(grid_um=grid_um, arm_resistance_factors=tuple(factors), **args)


@pytest.fixture(scope="module")
def sym() -> FieldGrid:
    return solve_field(_geom())


@pytest.fixture(scope="module")
def asym() -> FieldGrid:
    return solve_field(_geom((1.0, 1.08, 1.0, 1.06)))


@pytest.fixture(scope="module")
def sym_solution():
    return _solve(_geom())


def _dudx(grid: FieldGrid, x: float, y: float, v1: float, v2: float, d: float = 0.5) -> float:
    ux, _ = grid.velocity(np.array([x - d, x + d]), np.array([y, y]), v1, v2, -1.0)
    return float((ux[1] - ux[0]) / (2 * d))


def _u(grid: FieldGrid, x: float, y: float, v1: float, v2: float, mu: float = -1.0):
    ux, uy = grid.velocity(np.array([x]), np.array([y]), v1, v2, mu)
    return float(ux[0]), float(uy[0])


# ------------------------------------------------------------------ strain and drift


@pytest.mark.parametrize("which", ["sym", "asym"])
def test_strain_rate_proportional_to_stretching_voltage(which, request) -> None:
    grid = request.getfixturevalue(which)
    c = linear_coefficients(grid)
    xs, ys = c.stagnation_x_um, c.stagnation_y_um
    rates = []
    for vs in (1.0, 5.0, 20.0, 50.0, 150.0):
        rate = _dudx(grid, xs, ys, vs, vs)
        # negative mobility: x is the extensional axis
        assert rate > 0
        rates.append(rate / vs)
        # linear_coefficients differences over ±1 cell, here ±0.5 µm: same to 1e-3
        assert rate == pytest.approx(c.strain_rate_per_V * vs, rel=1e-3)
    np.testing.assert_allclose(rates, rates[0], rtol=1e-6)


def test_strain_rate_depends_only_on_v1_plus_v2_in_a_symmetric_device(sym) -> None:
    ref = _dudx(sym, 0.0, 0.0, 20.0, 20.0)
    for v1, v2 in ((40.0, 0.0), (0.0, 40.0), (10.0, 30.0), (33.0, 7.0)):
        assert _dudx(sym, 0.0, 0.0, v1, v2) == pytest.approx(ref, rel=1e-6)
    # and it is linear in V1 + V2
    assert _dudx(sym, 0.0, 0.0, 70.0, 30.0) == pytest.approx(2.5 * ref, rel=1e-6)


@pytest.mark.parametrize("which", ["sym", "asym"])
def test_drift_at_stagnation_point_proportional_to_v1_minus_v2(which, request) -> None:
    grid = request.getfixturevalue(which)
    c = linear_coefficients(grid)
    xs, ys = c.stagnation_x_um, c.stagnation_y_um
    assert _u(grid, xs, ys, 30.0, 30.0)[0] == pytest.approx(0.0, abs=1e-9)
    for v1, v2 in ((21.0, 19.0), (30.0, 10.0), (50.0, 0.0), (0.0, 50.0), (120.0, 80.0)):
        ux, _ = _u(grid, xs, ys, v1, v2)
        # the paper's restoring convention: V1 > V2 pushes a negative-mobility object to −x
        assert ux == pytest.approx(-c.drift_per_V * (v1 - v2) / 2, rel=1e-6, abs=1e-12)


def test_linear_coefficients_of_an_ideal_field() -> None:
    grid = linear_field_grid(strain_rate_per_V=0.02, drift_per_V=2.3, half_extent_um=50.0)
    c = linear_coefficients(grid)
    assert c.strain_rate_per_V == pytest.approx(0.02, rel=1e-9)
    assert c.drift_per_V == pytest.approx(2.3, rel=1e-9)
    assert abs(c.stagnation_x_um) < 1e-9 and abs(c.stagnation_y_um) < 1e-9


# ------------------------------------------------------------------ superposition


def test_superposition_of_solver_potentials(sym_solution) -> None:
    """The field of φ = V1·ψ1 + V2·ψ2 equals V1·E(1,0) + V2·E(0,1) at interpolated points."""
    psi, mask, x0 = sym_solution
    h = 2.0
    base = FieldGrid(x0, x0, h, _field_from_potential(psi, mask, h))
    rng = np.random.default_rng(11)
    x = rng.uniform(-300, 300, 400)
    y = rng.uniform(-W / 2, W / 2, 400)
    x[::2], y[::2] = y[::2], x[::2]  # half the points in the vertical arms
    for v1, v2 in ((13.0, 0.0), (0.0, 7.5), (42.0, 17.0), (3.0, 150.0)):
        combined = np.stack([v1 * psi[0] + v2 * psi[1], np.zeros_like(psi[0])])
        g = FieldGrid(x0, x0, h, _field_from_potential(combined, mask, h))
        ux, uy = g.velocity(x, y, 1.0, 0.0, 1.0)
        u1x, u1y = base.velocity(x, y, 1.0, 0.0, 1.0)
        u2x, u2y = base.velocity(x, y, 0.0, 1.0, 1.0)
        scale = np.abs(ux).max()
        np.testing.assert_allclose(ux, v1 * u1x + v2 * u2x, rtol=0, atol=1e-12 * scale)
        np.testing.assert_allclose(uy, v1 * u1y + v2 * u2y, rtol=0, atol=1e-12 * scale)
        # and the grid's own superposition gives the same
        sx, sy = base.velocity(x, y, v1, v2, 1.0)
        np.testing.assert_allclose(sx, ux, rtol=0, atol=1e-12 * scale)
        np.testing.assert_allclose(sy, uy, rtol=0, atol=1e-12 * scale)


def _end_conductance(geom: CrossSlotGeometry, arm: int) -> float:
    """Conductance (per unit cell face) from a truncated arm end's cell centre to its
    reservoir: half a cell plus the unresolved arm (a 1-D resistor)."""
    h = geom.grid_um
    rest = (geom.arm_length_um - geom.solve_half_extent_um) * geom.arm_resistance_factors[arm]
    return h / (h / 2 + rest)


def _laplace_residual(psi, mask, geom, v_res):
    """Net current into every channel cell (should vanish) and the reservoir currents.

    Recomputed here cell by cell from the physics (unit sheet conductance, insulating walls,
    reservoirs at v_res = (left, right, bottom, top) behind 1-D arm resistors)."""
    p = np.where(mask, psi, 0.0)
    net = np.zeros_like(p)
    for axis in (0, 1):
        for shift in (1, -1):
            nb = np.roll(p, shift, axis=axis)
            nb_mask = np.roll(mask, shift, axis=axis)
            # np.roll wraps around: drop the wrapped row/column
            edge = [slice(None), slice(None)]
            edge[axis] = 0 if shift == 1 else -1
            nb_mask[tuple(edge)] = False
            net += np.where(mask & nb_mask, nb - p, 0.0)
    currents = []
    for arm, sel in enumerate(
        [(slice(None), 0), (slice(None), -1), (0, slice(None)), (-1, slice(None))]
    ):
        g = _end_conductance(geom, arm)
        cells = np.zeros_like(mask)
        cells[sel] = mask[sel]
        inflow = np.where(cells, g * (v_res[arm] - p), 0.0)
        net += inflow
        currents.append(inflow.sum())
    return np.where(mask, net, 0.0), np.array(currents)


@pytest.mark.parametrize("factors", [(1.0, 1.0, 1.0, 1.0), (1.0, 1.08, 1.0, 1.06)])
def test_potential_solves_discrete_laplace_and_conserves_current(factors) -> None:
    geom = _geom(factors)
    psi, mask, _ = _solve(geom)
    for v1, v2 in ((1.0, 0.0), (0.0, 1.0), (30.0, 12.0)):
        phi = v1 * np.nan_to_num(psi[0]) + v2 * np.nan_to_num(psi[1])
        net, currents = _laplace_residual(phi, mask, geom, (v1, v2, 0.0, 0.0))
        assert np.abs(net).max() < 1e-9 * max(v1, v2)
        # net current out of the four reservoirs is zero; driven ones source, grounded sink
        assert abs(currents.sum()) < 1e-9 * np.abs(currents).max()
        assert currents[2] < 0 and currents[3] < 0
        # the potential lies between the reservoir potentials (maximum principle)
        assert phi[mask].min() >= -1e-12 and phi[mask].max() <= max(v1, v2) + 1e-12


def test_current_through_arm_cross_sections_balances(sym, asym) -> None:
    """Flux of E through a cross-section of each arm (from the interpolated field): the
    left-reservoir current leaves through the other three arms."""
    y = np.linspace(-W / 2 + 1, W / 2 - 1, 171)  # midpoint rule over the width
    dy = y[1] - y[0]
    for grid in (sym, asym):
        out = []
        for sx, sy, comp in ((-300, None, 0), (300, None, 0), (None, -300, 1), (None, 300, 1)):
            if sx is not None:
                e = grid.velocity(np.full_like(y, sx), y, 1.0, 0.0, 1.0)[comp]
                out.append(np.sign(sx) * e.sum() * dy)
            else:
                e = grid.velocity(y, np.full_like(y, sy), 1.0, 0.0, 1.0)[comp]
                out.append(np.sign(sy) * e.sum() * dy)
        out = np.array(out)  # outward flux of E per arm: negative into the cross (left)
        assert out[0] < 0 and (out[1:] > 0).all()
        assert abs(out.sum()) < 2e-3 * abs(out[0])


def test_symmetric_unit_potential_is_one_quarter_at_the_centre(sym_solution) -> None:
    psi, mask, _ = sym_solution
    n = psi.shape[-1]
    c = n // 2
    centre = psi[0, c - 1 : c + 1, c - 1 : c + 1].mean()
    # ψ_left + ψ_right + ψ_bottom + ψ_top = 1 and all four are equal at the centre
    assert centre == pytest.approx(0.25, abs=1e-9)
    # mirror symmetry: ψ_right(x, y) = ψ_left(−x, y); ψ_left(x, y) = ψ_left(x, −y)
    np.testing.assert_allclose(psi[1][mask], psi[0][:, ::-1][mask], atol=1e-12)
    np.testing.assert_allclose(psi[0][mask], psi[0][::-1, :][mask], atol=1e-12)


# ------------------------------------------------------------------ structure near the centre


def test_symmetric_device_stagnation_point_at_centre_and_odd_velocities(sym) -> None:
    c = linear_coefficients(sym)
    assert abs(c.stagnation_x_um) < 0.05 and abs(c.stagnation_y_um) < 0.05
    s = np.linspace(0.5, 80.0, 60)
    zero = np.zeros_like(s)
    for v1, v2 in ((20.0, 20.0), (50.0, 50.0)):
        up, _ = sym.velocity(s, zero, v1, v2, -1.0)
        um, _ = sym.velocity(-s, zero, v1, v2, -1.0)
        np.testing.assert_allclose(up, -um, rtol=0, atol=1e-9 * np.abs(up).max())
        assert (up > 0).all()  # extensional along x for a negative mobility
        _, vp = sym.velocity(zero, s, v1, v2, -1.0)
        _, vm = sym.velocity(zero, -s, v1, v2, -1.0)
        np.testing.assert_allclose(vp, -vm, rtol=0, atol=1e-9 * np.abs(vp).max())
        assert (vp < 0).all()  # compressional along y


def test_velocity_is_divergence_free_near_the_centre(asym) -> None:
    c = linear_coefficients(asym)
    rate = c.strain_rate_per_V * 40.0
    rng = np.random.default_rng(5)
    d = 0.5
    for x, y in rng.uniform(-50, 50, (25, 2)):
        ux, _ = asym.velocity(np.array([x - d, x + d]), np.array([y, y]), 40.0, 40.0, -1.0)
        _, uy = asym.velocity(np.array([x, x]), np.array([y - d, y + d]), 40.0, 40.0, -1.0)
        div = (ux[1] - ux[0] + uy[1] - uy[0]) / (2 * d)
        # bilinear interpolation of cell-centred differences: not exactly zero off the nodes
        assert abs(div) < 1e-2 * rate


def _stagnation_x(factors) -> tuple[float, float]:
    c = linear_coefficients(solve_field(_geom(factors)))
    return c.stagnation_x_um, c.stagnation_y_um


def test_stagnation_point_moves_towards_the_more_resistive_arm() -> None:
    """Derivation: with V1 = V2 a more resistive right arm drops more of V2 before the cross,
    so near the centre φ ≈ c − a·x + b·x² with a > 0 (b > 0: saddle, high along x), and
    ∂φ/∂x = 0 at x = a/(2b) > 0 — the stagnation point moves towards the resistive arm (for
    either sign of mobility). Likewise a more resistive (grounded) top arm drains less current,
    φ ≈ c + a'·y − b·y², and the point moves to +y."""
    factors = [0.92, 0.96, 1.0, 1.04, 1.08, 1.16]
    xs = np.array([_stagnation_x((1.0, f, 1.0, 1.0))[0] for f in factors])
    assert np.all(np.diff(xs) > 0)
    assert abs(xs[2]) < 0.05
    assert xs[-1] > 0 > xs[0]
    # the left arm is the mirror image
    assert _stagnation_x((1.08, 1.0, 1.0, 1.0))[0] == pytest.approx(-xs[4], abs=1e-6)
    ys = np.array([_stagnation_x((1.0, 1.0, 1.0, f))[1] for f in (0.96, 1.0, 1.06)])
    assert np.all(np.diff(ys) > 0) and ys[0] < 0 < ys[2]


def test_default_asymmetry_moves_stagnation_point_by_a_few_um(asym) -> None:
    c = linear_coefficients(asym)
    assert 1.0 < c.stagnation_x_um < 5.0
    assert 1.0 < c.stagnation_y_um < 5.0
    # it is a stagnation point of the solved field
    ux, uy = _u(asym, c.stagnation_x_um, c.stagnation_y_um, 50.0, 50.0)
    assert abs(ux) < 1e-9 and abs(uy) < 1e-9
    ux0, uy0 = _u(asym, 0.0, 0.0, 50.0, 50.0)
    # at the geometric centre a negative-mobility object drifts away (strain carries it off)
    assert ux0 < 0 and uy0 > 0


# ------------------------------------------------------------------ 1-D arm and convergence


def test_field_deep_in_an_arm_is_the_1d_resistor_value(sym, sym_solution) -> None:
    """1 V on the left reservoir, the rest grounded: by symmetry the centre is at 1/4, so the
    left arm carries (1 − 1/4)/R with L − w/2 < R·w < L (the central square conducts better
    than an arm but not infinitely well): E_x = 0.75/(R·w), uniform across the arm."""
    x = np.full(41, -350.0)
    y = np.linspace(-80, 80, 41)
    ex, ey = sym.velocity(x, y, 1.0, 0.0, 1.0)  # unit mobility: velocity = E
    assert 0.75 / L < ex.min() and ex.max() < 0.75 / (L - W / 2)
    assert np.ptp(ex) < 1e-4 * ex.mean()
    assert np.abs(ey).max() < 1e-3 * ex.mean()
    # the potential is linear along the arm and extrapolates to 1 V at the reservoir
    psi, mask, x0 = sym_solution
    n = psi.shape[-1]
    cx = x0 + 2.0 * np.arange(n)
    sel = cx < -350  # the end effect of the junction decays as exp(−π·|x|/w)
    row = psi[0, n // 2, sel]
    slope, icpt = np.polyfit(cx[sel], row, 1)
    assert np.abs(row - (slope * cx[sel] + icpt)).max() < 1e-7
    # half a cell of error in the arm-end condition would be h/2·slope ≈ 1.5e-4
    assert slope * -L + icpt == pytest.approx(1.0, abs=2e-5)


def test_resistance_factor_lengthens_the_unresolved_arm() -> None:
    geom = _geom((1.5, 1.0, 1.0, 1.0))
    psi, mask, x0 = _solve(geom)
    n = psi.shape[-1]
    cx = x0 + 2.0 * np.arange(n)
    sel = cx < -350
    slope, icpt = np.polyfit(cx[sel], psi[0, n // 2, sel], 1)
    # the potential reaches 1 V at the reservoir of a 1-D arm 1.5× as resistive beyond S
    x_res = -(S + 1.5 * (L - S))
    assert slope * x_res + icpt == pytest.approx(1.0, abs=2e-5)
    # (not where the nominal arm would end)
    assert abs(slope * -L + icpt - 1.0) > 0.1


def test_grid_convergence_of_centre_strain_rate() -> None:
    rates = []
    for h in (2.0, 1.0):
        geom = _geom((1.0, 1.08, 1.0, 1.06), grid_um=h)
        psi, mask, x0 = _solve(geom)
        grid = FieldGrid(x0, x0, h, _field_from_potential(psi, mask, h))
        rates.append(linear_coefficients(grid).strain_rate_per_V)
    assert abs(rates[0] - rates[1]) < 0.02 * rates[1]


# ------------------------------------------------------------------ cache


def test_disk_cache_round_trip(tmp_path, monkeypatch) -> None:
    monkeypatch.setenv("EKSTRETCH_CACHE_DIR", str(tmp_path))
    geom = CrossSlotGeometry(
        arm_width_um=40.0, arm_length_um=500.0, solve_half_extent_um=60.0, grid_um=2.0,
        arm_resistance_factors=(1.0, 1.1, 1.0, 0.9),
    )
    fresh = solve_field.__wrapped__(geom)  # bypass the in-memory cache
    path = tmp_path / f"field-{geom.key()}.npz"
    assert path.exists()

    def no_solve(_geom):
        raise AssertionError("solved again instead of reading the cache")

    monkeypatch.setattr(field_mod, "_solve", no_solve)
    cached = solve_field.__wrapped__(geom)
    assert (cached.x0_um, cached.y0_um, cached.h_um) == (fresh.x0_um, fresh.y0_um, fresh.h_um)
    np.testing.assert_array_equal(cached.e, fresh.e)
    # another geometry has another key
    other = CrossSlotGeometry(40.0, 500.0, 60.0, 2.0, (1.0, 1.1, 1.0, 0.95))
    assert other.key() != geom.key()
    # an unreadable cache file is solved again and overwritten
    monkeypatch.undo()
    monkeypatch.setenv("EKSTRETCH_CACHE_DIR", str(tmp_path))
    path.write_bytes(b"not an npz file")
    again = solve_field.__wrapped__(geom)
    np.testing.assert_array_equal(again.e, fresh.e)
    with np.load(path) as z:
        np.testing.assert_array_equal(z["e"], fresh.e)
