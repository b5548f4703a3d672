"""``ekstretch bench``: performance benchmarks (``bench tracker``: per-frame tracking time).

``bench tracker`` times threshold + cluster + centroid + extension for one frame of

* a 128×128 ROI holding a stretched DNA (≈ 15 µm, 500–600 px cluster),
* a 128×128 ROI holding a bead (≈ 30–40 px cluster),
* a 512×512 ROI holding the same DNA (cost should not depend on the ROI size),

with the numba tracker (:func:`ekstretch.tracking.measure.track_frame`, fixed threshold, the
background estimated per frame; and the live path, ``RoiTracker.update`` with its defaults),
against, in the same run, (i) the pure-Python transcription
(:func:`ekstretch.tracking.reference.reference_track_frame`) and (ii) scikit-learn's DBSCAN on
the bright-pixel coordinates (Chebyshev metric, eps = 2 px ⇔ 5×5 neighbourhood,
``min_samples = min_density + 1`` because DBSCAN counts the point itself). Frames are
realistic noisy synthetic images (Poisson shot noise, read noise, uint16), 16 noise
realisations cycled. numba is warmed up first (compile/cache load excluded).
"""

from __future__ import annotations

import json
import math
import time
from collections.abc import Callable
from typing import Any

import click
import numpy as np

PIXEL_UM = 0.183
NEIGHBORHOOD = 5
MIN_DENSITY = 6
_N_REALISATIONS = 16


# --------------------------------------------------------------------------------------------
# synthetic scenes (analytic PSF-blurred objects through a camera model)
# --------------------------------------------------------------------------------------------


def _segment(shape: tuple[int, int], p0, p1, sigma_px: float, photons_per_px: float):
    from scipy.special import erf

    rows, cols = np.indices(shape, dtype=np.float64)
    (x0, y0), (x1, y1) = p0, p1
    length = math.hypot(x1 - x0, y1 - y0)
    ux, uy = (x1 - x0) / length, (y1 - y0) / length
    t = (cols - x0) * ux + (rows - y0) * uy
    d = -(cols - x0) * uy + (rows - y0) * ux
    s = math.sqrt(2.0) * sigma_px
    along = 0.5 * (erf((length - t) / s) - erf(-t / s))
    across = np.exp(-0.5 * (d / sigma_px) ** 2) / (math.sqrt(2 * math.pi) * sigma_px)
    return photons_per_px * along * across


def _camera(photons: np.ndarray, rng: np.random.Generator) -> np.ndarray:
    counts = rng.poisson(photons + 20.0).astype(np.float64)  # 20 background photons/px
    adu = 100.0 + counts + rng.normal(0.0, 2.0, photons.shape)  # offset 100, read noise 2 ADU
    return np.clip(np.rint(adu), 0, 65535).astype(np.uint16)


def dna_frames(shape: tuple[int, int], rng: np.random.Generator, n: int) -> list[np.ndarray]:
    """``n`` noisy frames of a stretched DNA (80 px ≈ 14.6 µm along x, wiggly) at the centre.

    The molecule's shape is fixed (the same in every ROI size); only the noise uses ``rng``.
    """
    ny, nx = shape
    cx, cy = (nx - 1) / 2.0, (ny - 1) / 2.0
    xs = np.linspace(cx - 40.0, cx + 40.0, 20)
    ys = cy + np.random.default_rng(2024).normal(0.0, 0.8, xs.size)  # same shape in all ROIs
    photons = np.zeros(shape)
    for a, b in zip(
        zip(xs[:-1], ys[:-1], strict=True), zip(xs[1:], ys[1:], strict=True), strict=True
    ):
        photons += _segment(shape, a, b, 1.8, 600.0)
    return [_camera(photons, rng) for _ in range(n)]


def bead_frames(shape: tuple[int, int], rng: np.random.Generator, n: int) -> list[np.ndarray]:
    """``n`` noisy frames of a bead (Gaussian spot, sigma 1.3 px, 5000 photons) near the centre."""
    from scipy.special import erf

    ny, nx = shape
    x0, y0 = (nx - 1) / 2.0 + 0.3, (ny - 1) / 2.0 - 0.2
    s = math.sqrt(2.0) * 1.3
    px = np.diff(0.5 * erf((np.arange(nx + 1) - 0.5 - x0) / s))
    py = np.diff(0.5 * erf((np.arange(ny + 1) - 0.5 - y0) / s))
    photons = 5000.0 * np.outer(py, px)
    return [_camera(photons, rng) for _ in range(n)]


# --------------------------------------------------------------------------------------------
# trackers under test
# --------------------------------------------------------------------------------------------


