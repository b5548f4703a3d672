"""The twin's world: the beads and DNA chains in the channel and how they move.

A :class:`World` owns the objects (:class:`SimObject`), their arrival from the inlets and
removal far from the cross, and advances them under a
:class:`~ekstretch.physics.electronics.VoltageSchedule` through the cross-slot field
(``brownian.step_beads_kernel`` for beads, ``dna.step_chains_kernel`` for chains). Time is
the world's own, ``t_s``; the microscope façade keeps it in step with its clock.

The objects are stacked into arrays for the numba kernels (:class:`Packed`, rebuilt when
the set of objects changes); each object's ``pos`` is a view into the stacked positions, so
it stays current. One :class:`numpy.random.Generator` drives everything in a fixed order
(arrival counts, entry points, new objects' conformations, Brownian steps), so a seed fixes
the world's history.

Coordinates: device µm, origin at the geometric centre of the cross.
"""

from __future__ import annotations

import inspect
import math
from dataclasses import dataclass, field

import numpy as np
from numba import njit

from ekstretch.config import ObjectConfig, Settings, settings_for_preset
from ekstretch.physics import brownian, dna
from ekstretch.physics.electronics import VoltageSchedule
from ekstretch.physics.fieldgrid import FieldGrid
from ekstretch.physics.sample import Inlets, molecules_per_um3

__all__ = ["REMOVE_BEYOND_UM", "Packed", "SimObject", "World"]

REMOVE_BEYOND_UM = 220.0  # objects farther than this from the centre leave the simulation


@dataclass
class SimObject:
    """One bead or DNA molecule in the twin."""

    object_id: int
    kind: str  # "bead" | "dna"
    preset: str
    pos: np.ndarray  # (n_beads, 2) device µm
    diffusion: float  # µm²/s (bead) or CoM target (dna)
    mobility: float  # µm²/(V·s)
    photons_per_s: float
    broken: bool = False
    contour_um: float = 0.0
    chain: dna.ChainParameters | None = None
    illuminated_s: float = 0.0
    t_created_s: float = 0.0


def _chain_parameters(o: SimObject) -> dna.ChainParameters:
    """The chain parameters of a DNA object; ValueError if it was made without them."""
    if o.chain is None:
        raise ValueError(f"object {o.object_id} ({o.kind}, {o.preset}) has no chain parameters")
    return o.chain


@dataclass
class Packed:
    """The objects stacked for the numba kernels (rebuilt when the set of objects changes)."""

    bead_idx: list[int] = field(default_factory=list)
    chain_idx: list[int] = field(default_factory=list)
    bead_pos: np.ndarray = field(default_factory=lambda: np.zeros((0, 2)))
    bead_d: np.ndarray = field(default_factory=lambda: np.zeros(0))
    bead_mu: np.ndarray = field(default_factory=lambda: np.zeros(0))
    chain_pos: np.ndarray = field(default_factory=lambda: np.zeros((0, 2)))
    chain_start: np.ndarray = field(default_factory=lambda: np.zeros(1, dtype=np.int64))
    #: (q0, persistence, zeta, d_extra, mobility) per chain, float64
    chain_params: tuple = field(default_factory=lambda: (np.zeros(0),) * 5)
    end_force: np.ndarray = field(default_factory=lambda: np.zeros((0, 2)))
    # per object, beads first then chains (the truth order)
    ids: np.ndarray = field(default_factory=lambda: np.zeros(0, dtype=np.int64))
    kind: np.ndarray = field(default_factory=lambda: np.zeros(0, dtype=object))
    preset: np.ndarray = field(default_factory=lambda: np.zeros(0, dtype=object))
    broken: np.ndarray = field(default_factory=lambda: np.zeros(0, dtype=bool))
    photons_per_s: np.ndarray = field(default_factory=lambda: np.zeros(0))
    contour_um: np.ndarray = field(default_factory=lambda: np.zeros(0))  # 0 for beads
    max_chain_beads: int = 0


