"""Every report kind (trap, sweep, stretch, sort, calibrate, and the combined batch report)
written by the CLI from a short twin run and opened in headless Chromium: the conditions table
comes first, the expected figures are there and decoded (naturalWidth > 0), every figure is
written beside the HTML as PNG and SVG, and the twin's truth sits in its own section.

The runs are short (seconds of experiment time, the twin's exact calibration) and made once
per module."""

from __future__ import annotations

import json
from pathlib import Path

import pytest
from click.testing import CliRunner

from ekstretch.cli import main
from ekstretch.protocols.calibrate import write_truth_calibration

TRAP_FIGS = {"fig-trap-trajectories", "fig-trap-xy", "fig-trap-histograms", "fig-trap-psd"}
SWEEP_FIGS = {"fig-asap-sweep-rms", "fig-asap-sweep-psd", "fig-asap-sweep-gamma"}
STRETCH_FIGS = {"fig-stretch-series", "fig-stretch-aligned", "fig-stretch-strain",
                "fig-stretch-wi", "fig-extension-time", "fig-conformation-counts"}
SORT_FIGS = {"fig-sort", "fig-sort-relaxation", "fig-stretch-aligned", "fig-extension-time"}
NARROW = {"fig-calibration-streak"}
CALIBRATE_FIGS = {"fig-calibration-streak", "fig-calibration-steps",
                  "fig-calibration-convergence"}


@pytest.fixture(scope="module")
def twin_runs(tmp_path_factory):
    """Factory: kind → run folder (made on first use, by the CLI, with truth calibrations)."""
    root = tmp_path_factory.mktemp("runs")
    made: dict[str, Path] = {}
    cals = {p: write_truth_calibration(root / f"cal_{p}.json", p)
            for p in ("bead190", "t4", "lambda")}
    args = {
        "trap": ["trap", "--object", "bead190", "--voltage", "20", "--gain", "1.1",
                 "--duration", "4", "--seed", "2", "--calibration", str(cals["bead190"])],
        "sweep": ["sweep", "--object", "bead190", "--voltage", "50", "--gains", "3,6",
                  "--timing", "asap", "--duration", "3", "--seed", "1", "--calibration",
                  str(cals["bead190"])],
        "stretch": ["stretch", "--object", "t4", "--duration", "40", "--equilibrate", "2",
                    "--relax", "2s", "--seed", "1", "--calibration", str(cals["t4"])],
        "sort": ["sort", "--duration", "40", "--seed", "1", "--calibration",
                 str(cals["lambda"])],
        "calibrate": ["calibrate", "--object", "bead190", "--seed", "1", "--streak", "2s"],
    }

    def make(kind: str) -> Path:
        if kind not in made:
            out = root / kind
            r = CliRunner().invoke(main, [*args[kind], "--out", str(out)])
            assert r.exit_code == 0, r.output
            made[kind] = out
        return made[kind]

    return make


def _report(run: Path) -> Path:
    r = CliRunner().invoke(main, ["report", str(run), "--no-conformations"]
                           if json.loads((run / "run.json").read_text())["run_kind"]
                           in ("stretch", "sort") else ["report", str(run)])
    assert r.exit_code == 0, r.output
    assert "PNG + SVG" in r.output
    return run / "report.html"


def check_in_browser(page, html_path: Path, figure_ids: set[str]) -> dict:
    """Open the report in Chromium; the checks every report shares. Returns what the page
    showed (section ids in order, decoded image sizes by figure id)."""
    page.goto(html_path.as_uri())
    page.wait_for_load_state("load")
    info = page.evaluate("""() => ({
        sections: [...document.querySelectorAll('section')].map(s => s.id),
        firstTable: document.querySelector('table') && document.querySelector('table').id,
        images: Object.fromEntries([...document.querySelectorAll('figure')].map(f => {
            const img = f.querySelector('img');
            return [f.id, img ? [img.complete, img.naturalWidth, img.naturalHeight,
                                 img.getBoundingClientRect().width] : null];
        })),
        ids: [...document.querySelectorAll('[id]')].map(e => e.id),
        links: [...document.querySelectorAll('figcaption a')].map(a => a.getAttribute('href')),
        truthText: (document.getElementById('truth') || {}).innerText || '',
        bodyWidth: document.body.getBoundingClientRect().width,
    })""")
    assert not page.js_errors
    assert info["sections"][0].startswith("conditions"), info["sections"]
    assert info["firstTable"].startswith("conditions-table"), info["firstTable"]
    missing = figure_ids - set(info["ids"])
    assert not missing, missing
    for fid in figure_ids & set(info["images"]):
        complete, w, h, shown_w = info["images"][fid]
        assert complete and w > 0 and h > 0, (fid, info["images"][fid])
        wide = 0.55 if fid in NARROW else 0.9  # full width; a square image at 60 %
        assert shown_w > wide * info["bodyWidth"] - 100, (fid, shown_w)
    # every figure also as PNG and SVG beside the HTML, linked under it
    fig_dir = html_path.parent / "report_figures"
    for fid in info["images"]:
        png, svg = fig_dir / f"{fid}.png", fig_dir / f"{fid}.svg"
        assert png.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
        assert svg.read_text()[:200].lstrip().startswith("<?xml")
        assert f"report_figures/{fid}.png" in info["links"]
        assert f"report_figures/{fid}.svg" in info["links"]
    assert "truth" in info["sections"]
    return info