def _dbscan_track(
    frame: np.ndarray,
    start_xy: tuple[float, float],
    threshold: float,
    background: float,
    dbscan: Any,
) -> int:
    """Threshold + DBSCAN + pick the cluster nearest the start + centroid + extension."""
    bright = frame > threshold
    coords = np.argwhere(bright)
    if len(coords) == 0:
        return 0
    labels = dbscan.fit(coords).labels_
    core = np.zeros(len(coords), dtype=bool)
    core[dbscan.core_sample_indices_] = True
    d2 = (coords[:, 1] - start_xy[0]) ** 2 + (coords[:, 0] - start_xy[1]) ** 2
    order = np.argsort(d2, kind="stable")
    cand = order[core[order]]
    if len(cand) == 0:
        return 0
    sel = (labels == labels[cand[0]]) & core
    pix = coords[sel]
    w = np.maximum(frame[pix[:, 0], pix[:, 1]].astype(np.float64) - background, 0.0)
    _ = (w @ pix[:, 1]) / w.sum(), (w @ pix[:, 0]) / w.sum()
    _ = pix[:, 1].max() - pix[:, 1].min() + 1, pix[:, 0].max() - pix[:, 0].min() + 1
    return int(sel.sum())


def _time_us(fn: Callable[[np.ndarray], Any], frames: list[np.ndarray], repeats: int) -> np.ndarray:
    out = np.empty(repeats)
    for i in range(repeats):
        f = frames[i % len(frames)]
        t0 = time.perf_counter()
        fn(f)
        out[i] = time.perf_counter() - t0
    return out * 1e6


def run_tracker_benchmark(
    repeats: int = 2000, slow_repeats: int = 30, seed: int = 0, include_dbscan: bool = True
) -> dict[str, Any]:
    """Run the tracker benchmark; return medians (µs), ratios and cluster sizes.

    Args:
        repeats: timed frames per scene for the numba tracker.
        slow_repeats: timed frames for the pure-Python and DBSCAN baselines.
        seed: random seed of the synthetic frames.
        include_dbscan: also time scikit-learn DBSCAN (needs scikit-learn).
    """
    from ekstretch.tracking.measure import track_frame
    from ekstretch.tracking.reference import reference_track_frame
    from ekstretch.tracking.roi import RoiTracker
    from ekstretch.tracking.threshold import auto_threshold, estimate_background

    dbscan = None
    if include_dbscan:
        try:
            from sklearn.cluster import DBSCAN
        except ImportError:
            raise click.ClickException(
                "the DBSCAN baseline needs scikit-learn: pip install 'ekstretch[bench]' "
                "(or pass --no-dbscan)"
            ) from None
        dbscan = DBSCAN(eps=2.0, min_samples=MIN_DENSITY + 1, metric="chebyshev")

    rng = np.random.default_rng(seed)
    scenes = {
        "dna": dna_frames((128, 128), rng, _N_REALISATIONS),
        "bead": bead_frames((128, 128), rng, _N_REALISATIONS),
        "dna_512": dna_frames((512, 512), rng, _N_REALISATIONS),
    }
    result: dict[str, Any] = {"repeats": repeats, "slow_repeats": slow_repeats, "seed": seed}
    for name, frames in scenes.items():
        ny, nx = frames[0].shape
        stag = ((nx - 1) / 2.0, (ny - 1) / 2.0)
        thr = auto_threshold(frames[0])

        def numba_fn(f: np.ndarray, stag=stag, thr=thr):
            return track_frame(f, stag, PIXEL_UM, thr, NEIGHBORHOOD, MIN_DENSITY)

        for f in frames:  # warm-up: numba compile / cache load, work arrays
            numba_fn(f)
        t = _time_us(numba_fn, frames, repeats)
        m = numba_fn(frames[0])
        result[f"{name}_median_us"] = float(np.median(t))
        result[f"{name}_p99_us"] = float(np.percentile(t, 99))
        result[f"{name}_n_pixels"] = m.n_pixels
        if name in ("dna", "bead"):
            # the live path: RoiTracker.update with its defaults (local automatic threshold on
            # the smoothed detection image, identity check); a fresh tracker per scene
            roi_tracker = RoiTracker(stag, PIXEL_UM, max_jump_um=None)

            def roi_fn(f: np.ndarray, t=roi_tracker):
                return t.update(f, (0, 0))

            for f in frames:
                roi_fn(f)
            result[f"roi_tracker_{name}_median_us"] = float(
                np.median(_time_us(roi_fn, frames, repeats))
            )
        if name == "dna":

            def auto_fn(f: np.ndarray, stag=stag):
                return track_frame(f, stag, PIXEL_UM, auto_threshold(f), NEIGHBORHOOD, MIN_DENSITY)

            auto_fn(frames[0])
            result["dna_auto_threshold_median_us"] = float(
                np.median(_time_us(auto_fn, frames, repeats))
            )
        if name == "dna_512":
            continue
        bg = estimate_background(frames[0], thr)

        def py_fn(f: np.ndarray, stag=stag, thr=thr, bg=bg):
            return reference_track_frame(f, stag, PIXEL_UM, thr, bg, NEIGHBORHOOD, MIN_DENSITY)

        ref = py_fn(frames[0])
        result[f"{name}_agrees_with_python"] = bool(ref["n_pixels"] == m.n_pixels)
        result[f"python_{name}_median_us"] = float(np.median(_time_us(py_fn, frames, slow_repeats)))
        if dbscan is not None:

            def db_fn(f: np.ndarray, stag=stag, thr=thr, bg=bg):
                return _dbscan_track(f, stag, thr, bg, dbscan)

            result[f"{name}_agrees_with_dbscan"] = bool(db_fn(frames[0]) == m.n_pixels)
            result[f"dbscan_{name}_median_us"] = float(
                np.median(_time_us(db_fn, frames, slow_repeats))
            )

    result["python_over_numba_dna"] = result["python_dna_median_us"] / result["dna_median_us"]
    result["python_over_numba_bead"] = result["python_bead_median_us"] / result["bead_median_us"]
    if dbscan is not None:
        result["dbscan_over_numba_dna"] = result["dbscan_dna_median_us"] / result["dna_median_us"]
        result["dbscan_over_numba_bead"] = (
            result["dbscan_bead_median_us"] / result["bead_median_us"]
        )
    result["dna_512_over_128"] = result["dna_512_median_us"] / result["dna_median_us"]
    return result


