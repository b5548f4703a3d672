"""Figures of the paper (Figs. 3–6) from analysis results, as matplotlib Figures.

Every function takes results of :mod:`ekstretch.analysis.summary` (or plain arrays) and returns
a :class:`matplotlib.figure.Figure` built without pyplot (no global state, Agg canvas), so
they work headless and in threads. :func:`to_png` renders one to PNG bytes. Units on the axes
follow the data: µm, s, V/µm, Hz.
"""

from __future__ import annotations

import io
import math
from collections.abc import Sequence
from typing import Any

import numpy as np
import numpy.typing as npt
from matplotlib.figure import Figure

from ekstretch.analysis import spectra
from ekstretch.analysis.datasets import Trajectory
from ekstretch.analysis.summary import MoleculeAnalysis, StretchSummary, SweepSummary, TrapSummary

__all__ = [
    "conformation_examples",
    "conformation_snapshots",
    "extension_time_histogram",
    "first_molecules",
    "held_trajectory_figure",
    "sort_trajectories",
    "stretch_aligned",
    "sweep_gamma_eff",
    "sweep_psd",
    "sweep_rms",
    "to_png",
    "trap_histograms",
    "trap_trajectories",
]

TRAPPED = "black"
UNTRAPPED = "tab:red"
DUMBBELL = "tab:blue"
FOLDED = "tab:red"


def to_png(fig: Figure, dpi: int = 100) -> bytes:
    """PNG bytes of a figure."""
    buf = io.BytesIO()
    fig.savefig(buf, format="png", dpi=dpi, bbox_inches="tight")
    return buf.getvalue()


def _fig(w: float, h: float) -> Figure:
    fig = Figure(figsize=(w, h))
    fig.set_layout_engine("constrained")
    return fig


# ---------------------------------------------------------------------------------------------
# Fig. 3 — trapping
# ---------------------------------------------------------------------------------------------


def trap_trajectories(
    t_s: npt.ArrayLike,
    x_um: npt.ArrayLike,
    y_um: npt.ArrayLike | None,
    trapped: npt.ArrayLike,
) -> Figure:
    """x(t) and y(t); trapped samples black, the rest (search, capture, escape) red."""
    t = np.asarray(t_s, float)
    held = np.asarray(trapped, bool)
    series = [("x", np.asarray(x_um, float))]
    if y_um is not None and np.isfinite(np.asarray(y_um, float)).any():
        series.append(("y", np.asarray(y_um, float)))
    fig = _fig(7.0, 2.0 * len(series) + 0.4)
    axes = fig.subplots(len(series), 1, sharex=True, squeeze=False)[:, 0]
    for ax, (name, v) in zip(axes, series, strict=True):
        ax.plot(t, np.where(~held, v, np.nan), color=UNTRAPPED, lw=0.7, label="not trapped")
        ax.plot(t, np.where(held, v, np.nan), color=TRAPPED, lw=0.7, label="trapped")
        ax.set_ylabel(f"{name} (µm)")
        ax.axhline(0, color="0.6", lw=0.5)
    axes[0].legend(loc="upper right", fontsize=8, frameon=False)
    axes[-1].set_xlabel("t (s)")
    return fig


def trap_histograms(summary: TrapSummary) -> Figure:
    """Displacement histograms with their Gaussian fits (x elongational, y compressional)."""
    fits = [(a, f) for a, f in (("x", summary.fit_x), ("y", summary.fit_y)) if f is not None]
    fig = _fig(3.2 * max(len(fits), 1), 2.8)
    if not fits:
        ax = fig.add_subplot()
        ax.text(0.5, 0.5, "too few samples for a histogram", ha="center", va="center")
        ax.set_axis_off()
        return fig
    axes = fig.subplots(1, len(fits), squeeze=False)[0]
    for ax, (axis, fit) in zip(axes, fits, strict=True):
        c = fit.bin_centres_um
        width = float(c[1] - c[0]) if c.size > 1 else 1.0
        ax.bar(c, fit.counts, width=width, color="0.7", edgecolor="0.5", lw=0.3)
        xs = np.linspace(c[0] - width, c[-1] + width, 400)
        ax.plot(xs, fit.amplitude * np.exp(-0.5 * ((xs - fit.centre_um) / fit.sigma_um) ** 2),
                color="black", lw=1.2, label=f"σ = {fit.sigma_um:.3f} ± {fit.sigma_err_um:.3f} µm")
        ax.set_xlabel(f"{axis} displacement (µm)")
        ax.set_ylabel("counts")
        ax.legend(fontsize=8, frameon=False, loc="upper right")
    return fig


