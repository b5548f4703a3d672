"""The digital twin: a simulated microscope that owns the world and its clock.

``SimulatedMicroscope`` advances beads and DNA chains in the cross-slot field under the
voltages written to it, renders what the camera sees, and returns frames with their timing
and the ground truth. Time is virtual (:class:`~ekstretch.clock.VirtualClock`); a voltage acts
from the moment it is written on that clock, so the feedback latency comes out of the frame
timing (exposure, readout, transfer, processing), not from a hard-coded delay.

Camera timing, frame n (0-based, after ``start_sequence`` at t0):
exposure ``[t0 + n·frame_s, t0 + n·frame_s + exposure_s]``; the frame reaches the host at
``t_end + readout(rows) + transfer(pixels)``. Frames the host did not pick up before a newer
one was available are dropped (counted), as with a camera's newest-frame polling.

Coordinates: device µm (origin at the geometric centre of the cross); sensor pixels with
``(col + 0.5, row + 0.5)`` at a pixel centre; the ground truth is given relative to the true
stagnation point, which an asymmetric device moves off the geometric centre.
"""

from __future__ import annotations

import inspect
import math
from dataclasses import dataclass, field

import numpy as np
from numba import njit

from ekstretch.clock import VirtualClock
from ekstretch.config import ObjectConfig, Settings, settings_for_preset
from ekstretch.physics import brownian, camera, dna, optics
from ekstretch.physics.electronics import AmplifierModel, VoltageSchedule
from ekstretch.physics.field import CrossSlotGeometry, linear_coefficients, solve_field
from ekstretch.physics.fieldgrid import FieldGrid
from ekstretch.physics.sample import Inlets, molecules_per_um3

_REMOVE_BEYOND_UM = 220.0  # objects farther than this from the centre leave the simulation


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


@dataclass(frozen=True)
class FrameTruth:
    """Ground truth of one frame (exposure-averaged), positions relative to the true
    stagnation point, µm."""

    object_id: np.ndarray
    kind: np.ndarray
    preset: np.ndarray
    broken: np.ndarray
    x_um: np.ndarray
    y_um: np.ndarray
    extension_um: np.ndarray
    v1_V: float
    v2_V: float


@dataclass(frozen=True)
class SimFrame:
    """A camera frame and its timing (s, on the microscope's clock)."""

    image: np.ndarray
    frame_number: int
    t_start_s: float
    t_end_s: float
    t_available_s: float
    roi: tuple[int, int, int, int]
    truth: FrameTruth


@dataclass
class _Packed:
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
    """Steps for [s, e] as ``_integrate`` always chose them: ⌈(e − s)/dt_max⌉ (≥ 1)."""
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


@njit(cache=True)
def _bead_outputs(bead_samples, ox, oy, pixel_um, half_w, half_h, roi_x0, roi_y0, photons,
                  xy_out, ph_out, tx, ty):  # fmt: skip
    """Blur samples of beads → emitters in ROI px (sample-major, as
    ``device_to_sensor_px(...) − roi origin``) with ``photons`` each, and the exposure-averaged
    positions (running sum of sample/k, in sample order)."""
    k = bead_samples.shape[0]
    nb = bead_samples.shape[1]
    for kk in range(k):
        for b in range(nb):
            x = bead_samples[kk, b, 0]
            y = bead_samples[kk, b, 1]
            col = (x - ox) / pixel_um + half_w
            row = (y - oy) / pixel_um + half_h
            xy_out[kk * nb + b, 0] = col - roi_x0
            xy_out[kk * nb + b, 1] = row - roi_y0
            ph_out[kk * nb + b] = photons[b]
            tx[b] += x / k
            ty[b] += y / k


