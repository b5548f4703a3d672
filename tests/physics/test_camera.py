"""Tests of the sCMOS sensor model: photon transfer, clipping, hot pixels, timing, validation."""

from __future__ import annotations

import dataclasses
import math

import numpy as np
import pytest

from ekstretch.physics import camera
from ekstretch.physics.camera import SensorModel

CLEAN = SensorModel(hot_pixel_fraction=0.0)  # no hot pixels: every pixel follows the model
EXPOSURE_S = 0.037


def _frames(sensor: SensorModel, n_frames: int, seed: int, **kwargs) -> np.ndarray:
    rng = np.random.default_rng(seed)
    expected = kwargs.pop("expected")
    return np.stack(
        [camera.expose(expected, sensor, EXPOSURE_S, rng, **kwargs) for _ in range(n_frames)]
    ).astype(np.float64)


@pytest.mark.parametrize("photons", [0.0, 2.0, 20.0, 300.0, 5000.0])
@pytest.mark.parametrize("path", ["signal", "background"])
def test_photon_transfer_mean_and_variance(photons: float, path: str) -> None:
    """Flat fields (or dark frames) follow mean = offset + e/g, var = (e + σr²)/g² + 1/12.

    ``signal`` puts the light in the expected image (explicit per-pixel draws); ``background``
    passes it as uniform background (tabulated path). Both must follow the same model.
    """
    shape = (128, 128)
    if path == "signal":
        kwargs = {"expected": np.full(shape, photons)}
    else:
        kwargs = {"expected": np.zeros(shape), "background_photons_per_px": photons}
    frames = _frames(CLEAN, 8, seed=int(photons) + (path == "signal"), **kwargs)
    mean_model, var_model = camera.photon_transfer_expectation(photons, CLEAN, EXPOSURE_S)
    n = frames.size
    # mean within 5 standard errors; variance within 2 % (≈ 5 standard errors at n = 131k)
    assert abs(frames.mean() - mean_model) < 5 * math.sqrt(var_model / n)
    assert frames.var() == pytest.approx(var_model, rel=0.02)


def test_dark_frame_is_read_noise_and_quantisation() -> None:
    frames = _frames(CLEAN, 8, seed=11, expected=np.zeros((128, 128)))
    g = CLEAN.gain_e_per_adu
    dark_e = CLEAN.dark_current_e_per_px_per_s * EXPOSURE_S
    assert frames.var() == pytest.approx((CLEAN.read_noise_e**2 + dark_e) / g**2 + 1 / 12, rel=0.02)
    assert frames.mean() == pytest.approx(CLEAN.offset_adu + dark_e / g, abs=0.02)


def test_tabulated_and_explicit_paths_have_the_same_distribution() -> None:
    """A vanishing signal forces the explicit path; the histograms must agree with the table."""
    shape = (256, 256)
    bg = 3.0
    rng = np.random.default_rng(5)
    table = camera.expose(np.zeros(shape), CLEAN, EXPOSURE_S, rng, bg).ravel()
    explicit = camera.expose(np.full(shape, 1e-300), CLEAN, EXPOSURE_S, rng, bg).ravel()
    lo = int(min(table.min(), explicit.min()))
    hi = int(max(table.max(), explicit.max()))
    edges = np.arange(lo, hi + 2) - 0.5
    cdf_t = np.cumsum(np.histogram(table, edges)[0]) / table.size
    cdf_e = np.cumsum(np.histogram(explicit, edges)[0]) / explicit.size
    # two-sample Kolmogorov–Smirnov: critical value at α = 1e-3 is 1.95·√(2/n) ≈ 0.0076
    assert np.abs(cdf_t - cdf_e).max() < 0.0076
    # and the table matches the analytic model
    first, cdf, _ = camera._background_table(
        CLEAN.qe * bg + CLEAN.dark_current_e_per_px_per_s * EXPOSURE_S,
        CLEAN.full_well_e, CLEAN.read_noise_e, CLEAN.gain_e_per_adu, CLEAN.offset_adu,
        CLEAN.max_adu,
    )  # fmt: skip
    pmf = np.diff(np.concatenate([[0.0], cdf]))
    codes = first + np.arange(len(pmf))
    mean_model, var_model = camera.photon_transfer_expectation(bg, CLEAN, EXPOSURE_S)
    mean_table = float(pmf @ codes)
    assert mean_table == pytest.approx(mean_model, abs=1e-3)
    # exact quantisation differs from the 1/12 approximation by < 1e-3 ADU² here
    assert float(pmf @ (codes - mean_table) ** 2) == pytest.approx(var_model, abs=2e-3)


def test_full_well_saturation() -> None:
    frame = camera.expose(np.full((64, 64), 1e6), CLEAN, EXPOSURE_S, np.random.default_rng(2))
    g = CLEAN.gain_e_per_adu
    # electrons clip at full well, read noise is still added after the clip
    assert frame.mean() == pytest.approx(CLEAN.offset_adu + CLEAN.full_well_e / g, abs=0.05)
    assert frame.astype(float).var() == pytest.approx(
        (CLEAN.read_noise_e / g) ** 2 + 1 / 12, rel=0.1
    )
    # the same clip on the tabulated (uniform background) path
    bg = camera.expose(np.zeros((64, 64)), CLEAN, EXPOSURE_S, np.random.default_rng(2), 1e6)
    assert bg.mean() == pytest.approx(frame.mean(), abs=0.1)