def format_table(r: dict[str, Any]) -> str:
    """Human-readable table of :func:`run_tracker_benchmark` results."""

    def cell(key: str) -> str:
        return f"{r[key]:>12.1f}" if key in r else f"{'-':>12}"

    def ratio(key: str) -> str:
        return f"{r[key]:>10.0f}x" if key in r else f"{'-':>11}"

    lines = [
        "per-frame tracking time, median µs (threshold + cluster + centroid + extension)",
        f"{'scene':<22}{'pixels':>7}{'numba':>12}{'python':>12}{'dbscan':>12}"
        f"{'py/numba':>11}{'db/numba':>11}",
    ]
    for name, label in (
        ("dna", "DNA 128x128"),
        ("bead", "bead 128x128"),
        ("dna_512", "DNA 512x512"),
    ):
        lines.append(
            f"{label:<22}{r[name + '_n_pixels']:>7d}{cell(name + '_median_us')}"
            f"{cell('python_' + name + '_median_us')}{cell('dbscan_' + name + '_median_us')}"
            f"{ratio('python_over_numba_' + name)}{ratio('dbscan_over_numba_' + name)}"
        )
    lines.append(
        f"DNA 128x128 with auto threshold per frame: "
        f"{r['dna_auto_threshold_median_us']:.1f} µs;  "
        f"512²/128² time ratio: {r['dna_512_over_128']:.2f}"
    )
    lines.append(
        f"RoiTracker.update, defaults (local threshold on the smoothed image, identity "
        f"check): DNA {r['roi_tracker_dna_median_us']:.1f} µs, "
        f"bead {r['roi_tracker_bead_median_us']:.1f} µs"
    )
    lines.append(
        f"(numba: {r['repeats']} frames per scene, 99th percentile DNA "
        f"{r['dna_p99_us']:.1f} µs; baselines: {r['slow_repeats']} frames)"
    )
    return "\n".join(lines)


@click.group("bench")
def bench() -> None:
    """Performance benchmarks."""


@bench.command("tracker")
@click.option(
    "--repeats",
    type=click.IntRange(min=10),
    default=2000,
    show_default=True,
    help="Timed frames per scene (numba tracker).",
)
@click.option(
    "--slow-repeats",
    type=click.IntRange(min=1),
    default=30,
    show_default=True,
    help="Timed frames for the pure-Python and DBSCAN baselines.",
)
@click.option("--seed", type=int, default=0, show_default=True, help="Seed of the frames.")
@click.option("--no-dbscan", is_flag=True, help="Skip the scikit-learn DBSCAN baseline.")
@click.option("--json", "as_json", is_flag=True, help="Print the results as JSON.")
def tracker(repeats: int, slow_repeats: int, seed: int, no_dbscan: bool, as_json: bool) -> None:
    """Per-frame tracking time: numba vs pure Python vs DBSCAN, DNA and bead ROIs."""
    r = run_tracker_benchmark(repeats, slow_repeats, seed, include_dbscan=not no_dbscan)
    click.echo(json.dumps(r, indent=2) if as_json else format_table(r))