@njit(cache=True)
def _chain_emitters_px(chain_samples, chain_start, photons, spacing, ox, oy, pixel_um, half_w,
                       half_h, roi_x0, roi_y0, counts):  # fmt: skip
    """Emitters of the chains of every blur sample (``optics.emitters_from_chains`` of each
    sample, concatenated in sample order) in ROI px; ``counts[k]`` = emitters of sample k.
    Returns (xy, photons), or empty arrays with counts[0] = −1 for a non-finite position."""
    k = chain_samples.shape[0]
    total = 0
    for kk in range(k):
        for b in range(chain_samples.shape[1]):
            if not (math.isfinite(chain_samples[kk, b, 0])
                    and math.isfinite(chain_samples[kk, b, 1])):
                counts[0] = -1
                return np.empty((0, 2)), np.empty(0)
        counts[kk] = optics._count_emitters(chain_samples[kk], chain_start, spacing)
        total += counts[kk]
    xy = np.empty((total, 2))
    ph = np.empty(total)
    e0 = 0
    for kk in range(k):
        e1 = e0 + counts[kk]
        optics._fill_emitters(chain_samples[kk], chain_start, photons, spacing, xy[e0:e1],
                              ph[e0:e1])
        e0 = e1
    for i in range(total):
        xy[i, 0] = ((xy[i, 0] - ox) / pixel_um + half_w) - roi_x0
        xy[i, 1] = ((xy[i, 1] - oy) / pixel_um + half_h) - roi_y0
    return xy, ph


@njit(cache=True)
def _interleave(bead_xy, bead_ph, nb, chain_xy, chain_ph, counts):
    """Per blur sample: its nb bead emitters, then its chain emitters."""
    k = counts.shape[0]
    m = bead_xy.shape[0] + chain_xy.shape[0]
    xy = np.empty((m, 2))
    ph = np.empty(m)
    o = 0
    c = 0
    for kk in range(k):
        for b in range(kk * nb, (kk + 1) * nb):
            xy[o, 0] = bead_xy[b, 0]
            xy[o, 1] = bead_xy[b, 1]
            ph[o] = bead_ph[b]
            o += 1
        for e in range(c, c + counts[kk]):
            xy[o, 0] = chain_xy[e, 0]
            xy[o, 1] = chain_xy[e, 1]
            ph[o] = chain_ph[e]
            o += 1
        c += counts[kk]
    return xy, ph


_PAIRWISE_BLOCK = 128  # NumPy's PW_BLOCKSIZE


@njit(cache=True)
def _pairwise_sum(a, n):
    """Σ a[:n] for n ≤ 128 in NumPy's order (``pairwise_sum`` of its add reduction: 8
    partial sums), so means match ``ndarray.mean``. (Not recursive: numba's cache cannot
    reload recursive functions; longer chains take the NumPy path.)"""
    if n < 8:
        res = 0.0
        for i in range(n):
            res += a[i]
        return res
    r0, r1, r2, r3 = a[0], a[1], a[2], a[3]
    r4, r5, r6, r7 = a[4], a[5], a[6], a[7]
    i = 8
    while i < n - (n % 8):
        r0 += a[i]
        r1 += a[i + 1]
        r2 += a[i + 2]
        r3 += a[i + 3]
        r4 += a[i + 4]
        r5 += a[i + 5]
        r6 += a[i + 6]
        r7 += a[i + 7]
        i += 8
    res = ((r0 + r1) + (r2 + r3)) + ((r4 + r5) + (r6 + r7))
    while i < n:
        res += a[i]
        i += 1
    return res


