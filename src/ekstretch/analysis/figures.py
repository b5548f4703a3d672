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
from matplotlib.ticker import MaxNLocator

from ekstretch.analysis import spectra
from ekstretch.analysis.datasets import Trajectory
from ekstretch.analysis.summary import MoleculeAnalysis, StretchSummary, SweepSummary, TrapSummary

__all__ = [
    "FULL_WIDTH_IN",
    "batch_comparison",
    "calibration_convergence",
    "calibration_steps",
    "conformation_examples",
    "conformation_snapshots",
    "counts_bar",
    "extension_time_histogram",
    "extension_vs_strain",
    "extension_vs_wi",
    "first_molecules",
    "held_trajectory_figure",
    "image_with_point",
    "relaxation_curves",
    "sort_trajectories",
    "stretch_aligned",
    "sweep_gamma_eff",
    "sweep_psd",
    "sweep_rms",
    "to_png",
    "to_svg",
    "trap_histograms",
    "trap_psd",
    "trap_trajectories",
    "trap_xy_scatter",
]

FULL_WIDTH_IN = 10.0
"""Width of a full-width figure, inches (the report shows every figure at the page width)."""
TRAPPED = "black"
UNTRAPPED = "tab:red"
DUMBBELL = "tab:blue"
FOLDED = "tab:red"


def to_png(fig: Figure, dpi: int = 100) -> bytes:
    """PNG bytes of a figure."""
    buf = io.BytesIO()
    fig.savefig(buf, format="png", dpi=dpi, bbox_inches="tight")
    return buf.getvalue()


