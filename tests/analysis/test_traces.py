"""``ekstretch analyze TABLE``: simulated OU traces (κ, γ known) with and without exposure blur,
irregular time stamps, one-column files, NaN rows, too-short tables, and a fuzzed reader."""

from __future__ import annotations

import json
import math

import numpy as np
import pytest
from _analysis_sim import simulate_ou_camera
from click.testing import CliRunner
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from ekstretch.analysis import theory
from ekstretch.analysis.traces import (
    MIN_SAMPLES,
    TraceInputError,
    analyze_trace,
    read_trace,
)
from ekstretch.commands.analyze import analyze

# a 1 µm bead in water at 293.15 K held by an optical-tweezer-like spring
KT_J = theory.thermal_energy_J(293.15)
DRAG_KG_PER_S = 6 * math.pi * 1.0e-3 * 0.5e-6  # γ = 6πηr
CORNER_HZ = 5.0
STIFFNESS_N_PER_M = 2 * math.pi * CORNER_HZ * DRAG_KG_PER_S  # κ = 2π f_c γ
D_UM2_PER_S = KT_J / DRAG_KG_PER_S * 1e12
STIFFNESS_NN_PER_M = STIFFNESS_N_PER_M * 1e9
FRAME_S, EXPOSURE_S, N_FRAMES = 0.020, 0.010, 160_000


def _write_csv(path, t, x, y=None, header=True):
    cols = [t, x] if y is None else [t, x, y]
    names = "t_s,x_um" if y is None else "t_s,x_um,y_um"
    np.savetxt(path, np.column_stack(cols), delimiter=",", header=names if header else "",
               comments="", fmt="%.9g")
    return path


def _run(*args):
    res = CliRunner().invoke(analyze, [str(a) for a in args])
    return res


@pytest.fixture(scope="module")
def ou_tables(tmp_path_factory):
    d = tmp_path_factory.mktemp("ou")
    t = FRAME_S * np.arange(N_FRAMES)
    sharp = simulate_ou_camera(CORNER_HZ, D_UM2_PER_S, FRAME_S, 0.0, N_FRAMES, seed=21)
    blurred = simulate_ou_camera(CORNER_HZ, D_UM2_PER_S, FRAME_S, EXPOSURE_S, N_FRAMES,
                                 seed=22)
    return _write_csv(d / "sharp.csv", t, sharp), _write_csv(d / "blurred.csv", t, blurred)


def _check_recovers(fit: dict, rel: float = 0.02) -> None:
    assert fit["ok"], fit["reason"]
    assert fit["corner_frequency_hz"] == pytest.approx(CORNER_HZ, rel=rel)
    assert fit["diffusion_um2_per_s"] == pytest.approx(D_UM2_PER_S, rel=rel)
    assert fit["stiffness_nN_per_m"] == pytest.approx(STIFFNESS_NN_PER_M, rel=rel)
    for k in ("corner_frequency_hz", "diffusion_um2_per_s", "stiffness_nN_per_m"):
        assert 0 < fit[f"{k}_err"] < 0.02 * fit[k]


def test_ou_trace_without_blur_recovers_kappa_fc_and_d(ou_tables) -> None:
    res = _run(ou_tables[0], "--json")
    assert res.exit_code == 0, res.output
    d = json.loads(res.output)
    assert d["timestamps"]["resampled"] is False
    assert d["exposure_s"] is None and "none" in d["blur_correction"]
    _check_recovers(d["x"]["psd_fit"])
    eq = d["x"]["equipartition"]
    assert eq["stiffness_nN_per_m"] == pytest.approx(STIFFNESS_NN_PER_M, rel=0.02)
    assert d["recommended"]["stiffness_x_nN_per_m"] == d["x"]["psd_fit"]["stiffness_nN_per_m"]