# the chain integrator's defaults (step_chains' keyword defaults), used by the fused kernel
_STEP_CHAINS_DEFAULTS = inspect.signature(dna.step_chains).parameters
_SPRING_FRACTION = float(_STEP_CHAINS_DEFAULTS["spring_fraction"].default)
_MAX_STRAIN = float(_STEP_CHAINS_DEFAULTS["max_strain"].default)
_NO_SAMPLES = np.zeros((0, 0, 2))
_NO_TIMES = np.zeros(0)
_NO_RATES = np.zeros((0, 2))


@njit(cache=True)
def _step_piece(
    bead_pos, bead_d, bead_mu, chain_pos, chain_start, q0, persistence, zeta, d_extra,
    chain_mu, kT, e, x0, y0, h, v1, v2, dt, n, rng, end_force, spring_fraction, max_strain,
    stats, max_fraction_seen,
):  # fmt: skip
    """n steps of dt at (v1, v2): all beads (``step_beads_kernel``), then all chains
    (``step_chains_kernel``) — the steps and draws of one ``step_beads`` + ``step_chains``."""
    if n <= 0:
        return
    if bead_pos.shape[0] > 0:
        brownian.step_beads_kernel(bead_pos, bead_d, bead_mu, e, x0, y0, h, v1, v2, dt, n, rng)
    if chain_start.shape[0] > 1:
        dna.step_chains_kernel(
            chain_pos, chain_start, q0, persistence, zeta, d_extra, chain_mu, kT, e, x0, y0,
            h, v1, v2, dt, n, rng, end_force, spring_fraction, max_strain, stats,
            max_fraction_seen,
        )


@njit(cache=True)
def _take_sample(k, bead_pos, chain_pos, bead_samples, chain_samples):
    for b in range(bead_pos.shape[0]):
        bead_samples[k, b, 0] = bead_pos[b, 0]
        bead_samples[k, b, 1] = bead_pos[b, 1]
    for b in range(chain_pos.shape[0]):
        chain_samples[k, b, 0] = chain_pos[b, 0]
        chain_samples[k, b, 1] = chain_pos[b, 1]


@njit(cache=True)
def _n_steps(s, e, dt_max):
    """Steps for [s, e]: ⌈(e − s)/dt_max⌉ (≥ 1)."""
    return max(1, math.ceil((e - s) / dt_max - 1e-9))


@njit(cache=True)
def _advance_kernel(
    seg, rates, sample_t, start_piece, skip_draw, draw, bead_pos, bead_d, bead_mu, chain_pos,
    chain_start, q0, persistence, zeta, d_extra, chain_mu, kT, e, x0, y0, h, dt_max, rng,
    end_force, spring_fraction, max_strain, stats, max_fraction_seen, bead_samples,
    chain_samples, stop,
):  # fmt: skip
    """Advance beads and chains through constant-voltage segments ``seg`` (m, 4) = (start,
    end, v1, v2), split into pieces at the increasing ``sample_t``; at sample time j the
    positions are copied into blur sample j. Each piece of positive length takes
    ⌈length/dt_max⌉ equal steps.

    With ``draw``, every piece of positive length first draws its inlet arrival counts,
    ``rng.poisson(rates[seg, inlet] · length)`` for inlet 0 then 1 (the draws of
    ``Inlets.draw_arrivals``). The kernel stops at the first non-zero count, before drawing
    that arrival's entry points and before stepping the piece, and returns the piece's index
    with ``stop`` = (segment, inlet, count, piece start, piece end); the caller draws the rest
    of the piece's arrivals and calls again from that piece with ``skip_draw``. Pieces before
    ``start_piece`` are skipped. Returns −1 when all pieces are done."""
    j = 0
    n_samples = sample_t.shape[0]
    piece = 0
    for i in range(seg.shape[0]):
        s = seg[i, 0]
        t1 = seg[i, 1]
        v1 = seg[i, 2]
        v2 = seg[i, 3]
        while True:
            if j < n_samples and sample_t[j] <= t1:
                pe = sample_t[j] if sample_t[j] > s else s
                sample = j
                j += 1
            elif t1 > s:
                pe = t1
                sample = -1
            else:
                break
            if piece >= start_piece:
                if draw and pe > s and not (skip_draw and piece == start_piece):
                    for inlet in range(2):
                        k = rng.poisson(rates[i, inlet] * (pe - s))
                        if k > 0:
                            stop[0] = i
                            stop[1] = inlet
                            stop[2] = k
                            stop[3] = s
                            stop[4] = pe
                            return piece
                if pe > s:
                    n = _n_steps(s, pe, dt_max)
                    _step_piece(
                        bead_pos, bead_d, bead_mu, chain_pos, chain_start, q0, persistence,
                        zeta, d_extra, chain_mu, kT, e, x0, y0, h, v1, v2, (pe - s) / n, n, rng,
                        end_force, spring_fraction, max_strain, stats, max_fraction_seen,
                    )
                if sample >= 0:
                    _take_sample(sample, bead_pos, chain_pos, bead_samples, chain_samples)
            s = pe
            piece += 1
    return -1


