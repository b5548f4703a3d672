"""Numbers against known synthetic inputs, the HTML report, the CLI and the twin check of the
conformation classifier."""

from __future__ import annotations

import base64
import json
import math
import re
import sys
from html.parser import HTMLParser
from pathlib import Path

import numpy as np
import pandas as pd
import pytest
from _analysis_sim import simulate_ar2, simulate_ou_fine
from click.testing import CliRunner
from test_datasets import FRAME_S, write_stretch_run, write_sweep_run, write_trap_run

from ekstretch.analysis import theory
from ekstretch.analysis.datasets import load_dataset
from ekstretch.analysis.report import build_report
from ekstretch.analysis.summary import (
    analyze,
    chain_conformation,
    confinement_estimate,
    molecule_profile,
)
from ekstretch.commands.analyze import analyze as analyze_cmd
from ekstretch.commands.analyze import report as report_cmd

BENCH = Path(__file__).resolve().parents[2] / "benchmarks"

# --- numbers ---------------------------------------------------------------------------------


def test_stiffness_of_known_gaussian(tmp_path: Path) -> None:
    sigma = 0.8
    rng = np.random.default_rng(0)
    n = 40_000
    p = tmp_path / "g.csv"
    pd.DataFrame({"t_s": 0.01 * np.arange(n), "x_um": rng.normal(0.3, sigma, n),
                  "y_um": rng.normal(0, 2 * sigma, n)}).to_csv(p, index=False)
    d = analyze(load_dataset(p)).to_dict()
    k_true = theory.thermal_energy_J() / (sigma * 1e-6) ** 2 * 1e9
    assert d["sigma_x_um"] == pytest.approx(sigma, rel=0.01)
    assert d["stiffness_x_nN_per_m"] == pytest.approx(k_true, rel=0.02)
    assert d["stiffness_y_nN_per_m"] == pytest.approx(k_true / 4, rel=0.02)
    assert d["gaussian_sigma_x_um"] == pytest.approx(sigma, rel=0.02)
    assert d["gaussian_centre_x_um"] == pytest.approx(0.3, abs=0.02)
    # no exposure given: the "corrected" stiffness is the measured one
    assert d["blur_corrected"] is False
    assert d["stiffness_x_blur_corrected_nN_per_m"] == d["stiffness_x_nN_per_m"]


