"""What a real experiment has, as features: the video and the tracked trajectory.

Per frame (pure functions on arrays):

1. **profile** (:func:`frame_profile`): the molecule's intensity profile along x — the row of
   the molecule's kymograph. Background = median of the frame; a band of rows
   ``±band_px`` around the tracked y is smoothed (Gaussian 1.5 px) and thresholded at
   ``median + 6 σ`` of the smoothed band (σ robust, from the whole frame scaled by the
   smoothing's noise reduction); the connected component nearest the tracked position,
   dilated by 3 px, is the molecule; the profile is the column sum of the
   background-subtracted band inside it (other molecules in the band are left out).
2. **shape** (:func:`profile_features`): on the profile's support (where it exceeds 2 % of its
   maximum), oriented so that the brighter half is on the left (the classes are mirror
   symmetric): the profile resampled to :data:`N_BINS` bins normalised by its mean, the
   positions (fraction of the extent) where the cumulative intensity reaches 5 … 95 %, peak /
   median level, the extent in µm and / contour, the contour stored at each end (the image
   analogue of the truth rule's end excess: intensity fraction within 1–3 µm of a tip × the
   contour − the window, / contour), and the features and the label of the rule-based
   :func:`ekstretch.analysis.stretching.classify_conformation`.
3. **time** (:func:`molecule_features`): the tracked extension over the molecule's final one
   (median of the last 1 s), its rate of change (per s, central difference over ±2 frames),
   time since field-on, total intensity over the molecule's median, and the mean of the
   shape features over the neighbouring frames (``±context`` frames) — a short piece of the
   kymograph.

The feature names are :func:`feature_names`; the model stores them and refuses a mismatch.
"""

from __future__ import annotations

import json
import math
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import numpy.typing as npt
import pandas as pd
from scipy import ndimage

from ekstretch.analysis.stretching import classify_conformation
from ekstretch.conformations.labels import CLASSES

N_BINS = 24
QUANTILES = tuple(np.round(np.arange(0.05, 0.951, 0.075), 3))
RULE_FEATURES = (
    "extension_um", "fraction_left", "fraction_middle", "fraction_right", "end_asymmetry",
    "single_strand_level", "excess_left", "excess_middle", "excess_right",
    "excess_width_left_um", "excess_width_middle_um", "excess_width_right_um",
)
END_WINDOWS_UM = (1.0, 1.5, 2.0, 3.0)
N_ASYMMETRY = len(END_WINDOWS_UM) + 3
N_SCALARS = 8 + 2 * len(END_WINDOWS_UM) + 2 + N_ASYMMETRY
N_CONTEXT = N_BINS + len(QUANTILES) + N_SCALARS
"""Leading shape features that are also averaged over the neighbouring frames."""
_SMOOTH_PX = 1.5
# noise of a Gaussian-smoothed white field relative to the raw one: 1/(2 √π σ)
_SMOOTH_NOISE = 1.0 / (2.0 * math.sqrt(math.pi) * _SMOOTH_PX)