def test_ou_trace_with_10ms_blur_recovers_kappa_fc_and_d(ou_tables) -> None:
    res = _run(ou_tables[1], "--json", "--exposure-ms", EXPOSURE_S * 1e3)
    assert res.exit_code == 0, res.output
    d = json.loads(res.output)
    x = d["x"]
    _check_recovers(x["psd_fit_blur_corrected"])
    eqb = x["equipartition_blur_corrected"]
    assert eqb["stiffness_nN_per_m"] == pytest.approx(STIFFNESS_NN_PER_M, rel=0.02)
    # without the correction the same data are clearly off (β = 2π f_c t_e = 0.31)
    raw = x["psd_fit"]
    assert abs(raw["corner_frequency_hz"] / CORNER_HZ - 1) > 0.1
    assert abs(raw["diffusion_um2_per_s"] / D_UM2_PER_S - 1) > 0.1
    assert x["equipartition"]["stiffness_nN_per_m"] > 1.07 * STIFFNESS_NN_PER_M
    assert d["recommended"]["method"].startswith("PSD fit of the blur-corrected")


def test_temperature_option_scales_stiffness_and_is_validated(ou_tables) -> None:
    a = json.loads(_run(ou_tables[0], "--json").output)
    b = json.loads(_run(ou_tables[0], "--json", "--temperature-K", 310).output)
    ratio = b["x"]["psd_fit"]["stiffness_nN_per_m"] / a["x"]["psd_fit"]["stiffness_nN_per_m"]
    assert ratio == pytest.approx(310 / 293.15, rel=1e-9)
    for bad in ("-1", "0", "nan", "inf", "5000"):
        res = _run(ou_tables[0], "--temperature-K", bad)
        assert res.exit_code != 0 and "temperature" in res.output
        assert "Traceback" not in res.output


def test_trap_trace_with_short_steps_among_35ms_frames_is_resampled(tmp_path) -> None:
    """The tool's own trap export: 7.7-ms steps among 35-ms frames."""
    n = 2000
    steps = np.full(n - 1, 0.035)
    steps[[100, 400, 401, 900, 1500]] = 0.0077
    t = np.concatenate([[0.0], np.cumsum(steps)])
    rng = np.random.default_rng(5)
    x = rng.normal(0, 0.3, n)
    y = rng.normal(0, 0.5, n)
    res = _run(_write_csv(tmp_path / "trap.csv", t, x, y), "--json")
    assert res.exit_code == 0, res.output
    d = json.loads(res.output)
    ts = d["timestamps"]
    assert ts["resampled"] is True and ts["n_irregular_steps"] == 5
    assert "linear interpolation" in ts["method"] and "35 ms" in ts["method"]
    assert "5 of 1999" in ts["reason"]
    assert d["frame_s"] == pytest.approx(0.035)
    assert d["n_samples"] == int(np.floor(t[-1] / 0.035)) + 1
    assert "y" in d
    human = _run(tmp_path / "trap.csv")
    assert human.exit_code == 0 and "linear interpolation" in human.output


def test_one_column_file_with_frame_ms(tmp_path) -> None:
    x = simulate_ou_camera(CORNER_HZ, D_UM2_PER_S, FRAME_S, 0.0, 20_000, seed=3)
    p = tmp_path / "x.txt"
    np.savetxt(p, x, fmt="%.9g")
    no = _run(p)
    assert no.exit_code != 0 and "--frame-ms" in no.output and "Expected" not in no.output
    res = _run(p, "--json", "--frame-ms", FRAME_S * 1e3)
    assert res.exit_code == 0, res.output
    d = json.loads(res.output)
    assert d["time_source"] == "row number × frame time"
    assert d["x"]["psd_fit"]["corner_frequency_hz"] == pytest.approx(CORNER_HZ, rel=0.05)


def test_nan_rows_dropped_and_counted_or_refused(tmp_path) -> None:
    t = FRAME_S * np.arange(500)
    x = np.random.default_rng(1).normal(0, 0.1, 500)
    x[[3, 50, 51, 200]] = np.nan
    x[[300, 301]] = [np.inf, -np.inf]
    res = _run(_write_csv(tmp_path / "nan.csv", t, x), "--json")
    assert res.exit_code == 0, res.output
    d = json.loads(res.output)
    assert d["n_dropped_rows"] == 6 and d["n_rows"] == 500
    assert "dropped 6 of 500 rows" in d["notes"][0]
    assert d["timestamps"]["resampled"] is True  # the dropped rows leave gaps
    human = _run(tmp_path / "nan.csv")
    assert "warning: dropped 6 of 500 rows" in human.output
    x[:150] = np.nan
    res = _run(_write_csv(tmp_path / "mostly_nan.csv", t, x))
    assert res.exit_code != 0 and "refusing" in res.output