class World:
    """The objects in the channel and their dynamics.

    Args:
        settings: validated settings (device, object preset, sample, timing).
        field: the cross-slot field per volt.
        voltages: the electrode voltages in time (read, and forgotten behind world time).
        rng: the twin's generator (shared with the camera noise, in a fixed order).
        t0_s: world time at the start, s.
        inflow: whether objects keep arriving from the inlets.
    """

    def __init__(self, settings: Settings, field: FieldGrid, voltages: VoltageSchedule,
                 rng: np.random.Generator, t0_s: float = 0.0, inflow: bool = True) -> None:
        self.settings = settings
        dev = settings.device
        g = dev.geometry
        self.field = field
        self.voltages = voltages
        self.rng = rng
        self.t_s = float(t0_s)
        self.inflow = inflow
        self._fx0 = float(field.x0_um)
        self._fy0 = float(field.y0_um)
        self._fh = float(field.h_um)
        self._kT = float(dev.kT_pN_um)
        #: chain integrator counters (sub-steps, rejections, Newton iterations, failures)
        self.chain_stats = np.zeros(4, dtype=np.int64)
        self.chain_max_fraction = np.zeros(1)
        self.inlets = Inlets.from_field(
            field, g.arm_width_um, g.depth_um, y_spawn_um=min(140.0, REMOVE_BEYOND_UM)
        )
        self.density_per_um3 = molecules_per_um3(settings.sample.concentration_pM)
        mix = settings.sample.mixture or {settings.object.name: 1.0}
        self._mix_names = list(mix)
        w = np.array([mix[k] for k in self._mix_names], dtype=float)
        self._mix_p = w / w.sum()
        self._mix_cfg = {
            k: (settings.object if k == settings.object.name else settings_for_preset(k, settings))
            for k in self._mix_names
        }
        self.objects: dict[int, SimObject] = {}
        self._next_id = 0
        self._pending_arrivals: list[np.ndarray] = []
        self._packed = Packed()
        self._dirty = True
        self._far_checked: tuple | None = None
        self._inflow_mu = abs(settings.object.mobility_um2_per_V_s)
        self._rates_cache: dict[tuple[float, float], tuple[np.ndarray, np.ndarray]] = {}
        self._stop = np.zeros(5)

    # ------------------------------------------------------------------ objects
    def add_object(self, xy_um: np.ndarray, preset: str | None = None, broken: bool = False,
                   fraction: float = 1.0) -> int:
        """Place a bead or an equilibrium DNA coil at device position xy_um; returns its id.
        ``fraction`` < 1 with ``broken`` makes a fragment of that fraction of the contour."""
        name = preset or self.settings.object.name
        cfg = self._mix_cfg.get(name) or settings_for_preset(name, self.settings)
        obj = self._make_object(cfg, np.asarray(xy_um, dtype=np.float64), broken, fraction)
        self.objects[obj.object_id] = obj
        self._dirty = True
        return obj.object_id

    def remove_object(self, object_id: int) -> None:
        """Take an object out of the simulation."""
        self._sync_back()
        self.objects.pop(object_id, None)
        self._dirty = True

    def clear_objects(self) -> None:
        """Remove all objects."""
        self.objects.clear()
        self._dirty = True

    def _make_object(
        self, cfg: ObjectConfig, xy: np.ndarray, broken: bool, fraction: float
    ) -> SimObject:
        oid = self._next_id
        self._next_id += 1
        if cfg.kind == "bead":
            return SimObject(oid, "bead", cfg.name, xy.reshape(1, 2).copy(),
                             cfg.diffusion_um2_per_s, cfg.mobility_um2_per_V_s,
                             cfg.brightness_photons_per_s, t_created_s=self.t_s)
        frac = fraction if broken else 1.0
        contour = cfg.contour_length_um * frac
        n_springs = max(2, int(round(cfg.n_springs * frac)))
        params = dna.chain_parameters(
            contour_um=contour,
            n_springs=n_springs,
            persistence_um=cfg.persistence_length_um,
            relaxation_time_s=cfg.relaxation_time_s * frac**1.65,
            diffusion_um2_per_s=cfg.diffusion_um2_per_s * frac**-0.6,
            temperature_K=self.settings.device.temperature_K,
        )
        pos = dna.equilibrium_chain(params, self.rng, centre_um=(float(xy[0]), float(xy[1])))
        return SimObject(oid, "dna", cfg.name, pos, cfg.diffusion_um2_per_s,
                         cfg.mobility_um2_per_V_s, cfg.brightness_photons_per_s * frac,
                         broken=broken, contour_um=contour, chain=params,
                         t_created_s=self.t_s)

    def join_arrivals(self) -> None:
        """Objects that arrived while an exposure was being sampled enter now (up to the
        sample's object cap)."""
        if not self._pending_arrivals:
            return
        pts, self._pending_arrivals = self._pending_arrivals, []
        for xy in pts:
            if len(self.objects) >= self.settings.sample.max_objects:
                break
            self._sync_back()
            self._add_random_object(xy)

    def prefill(self) -> None:
        """Fill the cross with objects at the sample concentration (a loaded device)."""
        half_w = self.settings.device.geometry.arm_width_um / 2
        r = REMOVE_BEYOND_UM * 0.95
        area = 2 * (2 * r) * (2 * half_w) - (2 * half_w) ** 2
        depth = self.settings.device.geometry.depth_um
        n = self.rng.poisson(self.density_per_um3 * depth * area)
        n = min(int(n), self.settings.sample.max_objects)
        placed = 0
        while placed < n:
            x, y = self.rng.uniform(-r, r, 2)
            if abs(x) > half_w and abs(y) > half_w:
                continue  # outside the cross
            self._add_random_object(np.array([x, y]))
            placed += 1

    def _add_random_object(self, xy: np.ndarray) -> None:
        """A sample object at device position xy: preset drawn from the mixture, DNA broken
        into a 20–80 % fragment with the preset's broken fraction."""
        name = self._mix_names[self.rng.choice(len(self._mix_names), p=self._mix_p)]
        cfg = self._mix_cfg[name]
        broken = cfg.kind == "dna" and self.rng.random() < cfg.broken_fraction
        frac = float(self.rng.uniform(0.2, 0.8)) if broken else 1.0
        obj = self._make_object(cfg, xy, broken, frac)
        self.objects[obj.object_id] = obj
        self._dirty = True

    def illuminate(self, exposure_s: float) -> None:
        """Every object has been lit for another exposure_s (photobleaching)."""
        for o in self.objects.values():
            o.illuminated_s += exposure_s

    # ------------------------------------------------------------------ packing
    def _sync_back(self) -> None:
        """Copy packed positions into the objects (a no-op while they are views into the
        packed arrays, kept for safety)."""
        p = self._packed
        if self._dirty:
            return
        for k, oid in enumerate(p.bead_idx):
            pos = self.objects[oid].pos
            if not np.shares_memory(pos, p.bead_pos):
                pos[0] = p.bead_pos[k]
        for k, oid in enumerate(p.chain_idx):
            pos = self.objects[oid].pos
            if not np.shares_memory(pos, p.chain_pos):
                pos[:] = p.chain_pos[p.chain_start[k] : p.chain_start[k + 1]]

    @property
    def packed(self) -> Packed:
        """The objects stacked for the kernels (restacked first if the set changed)."""
        self._pack()
        return self._packed

    def _pack(self) -> None:
        """Stack the objects' positions and parameters into arrays for the kernels; each
        object's ``pos`` then becomes a view into the packed positions, so it stays current."""
        if not self._dirty:
            return
        p = Packed()
        chains = []
        for oid, o in self.objects.items():
            if o.kind == "bead":
                p.bead_idx.append(oid)
            else:
                p.chain_idx.append(oid)
                chains.append(o)
        beads = [self.objects[i] for i in p.bead_idx]
        p.bead_pos = np.array([b.pos[0] for b in beads], dtype=np.float64).reshape(-1, 2)
        p.bead_d = np.array([b.diffusion for b in beads], dtype=np.float64)
        p.bead_mu = np.array([b.mobility for b in beads], dtype=np.float64)
        if chains:
            p.chain_pos = np.ascontiguousarray(np.concatenate([c.pos for c in chains]))
            p.chain_start = np.cumsum([0] + [len(c.pos) for c in chains]).astype(np.int64)
            p.max_chain_beads = max(len(c.pos) for c in chains)
            ca = dna.chain_arrays([_chain_parameters(c) for c in chains])
            chain_mu = np.array([c.mobility for c in chains], dtype=np.float64)
            p.chain_params = tuple(
                np.ascontiguousarray(a, dtype=np.float64)
                for a in (ca.q0, ca.persistence, ca.zeta, ca.d_extra, chain_mu)
            )
        else:
            p.chain_pos = np.zeros((0, 2))
            p.chain_start = np.zeros(1, dtype=np.int64)
            p.chain_params = (np.zeros(0),) * 5
        for k, b in enumerate(beads):
            b.pos = p.bead_pos[k : k + 1]
        for k, c in enumerate(chains):
            c.pos = p.chain_pos[p.chain_start[k] : p.chain_start[k + 1]]
        p.end_force = np.zeros((len(chains), 2))
        ids = p.bead_idx + p.chain_idx
        objs = [self.objects[i] for i in ids]
        p.ids = np.array(ids, dtype=np.int64)
        p.kind = np.array([o.kind for o in objs], dtype=object)
        p.preset = np.array([o.preset for o in objs], dtype=object)
        p.broken = np.array([o.broken for o in objs], dtype=bool)
        p.photons_per_s = np.array([o.photons_per_s for o in objs], dtype=np.float64)
        p.contour_um = np.array([o.contour_um for o in objs], dtype=np.float64)
        self._packed = p
        self._dirty = False

    # ------------------------------------------------------------------ dynamics
    def _inlet_rates(self, v1: float, v2: float) -> tuple[np.ndarray, np.ndarray]:
        """``Inlets.rates_per_s`` at (v1, v2) for the sample's mobility, cached per voltage
        pair (the same few pairs recur frame after frame)."""
        key = (v1, v2)
        hit = self._rates_cache.get(key)
        if hit is None:
            if len(self._rates_cache) > 4096:
                self._rates_cache.clear()
            hit = self.inlets.rates_per_s(v1, v2, self._inflow_mu, self.density_per_um3)
            self._rates_cache[key] = hit
        return hit

    def _draws_arrivals(self) -> bool:
        return bool(self.inflow and self.density_per_um3 > 0)

    def _run_segments(self, segs, sample_t, freeze, bead_samples, chain_samples) -> None:
        """Advance the world through voltage segments ``segs`` [(start, end, v1, v2), ...],
        with blur samples at ``sample_t`` (increasing), in as few kernel calls as possible:
        one, plus one per piece in which objects arrive. Random draws, steps and arrivals are
        those of drawing arrivals and integrating piece by piece (arrivals first)."""
        draw = self._draws_arrivals()
        seg = np.array(segs, dtype=np.float64)
        if draw:
            rates = np.array([self._inlet_rates(v1, v2)[0] for _, _, v1, v2 in segs],
                             dtype=np.float64)
        else:
            rates = _NO_RATES
        stop = self._stop
        start = 0
        skip = False
        dt_max = self.settings.timing.dt_s
        while True:
            p = self.packed
            q0, persistence, zeta, d_extra, chain_mu = p.chain_params
            piece = _advance_kernel(
                seg, rates, sample_t, start, skip, draw, p.bead_pos, p.bead_d, p.bead_mu,
                p.chain_pos, p.chain_start, q0, persistence, zeta, d_extra, chain_mu, self._kT,
                self.field.e, self._fx0, self._fy0, self._fh, dt_max, self.rng, p.end_force,
                _SPRING_FRACTION, _MAX_STRAIN, self.chain_stats, self.chain_max_fraction,
                bead_samples, chain_samples, stop,
            )  # fmt: skip
            if piece < 0:
                return
            # arrivals in this piece: the rest of its draws, then (outside an exposure) the
            # new objects join before the piece is integrated
            i, inlet, k = int(stop[0]), int(stop[1]), int(stop[2])
            ps, pe = float(stop[3]), float(stop[4])
            self.t_s = ps
            _, _, v1, v2 = segs[i]
            r, speed = self._inlet_rates(v1, v2)
            pts = [self.inlets.entry_points(self.rng, inlet, k, speed)]
            for other in range(inlet + 1, 2):
                k2 = self.rng.poisson(r[other] * (pe - ps))
                if k2:
                    pts.append(self.inlets.entry_points(self.rng, other, k2, speed))
            self._pending_arrivals.extend(np.concatenate(pts) if len(pts) > 1 else pts[0])
            if not freeze:
                self.join_arrivals()
            start = piece
            skip = True

    def integrate(self, t1: float, freeze: bool = False, sample_times=None,
                  bead_samples=None, chain_samples=None, segs=None) -> None:
        """Advance the world from ``t_s`` to t1 under the scheduled voltages.

        With ``freeze`` (inside an exposure) no object enters or leaves, so the samples of one
        exposure all describe the same set of objects; positions at ``sample_times`` (float64
        array) are written to ``bead_samples``/``chain_samples`` (K, n, 2). ``segs``: the
        schedule's segments from world time to t1, if already known."""
        if segs is None:
            if t1 > self.t_s:
                segs = self.voltages.segments(self.t_s, t1)
                self.voltages.forget_before(self.t_s)
            else:
                segs = ()
        if segs:
            if bead_samples is None:
                bead_samples = chain_samples = _NO_SAMPLES
            self._run_segments(segs, _NO_TIMES if sample_times is None else sample_times,
                               freeze, bead_samples, chain_samples)
        self.t_s = t1  # (as before: may step back by rounding when t1 ≈ world time)
        if not freeze:
            self.join_arrivals()
            self._remove_far()

    def _remove_far(self) -> None:
        p = self.packed
        if not p.ids.size or self._far_checked == (p, self.t_s):
            return  # nothing to check, or nothing moved or arrived since the last check
        self._far_checked = (p, self.t_s)
        far = np.zeros(p.ids.size, dtype=bool)
        nb = len(p.bead_idx)
        if nb:
            far[:nb] = np.hypot(p.bead_pos[:, 0], p.bead_pos[:, 1]) > REMOVE_BEYOND_UM
        if len(p.chain_idx):
            st = p.chain_start
            com = np.add.reduceat(p.chain_pos, st[:-1], axis=0) / np.diff(st)[:, None]
            far[nb:] = np.hypot(com[:, 0], com[:, 1]) > REMOVE_BEYOND_UM
        if far.any():
            self._sync_back()
            for oid in p.ids[far]:
                del self.objects[int(oid)]
            self._dirty = True

    def sample_exposure(self, t_start: float, t_end: float, mids: np.ndarray,
                        segs) -> tuple[Packed, np.ndarray, np.ndarray]:
        """Advance through an exposure [t_start, t_end] (world at t_start) with no object
        entering or leaving, recording positions at the blur times ``mids``: (the objects
        stacked, bead samples (K, beads, 2), chain-bead samples (K, chain beads, 2))."""
        p = self.packed
        k = mids.shape[0]
        bead_samples = np.empty((k, len(p.bead_idx), 2))
        chain_samples = np.empty((k, p.chain_pos.shape[0], 2))
        self.integrate(t_end, freeze=True, sample_times=mids, bead_samples=bead_samples,
                       chain_samples=chain_samples, segs=segs)
        return p, bead_samples, chain_samples

    def illuminated_s(self, ids: list[int]) -> np.ndarray:
        """Time each of the objects ``ids`` has been lit, s."""
        return np.array([self.objects[i].illuminated_s for i in ids])