@njit(cache=True)
def _chain_truth(chain_samples, chain_start, nb, tx, ty, text):
    """Exposure-averaged centre (tx, ty) and x extension of every chain into entries nb…:
    per sample the mean of its beads (as ``mean(axis=1)``) and max − min of x, then the
    running sum of value/k in sample order (as ``cumsum(·/k)[-1]``). Chains of at most
    128 beads."""
    k = chain_samples.shape[0]
    nc = chain_start.shape[0] - 1
    tmp = np.empty(chain_samples.shape[1])
    for j in range(nc):
        a = chain_start[j]
        n = chain_start[j + 1] - a
        for kk in range(k):
            lo = chain_samples[kk, a, 0]
            hi = lo
            for i in range(n):
                x = chain_samples[kk, a + i, 0]
                tmp[i] = x
                lo = min(lo, x)
                hi = max(hi, x)
            mx = _pairwise_sum(tmp, n) / n
            for i in range(n):
                tmp[i] = chain_samples[kk, a + i, 1]
            my = _pairwise_sum(tmp, n) / n
            if kk == 0:
                sx = mx / k
                sy = my / k
                se = (hi - lo) / k
            else:
                sx += mx / k
                sy += my / k
                se += (hi - lo) / k
        tx[nb + j] = sx
        ty[nb + j] = sy
        text[nb + j] = se


