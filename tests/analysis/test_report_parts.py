"""Parts of the reports against independent expectations: integer count ticks, a failed fit
shown as failed (never as a number), the conditions table's strain rate and Weissenberg
number, the twin's truth kept out of the measured tables, the relaxation curves, and a sort
legend that no longer covers the trajectories."""

from __future__ import annotations

import re
from pathlib import Path

import numpy as np
import pandas as pd
import pytest
from test_datasets import write_stretch_run, write_trap_run

from ekstretch.analysis import figures
from ekstretch.analysis.datasets import load_dataset
from ekstretch.analysis.report import build_report, relaxation_curves
from ekstretch.analysis.report_conditions import conditions, is_truth_key, split_truth
from ekstretch.analysis.summary import analyze, analyze_molecule, stretch_summary


def _ticks_in_view(ax, axis: str = "y") -> np.ndarray:
    lo, hi = ax.get_ylim() if axis == "y" else ax.get_xlim()
    t = np.asarray(ax.get_yticks() if axis == "y" else ax.get_xticks(), float)
    return t[(t >= lo - 1e-9) & (t <= hi + 1e-9)]


def test_extension_time_histogram_has_integer_count_ticks() -> None:
    """Three molecules (at most 2 per bin): matplotlib's default locator would put ticks at
    0.25/0.5 counts; the report's histogram has integer ticks only."""
    t = np.linspace(0, 6, 121)
    mols = [analyze_molecule(t, 30 * -np.expm1(-t / tau), molecule_id=i)
            for i, tau in enumerate((0.5, 0.55, 1.5))]
    fig = figures.extension_time_histogram(stretch_summary(mols))
    figures.to_png(fig)  # lay it out
    ticks = _ticks_in_view(fig.axes[0])
    assert ticks.size >= 2 and np.all(ticks == np.round(ticks)), ticks
    assert max(fig.axes[0].patches, key=lambda p: p.get_height()).get_height() == 2
    bars = figures.counts_bar({"dumbbell": 1, "folded": 2, "extended": 0})
    figures.to_png(bars)
    xt = _ticks_in_view(bars.axes[0], "x")
    assert np.all(xt == np.round(xt)), xt


def test_failed_psd_fit_is_printed_as_failed(tmp_path: Path) -> None:
    """White noise (every frame independent) has its corner frequency above the Nyquist
    frequency: the Lorentzian fit must be reported as failed with that reason, no number in
    its cells, and the one stiffness of the main table falls back to an estimate that
    succeeded, named."""
    ds = load_dataset(write_trap_run(tmp_path / "t", n_hold=1500, sigma=0.5))
    text = build_report(ds, analyze(ds), svg=False).html
    details = text[text.index('id="trap-details"'):]
    details = details[:details.index("</table>")]
    row = re.search(r"x\.psd_fit\.stiffness_nN_per_m</td><td>(.*?)</td><td>(.*?)</td>"
                    r"<td[^>]*>.*?</td><td[^>]*>(.*?)</td>", details)
    assert row is not None
    value, err, status = row.groups()
    assert value == "–" and err == "–"
    assert "failed:" in status and "Nyquist" in status
    main = text[text.index('id="trap-main"'):]
    main = main[:main.index("</table>")]
    assert main.count("stiffness k_x") == 1
    assert "(stiffness_x_" in main and "psd_fit" not in main.split("stiffness k_x")[1][:80]
    # the figure says so on the panel
    fig = figures.trap_psd([("x", _white_spectrum(), {"ok": False, "reason": "f_c above the "
                                                      "Nyquist frequency"})], 0.0)
    texts = [t.get_text() for t in fig.axes[0].texts]
    assert any(t.startswith("fit failed: f_c above") for t in texts)
    assert not any(line.get_label() == "Lorentzian fit" for line in fig.axes[0].lines)


def _white_spectrum():
    from ekstretch.analysis import spectra

    return spectra.psd_welch(np.random.default_rng(0).normal(0, 1, 2048), 0.01, 256)