# ---------------------------------------------------------------------------------------------
# Fig. 4 — gain sweep
# ---------------------------------------------------------------------------------------------


def sweep_rms(summary: SweepSummary) -> Figure:
    """σ_x and σ_y vs gain (Fig. 4a)."""
    g = np.array([p.gain_V_per_um for p in summary.points])
    fig = _fig(4.5, 3.0)
    ax = fig.add_subplot()
    ax.plot(g, [p.sigma_x_um for p in summary.points], "o-", color="black", label="σx")
    ax.plot(g, [p.sigma_y_um for p in summary.points], "s-", color="tab:gray", label="σy")
    ax.set_xlabel("gain (V/µm)")
    ax.set_ylabel("positional RMS (µm)")
    ax.set_ylim(bottom=0)
    ax.legend(frameon=False)
    return fig


def sweep_psd(summary: SweepSummary, offset_decades: float = 1.0) -> Figure:
    """PSD of x per gain with the fitted oscillator model, displaced by ``offset_decades`` per
    gain for clarity (Fig. 4b); ω₀ marked with '+'."""
    pts = summary.fitted_points
    fig = _fig(5.0, 1.0 + 0.7 * max(len(pts), 1))
    ax = fig.add_subplot()
    fit = summary.fit
    for i, p in enumerate(pts):
        spec = p.spectrum
        assert spec is not None
        shift = 10.0 ** (offset_decades * i)
        f, psd = spec.frequency_hz[1:], spec.psd_um2_per_hz[1:]
        ax.loglog(f, psd * shift, ".", ms=3, color=f"C{i % 10}",
                  label=f"{p.gain_V_per_um:g} V/µm")
        if fit is not None:
            fi = fit.fits[i]
            model = spectra.damped_oscillator_psd(f, fi.amplitude, fi.omega0_rad_per_s,
                                                  fi.gamma_eff_per_s)
            ax.loglog(f, model * shift, "-", color=f"C{i % 10}", lw=1)
            f0 = fi.omega0_rad_per_s / (2 * math.pi)
            if f[0] <= f0 <= f[-1]:
                m0 = spectra.damped_oscillator_psd([f0], fi.amplitude, fi.omega0_rad_per_s,
                                                   fi.gamma_eff_per_s)[0]
                ax.plot([f0], [m0 * shift], "+", color="black", ms=10, mew=1.5)
    ax.set_xlabel("f (Hz)")
    ax.set_ylabel("PSD of x (µm²/Hz, displaced)")
    ax.legend(fontsize=7, frameon=False, loc="lower left", ncol=2)
    return fig


def sweep_gamma_eff(summary: SweepSummary) -> Figure:
    """Fitted γ_eff vs gain with the straight line and its x-intercept (Fig. 4c)."""
    fig = _fig(4.5, 3.0)
    ax = fig.add_subplot()
    fit = summary.fit
    if fit is None or not getattr(fit, "ok", True):
        why = summary.fit_error or getattr(fit, "reason", None) or "no fit"
        ax.text(0.5, 0.5, f"γ_eff fit failed:\n{why}", ha="center", va="center",
                transform=ax.transAxes, wrap=True, fontsize=8)
        ax.set_axis_off()
        return fig
    g = fit.gains_V_per_um
    ax.errorbar(g, fit.gamma_eff_per_s, yerr=fit.gamma_eff_err_per_s, fmt="x", color="black",
                ms=7, capsize=2)
    g_star = fit.instability_gain_V_per_um
    hi = max(float(g.max()), g_star if math.isfinite(g_star) and g_star > 0 else 0.0) * 1.08
    gg = np.linspace(0.0, hi, 50)
    ax.plot(gg, fit.slope_per_s_per_V_per_um * gg + fit.intercept_per_s, "-", color="black",
            lw=1)
    ax.axhline(0, color="0.6", lw=0.5)
    if math.isfinite(g_star):
        ax.plot([g_star], [0], "o", mfc="none", color="tab:red",
                label=f"x-intercept {g_star:.2f} ± {fit.instability_gain_err_V_per_um:.2f} V/µm")
        ax.legend(frameon=False, fontsize=8)
    ax.set_xlabel("gain (V/µm)")
    ax.set_ylabel("γ_eff (1/s)")
    return fig