def to_svg(fig: Figure) -> bytes:
    """SVG bytes of a figure (text kept as text, no embedded date: same figure → same file)."""
    buf = io.BytesIO()
    fig.savefig(buf, format="svg", bbox_inches="tight",
                metadata={"Date": None, "Creator": "ekstretch"})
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
    fig = _fig(FULL_WIDTH_IN, 2.2 * len(series) + 0.4)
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
    fig = _fig(FULL_WIDTH_IN, 3.4)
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
    fig = _fig(FULL_WIDTH_IN, 3.6)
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
    fig = _fig(FULL_WIDTH_IN, 1.5 + 0.8 * max(len(pts), 1))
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
    fig = _fig(FULL_WIDTH_IN, 3.6)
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
    fig = _fig(FULL_WIDTH_IN, 3.0)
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
    fig = _fig(FULL_WIDTH_IN, 3.8)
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
    fig = _fig(FULL_WIDTH_IN, 3.4)
    ax = fig.add_subplot()
    if h.n_used:
        ax.bar(h.centres, h.counts, width=np.diff(h.edges), color="0.6", edgecolor="0.3",
               lw=0.4)
    ax.set_xlabel("extension time (s)")
    ax.set_ylabel("molecules")
    ax.yaxis.set_major_locator(MaxNLocator(integer=True))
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
    fig = _fig(FULL_WIDTH_IN, 0.6 + 0.35 * max(len(names), 1))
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
    fig = _fig(FULL_WIDTH_IN, 3.8)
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
    fig = _fig(max(2.4 * n_cols, FULL_WIDTH_IN), 0.9 * n_rows + 0.3)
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
                ax.text(w * 0.05 + bar_px / 2, h * 0.8, f"{scale_bar_um:g} µm", ha="center",
                        va="bottom", fontsize=6, color="tab:blue")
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
    fig = _fig(FULL_WIDTH_IN, 4.6)
    ax_x, ax_e = fig.subplots(2, 1, sharex=True)
    for i, (label, t, x, e) in enumerate(molecules):
        ax_x.plot(np.asarray(t, float), np.asarray(x, float), color=f"C{i % 10}", lw=0.8,
                  label=label)
        ax_e.plot(np.asarray(t, float), np.asarray(e, float), color=f"C{i % 10}", lw=0.8)
    ax_x.set_ylabel("x (µm)")
    ax_e.set_ylabel("extension (µm)")
    ax_e.set_xlabel("t (s)")
    if molecules:  # beside the axes: a legend inside would hide a molecule's trajectory
        ax_x.legend(fontsize=7, frameon=False, loc="upper left", bbox_to_anchor=(1.01, 1.0),
                    ncol=1 + len(molecules) // 12)
    return fig


def held_trajectory_figure(traj: Trajectory) -> Figure:
    """x(t) (and y(t)) of a plain table, all samples treated as trapped."""
    return trap_trajectories(traj.t_s, traj.x_um, traj.y_um if traj.has_y else None,
                             np.ones(traj.t_s.size, bool))


def extension_by_class(curves: list[tuple[str, np.ndarray, np.ndarray]]) -> Figure:
    """Extension vs time since field-on, one panel per class (label, t_s, extension_um)."""
    labels = sorted({c[0] for c in curves})
    fig = _fig(FULL_WIDTH_IN, 3.2)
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


# ---------------------------------------------------------------------------------------------
# Report additions: trap x–y and PSD, stretch vs strain / Wi, relaxation, counts
# ---------------------------------------------------------------------------------------------


def trap_xy_scatter(x_um: npt.ArrayLike, y_um: npt.ArrayLike) -> Figure:
    """The trapped positions in the plane (x elongational, y compressional), equal axes."""
    x, y = np.asarray(x_um, float), np.asarray(y_um, float)
    ok = np.isfinite(x) & np.isfinite(y)
    fig = _fig(FULL_WIDTH_IN, 4.5)
    ax = fig.add_subplot()
    ax.plot(x[ok], y[ok], ".", ms=2, color=TRAPPED, alpha=0.5)
    ax.plot([0], [0], "+", color="tab:red", ms=12, mew=1.5, label="stagnation point")
    ax.set_aspect("equal", adjustable="datalim")
    ax.set_xlabel("x (µm)")
    ax.set_ylabel("y (µm)")
    ax.legend(fontsize=8, frameon=False, loc="upper right")
    ax.set_title(f"{int(ok.sum())} trapped frames", fontsize=9)
    return fig


def trap_psd(
    spectra_by_axis: Sequence[tuple[str, spectra.PowerSpectrum, dict[str, Any] | None]],
    exposure_s: float,
) -> Figure:
    """Welch PSD per axis with the fitted exposure-averaged, aliased Lorentzian
    (``fit``: the dict of :func:`ekstretch.analysis.traces.analyze_trace`'s ``psd_fit``;
    its ``exposure_s`` says which model) and the corner frequency marked; a failed fit is
    written on the panel with its reason instead of a curve."""
    n = max(len(spectra_by_axis), 1)
    fig = _fig(FULL_WIDTH_IN, 3.4)
    axes = fig.subplots(1, n, squeeze=False)[0]
    for ax, (axis, spec, fit) in zip(axes, spectra_by_axis, strict=True):
        f, p = spec.frequency_hz[1:], spec.psd_um2_per_hz[1:]
        ax.loglog(f, p, ".", ms=3, color="0.4", label=f"Welch PSD of {axis} "
                  f"({spec.n_segments} segments)")
        if fit is not None and fit.get("ok"):
            fc, d = float(fit["corner_frequency_hz"]), float(fit["diffusion_um2_per_s"])
            te = float(fit.get("exposure_s") or 0.0)
            model = spectra.blurred_lorentzian_psd_um2_per_hz(f, d, fc, spec.frame_s, te)
            ax.loglog(f, model, "-", color="tab:blue", lw=1.2,
                      label="Lorentzian fit" + (" (blur-corrected)" if te > 0 else ""))
            fc_err = fit.get("corner_frequency_hz_err")
            ax.axvline(fc, color="tab:red", lw=0.8, ls="--",
                       label=f"f_c = {fc:.3g} ± {fc_err:.2g} Hz" if fc_err is not None
                       else f"f_c = {fc:.3g} Hz")
        else:
            import textwrap

            why = (fit or {}).get("reason") or "no fit"
            ax.text(0.5, 0.97, textwrap.fill(f"fit failed: {why}", 60), transform=ax.transAxes,
                    ha="center", va="top", fontsize=7, color="tab:red",
                    bbox={"facecolor": "white", "alpha": 0.85, "edgecolor": "none"})
        ax.set_xlabel("f (Hz)")
        ax.set_ylabel(f"PSD of {axis} (µm²/Hz)")
        ax.legend(fontsize=7, frameon=False, loc="lower left")
    del exposure_s  # the model of each fit carries its own exposure
    return fig


def extension_vs_strain(summary: StretchSummary, strain_rate_per_s: float) -> Figure:
    """Extension vs accumulated strain ε = ε̇·t since field-on (clean molecules; the first
    ten in black)."""
    fig = _fig(FULL_WIDTH_IN, 3.4)
    ax = fig.add_subplot()
    first = {m.molecule_id for m in summary.molecules[:10]}
    for m in summary.clean:
        on = m.t_s >= 0
        ax.plot(strain_rate_per_s * m.t_s[on], m.extension_um[on],
                color="black" if m.molecule_id in first else "0.7",
                lw=0.8 if m.molecule_id in first else 0.5)
    ax.set_xlabel(f"accumulated strain ε = ε̇·t (ε̇ = {strain_rate_per_s:.3g} 1/s)")
    ax.set_ylabel("extension (µm)")
    return fig


def extension_vs_wi(points: Sequence[tuple[str, float, float]],
                    contour_um: float | None = None) -> Figure:
    """Final extension vs Weissenberg number, one point per molecule ``(group, Wi,
    final_extension_um)``, coloured by group (one run, or one run per colour in a batch)."""
    fig = _fig(FULL_WIDTH_IN, 3.4)
    ax = fig.add_subplot()
    groups = list(dict.fromkeys(g for g, _, _ in points))
    for i, g in enumerate(groups):
        wi = [w for gg, w, _ in points if gg == g]
        ext = [e for gg, _, e in points if gg == g]
        ax.plot(wi, ext, "o", ms=4, mfc="none", color=f"C{i % 10}", label=g)
    if contour_um:
        ax.axhline(contour_um, color="0.6", lw=0.6, ls=":",
                   label=f"contour length {contour_um:.3g} µm")
    ax.axvline(0.5, color="0.6", lw=0.6, ls="--", label="Wi = 0.5 (coil–stretch)")
    ax.set_xlabel("Weissenberg number Wi = ε̇·τ")
    ax.set_ylabel("final extension (µm)")
    ax.set_xlim(left=0)
    top = max([e for _, _, e in points] + [contour_um or 0.0, 1.0])
    ax.set_ylim(0, 1.08 * top)
    if points:
        ax.legend(fontsize=7, frameon=False, loc="upper left", bbox_to_anchor=(1.01, 1.0))
    return fig


def relaxation_curves(curves: Sequence[tuple[str, npt.ArrayLike, npt.ArrayLike]]) -> Figure:
    """Extension vs time after field-off, one curve per molecule ``(label, t_s, ext_um)``."""
    fig = _fig(FULL_WIDTH_IN, 3.4)
    ax = fig.add_subplot()
    for i, (label, t, e) in enumerate(curves):
        ax.plot(np.asarray(t, float), np.asarray(e, float), color=f"C{i % 10}", lw=0.8,
                label=label)
    ax.set_xlabel("time since field off (s)")
    ax.set_ylabel("extension (µm)")
    ax.set_ylim(bottom=0)
    if 0 < len(curves) <= 24:
        ax.legend(fontsize=7, frameon=False, loc="upper left", bbox_to_anchor=(1.01, 1.0),
                  ncol=1 + len(curves) // 12)
    return fig


def counts_bar(counts: dict[str, int], xlabel: str = "molecules",
               title: str = "") -> Figure:
    """Horizontal bars of integer counts per label, integer ticks."""
    names = list(counts)
    fig = _fig(FULL_WIDTH_IN, 0.6 + 0.35 * max(len(names), 1))
    ax = fig.add_subplot()
    vals = [int(counts[k]) for k in names]
    ax.barh(names, vals, color="0.6", edgecolor="0.3", lw=0.4)
    for i, v in enumerate(vals):
        ax.text(v, i, f" {v}", va="center", fontsize=8)
    ax.invert_yaxis()
    ax.xaxis.set_major_locator(MaxNLocator(integer=True))
    ax.set_xlabel(xlabel)
    if title:
        ax.set_title(title, fontsize=9)
    return fig


def image_with_point(img: np.ndarray, pixel_um: float, point_px: tuple[float, float] | None,
                     sigma_px: tuple[float, float] | None = None, title: str = "",
                     scale_bar_um: float = 20.0) -> Figure:
    """An image in µm coordinates with a marked point (±σ ellipse) and a labelled scale bar."""
    im = np.asarray(img, float)
    h, w = im.shape
    fig = _fig(6.0, 6.0 * h / max(w, 1) + 0.4)
    ax = fig.add_subplot()
    lo, hi = np.percentile(im, [1, 99.7])
    ax.imshow(im, cmap="gray", vmin=lo, vmax=max(hi, lo + 1e-9), interpolation="nearest",
              extent=(0, w * pixel_um, h * pixel_um, 0))
    if point_px is not None:
        cx, cy = point_px[0] * pixel_um, point_px[1] * pixel_um
        ax.plot([cx], [cy], "+", color="tab:red", ms=14, mew=1.5, label="stagnation point")
        if sigma_px is not None and all(math.isfinite(v) for v in sigma_px):
            from matplotlib.patches import Ellipse

            ax.add_patch(Ellipse((cx, cy), 2 * max(sigma_px[0], 0.5) * pixel_um,
                                 2 * max(sigma_px[1], 0.5) * pixel_um, fill=False,
                                 color="tab:red", lw=0.8))
        ax.legend(fontsize=8, frameon=False, loc="upper right", labelcolor="white")
    x0, y0 = 0.05 * w * pixel_um, 0.92 * h * pixel_um
    ax.plot([x0, x0 + scale_bar_um], [y0, y0], color="white", lw=3)
    ax.text(x0 + scale_bar_um / 2, y0 - 0.02 * h * pixel_um, f"{scale_bar_um:g} µm",
            color="white", ha="center", va="bottom", fontsize=8)
    ax.set_xlabel("x on the sensor (µm)")
    ax.set_ylabel("y on the sensor (µm)")
    if title:
        ax.set_title(title, fontsize=9)
    return fig


def calibration_steps(t_s: npt.ArrayLike, x_um: npt.ArrayLike, y_um: npt.ArrayLike,
                      dv_V: npt.ArrayLike, state: npt.ArrayLike) -> Figure:
    """The held object of a calibration: x, y and the applied V1 − V2 vs time; the open-loop
    steps (state ``step``) shaded."""
    t = np.asarray(t_s, float)
    st = np.asarray(state).astype(str)
    fig = _fig(FULL_WIDTH_IN, 5.0)
    axes = fig.subplots(3, 1, sharex=True)
    for ax, (v, lab) in zip(axes, ((x_um, "x (µm)"), (y_um, "y (µm)"), (dv_V, "V1 − V2 (V)")),
                            strict=True):
        ax.plot(t, np.asarray(v, float), color="black", lw=0.6)
        ax.set_ylabel(lab)
        step = st == "step"
        if step.any():
            ax.fill_between(t, 0, 1, where=step, color="tab:orange", alpha=0.2, lw=0,
                            transform=ax.get_xaxis_transform(), label="open-loop step")
    axes[0].legend(fontsize=7, frameon=False, loc="upper right")
    axes[-1].set_xlabel("t (s)")
    return fig


def calibration_convergence(progress: Sequence[dict[str, Any]]) -> Figure:
    """The running estimates of a calibration (``calibration_progress`` events) against the
    number of open-loop steps: strain rate, drift and stagnation point."""
    keys = (("strain_rate_per_s", "strain rate (1/s)"),
            ("drift_um_per_s_per_V", "drift (µm/s/V)"),
            ("x_um", "stagnation x (µm)"), ("y_um", "stagnation y (µm)"))
    fig = _fig(FULL_WIDTH_IN, 3.2)
    axes = fig.subplots(1, len(keys), squeeze=False)[0]
    n_steps = [sum((p.get("steps") or {}).values()) for p in progress]
    for ax, (k, lab) in zip(axes, keys, strict=True):
        v = [_nan((p.get("estimates") or {}).get(k)) for p in progress]
        ax.plot(n_steps, v, "o-", ms=3, color="black", lw=0.8)
        ax.set_xlabel("open-loop steps")
        ax.set_title(lab, fontsize=9)
        ax.xaxis.set_major_locator(MaxNLocator(integer=True))
    return fig


def _nan(v: Any) -> float:
    try:
        return float(v)
    except (TypeError, ValueError):
        return math.nan


def batch_comparison(rows: Sequence[dict[str, Any]], keys: Sequence[tuple[str, str]]) -> Figure:
    """One panel per quantity ``(key, label)``: its value per run (bars, runs by name)."""
    names = [str(r.get("name", i)) for i, r in enumerate(rows)]
    fig = _fig(FULL_WIDTH_IN, 0.8 + 0.3 * max(len(names), 1) + 0.6)
    axes = fig.subplots(1, max(len(keys), 1), sharey=True, squeeze=False)[0]
    for ax, (k, lab) in zip(axes, keys, strict=False):
        v = [_nan(r.get(k)) for r in rows]
        ax.barh(names, np.nan_to_num(v, nan=0.0), color="0.6", edgecolor="0.3", lw=0.4)
        for i, x in enumerate(v):
            ax.text(0 if not math.isfinite(x) else x, i, " –" if not math.isfinite(x)
                    else f" {x:.3g}", va="center", fontsize=7)
        ax.set_title(lab, fontsize=9)
    axes[0].invert_yaxis()
    return fig
