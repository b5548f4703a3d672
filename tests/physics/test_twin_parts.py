"""The twin's parts on their own: camera timing (pure bookkeeping) and one exposure's scene."""

from __future__ import annotations

import numpy as np
import pytest

from ekstretch.config import load_settings
from ekstretch.physics.camera_timing import CameraTiming, centred_roi
from ekstretch.physics.scene import PixelMap, _chain_truth_numpy, exposure_scene
from ekstretch.physics.world import Packed

CAM = load_settings("bead190").device.camera  # 1200 × 1200 px, 20 µs lines, 400 MB/s


def _timing(exposure_s=0.005, frame_s=0.01, side=100) -> CameraTiming:
    return CameraTiming(CAM, exposure_s, frame_s, centred_roi((1200, 1200), side))


def test_centred_roi() -> None:
    assert centred_roi((1200, 1000), 100) == (450, 550, 100, 100)


def test_sequence_frames_latency_and_numbering_across_sequences() -> None:
    t = _timing()
    lat = 100 * 20e-6 + 2 * 100 * 100 / 400e6  # readout of 100 rows + transfer of 10⁴ px
    assert t.latency_s == pytest.approx(lat, rel=1e-12)
    t.start(1.0)
    for i in range(3):
        n, t0, t1 = t.next_exposure(now_s=1.0 + i * 0.01, world_t_s=1.0 + i * 0.01)
        assert (n, t0, t1) == (i, pytest.approx(1.0 + i * 0.01), pytest.approx(t0 + 0.005))
        number, t_avail = t.delivered(n, t1)
        assert number == i and t_avail == t1 + t.latency_s
    t.stop()
    assert not t.running
    t.start(2.0)  # a new sequence: exposures from 2.0 s, frame numbers go on
    n, t0, t1 = t.next_exposure(2.0, 2.0)
    assert n == 0 and t0 == 2.0
    assert t.delivered(n, t1)[0] == 3
    assert t.frames_delivered == 4 and t.dropped_frames == 0


def test_late_host_gets_the_newest_available_frame_and_drops_the_rest() -> None:
    t = _timing()
    t.start(0.0)
    t.delivered(*t.next_exposure(0.0, 0.0)[::2])  # frame 0
    # the host asks at 0.0575 s (world still at frame 0's end): frames 1…4 arrived by
    # 0.045 + lat; frame 5 (exposed 0.05–0.055 s) arrived at 0.05705 s < 0.0575 s, the newest
    n, t0, _ = t.next_exposure(now_s=0.0575, world_t_s=0.005)
    assert n == 5 and t0 == pytest.approx(0.05)
    assert t.dropped_frames == 4


def test_exposure_in_the_past_is_skipped_for_the_next_whole_frame() -> None:
    t = _timing()
    t.start(0.0)
    # world already at 0.023 s (a host late within a frame): frame 2 would start at 0.02 s,
    # partly in the past, so frame 3 is exposed (not counted as dropped)
    n, t0, _ = t.next_exposure(now_s=0.0, world_t_s=0.023)
    assert n == 3 and t0 == pytest.approx(0.03) and t.dropped_frames == 0


def test_roi_and_exposure_are_checked() -> None:
    t = _timing()
    with pytest.raises(ValueError, match="inside"):
        t.set_roi(1150, 0, 100, 100)
    with pytest.raises(ValueError, match="reads out"):
        t.set_roi(0, 0, 100, 1000)  # 1000 rows × 20 µs = 20 ms > 10 ms frame
    with pytest.raises(ValueError, match="exposure_s"):
        t.set_exposure(0.02)
    t.start(0.0)
    t.set_exposure(0.004, 0.008)
    assert not t.running and (t.exposure_s, t.frame_s) == (0.004, 0.008)
    with pytest.raises(RuntimeError):
        t.next_exposure(0.0, 0.0)


def _packed(n_beads: int, chain_lengths: list[int]) -> Packed:
    p = Packed()
    p.bead_idx = list(range(n_beads))
    p.chain_idx = list(range(n_beads, n_beads + len(chain_lengths)))
    p.chain_start = np.cumsum([0, *chain_lengths]).astype(np.int64)
    p.max_chain_beads = max(chain_lengths, default=0)
    n = n_beads + len(chain_lengths)
    p.ids = np.arange(n, dtype=np.int64)
    p.kind = np.array(["bead"] * n_beads + ["dna"] * len(chain_lengths), dtype=object)
    p.preset = p.kind.copy()
    p.broken = np.zeros(n, dtype=bool)
    return p