def test_adc_clipping_at_both_ends() -> None:
    rng = np.random.default_rng(3)
    # gain 1 e-/ADU: full well (80 000 e-) + offset is beyond the 16-bit range
    unity = dataclasses.replace(CLEAN, gain_e_per_adu=1.0)
    frame = camera.expose(np.full((32, 32), 1e6), unity, EXPOSURE_S, rng)
    assert frame.dtype == np.uint16 and np.all(frame == 65535)
    twelve = dataclasses.replace(CLEAN, bit_depth=12)
    frame = camera.expose(np.full((32, 32), 1e5), twelve, EXPOSURE_S, rng)
    assert np.all(frame == 4095)
    frame = camera.expose(np.zeros((32, 32)), twelve, EXPOSURE_S, rng, 1e5)
    assert np.all(frame == 4095)
    # no offset: half of a dark frame's read noise would be negative and is clipped at 0
    no_offset = dataclasses.replace(CLEAN, offset_adu=0.0, dark_current_e_per_px_per_s=0.0)
    frame = camera.expose(np.zeros((128, 128)), no_offset, EXPOSURE_S, rng)
    assert frame.min() == 0
    # P(code 0) = P(read noise < 0.5 ADU) = Φ(0.5·g/σ)
    p0 = 0.5 * math.erfc(-0.5 * 1.25 / 1.8 / math.sqrt(2))
    assert np.mean(frame == 0) == pytest.approx(p0, abs=0.01)


def test_hot_pixels_stay_on_the_same_sensor_pixels_whatever_the_roi() -> None:
    sensor = SensorModel(
        hot_pixel_fraction=2e-3, hot_pixel_e_per_s=5000.0, sensor_shape=(300, 400)
    )
    index, rate = camera.hot_pixel_map(sensor)
    assert len(index) == round(2e-3 * 300 * 400)
    assert np.all(np.diff(index) > 0) and np.all(rate >= 0)
    rng = np.random.default_rng(4)

    def bright(x0: int, y0: int, ny: int, nx: int) -> set[tuple[int, int]]:
        frame = camera.expose(
            np.zeros((ny, nx)), sensor, 1.0, rng, roi_origin=(x0, y0)
        )  # 1 s: hot pixels collect ~5000 e-, normal ones ~0.55 e-
        rows, cols = np.nonzero(frame > sensor.offset_adu + 50)
        return {(int(r) + y0, int(c) + x0) for r, c in zip(rows, cols, strict=True)}

    hot = set(zip(*(v.tolist() for v in np.divmod(index, 400)), strict=True))
    # clearly hot: mean excess ≥ 200 ADU, far above the 50 ADU threshold (Poisson σ ≈ 13 ADU)
    clear = set(zip(*(v.tolist() for v in np.divmod(index[rate / 1.25 > 200], 400)), strict=True))
    for x0, y0, ny, nx in [(0, 0, 300, 400), (37, 81, 120, 150), (250, 10, 64, 128)]:
        roi = bright(x0, y0, ny, nx)
        clear_inside = {(r, c) for r, c in clear if y0 <= r < y0 + ny and x0 <= c < x0 + nx}
        assert len(clear_inside) > 3
        assert clear_inside <= roi <= hot  # same physical pixels, and only hot ones
    # a different pattern seed moves them
    other = camera.hot_pixel_map(dataclasses.replace(sensor, seed_pattern=96))[0]
    assert len(np.intersect1d(index, other)) < 0.05 * len(index)


def test_reproducible_for_a_seed() -> None:
    expected = np.zeros((100, 120))
    expected[40:60, 50:70] = 250.0
    a = camera.expose(expected, SensorModel(), 0.02, np.random.default_rng(42), 4.0)
    b = camera.expose(expected, SensorModel(), 0.02, np.random.default_rng(42), 4.0)
    c = camera.expose(expected, SensorModel(), 0.02, np.random.default_rng(43), 4.0)
    np.testing.assert_array_equal(a, b)
    assert np.any(a != c)
    # consecutive frames from one generator differ; out is filled in place
    rng = np.random.default_rng(42)
    buf = np.empty((100, 120), np.uint16)
    first = camera.expose(expected, SensorModel(), 0.02, rng, 4.0, out=buf).copy()
    np.testing.assert_array_equal(first, a)
    second = camera.expose(expected, SensorModel(), 0.02, rng, 4.0, out=buf)
    assert second is buf and np.any(second != first)


def test_signal_raises_the_frame_where_the_light_is() -> None:
    expected = np.zeros((50, 50))
    expected[20:30, 10:15] = 400.0
    frame = camera.expose(expected, CLEAN, EXPOSURE_S, np.random.default_rng(9)).astype(float)
    mean_lit, _ = camera.photon_transfer_expectation(400.0, CLEAN, EXPOSURE_S)
    assert frame[20:30, 10:15].mean() == pytest.approx(mean_lit, rel=0.02)
    assert frame[:20].mean() == pytest.approx(CLEAN.offset_adu, abs=0.3)