# ---------------------------------------------------------------------------------------------
# Fig. 5 — stretching
# ---------------------------------------------------------------------------------------------


def first_molecules(summary: StretchSummary, n: int = 10) -> Figure:
    """Extension vs experiment time of the first ``n`` molecules in series (Fig. 5a)."""
    fig = _fig(7.0, 2.6)
    ax = fig.add_subplot()
    starts = summary.t_start_s
    for i, m in enumerate(summary.molecules[:n]):
        t0 = starts[i] if i < len(starts) and math.isfinite(starts[i]) else 0.0
        ax.plot((m.t_s + t0) / 60.0, m.extension_um, color="black", lw=0.8)
    ax.set_xlabel("experiment time (min)")
    ax.set_ylabel("extension (µm)")
    return fig


def stretch_aligned(summary: StretchSummary, highlight: int = 10) -> Figure:
    """All clean trajectories aligned at field-on (grey), the first ``highlight`` in black
    (Fig. 5b)."""
    fig = _fig(5.0, 3.2)
    ax = fig.add_subplot()
    clean = summary.clean
    first = {m.molecule_id for m in summary.molecules[:highlight]}
    for m in clean:
        if m.molecule_id not in first:
            ax.plot(m.t_s, m.extension_um, color="0.7", lw=0.5, alpha=0.6)
    for m in clean:
        if m.molecule_id in first:
            ax.plot(m.t_s, m.extension_um, color="black", lw=0.8)
    ax.set_xlabel("time since field on (s)")
    ax.set_ylabel("extension (µm)")
    ax.set_title(f"{len(clean)} intact, unperturbed molecules", fontsize=9)
    return fig


def extension_time_histogram(summary: StretchSummary) -> Figure:
    """Histogram of the extension time (90 % of final) of the clean molecules (Fig. 5c)."""
    h = summary.extension_time_histogram
    fig = _fig(4.0, 3.0)
    ax = fig.add_subplot()
    if h.n_used:
        ax.bar(h.centres, h.counts, width=np.diff(h.edges), color="0.6", edgecolor="0.3",
               lw=0.4)
    ax.set_xlabel("extension time (s)")
    ax.set_ylabel("molecules")
    note = f"n = {h.n_used}" + (f", {h.n_dropped} never reached" if h.n_dropped else "")
    ax.set_title(note, fontsize=9)
    return fig


def time_budget(time_in_state_s: dict[str, Any]) -> Figure:
    """Where a stretch or sort run's time goes: mean time per finished molecule in each state
    (summary.json ``time_in_state_s``), one horizontal bar per state in protocol order."""
    order = ("search", "screen", "capture", "equilibrate", "stretch", "relax", "move",
             "release")
    names = sorted((k for k, v in time_in_state_s.items()
                    if (v or {}).get("per_molecule_s") is not None),
                   key=lambda k: (order.index(k) if k in order else len(order), k))
    vals = [float(time_in_state_s[k]["per_molecule_s"]) for k in names]
    fig = _fig(4.5, 0.4 + 0.3 * max(len(names), 1))
    ax = fig.add_subplot()
    ax.barh(names, vals, color="0.6", edgecolor="0.3", lw=0.4)
    ax.invert_yaxis()
    ax.set_xlabel("mean time per molecule (s)")
    ax.set_title(f"{sum(vals):.1f} s per molecule", fontsize=9)
    return fig


def conformation_examples(
    examples: Sequence[tuple[MoleculeAnalysis, Sequence[float]]],
) -> Figure:
    """Selected trajectories coloured by conformation (dumbbell blue, folded red, others
    grey), with markers at the snapshot times (Fig. 5d)."""
    fig = _fig(5.0, 3.2)
    ax = fig.add_subplot()
    markers = "o^sDvP*X"
    for m, snap_t in examples:
        color = {"dumbbell": DUMBBELL, "folded": FOLDED}.get(m.conformation or "", "0.4")
        ax.plot(m.t_s, m.extension_um, color=color, lw=1,
                label=f"#{m.molecule_id} {m.conformation}")
        for k, ts in enumerate(snap_t):
            e = float(np.interp(ts, m.t_s, m.extension_um))
            ax.plot([ts], [e], markers[k % len(markers)], color=color, mfc="white", ms=6)
    ax.set_xlabel("time since field on (s)")
    ax.set_ylabel("extension (µm)")
    if examples:
        ax.legend(fontsize=7, frameon=False, loc="lower right")
    return fig