def test_blur_correction_recovers_true_variance(tmp_path: Path) -> None:
    """OU process averaged over a full-frame exposure: the raw σ is low, the corrected one
    matches the true σ (exposure passed like --exposure-ms)."""
    tau, var, frame, sub = 0.05, 1.0, 0.05, 20
    fine = simulate_ou_fine(tau, var, frame / sub, 200_000 * sub // 10, seed=4)[0]
    x = fine.reshape(-1, sub).mean(axis=1)  # exposure = frame
    p = tmp_path / "blur.parquet"
    pd.DataFrame({"t_s": frame * np.arange(x.size), "x_um": x}).to_parquet(p)
    raw = analyze(load_dataset(p)).to_dict()
    cor = analyze(load_dataset(p, exposure_s=frame)).to_dict()
    assert raw["sigma_x_um"] ** 2 < 0.85 * var
    assert cor["sigma_x_blur_corrected_um"] ** 2 == pytest.approx(var, rel=0.05)
    assert cor["sigma_y_um"] is None  # 1-D table
    assert cor["stiffness_x_blur_corrected_nN_per_m"] < cor["stiffness_x_nN_per_m"]


def test_confinement_estimate_paper_numbers() -> None:
    c = confinement_estimate(0.5, 0.010)
    assert c.max_diffusion_um2_per_s == pytest.approx(12.5)
    assert c.min_radius_nm == pytest.approx(17.18, abs=0.05)


def test_trap_run_numbers(tmp_path: Path) -> None:
    d = analyze(load_dataset(write_trap_run(tmp_path / "t", n_hold=3000, sigma=0.5))).to_dict()
    assert d["n_samples"] == 3000  # only the hold phase
    assert d["sigma_x_um"] == pytest.approx(0.5, rel=0.04)
    assert d["temperature_K"] == 300.0 and d["exposure_s"] == 0.005
    assert d["confinement_latency_s"] == pytest.approx(FRAME_S)  # one frame by default


def _ar2_sweep(gains: list[float], drift: float = 2.3, strain: float = 1.0, D: float = 2.0,
               frame: float = 0.037, n: int = 24_000) -> dict[float, np.ndarray]:
    traces = {}
    a = math.exp(strain * frame)
    q = float(theory.ou_step_noise_variance_um2(D, strain, frame))
    for i, g in enumerate(gains):
        alpha = float(theory.exact_feedback_alpha(g * drift, strain, frame))
        traces[g] = simulate_ar2(a, alpha, q, n, seed=10 + i)
    return traces


def test_sweep_instability_gain_from_ar2(tmp_path: Path) -> None:
    """Gains 2–10 V/µm of the exact one-frame-delay trap: the paper's procedure predicts the
    instability near the exact gain (the delay-Taylor model is biased high by ≈ 8 %)."""
    gains = [2.0, 4.0, 6.0, 8.0, 10.0]
    ds = load_dataset(write_sweep_run(tmp_path / "sw", _ar2_sweep(gains), frame_s=0.037))
    s = analyze(ds)
    d = s.to_dict()
    exact = theory.feedback_gain_limits_V_per_um(2.3, 1.0, 0.037)[1]
    assert d["instability_gain_V_per_um"] == pytest.approx(exact, rel=0.15)
    assert d["instability_gain_err_V_per_um"] < 0.1 * exact
    assert [r["gain_V_per_um"] for r in d["gains"]] == gains
    gam = [r["gamma_eff_per_s"] for r in d["gains"]]
    assert all(x > y for x, y in zip(gam, gam[1:], strict=False))  # γ_eff falls with gain
    assert d["gains"][-1]["ringing_hz"] is not None  # rings at the top gain
    assert d["best_gain_V_per_um"] == 6.0  # optimum α ≈ 0.47 ⇒ 5.5 V/µm


def test_stretch_numbers(tmp_path: Path) -> None:
    taus = [0.4, 0.8, 1.2]
    ds = load_dataset(write_stretch_run(tmp_path / "st", taus, n_frames=120))
    s = analyze(ds, progress=False)
    d = s.to_dict()
    assert d["molecules_recorded"] == 3 and d["molecules_clean"] == 3
    # 30(1 − e^{−t/τ}) sampled every 50 ms for 6 s: final = median of the last 1 s; the
    # 90 % crossing is t = −τ ln(1 − 0.9 final/30) (linear interpolation error < 1 %)
    t = 0.05 * np.arange(120)
    expected = []
    for tau in taus:
        final = float(np.median(30.0 * -np.expm1(-t[t >= t[-1] - 1.0] / tau)))
        expected.append(-tau * math.log(1.0 - 0.9 * final / 30.0))
    times = [m.extension_time_s for m in s.molecules]
    np.testing.assert_allclose(times, expected, rtol=0.01)
    assert d["median_extension_time_s"] == pytest.approx(expected[1], rel=0.01)
    assert d["conformation_counts"]["dumbbell"] == 3
    assert d["seconds_per_molecule"] == pytest.approx(30.0)
    for m in s.molecules:  # classified at the first frame ≥ 50 % of the final extension
        assert m.extension_um[m.conformation_index] >= 0.5 * m.final_extension_um
        assert m.extension_um[m.conformation_index - 1] < 0.5 * m.final_extension_um


def test_molecule_profile_crops_to_the_molecule() -> None:
    rng = np.random.default_rng(0)
    img = 100.0 + rng.normal(0, 2, (60, 200))
    img[28:32, 50:150] += 50.0  # the molecule
    img[5:8, 180:190] += 80.0  # another object, not connected
    prof, (c0, r0, w, h) = molecule_profile(img, (100.0, 30.0))
    assert 45 <= c0 <= 50 and 150 <= c0 + w <= 155 and h < 20
    assert prof.sum() == pytest.approx(50.0 * 4 * 100, rel=0.05)
    empty, box = molecule_profile(100.0 + rng.normal(0, 2, (40, 40)))
    assert empty.size == 0 and box == (0, 0, 0, 0)


# --- geometric truth rule --------------------------------------------------------------------


def _blob(centre: float, n: int, rng) -> np.ndarray:
    return np.column_stack([centre + rng.normal(0, 0.3, n), rng.normal(0, 0.3, n)])


def test_chain_conformation_rules() -> None:
    rng = np.random.default_rng(1)
    line = np.column_stack([np.linspace(0, 20, 41), np.zeros(41)])
    assert chain_conformation(line) == "extended"
    coil = _blob(0, 40, rng)
    assert chain_conformation(coil) == "coiled"
    dumbbell = np.vstack([_blob(0, 15, rng), line, _blob(20, 15, rng)])
    assert chain_conformation(dumbbell) == "dumbbell"
    half = np.vstack([line, _blob(20, 15, rng)])
    assert chain_conformation(half) == "half-dumbbell"
    hairpin = np.vstack([line, line[::-1][1:] + [0, 0.5]])  # both ends at x = 0
    assert chain_conformation(hairpin) == "folded"
    tip_fold = np.vstack([line, np.column_stack([np.linspace(20, 14, 13), np.full(13, 0.5)])])
    assert chain_conformation(tip_fold) == "folded"  # end 6 µm inside the extent
    z = np.vstack([line[:21], np.column_stack([np.linspace(10, 6, 9), np.full(9, 0.5)]),
                   np.column_stack([np.linspace(6, 20, 29), np.full(29, 1.0)])])
    assert chain_conformation(z) == "kinked"
    # a bead-spring chain: compressed end springs still hold L/(N − 1) of contour each
    springs = np.column_stack([np.r_[0, 0.3, 0.6, np.linspace(1, 19, 10), 19.4, 19.7, 20],
                               np.zeros(16)])
    assert chain_conformation(springs) == "extended"
    assert chain_conformation(springs, contour_um=75.0) == "dumbbell"


def test_twin_image_profile_matches_chain() -> None:
    """Two T4 chains stretched in the twin: the extension measured from the rendered frames
    is within 1.5 µm of the chains' true extent (image ≥ truth: PSF + exposure blur), and
    every frame yields a stretched (not coiled) label. The accuracy against the geometric rule
    is measured on 40 chains by the benchmark (docs/analysis.md)."""
    sys.path.insert(0, str(BENCH))
    try:
        import bench_report
    finally:
        sys.path.remove(str(BENCH))
    recs = bench_report.simulate_conformations(2, seed=1, stretch_s=6.0)
    assert len(recs) == 6
    for r in recs:
        assert -0.2 < r["image_extension_um"] - r["true_extension_um"] < 1.5
        assert r["image"] not in ("coiled", "unclassified")
    rep = bench_report.conformation_report(recs)
    assert rep["n"] == 6 and 0.0 <= rep["accuracy"] <= 1.0


# --- report ----------------------------------------------------------------------------------


class _Checker(HTMLParser):
    VOID = {"meta", "img", "br", "hr", "input", "link"}

    def __init__(self) -> None:
        super().__init__()
        self.stack: list[str] = []
        self.ids: set[str] = set()
        self.imgs: list[str] = []
        self.errors: list[str] = []

    def handle_starttag(self, tag: str, attrs: list) -> None:
        a = dict(attrs)
        if "id" in a:
            self.ids.add(a["id"])
        if tag == "img":
            self.imgs.append(a.get("src", ""))
        if tag not in self.VOID:
            self.stack.append(tag)

    def handle_endtag(self, tag: str) -> None:
        if not self.stack or self.stack[-1] != tag:
            self.errors.append(f"unbalanced </{tag}>")
        else:
            self.stack.pop()


def check_html(text: str, sections: set[str], figure_ids: set[str]) -> None:
    """Well-formed, self-contained (no http(s) reference; images embedded; links only to the
    figure files beside it or within the page), expected sections and figures, every image a
    decodable PNG, the conditions section first."""
    assert text.startswith("<!DOCTYPE html>")
    assert not re.search(r"https?://", text)
    assert not re.search(r"""src=["'](?!data:)""", text)
    assert not re.search(r"""href=["'](?![\w.]+_figures/[\w.-]+\.(png|svg)["']|#)""", text)
    assert re.search(r'<section id="(\w+)"', text).group(1) == "conditions"
    c = _Checker()
    c.feed(text)
    assert not c.errors and not c.stack
    assert sections <= c.ids, sections - c.ids
    assert figure_ids <= c.ids, figure_ids - c.ids
    assert c.imgs
    for src in c.imgs:
        assert src.startswith("data:image/png;base64,")
        assert base64.b64decode(src.split(",", 1)[1])[:8] == b"\x89PNG\r\n\x1a\n"


def test_report_trap(tmp_path: Path) -> None:
    ds = load_dataset(write_trap_run(tmp_path / "t", n_hold=800))
    rep = build_report(ds, analyze(ds))
    text = rep.html
    check_html(text, {"conditions", "summary", "trap", "truth", "numbers"},
               {"fig-trap-trajectories", "fig-trap-xy", "fig-trap-histograms", "fig-trap-psd"})
    assert "stiffness_x_blur_corrected_nN_per_m" in text
    assert {f.fig_id for f in rep.figures} == {"fig-trap-trajectories", "fig-trap-xy",
                                                "fig-trap-histograms", "fig-trap-psd"}


def test_report_sweep(tmp_path: Path) -> None:
    ds = load_dataset(write_sweep_run(tmp_path / "sw", _ar2_sweep([2.0, 6.0, 10.0], n=3000),
                                      frame_s=0.037))
    text = build_report(ds, analyze(ds)).html
    check_html(text, {"summary", "sweep-asap"},
               {"fig-asap-sweep-rms", "fig-asap-sweep-psd", "fig-asap-sweep-gamma"})
    assert "instability_gain_V_per_um" in text


def test_report_stretch_and_sort(tmp_path: Path) -> None:
    extra = {1: {"class": "long", "side": "right"}, 2: {"class": "short", "side": "left"}}
    ds = load_dataset(write_stretch_run(tmp_path / "st", [0.5, 1.0], extra_columns=extra))
    text = build_report(ds, analyze(ds, progress=False)).html
    check_html(text, {"summary", "stretch", "sort"},
               {"fig-stretch-series", "fig-stretch-aligned", "fig-extension-time",
                "fig-conformation-examples", "fig-conformation-snapshots", "fig-sort",
                "fig-conformation-counts"})


# --- CLI -------------------------------------------------------------------------------------


def test_cli_analyze_json_and_text(tmp_path: Path) -> None:
    run = write_trap_run(tmp_path / "t", n_hold=600)
    r = CliRunner().invoke(analyze_cmd, [str(run), "--json", "--exposure-ms", "0"])
    assert r.exit_code == 0, r.output
    d = json.loads(r.output)
    assert d["kind"] == "trap" and d["exposure_s"] == 0.0
    for key in ("sigma_x_um", "sigma_y_um", "stiffness_x_nN_per_m",
                "stiffness_x_blur_corrected_nN_per_m", "confinement_min_radius_nm"):
        assert isinstance(d[key], float)
    r = CliRunner().invoke(analyze_cmd, [str(run), "--radius-um", "1", "--latency-ms", "10"])
    assert r.exit_code == 0 and "confinement_max_diffusion_um2_per_s" in r.output
    assert "50" in r.output.split("confinement_max_diffusion_um2_per_s")[1].split("\n")[0]


def test_cli_sweep_and_stretch(tmp_path: Path) -> None:
    sw = write_sweep_run(tmp_path / "sw", _ar2_sweep([2.0, 6.0, 10.0], n=3000), frame_s=0.037)
    r = CliRunner().invoke(analyze_cmd, [str(sw), "--json"])
    d = json.loads(r.output)
    assert len(d["gains"]) == 3 and d["instability_gain_V_per_um"] > 10
    st = write_stretch_run(tmp_path / "st", [0.5])
    r = CliRunner().invoke(analyze_cmd, [str(st), "--json", "--no-conformations"])
    d = json.loads(r.output)
    assert d["molecules_recorded"] == 1 and d["conformation_counts"]["unclassified"] == 1


def test_cli_report_default_and_out(tmp_path: Path) -> None:
    run = write_trap_run(tmp_path / "t")
    r = CliRunner().invoke(report_cmd, [str(run)])
    assert r.exit_code == 0, r.output
    assert (run / "report.html").exists() and "wrote" in r.output
    table = tmp_path / "x.csv"
    pd.DataFrame({"x_um": np.random.default_rng(0).normal(0, 1, 300)}).to_csv(table, index=False)
    out = tmp_path / "r" / "..." / "mine.html"
    r = CliRunner().invoke(report_cmd, [str(table), "--frame-ms", "10", "--out", str(out)])
    assert r.exit_code == 1 and "cannot write" in r.output
    out = tmp_path / "mine.html"
    r = CliRunner().invoke(report_cmd, [str(table), "--frame-ms", "10", "--out", str(out)])
    assert r.exit_code == 0, r.output
    check_html(out.read_text(), {"summary", "trap"}, {"fig-trap-trajectories"})


def test_cli_bad_inputs(tmp_path: Path) -> None:
    bad = tmp_path / "bad.csv"
    pd.DataFrame({"t_s": [0.0, 0.1, 0.2], "pos": [1.0, 2.0, 3.0]}).to_csv(bad, index=False)
    r = CliRunner().invoke(analyze_cmd, [str(bad)])
    assert r.exit_code == 1
    assert "missing column(s) x_um" in r.output and "Traceback" not in r.output
    (tmp_path / "folder").mkdir()
    r = CliRunner().invoke(report_cmd, [str(tmp_path / "folder")])
    assert r.exit_code == 1 and "not an ekstretch run folder" in r.output
    only_x = tmp_path / "only_x.csv"
    pd.DataFrame({"x_um": [1.0, 2.0, 3.0]}).to_csv(only_x, index=False)
    r = CliRunner().invoke(analyze_cmd, [str(only_x)])
    assert r.exit_code == 1 and "--frame-ms" in r.output