def _conditions(page) -> dict[str, str]:
    return page.evaluate("""() => Object.fromEntries(
        [...document.querySelectorAll('table.conditions tr')].slice(1).map(
            r => [r.cells[0].innerText, r.cells[1].innerText]))""")


def test_trap_report_in_chromium(twin_runs, page):
    info = check_in_browser(page, _report(twin_runs("trap")), TRAP_FIGS)
    cond = _conditions(page)
    for key in ("object", "seed", "voltage_V", "gain_V_per_um", "frame_time_s", "exposure_s",
                "controller", "strain_rate_per_s", "calibration.method", "backend",
                "hardware_profile", "software_version"):
        assert key in cond, key
    assert cond["object"] == "bead190" and cond["seed"] == "2" and cond["voltage_V"] == "20"
    assert cond["calibration.method"] == "truth" and cond["controller"] == "proportional"
    # one stiffness in the main table, its method named; the others in the details table
    main = page.evaluate("""() => [...document.querySelectorAll('#trap-main tr')].map(
        r => r.innerText)""")
    assert sum("stiffness k_x" in r for r in main) == 1
    details = page.inner_text("#trap-details")
    assert "x.psd_fit.stiffness_nN_per_m" in details
    assert "stiffness_x_gaussian_nN_per_m" in details
    assert "diffusion_configured_um2_per_s" in info["truthText"]  # the twin's D, not measured
    assert "diffusion_configured_um2_per_s" not in page.inner_text("#run-summary")


def test_sweep_report_in_chromium(twin_runs, page):
    check_in_browser(page, _report(twin_runs("sweep")), SWEEP_FIGS)
    cond = _conditions(page)
    assert cond["gains_V_per_um"] == "3, 6" and cond["voltage_V"] == "50"


def test_stretch_report_in_chromium(twin_runs, page):
    run = twin_runs("stretch")
    info = check_in_browser(page, _report(run), STRETCH_FIGS)
    cond = _conditions(page)
    summary = json.loads((run / "summary.json").read_text())
    for key in ("stretch_voltage_V", "strain_rate_per_s", "weissenberg_number",
                "settings.object.relaxation_time_s"):
        assert key in cond, key
    # Wi = ε̇·τ, ε̇ = calibrated strain rate per volt × Vs (independent of the report code)
    meta = json.loads((run / "run.json").read_text())
    rate = meta["calibration"]["strain_rate_per_s_per_V"] * meta["plan"]["stretch_V"]
    assert summary["strain_rate_per_s"] == pytest.approx(rate)
    assert summary["weissenberg_number"] == pytest.approx(
        rate * meta["settings"]["object"]["relaxation_time_s"])
    # --relax 2s: the relaxation after field-off is recorded and plotted
    assert "fig-stretch-relaxation" in info["images"]
    assert "not recorded" not in page.inner_text("#stretch")
    assert "true_broken" in info["truthText"] or "broken_true_count" in info["truthText"]
    assert "broken_true_count" not in page.inner_text("#summary")


def test_sort_report_in_chromium(twin_runs, page):
    info = check_in_browser(page, _report(twin_runs("sort")), SORT_FIGS)
    assert "fig-sort-relaxation" in info["images"]  # sort runs relax with the field off
    cond = _conditions(page)
    assert cond["run_kind"] == "sort" and "mixture" in cond and "classifier" in cond
    assert "weissenberg_number" not in cond  # a mixture has no single τ
    decisions = page.inner_text("#sort-decisions")
    assert "sent_left" in decisions and "purity" not in decisions
    assert "purity" in info["truthText"] and "recovery" in info["truthText"]
    assert page.query_selector("#truth #sort-confusion") is not None


@pytest.mark.slow
def test_calibrate_report_in_chromium(twin_runs, page):
    info = check_in_browser(page, _report(twin_runs("calibrate")), CALIBRATE_FIGS)
    results = page.inner_text("#calibration-results")
    assert "strain_rate_per_s_per_V" in results and "drift_um_per_s_per_V" in results
    assert "truth_strain_rate_error_rel" in info["truthText"]
    assert "truth_" not in results


def test_batch_report_in_chromium(twin_runs, page, tmp_path):
    runs = [twin_runs("trap"), twin_runs("stretch")]
    out = tmp_path / "batch"
    r = CliRunner().invoke(main, ["analyze", *map(str, runs), "--out", str(out),
                                  "--no-conformations"])
    assert r.exit_code == 0, r.output
    info = check_in_browser(page, out / "report.html",
                            {"fig-batch-trap", "fig-batch-stretch", "fig-batch-wi"})
    assert info["sections"][:4] == ["conditions", "runs", "compare", "molecules"]
    assert {"conditions-table-1", "conditions-table-2", "runs-table",
            "molecules-table"} <= set(info["ids"])
    import pandas as pd

    mols = pd.read_parquet(out / "molecules.parquet")
    rows = page.evaluate("() => document.querySelectorAll('#molecules-table tr').length")
    assert rows == len(mols) + 1 > 1  # every molecule × run, plus the header