def frame_profile(image: npt.ArrayLike, center_px: tuple[float, float],
                  band_px: int = 32, k_sigma: float = 6.0) -> tuple[np.ndarray, int]:
    """The molecule's profile along x in one frame.

    Args:
        image: (H, W) frame (ADU).
        center_px: tracked position in the frame, (col, row) pixel index (NaN: the centre).
        band_px: half-height of the band of rows searched.
        k_sigma: detection threshold in robust σ of the smoothed band (the frame's robust σ
            times the smoothing's white-noise factor 1/(2√π·1.5)).

    Returns:
        ``(profile, col0)``: the profile (background-subtracted ADU per column, zeros outside
        the molecule) over the columns ``col0 …`` of the frame; an empty profile if no
        molecule is found.
    """
    img = np.asarray(image, dtype=np.float32)
    h, w = img.shape
    c, r = center_px
    c = w / 2.0 if not np.isfinite(c) else float(np.clip(c, 0, w - 1))
    r = h / 2.0 if not np.isfinite(r) else float(np.clip(r, 0, h - 1))
    sample = img[::4, ::4]
    med = float(np.median(sample))
    mad = float(np.median(np.abs(sample - med)))
    sigma = max(1.4826 * mad, 1e-3)
    r0, r1 = max(int(r) - band_px, 0), min(int(r) + band_px + 1, h)
    band = img[r0:r1] - med
    sm = ndimage.gaussian_filter(band, _SMOOTH_PX, mode="nearest")
    mask = sm > k_sigma * sigma * _SMOOTH_NOISE
    lab, n = ndimage.label(mask)
    if n == 0:
        return np.zeros(0), 0
    # the component nearest the tracked position (by its nearest pixel)
    rr, cc = np.nonzero(lab)
    d2 = (rr + r0 - r) ** 2 + (cc - c) ** 2
    sizes = np.bincount(lab[rr, cc], minlength=n + 1)
    ok = sizes[lab[rr, cc]] >= 6
    if not ok.any():
        return np.zeros(0), 0
    j = int(np.argmin(np.where(ok, d2, np.inf)))
    k = int(lab[rr[j], cc[j]])
    sl_r, sl_c = ndimage.find_objects(lab, max_label=k)[k - 1]
    pad = 3
    ra, rb = max(sl_r.start - pad, 0), min(sl_r.stop + pad, band.shape[0])
    a, b = max(sl_c.start - pad, 0), min(sl_c.stop + pad, w)
    comp = ndimage.binary_dilation(lab[ra:rb, a:b] == k, iterations=pad)
    prof = (band[ra:rb, a:b] * comp).sum(axis=0).astype(float)
    return prof, a


def feature_names() -> list[str]:
    """Names of the per-frame feature columns, in model order."""
    shape = ([f"bin{i:02d}" for i in range(N_BINS)]
             + [f"q{int(round(q * 1000)):03d}" for q in QUANTILES]
             + ["peak_over_level", "end_peak_left", "end_peak_right", "mid_peak",
                "support_um", "support_over_contour", "ext_over_contour",
                "intensity_over_median"]
             + [f"end_excess_{side}_{w:g}um" for side in ("left", "right")
                for w in END_WINDOWS_UM]
             + ["end_excess_max_1.5um", "end_excess_min_1.5um"]
             + [f"end_excess_diff_{w:g}um" for w in END_WINDOWS_UM]
             + ["end_excess_ratio_1.5um", "end_peak_ratio", "profile_skewness"]
             + [f"rule_{n}" for n in RULE_FEATURES]
             + [f"rule_is_{c}" for c in CLASSES])
    time = ["track_ext_over_final", "track_ext_rate_per_s", "t_since_on_s",
            "track_ext_over_contour", "frame_fraction", "intensity_over_expected"]
    ctx = [f"ctx_{n}" for n in shape[:N_CONTEXT]]
    return shape + time + ctx


