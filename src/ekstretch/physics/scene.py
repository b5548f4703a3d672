"""What one exposure shows: point emitters in ROI pixels and the frame's ground truth.

The world's positions at K blur times of an exposure (:meth:`World.sample_exposure
<ekstretch.physics.world.World.sample_exposure>`) become

* the point emitters of every sample, in ROI pixel coordinates, each with its share of the
  exposure's photons — beads as points, chains as emitters spread along their springs
  (``optics.emitters_from_chains``); per sample the beads first, then the chains;
* the :class:`FrameTruth`: per object its exposure-averaged position (relative to the true
  stagnation point) and x extension, in the order beads then chains, and the beads of every
  chain at the end of the exposure (the true chain a conformation label is computed from).

Pure: arrays in, arrays out (numba kernels; sums in a fixed order, so the same positions
give the same bits). Pixel convention: ``(col + 0.5, row + 0.5)`` is a pixel centre;
sensor px = (device µm − view offset)/pixel + sensor size/2.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import NamedTuple

import numpy as np
from numba import njit

from ekstretch.physics import optics
from ekstretch.physics.world import Packed

__all__ = ["FrameTruth", "PixelMap", "Scene", "exposure_scene"]


@dataclass(frozen=True)
class FrameTruth:
    """Ground truth of one frame, positions relative to the true stagnation point, µm.

    Per object (beads, then chains): ``object_id``, ``kind``, ``preset``, ``broken``, the
    exposure-averaged ``x_um``, ``y_um`` and x ``extension_um``, and ``contour_um`` (0 for a
    bead). The chains' beads at the end of the exposure: chain ``j`` (object ``n_beads + j``)
    is ``chain_xy_um[chain_start[j]:chain_start[j + 1]]`` (see :meth:`chain_of`)."""

    object_id: np.ndarray
    kind: np.ndarray
    preset: np.ndarray
    broken: np.ndarray
    x_um: np.ndarray
    y_um: np.ndarray
    extension_um: np.ndarray
    v1_V: float
    v2_V: float
    contour_um: np.ndarray = field(default_factory=lambda: np.zeros(0))
    chain_start: np.ndarray = field(default_factory=lambda: np.zeros(1, dtype=np.int64))
    chain_xy_um: np.ndarray = field(default_factory=lambda: np.zeros((0, 2)))

    def chain_of(self, object_id: int) -> tuple[np.ndarray, float] | None:
        """The beads ((N+1, 2) µm, a copy) at the end of the exposure and the contour (µm) of
        the DNA chain ``object_id``; None when it is not a chain of this frame."""
        hit = np.flatnonzero(self.object_id == object_id)
        n_beads = len(self.object_id) - (len(self.chain_start) - 1)
        if not hit.size or hit[0] < n_beads:
            return None
        k, j = int(hit[0]), int(hit[0]) - n_beads
        return (self.chain_xy_um[self.chain_start[j]:self.chain_start[j + 1]].copy(),
                float(self.contour_um[k]))


@dataclass(frozen=True)
class PixelMap:
    """Device µm → ROI pixels: ``col = (x − ox)/pixel_um + half_w − roi_x0`` (rows alike).

    Attributes:
        ox_um, oy_um: device position at the sensor centre (the camera's view offset), µm.
        pixel_um: sample-plane pixel size, µm.
        half_w_px, half_h_px: half the sensor's width and height, px.
        roi_x0_px, roi_y0_px: the ROI's first column and row on the sensor.
    """

    ox_um: float
    oy_um: float
    pixel_um: float
    half_w_px: float
    half_h_px: float
    roi_x0_px: float
    roi_y0_px: float


class Scene(NamedTuple):
    """One exposure seen by the camera: emitters (all blur samples, ROI px) and the truth."""

    emitters_xy_px: np.ndarray  # (m, 2) ROI (col, row)
    photons: np.ndarray  # (m,) photons of each emitter over the exposure
    truth: FrameTruth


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


def _chain_truth_numpy(chain_samples, chain_start, nb, tx, ty, text) -> None:
    """``_chain_truth`` for chains of more than 128 beads, with NumPy's own reductions."""
    k = chain_samples.shape[0]
    nc = chain_start.shape[0] - 1
    mx = np.empty((k, nc))
    my = np.empty((k, nc))
    for j in range(nc):
        seg = chain_samples[:, chain_start[j] : chain_start[j + 1]]
        mx[:, j] = seg[:, :, 0].mean(axis=1)
        my[:, j] = seg[:, :, 1].mean(axis=1)
    st = chain_start[:-1]
    span = (np.maximum.reduceat(chain_samples[:, :, 0], st, axis=1)
            - np.minimum.reduceat(chain_samples[:, :, 0], st, axis=1))
    tx[nb:] = np.cumsum(mx / k, axis=0)[-1]
    ty[nb:] = np.cumsum(my / k, axis=0)[-1]
    text[nb:] = np.cumsum(span / k, axis=0)[-1]


def exposure_scene(
    packed: Packed,
    bead_samples: np.ndarray,
    chain_samples: np.ndarray,
    photons_per_object: np.ndarray,
    pixels: PixelMap,
    stagnation_um: tuple[float, float],
    mean_voltages_V: tuple[float, float],
    chain_end_um: np.ndarray | None = None,
) -> Scene:
    """The emitters and the truth of one exposure.

    Args:
        packed: the objects during the exposure (beads, then chains).
        bead_samples, chain_samples: positions at the K blur times, (K, n, 2) device µm.
        photons_per_object: photons of each object (packed order) over the whole exposure;
            each blur sample gets 1/K of them.
        pixels: the device → ROI pixel map.
        stagnation_um: the true stagnation point, device µm (the truth is relative to it).
        mean_voltages_V: the exposure's time-averaged (V1, V2), V (recorded in the truth).
        chain_end_um: the chains' beads at the end of the exposure, (chain beads, 2) device µm
            (recorded in the truth; None: not recorded).

    Raises:
        ValueError: a chain position is not finite.
    """
    k = bead_samples.shape[0]
    nb = len(packed.bead_idx)
    nc = len(packed.chain_idx)
    pm = pixels
    tx = np.zeros(nb + nc)
    ty = np.zeros(nb + nc)
    if nb:
        bead_xy = np.empty((k * nb, 2))
        bead_ph = np.empty(k * nb)
        _bead_outputs(bead_samples, pm.ox_um, pm.oy_um, pm.pixel_um, pm.half_w_px,
                      pm.half_h_px, pm.roi_x0_px, pm.roi_y0_px, photons_per_object[:nb] / k,
                      bead_xy, bead_ph, tx, ty)  # fmt: skip
    if nc:
        counts = np.zeros(k, dtype=np.int64)
        cpx, cph = _chain_emitters_px(
            chain_samples, packed.chain_start, photons_per_object[nb:] / k, 0.4 * pm.pixel_um,
            pm.ox_um, pm.oy_um, pm.pixel_um, pm.half_w_px, pm.half_h_px, pm.roi_x0_px,
            pm.roi_y0_px, counts,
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
    text = np.zeros(nb + nc)
    if nc and packed.max_chain_beads <= _PAIRWISE_BLOCK:
        _chain_truth(chain_samples, packed.chain_start, nb, tx, ty, text)
    elif nc:
        _chain_truth_numpy(chain_samples, packed.chain_start, nb, tx, ty, text)
    sx, sy = stagnation_um
    truth = FrameTruth(
        object_id=packed.ids.copy(),
        kind=packed.kind.copy(),
        preset=packed.preset.copy(),
        broken=packed.broken.copy(),
        x_um=tx - sx,
        y_um=ty - sy,
        extension_um=text,
        v1_V=mean_voltages_V[0],
        v2_V=mean_voltages_V[1],
        contour_um=packed.contour_um.copy() if len(packed.contour_um) else np.zeros(nb + nc),
        chain_start=packed.chain_start.copy(),
        chain_xy_um=(chain_end_um - (sx, sy) if chain_end_um is not None and nc
                     else np.zeros((0, 2))),
    )
    return Scene(exy, eph, truth)
