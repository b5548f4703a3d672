"""The simulated microscope: camera statistics, rendering, dynamics, timing, voltages, inflow.

Every test is seeded and uses a 128×128 ROI (or no imaging) so the file runs in seconds.
Settings that a test depends on are set explicitly, so that tuning the defaults does not
silently change what is tested.
"""

from __future__ import annotations

import numpy as np
import pytest

from ekstretch.config import load_settings
from ekstretch.physics import camera
from ekstretch.physics.microscope import SimulatedMicroscope

ROI = 128
FRAME_S = 0.035


def _mic(
    preset: str = "bead190",
    seed: int = 1,
    inflow: bool = False,
    exposure_s: float = FRAME_S,
    frame_s: float = FRAME_S,
    roi: int | None = ROI,
    bleach_rate: float | None = None,
    **fields,
) -> SimulatedMicroscope:
    """A twin without prefill; ``fields`` are ``section__name=value`` overrides."""
    optics = {"background_photons_per_px_per_s": 200.0}
    if bleach_rate is not None:
        optics["photobleach_rate_per_s"] = bleach_rate
    over = {
        "timing": {"frame_s": frame_s, "exposure_s": exposure_s, "blur_samples": 8},
        "device": {"optics": optics},
    }
    for key, value in fields.items():
        section, name = key.split("__")
        over.setdefault(section, {})[name] = value
    s = load_settings(preset, overrides=over)
    mic = SimulatedMicroscope(s, seed=seed, inflow=inflow, prefill=False)
    if roi is not None:
        # centred on the true stagnation point
        c, r = mic.stagnation_px
        mic.set_roi(int(c) - roi // 2, int(r) - roi // 2, roi, roi)
    return mic


def _still_bead(**kw) -> SimulatedMicroscope:
    """A microscope whose beads barely diffuse (D = 1e-8 µm²/s)."""
    return _mic(object__diffusion_um2_per_s=1e-8, **kw)


def _bg_expectation(mic: SimulatedMicroscope) -> tuple[float, float]:
    bg = mic.settings.device.optics.background_photons_per_px_per_s * mic.exposure_s
    return camera.photon_transfer_expectation(bg, mic.sensor, mic.exposure_s)


def _not_hot_mask(mic: SimulatedMicroscope) -> np.ndarray:
    x0, y0, w, h = mic.roi
    flat, _ = camera.hot_pixel_map(mic.sensor)
    rows, cols = np.divmod(flat, mic.sensor_shape[1])
    mask = np.ones((h, w), dtype=bool)
    inside = (rows >= y0) & (rows < y0 + h) & (cols >= x0) & (cols < x0 + w)
    mask[rows[inside] - y0, cols[inside] - x0] = False
    return mask


def _truth_roi_px(mic: SimulatedMicroscope, fr, k: int = 0) -> tuple[float, float]:
    sx, sy = mic.stagnation_um
    col, row = mic.device_to_sensor_px(fr.truth.x_um[k] + sx, fr.truth.y_um[k] + sy)
    return float(col) - fr.roi[0], float(row) - fr.roi[1]


def _spot(img: np.ndarray, c: float, r: float, bg: float, half: int = 8):
    """Background-subtracted total, centroid (pixel centres at i + 0.5) and S/N of a spot."""
    ic, ir = int(c), int(r)
    win = img[ir - half : ir + half + 1, ic - half : ic + half + 1].astype(float) - bg
    yy, xx = np.mgrid[ir - half : ir + half + 1, ic - half : ic + half + 1] + 0.5
    tot = win.sum()
    return tot, (win * xx).sum() / tot, (win * yy).sum() / tot


# ------------------------------------------------------------------ camera and rendering


def test_photon_transfer_on_empty_frames() -> None:
    mic = _mic()
    ok = _not_hot_mask(mic)
    frames = np.stack([mic.next_frame().image for _ in range(5)]).astype(float)
    values = frames[:, ok]
    mean, var = _bg_expectation(mic)
    off = mic.sensor.offset_adu
    assert values.mean() - off == pytest.approx(mean - off, rel=0.02)
    assert values.var() == pytest.approx(var, rel=0.03)
    # the noise is per pixel, not a fixed pattern: frames are uncorrelated
    d = frames[1] - frames[0]
    assert d[ok].var() == pytest.approx(2 * var, rel=0.05)


def test_bead_total_intensity_and_centroid() -> None:
    mic = _mic(seed=4)
    mic.add_object(0.0, 0.0)
    sens = mic.sensor
    bg_mean, bg_var = _bg_expectation(mic)
    expected = (
        mic.settings.object.photons_per_s * mic.exposure_s * sens.qe / sens.gain_e_per_adu
    )
    totals, errors = [], []
    for _ in range(20):
        fr = mic.next_frame()
        c, r = _truth_roi_px(mic, fr)
        tot, cx, cy = _spot(fr.image, c, r, bg_mean)
        noise = np.sqrt(17 * 17 * bg_var + tot / sens.gain_e_per_adu)
        assert tot / noise >= 10
        totals.append(tot)
        errors.append((cx - c, cy - r))
    assert np.mean(totals) == pytest.approx(expected, rel=0.02)
    assert np.abs(errors).max() < 0.1


def test_bead_is_imaged_where_the_truth_says() -> None:
    """Sensor mapping: a bead 5 µm right and 3 µm up of the stagnation point is imaged at
    (+5/pixel, +3/pixel) px from it (x = columns, y = rows)."""
    mic = _still_bead()
    mic.add_object(5.0, 3.0)
    fr = mic.next_frame()
    bg, _ = _bg_expectation(mic)
    c0, r0 = mic.stagnation_px
    c, r = c0 - fr.roi[0] + 5.0 / mic.pixel_um, r0 - fr.roi[1] + 3.0 / mic.pixel_um
    _, cx, cy = _spot(fr.image, c, r, bg)
    assert cx == pytest.approx(c, abs=0.1) and cy == pytest.approx(r, abs=0.1)
    assert fr.truth.x_um[0] == pytest.approx(5.0, abs=1e-3)
    assert fr.truth.y_um[0] == pytest.approx(3.0, abs=1e-3)


def test_photobleaching_reduces_brightness_with_illumination_only() -> None:
    rate = 2.0
    mic = _still_bead(bleach_rate=rate)
    mic.add_object(0.0, 0.0)
    bg, _ = _bg_expectation(mic)

    def totals(n: int) -> list[float]:
        out = []
        for _ in range(n):
            fr = mic.next_frame()
            out.append(_spot(fr.image, *_truth_roi_px(mic, fr), bg)[0])
        return out

    before = totals(12)
    # a second without imaging: the LED is off, nothing bleaches (else a factor e^-2 more)
    mic.stop_sequence()
    mic.advance_to(mic.clock.now() + 1.0)
    after = totals(6)
    logs = np.log(before + after)
    n = np.arange(logs.size)  # frames of illumination so far
    slope, icpt = np.polyfit(n, logs, 1)
    assert -slope / mic.exposure_s == pytest.approx(rate, rel=0.05)
    assert np.mean(logs[12:] - (slope * n[12:] + icpt)) == pytest.approx(0.0, abs=0.03)
    assert before[0] / before[-1] > 1.9


def test_no_bleaching_at_zero_rate() -> None:
    mic = _still_bead(bleach_rate=0.0)
    mic.add_object(0.0, 0.0)
    bg, _ = _bg_expectation(mic)
    totals = []
    for _ in range(10):
        fr = mic.next_frame()
        totals.append(_spot(fr.image, *_truth_roi_px(mic, fr), bg)[0])
    assert abs(np.polyfit(np.arange(10), np.log(totals), 1)[0]) < 0.003


# ------------------------------------------------------------------ dynamics


def _blurred_msd_factor(frame_s: float, exposure_s: float, k: int) -> float:
    """E[(X̄₁ − X̄₀)²]/(2D) for exposure averages over k midpoint samples, lag one frame."""
    a = (np.arange(k) + 0.5) * exposure_s / k
    t = np.concatenate([a, a + frame_s])
    w = np.concatenate([-np.ones(k), np.ones(k)]) / k
    return float(w @ np.minimum.outer(t, t) @ w)


def test_free_bead_diffusion_coefficient_from_truth() -> None:
    mic = _mic(roi=64, seed=8)
    for i in range(24):
        mic.add_object(3.0 * (i % 6) - 7.5, 3.0 * (i // 6) - 4.5)
    xs, ys = [], []
    for _ in range(300):
        fr = mic.next_frame()
        xs.append(fr.truth.x_um)
        ys.append(fr.truth.y_um)
    dx = np.diff(np.array(xs), axis=0)
    dy = np.diff(np.array(ys), axis=0)
    c = _blurred_msd_factor(mic.frame_s, mic.exposure_s, 8)
    d_est = 0.5 * (np.mean(dx**2) + np.mean(dy**2)) / (2 * c)
    assert d_est == pytest.approx(mic.settings.object.diffusion_um2_per_s, rel=0.05)
    # no drift with the field off
    assert abs(np.mean(dx)) < 4 * np.sqrt(2 * 2.0 * FRAME_S / dx.size)


def test_ensemble_mean_grows_with_the_strain_rate() -> None:
    vs = 100.0
    mic = _mic(roi=64, seed=12)
    rate = (
        mic.field_coefficients.strain_rate_per_V
        * abs(mic.settings.object.mobility_um2_per_V_s)
        * vs
    )
    x0 = 15.0
    for _ in range(60):
        mic.add_object(x0, 0.0)
    mic.write_voltages(vs, vs)
    t, mx, my = [], [], []
    for _ in range(23):
        fr = mic.next_frame()
        t.append(0.5 * (fr.t_start_s + fr.t_end_s))
        mx.append(fr.truth.x_um.mean())
        my.append(fr.truth.y_um.mean())
    slope = np.polyfit(t, np.log(mx), 1)[0]
    assert mx[-1] > 3 * x0
    assert slope == pytest.approx(rate, rel=0.05)
    # compressional along y: the mean stays on the axis
    assert np.abs(my).max() < 1.0


def test_voltage_written_mid_exposure_acts_from_then() -> None:
    mic = _still_bead()
    mic.add_object(0.0, 0.0)
    mic.start_sequence()
    t0 = mic.clock.now()
    mic.clock.advance(0.25 * mic.exposure_s)
    mic.write_voltages(40.0, 0.0)
    fr = mic.next_frame()
    assert fr.t_start_s == pytest.approx(t0)
    ramp = 40.0 / (2 * mic.amplifier.slew_rate_V_per_us * 1e6)
    assert fr.truth.v1_V == pytest.approx(40.0 * (0.75 - ramp / mic.exposure_s), rel=1e-9)
    assert fr.truth.v2_V == 0.0
    # the bead drifts only after the write: average of the 8 midpoint samples
    u = -mic.field_coefficients.drift_per_V * abs(mic.settings.object.mobility_um2_per_V_s) * 20
    tk = (np.arange(8) + 0.5) / 8 * mic.exposure_s
    expected_x = np.mean(u * np.clip(tk - 0.25 * mic.exposure_s, 0, None))
    assert fr.truth.x_um[0] == pytest.approx(expected_x, rel=0.02)
    # the next frame sees the new voltage throughout
    fr2 = mic.next_frame()
    assert fr2.truth.v1_V == 40.0


def test_same_seed_same_run_and_different_seed_differs() -> None:
    def run(seed: int):
        mic = _mic(seed=seed)
        mic.add_object(1.0, -1.0)
        mic.add_object(-2.0, 0.5)
        out = []
        for i in range(6):
            mic.write_voltages(20.0 + i, 20.0 - i)
            fr = mic.next_frame()
            out.append((fr.image.copy(), fr.truth.x_um.copy(), fr.truth.y_um.copy()))
        return out

    a, b, c = run(5), run(5), run(6)
    for (ia, xa, ya), (ib, xb, yb) in zip(a, b, strict=True):
        np.testing.assert_array_equal(ia, ib)
        np.testing.assert_array_equal(xa, xb)
        np.testing.assert_array_equal(ya, yb)
    assert not np.array_equal(a[-1][0], c[-1][0])
    assert not np.array_equal(a[-1][1], c[-1][1])


# ------------------------------------------------------------------ timing


def test_frame_timing_and_latency() -> None:
    mic = _mic(exposure_s=0.02, frame_s=FRAME_S)
    cam = mic.settings.device.camera
    frames = [mic.next_frame() for _ in range(5)]
    lat = cam.readout_s(ROI) + cam.transfer_s(ROI * ROI)
    assert lat == pytest.approx(ROI * 20e-6 + 2 * ROI * ROI / 400e6)
    for i, fr in enumerate(frames):
        assert fr.frame_number == i
        assert fr.t_start_s == pytest.approx(i * FRAME_S)
        assert fr.t_end_s - fr.t_start_s == pytest.approx(0.02)
        assert fr.t_available_s == pytest.approx(fr.t_end_s + lat, abs=1e-12)
        assert fr.image.shape == (ROI, ROI) and fr.image.dtype == np.uint16
    assert mic.clock.now() == pytest.approx(frames[-1].t_available_s)
    assert mic.dropped_frames == 0 and mic.frames_delivered == 5


def test_dropped_frames_when_the_host_is_late() -> None:
    mic = _mic()
    first = mic.next_frame()
    mic.clock.advance(5 * FRAME_S)  # the host was busy for five frame periods
    fr = mic.next_frame()
    # frames 1-4 became available and were superseded before the host asked: dropped
    assert mic.dropped_frames == 4
    assert fr.frame_number == first.frame_number + 5
    assert fr.t_start_s == pytest.approx(first.t_start_s + 5 * FRAME_S)
    assert fr.t_available_s <= mic.clock.now() + 1e-12
    nxt = mic.next_frame()
    assert nxt.frame_number == fr.frame_number + 1 and mic.dropped_frames == 4


# ------------------------------------------------------------------ sample inflow


def test_no_inflow_without_field() -> None:
    mic = _mic(inflow=True, roi=None, sample__concentration_pM=1.0)
    mic.advance_to(20.0)
    assert len(mic.objects) == 0


def test_inflow_arrival_count_matches_poisson_rate() -> None:
    mic = _mic(inflow=True, roi=None, sample__concentration_pM=0.2, sample__max_objects=1000)
    mu = abs(mic.settings.object.mobility_um2_per_V_s)
    rates, _ = mic.inlets.rates_per_s(50.0, 50.0, mu, mic.density_per_um3)
    mic.write_voltages(50.0, 50.0)
    duration = 30.0
    seen: set[int] = set()
    t = 0.0
    while t < duration:
        t += 0.25
        mic.advance_to(t)
        seen.update(mic.objects)
    expected = rates.sum() * duration
    assert expected > 100
    n = max(seen) + 1  # ids are handed out in order of arrival
    assert len(seen) == n  # every arrival lived long enough to be seen
    assert abs(n - expected) < 4 * np.sqrt(expected)
    ys = np.array([o.pos[0, 1] for o in mic.objects.values()])
    assert np.abs(ys).max() <= 140.0 + 1e-9  # entered at the inlets, then moved inwards


@pytest.mark.parametrize("preset", ["bead190", "lambda"])
def test_objects_leave_beyond_the_removal_radius(preset) -> None:
    mic = _mic(roi=None, object__diffusion_um2_per_s=1e-8)
    keep = mic.add_object(215.0, 0.0, preset=preset, relative_to_stagnation=False)
    gone = mic.add_object(225.0, 0.0, preset=preset, relative_to_stagnation=False)
    diag = mic.add_object(160.0, -160.0, preset=preset, relative_to_stagnation=False)
    mic.advance_to(0.002)
    assert keep in mic.objects
    assert gone not in mic.objects and diag not in mic.objects


# ------------------------------------------------------------------ object bookkeeping


def test_adding_an_object_leaves_the_others_where_they_are() -> None:
    """Regression: add_object used to rebuild the packed state from stale positions, sending
    every other object back to where it was at the last repack."""
    mic = _still_bead()
    first = mic.add_object(0.0, 0.0)
    mic.write_voltages(40.0, 0.0)  # drift towards −x at ≈ 50 µm/s
    for _ in range(20):
        fr = mic.next_frame()
    x_before = fr.truth.x_um[0]
    assert x_before < -20.0
    # the object's own position is current (device coordinates)
    assert mic.objects[first].pos[0, 0] - mic.stagnation_um[0] < -20.0
    mic.add_object(5.0, 5.0)
    fr = mic.next_frame()
    k = int(np.flatnonzero(fr.truth.object_id == first)[0])
    assert fr.truth.x_um[k] < x_before  # kept drifting, did not jump back to 0
    assert fr.truth.x_um[k] == pytest.approx(x_before, abs=5.0)


def test_truth_lists_every_object_once_with_its_kind() -> None:
    mic = _mic(roi=None)
    a = mic.add_object(0.0, 0.0)
    b = mic.add_object(2.0, 0.0, preset="lambda")
    c = mic.add_object(-2.0, 0.0)
    fr = mic.next_frame()
    ids = list(fr.truth.object_id)
    assert sorted(ids) == sorted([a, b, c])
    kinds = dict(zip(ids, fr.truth.kind, strict=True))
    assert kinds[a] == kinds[c] == "bead" and kinds[b] == "dna"
    k = ids.index(b)
    assert fr.truth.extension_um[k] > 0.1  # a coil has a finite projected extent
    assert fr.truth.extension_um[ids.index(a)] == 0.0
    mic.remove_object(b)
    assert sorted(mic.next_frame().truth.object_id) == sorted([a, c])