class SimulatedMicroscope:
    """The whole device in simulation: field, electronics, sample, optics and camera.

    Args:
        settings: validated settings (device, object preset, sample, timing).
        seed: random seed (defaults to ``settings.seed``); same seed → identical run.
        inflow: whether molecules keep arriving from the inlets.
        clock: a virtual clock to share with the control loop (a new one by default).
        prefill: start with the channel holding sample at the configured concentration
            (objects placed uniformly in the cross within the simulated region); default: the
            same as ``inflow``.
    """

    def __init__(
        self,
        settings: Settings,
        seed: int | None = None,
        inflow: bool = True,
        clock: VirtualClock | None = None,
        prefill: bool | None = None,
    ) -> None:
        self.settings = settings
        dev = settings.device
        self.clock = clock or VirtualClock()
        self.rng = np.random.default_rng(settings.seed if seed is None else seed)
        g = dev.geometry
        self.geometry = CrossSlotGeometry(
            arm_width_um=g.arm_width_um,
            arm_length_um=g.arm_length_um,
            solve_half_extent_um=g.solve_half_extent_um,
            grid_um=g.grid_um,
            arm_resistance_factors=tuple(g.arm_resistance_factors),
        )
        self.field: FieldGrid = solve_field(self.geometry)
        self._fx0 = float(self.field.x0_um)
        self._fy0 = float(self.field.y0_um)
        self._fh = float(self.field.h_um)
        self._kT = float(dev.kT_pN_um)
        #: chain integrator counters (sub-steps, rejections, Newton iterations, failures)
        self._chain_stats = np.zeros(4, dtype=np.int64)
        self._chain_max_fraction = np.zeros(1)
        coeffs = linear_coefficients(self.field)
        self.field_coefficients = coeffs
        #: true stagnation point (V1 = V2), device µm
        self.stagnation_um = (coeffs.stagnation_x_um, coeffs.stagnation_y_um)
        el = dev.electronics
        self.amplifier = AmplifierModel(el.v_max_V, el.amplifier_gain_V_per_V,
                                        el.slew_rate_V_per_us)
        self.voltages = VoltageSchedule(self.amplifier)
        self.pixel_um = dev.optics.pixel_um
        cam = dev.camera
        self.sensor = camera.SensorModel(
            qe=cam.qe,
            read_noise_e=cam.read_noise_e,
            gain_e_per_adu=cam.gain_e_per_adu,
            offset_adu=cam.offset_adu,
            bit_depth=cam.bit_depth,
            full_well_e=cam.full_well_e,
            dark_current_e_per_px_per_s=cam.dark_current_e_per_px_per_s,
            hot_pixel_fraction=cam.hot_pixel_fraction,
            hot_pixel_e_per_s=cam.hot_pixel_e_per_s,
            seed_pattern=int(settings.seed) + 7919,
            sensor_shape=(cam.sensor_height_px, cam.sensor_width_px),
        )
        self.inflow = inflow
        self.inlets = Inlets.from_field(
            self.field, g.arm_width_um, g.depth_um, y_spawn_um=min(140.0, _REMOVE_BEYOND_UM)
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
        self._packed = _Packed()
        self._dirty = True
        self._far_checked: tuple | None = None
        self._inflow_mu = abs(settings.object.mobility_um2_per_V_s)
        self._rates_cache: dict[tuple[float, float], tuple[np.ndarray, np.ndarray]] = {}
        self._stop = np.zeros(5)
        self._expected: np.ndarray | None = None
        self.world_t_s = self.clock.now()
        # camera state
        self.exposure_s = settings.timing.exposure_s
        self.frame_s = settings.timing.frame_s
        sz = min(settings.tracking.search_px, cam.sensor_width_px, cam.sensor_height_px)
        self.roi = self._centered_roi(sz)
        self._seq_t0: float | None = None
        self._next_frame_n = 0
        self._frame_base = 0
        self.frames_delivered = 0
        self.dropped_frames = 0
        if inflow if prefill is None else prefill:
            self._prefill()

    # ------------------------------------------------------------------ coordinates
    @property
    def sensor_shape(self) -> tuple[int, int]:
        """(height, width) of the sensor, px."""
        cam = self.settings.device.camera
        return cam.sensor_height_px, cam.sensor_width_px

    def device_to_sensor_px(self, x_um, y_um):
        """Device µm → sensor pixel coordinates (col, row), continuous."""
        cam = self.settings.device.camera
        ox, oy = cam.view_offset_um
        col = (np.asarray(x_um) - ox) / self.pixel_um + cam.sensor_width_px / 2
        row = (np.asarray(y_um) - oy) / self.pixel_um + cam.sensor_height_px / 2
        return col, row

    def sensor_px_to_device(self, col, row):
        """Sensor pixel coordinates (col, row) → device µm."""
        cam = self.settings.device.camera
        ox, oy = cam.view_offset_um
        x = (np.asarray(col) - cam.sensor_width_px / 2) * self.pixel_um + ox
        y = (np.asarray(row) - cam.sensor_height_px / 2) * self.pixel_um + oy
        return x, y

    @property
    def stagnation_px(self) -> tuple[float, float]:
        """True stagnation point in sensor pixels (col, row) — for tests; real runs calibrate."""
        c, r = self.device_to_sensor_px(*self.stagnation_um)
        return float(c), float(r)

    def _centered_roi(self, size: int) -> tuple[int, int, int, int]:
        h, w = self.sensor_shape
        return ((w - size) // 2, (h - size) // 2, size, size)

    # ------------------------------------------------------------------ camera control
    def set_roi(self, x0: int, y0: int, width: int, height: int) -> None:
        """Set the camera ROI in sensor pixels (stops a running sequence)."""
        h, w = self.sensor_shape
        if width <= 0 or height <= 0 or x0 < 0 or y0 < 0 or x0 + width > w or y0 + height > h:
            raise ValueError(
                f"ROI (x0={x0}, y0={y0}, w={width}, h={height}) must lie inside the "
                f"{w}×{h} sensor"
            )
        readout = self.settings.device.camera.readout_s(int(height))
        if readout > self.frame_s + 1e-12:
            raise ValueError(
                f"an ROI of {height} rows reads out in {readout * 1e3:.2f} ms, longer than the "
                f"{self.frame_s * 1e3:.2f} ms frame; use fewer rows or a longer frame"
            )
        self.roi = (int(x0), int(y0), int(width), int(height))
        self._seq_t0 = None

    def set_exposure(self, exposure_s: float, frame_s: float | None = None) -> None:
        """Set exposure (and optionally frame period), s; exposure ≤ frame."""
        frame_s = self.frame_s if frame_s is None else frame_s
        if not (0 < exposure_s <= frame_s):
            raise ValueError(f"need 0 < exposure_s ({exposure_s}) <= frame_s ({frame_s})")
        if frame_s < self.readout_s:
            raise ValueError(
                f"frame_s={frame_s} is shorter than the {self.roi[3]}-row ROI's readout "
                f"{self.readout_s:.4g} s; use a smaller ROI or a longer frame"
            )
        self.exposure_s, self.frame_s = float(exposure_s), float(frame_s)
        self._seq_t0 = None

    @property
    def readout_s(self) -> float:
        """Rolling readout time of the current ROI, s."""
        return self.settings.device.camera.readout_s(self.roi[3])

    @property
    def transfer_s(self) -> float:
        """Host transfer time of one frame of the current ROI, s."""
        return self.settings.device.camera.transfer_s(self.roi[2] * self.roi[3])

    def start_sequence(self) -> None:
        """Start continuous acquisition now (its first frame begins exposing at clock.now()).

        Frame numbers keep counting across sequences (like a camera's image counter)."""
        self._frame_base += self._next_frame_n
        self._seq_t0 = max(self.clock.now(), self.world_t_s)
        self._next_frame_n = 0

    def stop_sequence(self) -> None:
        """Stop acquisition."""
        self._seq_t0 = None

    # ------------------------------------------------------------------ voltages
    def write_voltages(self, v1: float, v2: float) -> tuple[float, float]:
        """Electrode voltages, acting from clock.now(); returns what the amplifier produces."""
        return self.voltages.write(max(self.clock.now(), self.world_t_s), v1, v2)

    # ------------------------------------------------------------------ objects
    def add_object(
        self,
        x_um: float,
        y_um: float,
        preset: str | None = None,
        relative_to_stagnation: bool = True,
        broken: bool = False,
        fraction: float = 1.0,
    ) -> int:
        """Place a bead or an equilibrium DNA coil; returns its id.

        Position in µm, relative to the true stagnation point by default. ``fraction`` < 1
        makes a broken fragment of that fraction of the contour.
        """
        name = preset or self.settings.object.name
        cfg = self._mix_cfg.get(name) or settings_for_preset(name, self.settings)
        if relative_to_stagnation:
            x_um += self.stagnation_um[0]
            y_um += self.stagnation_um[1]
        obj = self._make_object(cfg, np.array([x_um, y_um]), broken, fraction)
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
                             cfg.brightness_photons_per_s, t_created_s=self.world_t_s)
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
                         t_created_s=self.world_t_s)

    def _arrivals(self, duration_s: float, v1: float, v2: float, freeze: bool) -> None:
        """Draw inlet arrivals; while an exposure is being sampled (freeze) they wait."""
        if self.inflow and self.density_per_um3 > 0 and duration_s > 0:
            mu = abs(self.settings.object.mobility_um2_per_V_s)
            pts = self.inlets.draw_arrivals(self.rng, duration_s, v1, v2, mu,
                                            self.density_per_um3)
            self._pending_arrivals.extend(pts)
        if freeze or not self._pending_arrivals:
            return
        pts, self._pending_arrivals = self._pending_arrivals, []
        for xy in pts:
            if len(self.objects) >= self.settings.sample.max_objects:
                break
            self._sync_back()
            self._add_random_object(xy)

    def _prefill(self) -> None:
        """Fill the cross with objects at the sample concentration (a loaded device)."""
        half_w = self.settings.device.geometry.arm_width_um / 2
        r = _REMOVE_BEYOND_UM * 0.95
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

    def _pack(self) -> None:
        """Stack the objects' positions and parameters into arrays for the kernels; each
        object's ``pos`` then becomes a view into the packed positions, so it stays current."""
        if not self._dirty:
            return
        p = _Packed()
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
            ca = dna.chain_arrays([c.chain for c in chains])
            self._chain_arrays = ca
            self._chain_mu = np.array([c.mobility for c in chains], dtype=np.float64)
            p.chain_params = tuple(
                np.ascontiguousarray(a, dtype=np.float64)
                for a in (ca.q0, ca.persistence, ca.zeta, ca.d_extra, self._chain_mu)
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
            self._pack()
            p = self._packed
            q0, persistence, zeta, d_extra, chain_mu = p.chain_params
            piece = _advance_kernel(
                seg, rates, sample_t, start, skip, draw, p.bead_pos, p.bead_d, p.bead_mu,
                p.chain_pos, p.chain_start, q0, persistence, zeta, d_extra, chain_mu, self._kT,
                self.field.e, self._fx0, self._fy0, self._fh, dt_max, self.rng, p.end_force,
                _SPRING_FRACTION, _MAX_STRAIN, self._chain_stats, self._chain_max_fraction,
                bead_samples, chain_samples, stop,
            )  # fmt: skip
            if piece < 0:
                return
            # arrivals in this piece: the rest of its draws, then (outside an exposure) the
            # new objects join before the piece is integrated
            i, inlet, k = int(stop[0]), int(stop[1]), int(stop[2])
            ps, pe = float(stop[3]), float(stop[4])
            self.world_t_s = ps
            _, _, v1, v2 = segs[i]
            r, speed = self._inlet_rates(v1, v2)
            pts = [self.inlets.entry_points(self.rng, inlet, k, speed)]
            for other in range(inlet + 1, 2):
                k2 = self.rng.poisson(r[other] * (pe - ps))
                if k2:
                    pts.append(self.inlets.entry_points(self.rng, other, k2, speed))
            self._pending_arrivals.extend(np.concatenate(pts) if len(pts) > 1 else pts[0])
            self._arrivals(0.0, 0.0, 0.0, freeze)
            start = piece
            skip = True

    def _integrate(self, t1: float, freeze: bool = False, sample_times=None,
                   bead_samples=None, chain_samples=None, segs=None) -> None:
        """Advance the world from world_t_s to t1 under the scheduled voltages.

        With ``freeze`` (inside an exposure) no object enters or leaves, so the samples of one
        exposure all describe the same set of objects; positions at ``sample_times`` (float64
        array) are written to ``bead_samples``/``chain_samples`` (K, n, 2). ``segs``: the
        schedule's segments from world time to t1, if already known."""
        if segs is None:
            if t1 > self.world_t_s:
                segs = self.voltages.segments(self.world_t_s, t1)
                self.voltages.forget_before(self.world_t_s)
            else:
                segs = ()
        if segs:
            if bead_samples is None:
                bead_samples = chain_samples = _NO_SAMPLES
            self._run_segments(segs, _NO_TIMES if sample_times is None else sample_times,
                               freeze, bead_samples, chain_samples)
        self.world_t_s = t1  # (as before: may step back by rounding when t1 ≈ world time)
        if not freeze:
            if self._pending_arrivals:
                self._arrivals(0.0, 0.0, 0.0, False)
            self._remove_far()

    def _draws_arrivals(self) -> bool:
        return bool(self.inflow and self.density_per_um3 > 0)

    def _remove_far(self) -> None:
        self._pack()
        p = self._packed
        if not p.ids.size or self._far_checked == (p, self.world_t_s):
            return  # nothing to check, or nothing moved or arrived since the last check
        self._far_checked = (p, self.world_t_s)
        far = np.zeros(p.ids.size, dtype=bool)
        nb = len(p.bead_idx)
        if nb:
            far[:nb] = np.hypot(p.bead_pos[:, 0], p.bead_pos[:, 1]) > _REMOVE_BEYOND_UM
        if len(p.chain_idx):
            st = p.chain_start
            com = np.add.reduceat(p.chain_pos, st[:-1], axis=0) / np.diff(st)[:, None]
            far[nb:] = np.hypot(com[:, 0], com[:, 1]) > _REMOVE_BEYOND_UM
        if far.any():
            self._sync_back()
            for oid in p.ids[far]:
                del self.objects[int(oid)]
            self._dirty = True

    def advance_to(self, t_s: float) -> None:
        """Advance the world (without imaging) to time t_s ≥ world time."""
        if t_s > self.world_t_s:
            self._integrate(t_s)
        self.clock.sleep_until(t_s)

    # ------------------------------------------------------------------ imaging
    def _snapshot(self) -> tuple[np.ndarray, np.ndarray]:
        """Positions of all beads and chain beads now: (bead_pos, chain_pos) copies."""
        self._pack()
        p = self._packed
        return p.bead_pos.copy(), p.chain_pos.copy()

    def next_frame(self) -> SimFrame:
        """Advance to the end of the next frame's exposure and return it.

        Starts a sequence if none is running. The clock moves to the frame's availability
        time if it is behind it. Frames that became available before ``clock.now()`` and were
        superseded are dropped.
        """
        if self._seq_t0 is None:
            self.start_sequence()
        t0 = self._seq_t0
        lat = self.readout_s + self.transfer_s
        now = self.clock.now()
        # newest frame already available at `now`, or the next one to come
        n = self._next_frame_n
        n_avail = math.floor((now - lat - self.exposure_s - t0) / self.frame_s + 1e-9)
        if n_avail > n:
            self.dropped_frames += n_avail - n
            n = n_avail
        t_start = t0 + n * self.frame_s
        t_end = t_start + self.exposure_s
        if t_start < self.world_t_s - 1e-12:
            # exposure of this frame partly in the past (e.g. after a late host): skip it
            n = math.ceil((self.world_t_s - t0) / self.frame_s - 1e-9)
            t_start = t0 + n * self.frame_s
            t_end = t_start + self.exposure_s
        self.advance_to(t_start) if t_start > self.world_t_s else None
        image, truth = self._expose(t_start, t_end)
        self._next_frame_n = n + 1
        t_avail = t_end + lat
        self.clock.sleep_until(t_avail)
        self.frames_delivered += 1
        return SimFrame(image, self._frame_base + n, t_start, t_end, t_avail, self.roi, truth)

    def _expected_buffer(self, h: int, w: int) -> np.ndarray:
        """A zeroed float64 (h, w) image for the expected photons, kept between frames (the
        caller re-zeroes the rows it rendered)."""
        buf = self._expected
        if buf is None or buf.shape != (h, w):
            buf = self._expected = np.zeros((h, w))
        return buf

    def _expose(self, t_start: float, t_end: float) -> tuple[np.ndarray, FrameTruth]:
        k = self.settings.timing.blur_samples
        # midpoints of np.linspace(t_start, t_end, k + 1), computed the same way
        step = (t_end - t_start) / k
        edges = [i * step + t_start for i in range(k)] + [t_end]
        mids = np.array([0.5 * (edges[i] + edges[i + 1]) for i in range(k)])
        self._integrate(t_start)
        # the exposure's voltage segments; their time average is VoltageSchedule.mean's
        segs = self.voltages.segments(t_start, t_end)
        self.voltages.forget_before(t_start)
        if segs:
            total = sum(e - s for s, e, _, _ in segs)
            v1m = sum((e - s) * a for s, e, a, _ in segs) / total
            v2m = sum((e - s) * b for s, e, _, b in segs) / total
        else:
            v1m, v2m = self.voltages.at(t_start)
        self._pack()
        p = self._packed
        nb = len(p.bead_idx)
        nc = len(p.chain_idx)
        bead_samples = np.empty((k, nb, 2))
        chain_samples = np.empty((k, p.chain_pos.shape[0], 2))
        self._integrate(t_end, freeze=True, sample_times=mids, bead_samples=bead_samples,
                        chain_samples=chain_samples, segs=segs)
        x0, y0, w, h = self.roi
        exp_s = t_end - t_start
        optics_cfg = self.settings.device.optics
        bleach_rate = optics_cfg.photobleach_rate_per_s
        objects = self.objects
        if bleach_rate == 0.0:
            bright = p.photons_per_s  # exp(−0·t) = 1 exactly
        else:
            illuminated = [objects[i].illuminated_s for i in p.bead_idx + p.chain_idx]
            bright = p.photons_per_s * np.exp(-bleach_rate * np.array(illuminated))
        # emitters in ROI pixel coordinates, sample by sample (beads, then chain emitters)
        cam = self.settings.device.camera
        ox, oy = cam.view_offset_um
        half_w = cam.sensor_width_px / 2
        half_h = cam.sensor_height_px / 2
        tx = np.zeros(nb + nc)
        ty = np.zeros(nb + nc)
        if nb:
            bead_xy = np.empty((k * nb, 2))
            bead_ph = np.empty(k * nb)
            _bead_outputs(bead_samples, float(ox), float(oy), self.pixel_um, half_w, half_h,
                          float(x0), float(y0), bright[:nb] * exp_s / k, bead_xy, bead_ph,
                          tx, ty)  # fmt: skip
        if nc:
            counts = np.zeros(k, dtype=np.int64)
            cpx, cph = _chain_emitters_px(
                chain_samples, p.chain_start, bright[nb:] * exp_s / k, 0.4 * self.pixel_um,
                float(ox), float(oy), self.pixel_um, float(half_w), float(half_h), float(x0),
                float(y0), counts,
            )  # fmt: skip
            if counts[0] < 0:
                raise ValueError("emitters_from_chains: bead_xy_um contains non-finite values")
        if nb and nc:
            exy, eph = _interleave(bead_xy, bead_ph, nb, cpx, cph, counts)
        elif nb:
            exy, eph = bead_xy, bead_ph
        elif nc:
            exy, eph = cpx, cph
        else:
            exy, eph = np.zeros((0, 2)), np.zeros(0)
        sigma_px = optics_cfg.psf_sigma_um / self.pixel_um
        expected = self._expected_buffer(h, w)
        lo, hi = optics.render_expected_into(exy[None], eph, expected, sigma_px)
        bg = optics_cfg.background_photons_per_px_per_s * exp_s
        try:
            image = camera.expose(expected, self.sensor, exp_s, self.rng,
                                  background_photons_per_px=bg, roi_origin=(x0, y0))
        finally:
            expected[lo:hi] = 0.0  # the buffer is all zeros again
        for o in objects.values():
            o.illuminated_s += exp_s
        self._arrivals(0.0, 0.0, 0.0, False)
        # truth, exposure-averaged (running sums in sample order)
        sx, sy = self.stagnation_um
        text = np.zeros(nb + nc)
        if nc and p.max_chain_beads <= _PAIRWISE_BLOCK:
            _chain_truth(chain_samples, p.chain_start, nb, tx, ty, text)
        elif nc:
            mx = np.empty((k, nc))
            my = np.empty((k, nc))
            for j in range(nc):
                seg = chain_samples[:, p.chain_start[j] : p.chain_start[j + 1]]
                mx[:, j] = seg[:, :, 0].mean(axis=1)
                my[:, j] = seg[:, :, 1].mean(axis=1)
            st = p.chain_start[:-1]
            span = (np.maximum.reduceat(chain_samples[:, :, 0], st, axis=1)
                    - np.minimum.reduceat(chain_samples[:, :, 0], st, axis=1))
            tx[nb:] = np.cumsum(mx / k, axis=0)[-1]
            ty[nb:] = np.cumsum(my / k, axis=0)[-1]
            text[nb:] = np.cumsum(span / k, axis=0)[-1]
        truth = FrameTruth(
            object_id=p.ids.copy(),
            kind=p.kind.copy(),
            preset=p.preset.copy(),
            broken=p.broken.copy(),
            x_um=tx - sx,
            y_um=ty - sy,
            extension_um=text,
            v1_V=v1m,
            v2_V=v2m,
        )
        return image, truth

    def long_exposure(self, duration_s: float, v1: float, v2: float) -> np.ndarray:
        """A long exposure (the paper's streak image): the sum of consecutive frames over
        duration_s at constant voltages, as float ADU above offset."""
        self.write_voltages(v1, v2)
        n = max(1, int(round(duration_s / self.frame_s)))
        acc = None
        for _ in range(n):
            fr = self.next_frame()
            img = fr.image.astype(np.float64) - self.sensor.offset_adu
            acc = img if acc is None else acc + img
        return acc