def _shape_vector(prof: np.ndarray, pixel_um: float, contour_um: float,
                  intensity_ref: float) -> np.ndarray:
    n_shape = N_CONTEXT + len(RULE_FEATURES) + len(CLASSES)
    out = np.full(n_shape, np.nan)
    p = np.clip(prof, 0.0, None)
    if p.size < 2 or not p.max() > 0:
        return out
    sup = np.flatnonzero(p > 0.02 * p.max())
    p = p[sup[0]: sup[-1] + 1]
    if p.size < 2:
        p = np.concatenate([p, [0.0]])
    cum = np.cumsum(p)
    total = float(cum[-1])
    half = np.interp(0.5 * p.size, np.arange(1, p.size + 1), cum)
    if half < 0.5 * total:  # brighter half on the left
        p = p[::-1]
        cum = np.cumsum(p)
    edges = np.linspace(0.0, 1.0, N_BINS + 1)
    cum0 = np.concatenate([[0.0], cum])
    pos = np.arange(p.size + 1) / p.size
    binned = np.diff(np.interp(edges, pos, cum0)) * N_BINS / total
    quant = np.interp(np.asarray(QUANTILES) * total, cum0, pos)
    level = float(np.median(p))
    lv = max(level, 1e-9)
    third = max(p.size // 3, 1)
    i = 0
    out[i: i + N_BINS] = binned
    i += N_BINS
    out[i: i + len(QUANTILES)] = quant
    i += len(QUANTILES)
    support_um = p.size * pixel_um
    try:
        res = classify_conformation(p, pixel_um)
        rf = res.features
        rule = [getattr(rf, n) for n in RULE_FEATURES]
        onehot = [1.0 if res.label == c else 0.0 for c in CLASSES]
        ext = rf.extension_um
    except ValueError:
        rule = [np.nan] * len(RULE_FEATURES)
        onehot = [0.0] * len(CLASSES)
        ext = np.nan
    peak_left, peak_right = float(p[:third].max()) / lv, float(p[-third:].max()) / lv
    out[i: i + 8] = [float(p.max()) / lv, peak_left, peak_right,
                     float(p[third:-third].max()) / lv
                     if p.size > 2 * third else float(p.max()) / lv,
                     support_um, support_um / contour_um, ext / contour_um,
                     total / intensity_ref if intensity_ref > 0 else np.nan]
    i += 8
    ends = _end_excess(p, level, pixel_um, contour_um)
    out[i: i + ends.size] = ends
    i += ends.size
    out[i: i + N_ASYMMETRY] = _asymmetry(p, ends, peak_left, peak_right)
    i += N_ASYMMETRY
    out[i: i + len(RULE_FEATURES)] = rule
    i += len(RULE_FEATURES)
    out[i: i + len(CLASSES)] = onehot
    return out


def _asymmetry(p: np.ndarray, ends: np.ndarray, end_peak_left: float,
               end_peak_right: float) -> np.ndarray:
    """What tells one coiled end from two: per window of :data:`END_WINDOWS_UM` the left
    minus the right end excess (of :func:`_end_excess`), the smaller over the larger end excess
    at 1.5 µm, the right over the left end peak, and the intensity-weighted skewness of the
    position along the profile (0 for a symmetric one, as a dumbbell's; a half-dumbbell
    oriented brighter half left has it > 0)."""
    nw = len(END_WINDOWS_UM)
    out = np.full(N_ASYMMETRY, np.nan)
    out[:nw] = ends[:nw] - ends[nw: 2 * nw]
    hi, lo = ends[2 * nw], ends[2 * nw + 1]
    out[nw] = lo / hi if np.isfinite(hi) and hi > 0 else np.nan
    out[nw + 1] = end_peak_right / end_peak_left if end_peak_left > 0 else np.nan
    w = p / p.sum()
    x = np.arange(p.size, dtype=float)
    mu = float(w @ x)
    var = float(w @ (x - mu) ** 2)
    out[nw + 2] = float(w @ (x - mu) ** 3) / var ** 1.5 if var > 0 else 0.0
    return out


def _end_excess(p: np.ndarray, level: float, pixel_um: float, contour_um: float) -> np.ndarray:
    """Stored contour at each end, the image analogue of the truth rule's end excess: with the
    tips at the outermost crossings of half the single-strand level, the intensity fraction
    within ``w`` of a tip times the contour, minus ``w``, over the contour — per window of
    :data:`END_WINDOWS_UM` and end, then the larger and smaller of the two at 1.5 µm."""
    n = p.size
    half = 0.5 * level
    idx = np.flatnonzero(p >= half)
    out = np.full(2 * len(END_WINDOWS_UM) + 2, np.nan)
    if not idx.size or not p.sum() > 0:
        return out
    i, j = int(idx[0]), int(idx[-1])
    left = 0.0 if i == 0 else (i - 0.5) + (half - p[i - 1]) / max(p[i] - p[i - 1], 1e-12)
    right = float(n) if j == n - 1 else (j + 0.5) + (p[j] - half) / max(p[j] - p[j + 1], 1e-12)
    cum0 = np.concatenate([[0.0], np.cumsum(p)])
    pos = np.arange(n + 1, dtype=float)
    total = float(cum0[-1])
    vals = []
    for a_side in (0, 1):
        for w in END_WINDOWS_UM:
            wp = w / pixel_um
            if a_side == 0:
                frac = np.interp(left + wp, pos, cum0) / total
            else:
                frac = (total - np.interp(right - wp, pos, cum0)) / total
            vals.append((frac * contour_um - w) / contour_um)
    out[: len(vals)] = vals
    k = END_WINDOWS_UM.index(1.5)
    a, b = vals[k], vals[len(END_WINDOWS_UM) + k]
    out[-2:] = (max(a, b), min(a, b))
    return out


@dataclass(frozen=True)
class MoleculeInput:
    """One recorded molecule: its video, trajectory and what the run says about it.

    Attributes:
        video: (T, H, W) frames (ADU).
        t_s: per-frame time since field-on, s.
        col_px, row_px: tracked position per frame in the frame's pixel index (NaN: lost).
        extension_um: tracked extension per frame (NaN: lost).
        pixel_um: sample-plane pixel size, µm.
        contour_um: the molecule's stained contour, µm: the object's (from the run's settings)
            times ``intensity_over_expected`` when that is below 1 (a broken fragment holds
            less contour, and its intensity says how much less).
        intensity_over_expected: the molecule's total intensity (tracked, median over its
            first 1 s) over that of an intact molecule (the run's settings; NaN: unknown).
    """

    video: np.ndarray
    t_s: np.ndarray
    col_px: np.ndarray
    row_px: np.ndarray
    extension_um: np.ndarray
    pixel_um: float
    contour_um: float
    intensity_over_expected: float = math.nan


def molecule_profiles(mol: MoleculeInput) -> list[np.ndarray]:
    """:func:`frame_profile` of every frame (the molecule's kymograph rows, cropped)."""
    return [frame_profile(mol.video[k], (mol.col_px[k], mol.row_px[k]))[0]
            for k in range(mol.video.shape[0])]


def molecule_features(mol: MoleculeInput, context: int = 2) -> np.ndarray:
    """(T, n_features) feature matrix of one molecule, columns :func:`feature_names`."""
    profiles = molecule_profiles(mol)
    totals = np.array([float(np.clip(p, 0, None).sum()) for p in profiles])
    ref = float(np.median(totals[totals > 0])) if np.any(totals > 0) else 1.0
    shape = np.stack([_shape_vector(p, mol.pixel_um, mol.contour_um, ref) for p in profiles])
    t = np.asarray(mol.t_s, dtype=float)
    ext = pd.Series(np.asarray(mol.extension_um, dtype=float)).interpolate(
        limit_direction="both").to_numpy()
    n = t.size
    if np.all(np.isnan(ext)):
        ext = np.zeros(n)
    last = t >= t[-1] - 1.0
    final = float(np.nanmedian(ext[last])) if n else 1.0
    final = final if final > 0 else 1.0
    k2 = np.clip(np.arange(n) + 2, 0, n - 1)
    k0 = np.clip(np.arange(n) - 2, 0, n - 1)
    dt = np.where(t[k2] > t[k0], t[k2] - t[k0], 1.0)
    rate = (ext[k2] - ext[k0]) / dt / final
    time = np.column_stack([ext / final, rate, t - t[0], ext / mol.contour_um,
                            np.arange(n) / max(n - 1, 1),
                            np.full(n, mol.intensity_over_expected)])
    n_ctx = N_CONTEXT
    ctx = np.empty((n, n_ctx))
    base = shape[:, :n_ctx]
    for k in range(n):
        a, b = max(k - context, 0), min(k + context + 1, n)
        blk = base[a:b]
        good = np.isfinite(blk).all(axis=1)
        ctx[k] = blk[good].mean(axis=0) if good.any() else np.nan
    return np.column_stack([shape, time, ctx])


def _stagnation_px(meta: dict[str, Any]) -> tuple[float, float]:
    st = meta["calibration"]["stagnation_px"]
    return float(st[0]), float(st[1])


def load_molecule(folder: Path, meta: dict[str, Any], t_start_s: float | None = None
                  ) -> tuple[MoleculeInput, pd.DataFrame]:
    """A molecule folder of a dataset → (:class:`MoleculeInput`, its trajectory)."""
    from ekstretch.data.zarr_video import read_video, video_path

    traj = pd.read_parquet(folder / "trajectory.parquet")
    vp = video_path(folder)
    if vp is None:
        raise FileNotFoundError(f"{folder}: no video (video.ome.zarr or video.ome.tif)")
    video = read_video(vp)
    n = min(len(traj), video.shape[0])
    traj = traj.iloc[:n].reset_index(drop=True)
    video = video[:n]
    pixel_um = float(meta["calibration"]["pixel_um"])
    sx, sy = _stagnation_px(meta)
    x0 = traj["roi_x0_px" if "roi_x0_px" in traj.columns else "roi_x0"].to_numpy(float)
    y0 = traj["roi_y0_px" if "roi_y0_px" in traj.columns else "roi_y0"].to_numpy(float)
    col = sx - 0.5 + traj["x_um"].to_numpy(float) / pixel_um - x0
    row = sy - 0.5 + traj["y_um"].to_numpy(float) / pixel_um - y0
    t = traj["t_s"].to_numpy(float)
    t0 = t_start_s if t_start_s is not None and np.isfinite(t_start_s) else t[0]
    obj = meta["settings"]["object"]
    contour = float(obj.get("contour_length_um") or 0.0) or 5.0
    ratio = intensity_ratio(t - t0, traj["intensity_adu"].to_numpy(float),
                            expected_intensity(meta))
    if ratio < 1.0:
        contour *= ratio
    return MoleculeInput(video, t - t0, col, row, traj["extension_um"].to_numpy(float),
                         pixel_um, contour, ratio), traj


def expected_intensity(meta: dict[str, Any]) -> float:
    """Total intensity of an intact molecule in one exposure (ADU) for a run's settings
    (:func:`ekstretch.protocols.stretch.expected_intensity_adu`, the protocol's screen)."""
    from ekstretch.config import Settings
    from ekstretch.protocols.stretch import expected_intensity_adu

    return float(expected_intensity_adu(Settings.model_validate(meta["settings"])))


def intensity_ratio(t_s: np.ndarray, intensity_adu: np.ndarray, expected_adu: float,
                    window_s: float = 1.0) -> float:
    """Median tracked intensity over the first ``window_s`` after field-on (the first frames
    if none is that early) over ``expected_adu``; NaN when unknown. (Bleaching over the
    window is negligible: 0.2 % at the twin's 0.002 /s.)"""
    t = np.asarray(t_s, float)
    i = np.asarray(intensity_adu, float)
    good = np.isfinite(i) & (i > 0)
    if not good.any() or not expected_adu > 0:
        return math.nan
    early = good & (t <= t[good][0] + window_s)
    return float(np.median(i[early])) / expected_adu


def run_meta(run_dir: Path) -> dict[str, Any]:
    """run.json of a dataset."""
    meta: dict[str, Any] = json.loads((Path(run_dir) / "run.json").read_text())
    return meta


def field_on_times(run_dir: Path) -> dict[int, float]:
    """Each finished molecule's field-on time (``t_start_s`` of molecules.parquet), s."""
    path = Path(run_dir) / "molecules.parquet"
    if not path.exists():
        return {}
    m = pd.read_parquet(path, columns=["molecule_id", "t_start_s"])
    return dict(zip(m["molecule_id"].to_numpy(int).tolist(),
                    m["t_start_s"].to_numpy(float).tolist(), strict=True))