def test_conditions_of_a_stretch_run() -> None:
    meta = {"run_kind": "stretch", "seed": 7, "backend": "sim", "hardware_profile": None,
            "software_version": "9.9", "wall_time_iso": "t0",
            "settings": {"object": {"name": "t4", "kind": "dna", "relaxation_time_s": 6.0,
                                    "contour_length_um": 73.2},
                         "timing": {"frame_s": 0.05, "exposure_s": 0.02},
                         "control": {"controller": "proportional", "timing": "asap"},
                         "device": {"temperature_K": 293.15}},
            "plan": {"search_V": 20.0, "stretch_V": 50.0, "gain_V_per_um": 2.2,
                     "equilibrate_s": 10.0, "duration_s": 600.0},
            "calibration": {"method": "streak+held", "strain_rate_per_s_per_V": 0.016,
                            "strain_rate_sigma_per_s_per_V": 0.0002,
                            "drift_um_per_s_per_V": 2.4, "stagnation_px": [615.0, 611.0],
                            "stagnation_sigma_px": [0.7, 0.7], "pixel_um": 0.183}}
    rows = {c.key: c for c in conditions(meta, {"object": "t4", "seed": 7})}
    assert len(rows) == len(conditions(meta, {}))  # one row per quantity whatever the source
    assert rows["strain_rate_per_s"].value == pytest.approx(0.016 * 50.0)
    assert rows["weissenberg_number"].value == pytest.approx(0.016 * 50.0 * 6.0)
    assert rows["object"].source == "summary.json" and rows["strain_rate_per_s"].source \
        == "run.json"
    assert rows["frame_time_s"].value == 0.05 and rows["exposure_s"].value == 0.02
    assert rows["controller"].value == "proportional"
    assert rows["calibration.strain_rate_per_s_per_V"].value == "0.016 ± 0.0002"
    assert rows["hardware_profile"].value == "none" and rows["software_version"].value == "9.9"
    # a sort mixture has no single relaxation time: no Wi
    sort = {c.key for c in conditions({**meta, "run_kind": "sort"}, {})}
    assert "weissenberg_number" not in sort and "strain_rate_per_s" in sort


def test_truth_keys_are_split_off() -> None:
    d = {"sigma_x_um": 1.0, "true_broken": 1, "broken_true_count": 2, "purity_left": 1.0,
         "recovery": 0.5, "truth_strain_rate_error_rel": 0.01, "broken_flag_precision": 1.0,
         "diffusion_configured_um2_per_s": 2.0, "diffusion_um2_per_s": 2.1, "sent_left": 3,
         "misclassified": 0}
    measured, truth = split_truth(d)
    assert set(measured) == {"sigma_x_um", "diffusion_um2_per_s", "sent_left"}
    assert not is_truth_key("stiffness_x_nN_per_m") and is_truth_key("recovery_t4")


def test_relaxation_curves_from_relax_frames() -> None:
    t = np.arange(10) * 0.1
    frames = pd.DataFrame({
        "t_s": np.r_[t, 5 + t, 9 + t[:4]],
        "state": ["relax"] * 10 + ["relax"] * 10 + ["search"] * 4,
        "molecule_id": [3] * 10 + [4] * 10 + [-1] * 4,
        "extension_um": np.r_[30 * np.exp(-t), 20 * np.exp(-t), np.zeros(4)]})
    curves = relaxation_curves(frames)
    assert [c[0] for c in curves] == ["#3", "#4"]
    for (_, tc, e), e0 in zip(curves, (30.0, 20.0), strict=True):
        np.testing.assert_allclose(tc, t)  # time since field-off, from 0
        np.testing.assert_allclose(e, e0 * np.exp(-t))
    assert relaxation_curves(frames[frames["state"] != "relax"]) == []


def test_sort_legend_is_beside_the_axes() -> None:
    """The legend of the sort figure sits right of the axes, so it covers no trajectory."""
    t = np.linspace(0, 10, 50)
    mols = [(f"#{i} long → right", t, 40 * np.sin(t / 3 + i), 10 + i + 0 * t)
            for i in range(6)]
    from matplotlib.backends.backend_agg import FigureCanvasAgg

    fig = figures.sort_trajectories(mols)
    canvas = FigureCanvasAgg(fig)
    canvas.draw()
    ax = fig.axes[0]
    r = canvas.get_renderer()
    leg = ax.get_legend().get_window_extent(r)
    assert leg.x0 >= ax.get_window_extent(r).x1


def test_stretch_report_plots_the_recorded_relaxation(tmp_path: Path) -> None:
    """Frames recorded with the field off after the stretch (state relax) are plotted as the
    relaxation, and are not part of the stretching statistics: the final extension and the
    extension time equal those of the same run without them."""
    taus = [0.5, 1.0]
    with_relax = load_dataset(write_stretch_run(tmp_path / "r", taus, relax_frames=40))
    without = load_dataset(write_stretch_run(tmp_path / "n", taus))
    a, b = analyze(with_relax, classify=False), analyze(without, classify=False)
    for m, n in zip(a.molecules, b.molecules, strict=True):
        assert m.final_extension_um == pytest.approx(n.final_extension_um)
        assert m.extension_time_s == pytest.approx(n.extension_time_s)
        assert m.t_s.size == n.t_s.size
    text = build_report(with_relax, a, svg=False).html
    assert '<figure id="fig-stretch-relaxation">' in text
    assert "not recorded" not in text[text.index('id="stretch"'):text.index('id="summary"')]
    text = build_report(without, b, svg=False).html
    assert '<p class="note" id="fig-stretch-relaxation">Relaxation after field-off: not ' \
        "recorded" in text