def test_scene_of_beads_maps_every_sample_and_averages_the_truth() -> None:
    rng = np.random.default_rng(3)
    k, nb = 4, 3
    samples = rng.normal(0.0, 5.0, (k, nb, 2))
    pm = PixelMap(ox_um=1.0, oy_um=-2.0, pixel_um=0.2, half_w_px=600.0, half_h_px=500.0,
                  roi_x0_px=550.0, roi_y0_px=440.0)
    photons = np.array([400.0, 800.0, 1200.0])
    sc = exposure_scene(_packed(nb, []), samples, np.zeros((k, 0, 2)), photons, pm,
                        stagnation_um=(0.5, 0.25), mean_voltages_V=(10.0, 12.0))
    col = (samples[..., 0] - 1.0) / 0.2 + 600.0 - 550.0
    row = (samples[..., 1] + 2.0) / 0.2 + 500.0 - 440.0
    np.testing.assert_allclose(sc.emitters_xy_px, np.stack([col, row], -1).reshape(-1, 2),
                               rtol=0, atol=1e-9)
    np.testing.assert_array_equal(sc.photons, np.tile(photons / k, k))
    np.testing.assert_allclose(sc.truth.x_um, samples[..., 0].mean(0) - 0.5, atol=1e-12)
    np.testing.assert_allclose(sc.truth.y_um, samples[..., 1].mean(0) - 0.25, atol=1e-12)
    assert (sc.truth.v1_V, sc.truth.v2_V) == (10.0, 12.0)
    np.testing.assert_array_equal(sc.truth.extension_um, 0.0)


def test_scene_chain_truth_kernel_equals_numpy_bit_for_bit() -> None:
    """The numba truth of chains (≤ 128 beads) reproduces NumPy's pairwise-summed means and
    max − min bit for bit (so the fast path and the long-chain path agree)."""
    rng = np.random.default_rng(4)
    lengths = [3, 31, 8, 128, 17]
    k = 8
    chain = rng.normal(0.0, 20.0, (k, sum(lengths), 2))
    p = _packed(1, lengths)
    bead = rng.normal(0.0, 1.0, (k, 1, 2))
    pm = PixelMap(0.0, 0.0, 0.2, 600.0, 600.0, 300.0, 300.0)
    photons = np.full(1 + len(lengths), 1000.0)
    sc = exposure_scene(p, bead, chain, photons, pm, (0.0, 0.0), (0.0, 0.0))
    n = 1 + len(lengths)
    tx, ty, text = np.zeros(n), np.zeros(n), np.zeros(n)
    _chain_truth_numpy(chain, p.chain_start, 1, tx, ty, text)
    assert sc.truth.x_um[1:].tobytes() == tx[1:].tobytes()
    assert sc.truth.y_um[1:].tobytes() == ty[1:].tobytes()
    assert sc.truth.extension_um[1:].tobytes() == text[1:].tobytes()
    st = p.chain_start
    ext = np.mean([[np.ptp(chain[s, st[j]:st[j + 1], 0]) for j in range(len(lengths))]
                   for s in range(k)], axis=0)
    np.testing.assert_allclose(sc.truth.extension_um[1:], ext, rtol=1e-12)
    # per sample: the bead's emitter first, then the chains'
    assert sc.emitters_xy_px.shape[0] == sc.photons.shape[0]
    assert sc.photons[:1].tolist() == [1000.0 / k]
    np.testing.assert_allclose(sc.photons.sum(), photons.sum(), rtol=1e-12)


def test_scene_refuses_non_finite_chain_positions() -> None:
    chain = np.zeros((2, 3, 2))
    chain[1, 2, 0] = np.nan
    with pytest.raises(ValueError, match="non-finite"):
        exposure_scene(_packed(0, [3]), np.zeros((2, 0, 2)), chain, np.ones(1),
                       PixelMap(0.0, 0.0, 0.2, 600.0, 600.0, 0.0, 0.0), (0.0, 0.0), (0.0, 0.0))