def test_short_and_malformed_tables_give_one_line_errors(tmp_path) -> None:
    short = _write_csv(tmp_path / "three.csv", [0.0, 0.02, 0.04], [0.1, 0.2, 0.1])
    res = _run(short)
    assert res.exit_code != 0 and f"need at least {MIN_SAMPLES}" in res.output
    lines = ["t_s,x_um,y_um"] + [f"{i * 0.02},{i % 3},{i % 5}" for i in range(100)]
    lines[10] = "0.18,1,2,3,4,5,6,7"
    (tmp_path / "ragged.csv").write_text("\n".join(lines))
    res = _run(tmp_path / "ragged.csv")
    assert res.exit_code != 0
    assert "line 11 has 8 fields, expected 3" in res.output
    (tmp_path / "names.csv").write_text("time,pos\n" + "\n".join(f"{i},{i}" for i in range(99)))
    res = _run(tmp_path / "names.csv")
    assert "missing column(s) x_um" in res.output
    (tmp_path / "word.csv").write_text("t_s,x_um\n" + "\n".join(
        f"{i},{'abc' if i == 7 else i}" for i in range(99)))
    assert "line 9: x_um = 'abc' is not a number" in _run(tmp_path / "word.csv").output
    for r in (res,):
        assert len(r.output.strip().splitlines()) == 1


def test_parquet_with_phase_uses_hold_rows(tmp_path) -> None:
    import pandas as pd

    n = 600
    df = pd.DataFrame({"t_s": FRAME_S * np.arange(n),
                       "x_um": np.random.default_rng(2).normal(0, 0.2, n),
                       "phase": ["search"] * 100 + ["hold"] * 500})
    df.to_parquet(tmp_path / "tr.parquet")
    tr = read_trace(tmp_path / "tr.parquet")
    assert tr.x_um.size == 500 and "phase 'hold'" in tr.notes[0]
    (tmp_path / "bad.parquet").write_bytes(b"PAR1 not really")
    with pytest.raises(TraceInputError, match="not a readable Parquet"):
        read_trace(tmp_path / "bad.parquet")


# ------------------------------------------------------------------------------ fuzzing

_CSVISH = st.text(alphabet="0123456789.,;-+eE\t\n #naNifxyt_ums\"'", max_size=400)


def _read_or_clear_error(tmp_path, data: bytes) -> None:
    p = tmp_path / "fuzz.csv"
    p.write_bytes(data)
    try:
        tr = read_trace(p, frame_ms=20.0)
    except TraceInputError as exc:
        assert "\n" not in str(exc) and str(exc).startswith("fuzz.csv: ")
        return
    out = analyze_trace(tr, exposure_s=0.005)
    json.dumps(out, allow_nan=False)


@settings(max_examples=150, deadline=None,
          suppress_health_check=[HealthCheck.function_scoped_fixture])
@given(data=st.binary(max_size=300))
def test_fuzz_random_bytes_never_crash(tmp_path, data: bytes) -> None:
    _read_or_clear_error(tmp_path, data)


@settings(max_examples=150, deadline=None,
          suppress_health_check=[HealthCheck.function_scoped_fixture])
@given(text=_CSVISH)
def test_fuzz_csvish_text_never_crash(tmp_path, text: str) -> None:
    _read_or_clear_error(tmp_path, text.encode())


@settings(max_examples=40, deadline=None,
          suppress_health_check=[HealthCheck.function_scoped_fixture])
@given(values=st.lists(st.floats(allow_nan=True, allow_infinity=True, width=32),
                       min_size=60, max_size=120),
       header=st.sampled_from(["x_um", "t_s,x_um", ""]))
def test_fuzz_numeric_tables_analyse_or_refuse(tmp_path, values, header) -> None:
    rows = ([f"{v!r}" for v in values] if header in ("x_um", "") else
            [f"{i * 0.01!r},{v!r}" for i, v in enumerate(values)])
    text = "\n".join(([header] if header else []) + rows)
    _read_or_clear_error(tmp_path, text.encode())