def test_photon_transfer_expectation_formula() -> None:
    s = SensorModel(qe=0.8, read_noise_e=2.0, gain_e_per_adu=0.5, offset_adu=50.0,
                    dark_current_e_per_px_per_s=10.0)  # fmt: skip
    mean, var = camera.photon_transfer_expectation(100.0, s, 0.1)
    e = 0.8 * 100.0 + 10.0 * 0.1
    assert mean == pytest.approx(50.0 + e / 0.5)
    assert var == pytest.approx(e / 0.25 + 4.0 / 0.25 + 1 / 12)
    means, variances = camera.photon_transfer_expectation(np.array([0.0, 100.0]), s, 0.1)
    assert means.shape == (2,) and variances[1] == pytest.approx(var)


@pytest.mark.parametrize(
    ("field", "value", "allowed"),
    [
        ("qe", 1.5, "in \\(0, 1\\]"),
        ("qe", 0.0, "in \\(0, 1\\]"),
        ("read_noise_e", -1.0, ">= 0"),
        ("gain_e_per_adu", 0.0, "> 0"),
        ("bit_depth", 17, "1..16"),
        ("bit_depth", 12.0, "integer"),
        ("offset_adu", 70000.0, "for this bit_depth"),
        ("full_well_e", math.inf, "finite"),
        ("dark_current_e_per_px_per_s", -0.1, ">= 0"),
        ("hot_pixel_fraction", 1.2, "in \\[0, 1\\]"),
        ("hot_pixel_e_per_s", -5.0, ">= 0"),
        ("seed_pattern", -1, "non-negative integer"),
        ("sensor_shape", (0, 10), "positive integers"),
    ],
)
def test_sensor_validation(field: str, value: object, allowed: str) -> None:
    with pytest.raises(ValueError, match=f"SensorModel.{field} = .*{allowed}"):
        SensorModel(**{field: value})


def test_expose_validation() -> None:
    rng = np.random.default_rng(0)
    s = SensorModel(sensor_shape=(100, 100))
    with pytest.raises(ValueError, match="does not fit"):
        camera.expose(np.zeros((50, 50)), s, 0.01, rng, roi_origin=(60, 0))
    with pytest.raises(ValueError, match="2-D"):
        camera.expose(np.zeros(50), s, 0.01, rng)
    bad = np.zeros((10, 10))
    bad[3, 7] = -1.0
    with pytest.raises(ValueError, match=r"\(row, column\) = \(3, 7\)"):
        camera.expose(bad, s, 0.01, rng)
    bad[3, 7] = np.nan
    with pytest.raises(ValueError, match="finite"):
        camera.expose(bad, s, 0.01, rng)
    with pytest.raises(ValueError, match="exposure_s"):
        camera.expose(np.zeros((10, 10)), s, -0.01, rng)
    with pytest.raises(ValueError, match="background"):
        camera.expose(np.zeros((10, 10)), s, 0.01, rng, background_photons_per_px=-1.0)
    with pytest.raises(ValueError, match="out"):
        camera.expose(np.zeros((10, 10)), s, 0.01, rng, out=np.empty((10, 10), np.int32))


# --------------------------------------------------------------------------------------------
# Timing


def test_readout_time_scales_with_rows() -> None:
    assert camera.readout_time_s(1200) == pytest.approx(1 / 41, rel=1e-12)  # Prime 95B, 16 bit
    assert camera.readout_time_s(600) == pytest.approx(0.5 * camera.readout_time_s(1200))
    assert camera.readout_time_s(10, line_time_us=5.0) == pytest.approx(50e-6)
    with pytest.raises(ValueError, match="n_rows"):
        camera.readout_time_s(0)
    with pytest.raises(ValueError, match="line_time_us"):
        camera.readout_time_s(10, line_time_us=0.0)


def test_frame_timing() -> None:
    readout = camera.readout_time_s(600)
    t = camera.frame_timing(0.030, 0.037, readout, 0.001)
    assert t.latency_asap_s == pytest.approx(readout + 0.001)
    assert t.age_at_arrival_s == pytest.approx(0.015 + readout + 0.001)
    assert t.dead_time_s == pytest.approx(0.007)
    assert t.fps == pytest.approx(1 / 0.037)
    with pytest.raises(ValueError, match="exceeds frame_s"):
        camera.frame_timing(0.040, 0.037, readout)
    with pytest.raises(ValueError, match="shorter than the ROI readout"):
        camera.frame_timing(0.010, 0.010, readout)
    with pytest.raises(ValueError, match="exposure_s must be > 0"):
        camera.frame_timing(0.0, 0.037, readout)
    with pytest.raises(ValueError, match="transfer_s"):
        camera.frame_timing(0.01, 0.037, readout, -1.0)
    with pytest.raises(dataclasses.FrozenInstanceError):
        t.frame_s = 1.0  # type: ignore[misc]