def conformation_snapshots(
    rows: Sequence[tuple[str, Sequence[tuple[float, np.ndarray]]]],
    pixel_um: float,
    scale_bar_um: float = 5.0,
    band_um: float = 12.0,
) -> Figure:
    """Video snapshots: one row per molecule (``(title, [(t_s, image), …])``), intensity
    inverted as in the paper, cropped to a ``band_um`` tall band around the molecule's
    brightest row, with a ``scale_bar_um`` bar (Fig. 5e)."""
    band_px = max(int(round(band_um / pixel_um)), 8)
    n_rows = max(len(rows), 1)
    n_cols = max((len(s) for _, s in rows), default=1) or 1
    fig = _fig(2.4 * n_cols, 0.9 * n_rows + 0.3)
    axes = fig.subplots(n_rows, n_cols, squeeze=False)
    for ax in axes.ravel():
        ax.set_axis_off()
    for i, (title, snaps) in enumerate(rows):
        for j, (t, img) in enumerate(snaps):
            ax = axes[i, j]
            im = _band(np.asarray(img, float), band_px)
            lo, hi = np.percentile(im, [75, 99.8])
            ax.imshow(im, cmap="gray_r", vmin=lo, vmax=max(hi, lo + 1), interpolation="nearest")
            ax.set_title(f"{title}  t = {t:.1f} s" if j == 0 else f"t = {t:.1f} s", fontsize=7)
            bar_px = scale_bar_um / pixel_um
            h, w = im.shape
            if bar_px < 0.9 * w:
                ax.plot([w * 0.05, w * 0.05 + bar_px], [h * 0.85] * 2, color="tab:blue", lw=2)
    return fig


def _band(img: np.ndarray, height_px: int) -> np.ndarray:
    """Rows ``height_px`` tall centred on the row with the largest background-subtracted sum."""
    rows = (img - np.median(img)).sum(axis=1)
    k = np.convolve(rows, np.ones(5) / 5.0, mode="same")
    c = int(np.argmax(k))
    r0 = int(np.clip(c - height_px // 2, 0, max(img.shape[0] - height_px, 0)))
    return img[r0 : r0 + height_px]


# ---------------------------------------------------------------------------------------------
# Fig. 6 — sorting
# ---------------------------------------------------------------------------------------------


def sort_trajectories(
    molecules: Sequence[tuple[str, npt.ArrayLike, npt.ArrayLike, npt.ArrayLike]],
) -> Figure:
    """Per molecule ``(label, t_s, x_um, extension_um)``: x (top) and extension (bottom) vs
    time (Fig. 6)."""
    fig = _fig(6.0, 4.2)
    ax_x, ax_e = fig.subplots(2, 1, sharex=True)
    for i, (label, t, x, e) in enumerate(molecules):
        ax_x.plot(np.asarray(t, float), np.asarray(x, float), color=f"C{i % 10}", lw=0.8,
                  label=label)
        ax_e.plot(np.asarray(t, float), np.asarray(e, float), color=f"C{i % 10}", lw=0.8)
    ax_x.set_ylabel("x (µm)")
    ax_e.set_ylabel("extension (µm)")
    ax_e.set_xlabel("t (s)")
    if molecules:
        ax_x.legend(fontsize=7, frameon=False)
    return fig


def held_trajectory_figure(traj: Trajectory) -> Figure:
    """x(t) (and y(t)) of a plain table, all samples treated as trapped."""
    return trap_trajectories(traj.t_s, traj.x_um, traj.y_um if traj.has_y else None,
                             np.ones(traj.t_s.size, bool))


def extension_by_class(curves: list[tuple[str, np.ndarray, np.ndarray]]) -> Figure:
    """Extension vs time since field-on, one panel per class (label, t_s, extension_um)."""
    labels = sorted({c[0] for c in curves})
    fig = _fig(3.2 * max(len(labels), 1), 2.8)
    axes = fig.subplots(1, max(len(labels), 1), sharey=True, squeeze=False)[0]
    for ax, label in zip(axes, labels, strict=False):
        for lab, t, ext in curves:
            if lab == label:
                ax.plot(t, ext, lw=0.8, alpha=0.7)
        n = sum(1 for c in curves if c[0] == label)
        ax.set_title(f"{label} (n = {n})", fontsize=9)
        ax.set_xlabel("time since field-on (s)")
    axes[0].set_ylabel("extension (µm)")
    return fig
