"""Loading every dataset kind and plain tables; clear errors for bad inputs."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pandas as pd
import pytest

from ekstretch.analysis.datasets import (
    AnalysisInputError,
    StretchDataset,
    SweepDataset,
    TableDataset,
    TrapDataset,
    detect_kind,
    load_dataset,
    regular_trajectory,
)
from ekstretch.data.writer import DatasetWriter
from ekstretch.engine import documents

FRAME_S = 0.035
PIXEL_UM = 0.2


def _frame_doc(t_s, frame, x, y, state, segment=0, **extra):
    return {"doc": "frame", "t_s": float(t_s), "frame": int(frame), "segment": segment,
            "state": state, "found": True, "track_status": "ok", "x_um": float(x),
            "y_um": float(y), "extension_um": 0.3, "intensity_adu": 1e4, "V1_V": 20.0,
            "V2_V": 20.0, "molecule_id": -1, "roi_x0_px": 0, "roi_y0_px": 0, "roi_w_px": 8,
            "roi_h_px": 8, "processing_us": 500.0, "control_path_us": 500.0, "true_id": -1,
            "true_x_um": np.nan, "true_y_um": np.nan, "true_extension_um": np.nan, **extra}


def _open(root: Path, kind: str, settings: dict, plan: dict, calibration: dict | None = None
          ) -> DatasetWriter:
    root.mkdir(parents=True, exist_ok=True)
    w = DatasetWriter(root, PIXEL_UM, settings["timing"]["frame_s"], realtime=False)
    w(documents.make("start", 0.0, run_kind=kind, settings=settings, calibration=calibration,
                     software_version="test", seed=0, backend="sim", hardware_profile=None,
                     plan=plan, session=1, wall_time_iso="now"))
    return w


def write_trap_run(root: Path, n_hold: int = 400, seed: int = 0, sigma: float = 0.5) -> Path:
    """A trap run folder written by the real dataset writer: 50 capture frames, then hold."""
    rng = np.random.default_rng(seed)
    n = 50 + n_hold
    x = np.concatenate([np.linspace(10, 1, 50), rng.normal(0, sigma, n_hold)])
    y = np.concatenate([np.linspace(-5, 0, 50), rng.normal(0, 2 * sigma, n_hold)])
    settings = {"timing": {"frame_s": FRAME_S, "exposure_s": 0.005},
                "device": {"temperature_K": 300.0, "viscosity_Pa_s": 1.0e-3}}
    w = _open(root, "trap", settings, {"hold_s": n_hold * FRAME_S})
    w(documents.make("transition", 0.005, from_state=None, to_state="capture", reason="found"))
    for i in range(n):
        w(_frame_doc(0.005 + FRAME_S * i, i, x[i], y[i], "capture" if i < 50 else "hold"))
        if i == 50:
            w(documents.make("transition", 0.005 + FRAME_S * i, from_state="capture",
                             to_state="hold", reason="trapped"))
    w(documents.make("stop", FRAME_S * n, stop_reason="completed", frames=n))
    w.close()
    (root / "summary.json").write_text(json.dumps({"frame_time_s": FRAME_S}))
    return root


def write_sweep_run(root: Path, traces: dict[float, np.ndarray], frame_s: float = FRAME_S,
                    voltage: float = 50.0) -> Path:
    """A sweep run folder (one segment per gain) written by the real dataset writer."""
    rng = np.random.default_rng(1)
    gains = list(traces)
    settings = {"timing": {"frame_s": frame_s, "exposure_s": frame_s}}
    w = _open(root, "sweep", settings, {"voltage_V": voltage, "timings": ["asap"],
                                        "gains_V_per_um": gains, "hold_s": 1.0,
                                        "segments": [["asap", g] for g in gains]})
    k = 0
    for seg, (g, x) in enumerate(traces.items()):
        w(documents.make("event", 0.0, name="segment_start",
                         data={"segment": seg, "timing": "asap", "gain_V_per_um": g}))
        y = rng.normal(0, 1.0, x.size)
        for i in range(x.size):
            w(_frame_doc(frame_s * i, k, x[i], y[i], "hold", segment=seg))
            k += 1
        w(documents.make("event", 0.0, name="segment_end",
                         data={"segment": seg, "stop_reason": "completed", "error": None}))
    w(documents.make("stop", 1.0, stop_reason="completed", frames=k))
    w.close()
    return root


def dumbbell_image(ext_um: float, shape: tuple[int, int], blob: float, rng) -> np.ndarray:
    """A horizontal strand of ``ext_um`` with ``blob`` × a pixel column's strand intensity at
    each end (a dumbbell), Gaussian across, on a noisy offset."""
    h, w = shape
    cols = np.arange(w) + 0.5
    c0 = w / 2 - ext_um / PIXEL_UM / 2
    c1 = w / 2 + ext_um / PIXEL_UM / 2
    prof = ((cols > c0) & (cols < c1)).astype(float) * 60.0
    if ext_um > 3:
        for c in (c0 + 2, c1 - 2):
            prof += blob * 60.0 * np.exp(-0.5 * ((cols - c) / 1.5) ** 2)
    else:
        prof = 400.0 * np.exp(-0.5 * ((cols - w / 2) / 4.0) ** 2)
    rows = np.exp(-0.5 * ((np.arange(h) + 0.5 - h / 2) / 1.5) ** 2)
    img = 100.0 + np.outer(rows, prof) + rng.normal(0, 2.0, (h, w))
    return np.clip(img, 0, 65535).astype(np.uint16)


def write_stretch_run(root: Path, taus: list[float], final_um: float = 30.0,
                      shape: tuple[int, int] = (48, 256), n_frames: int = 80,
                      extra_columns: dict | None = None, relax_frames: int = 0) -> Path:
    """A stretch run written with the real dataset writer: exponential stretching
    ``final × (1 − e^{−t/τ})`` (t from field-on), dumbbell images; then ``relax_frames``
    recorded with the field off (state ``relax``, the extension decaying as e^{−t/τ})."""
    rng = np.random.default_rng(2)
    settings = {"timing": {"frame_s": 0.05, "exposure_s": 0.05}}
    w = _open(root, "stretch", settings, {"duration_s": 60.0},
              {"pixel_um": PIXEL_UM, "stagnation_px": [128.0, 24.0]})
    for i, tau in enumerate(taus, start=1):
        t_on = 30.0 * i
        t_rel = 0.05 * np.arange(n_frames)
        ext = final_um * -np.expm1(-t_rel / tau)
        ext = np.maximum(ext, 1.0)
        w(documents.make("molecule_start", t_on, molecule_id=i))
        for k in range(n_frames):
            d = _frame_doc(t_on + t_rel[k], 1000 * i + k, 0.0, 0.0, "stretch", molecule_id=i,
                           recording=True, image=dumbbell_image(ext[k], shape, blob=8.0,
                                                                rng=rng))
            d["extension_um"] = ext[k]
            d["V1_V"] = d["V2_V"] = 50.0
            w(d)
        for k in range(relax_frames):
            t_k = t_on + t_rel[-1] + 0.05 * (k + 1)
            e_k = max(ext[-1] * np.exp(-0.05 * (k + 1) / tau), 1.0)
            d = _frame_doc(t_k, 1000 * i + n_frames + k, 0.0, 0.0, "relax", molecule_id=i,
                           recording=True, image=dumbbell_image(e_k, shape, blob=8.0, rng=rng))
            d["extension_um"] = e_k
            d["V1_V"] = d["V2_V"] = 0.0
            w(d)
        row = {"molecule_id": i, "t_start_s": t_on, "t_end_s": t_on + t_rel[-1],
               "max_extension_um": float(ext.max()), "extension_time_s": np.nan,
               "intensity_adu": 1e4, "outcome": "stretched", "flags": "", "n_frames": n_frames,
               **(extra_columns or {}).get(i, {})}
        w(documents.make("molecule_end", t_on + t_rel[-1], molecule_id=i, row=row))
    w(documents.make("stop", 30.0 * len(taus) + 5, stop_reason="duration", frames=0))
    w.close()
    return root


# ---------------------------------------------------------------------------------------------


def test_trap_folder(tmp_path: Path) -> None:
    ds = load_dataset(write_trap_run(tmp_path / "trap"))
    assert isinstance(ds, TrapDataset) and ds.kind == "trap"
    assert ds.held.x_um.size == 400 and ds.held.n_lost == 0
    assert ds.frame_s == pytest.approx(FRAME_S)
    assert ds.exposure_s == pytest.approx(0.005)
    assert ds.temperature_K == 300.0
    assert len(ds.records) == 450 and len(ds.events) == 2
    # the exposure option overrides the settings
    assert load_dataset(tmp_path / "trap", exposure_s=0.0).exposure_s == 0.0


def test_sweep_folder(tmp_path: Path) -> None:
    rng = np.random.default_rng(0)
    ds = load_dataset(write_sweep_run(tmp_path / "sw", {2.0: rng.normal(0, 1, 300),
                                                        4.5: rng.normal(0, 1, 300)}))
    assert isinstance(ds, SweepDataset)
    assert sorted(ds.held) == [2.0, 4.5]
    assert ds.voltage_V == 50.0 and ds.frame_s == pytest.approx(FRAME_S)


def test_stretch_folder(tmp_path: Path) -> None:
    ds = load_dataset(write_stretch_run(tmp_path / "st", [0.5, 1.0]))
    assert isinstance(ds, StretchDataset)
    assert ds.recorded_ids() == [1, 2]
    assert ds.pixel_um == PIXEL_UM and ds.frame_s == 0.05
    m = ds.molecule(2)
    assert len(m.trajectory) == 80 and m.row["outcome"] == "stretched"
    frames = m.frames([0, 79])
    assert frames[0].shape == (48, 256) and frames[0].dtype == np.uint16
    with pytest.raises(AnalysisInputError, match="out of range"):
        m.frames([80])


@pytest.mark.parametrize("suffix", [".csv", ".parquet"])
def test_plain_table(tmp_path: Path, suffix: str) -> None:
    rng = np.random.default_rng(3)
    df = pd.DataFrame({"t_s": 0.01 * np.arange(500), "x_um": rng.normal(0, 1, 500),
                       "y_um": rng.normal(0, 1, 500)})
    p = tmp_path / f"data{suffix}"
    df.to_csv(p, index=False) if suffix == ".csv" else df.to_parquet(p, index=False)
    ds = load_dataset(p, exposure_s=0.002)
    assert isinstance(ds, TableDataset) and detect_kind(p) == "table"
    assert ds.trajectory.frame_s == pytest.approx(0.01)
    assert ds.exposure_s == 0.002
    np.testing.assert_allclose(ds.trajectory.x_um, df["x_um"].to_numpy())


def test_table_x_only_and_frame_time(tmp_path: Path) -> None:
    p = tmp_path / "x.csv"
    pd.DataFrame({"x_um": np.arange(10.0)}).to_csv(p, index=False)
    with pytest.raises(AnalysisInputError, match="no t_s column.*--frame-ms"):
        load_dataset(p)
    ds = load_dataset(p, frame_s=0.02)
    assert isinstance(ds, TableDataset)
    assert not ds.trajectory.has_y
    np.testing.assert_allclose(ds.trajectory.t_s, 0.02 * np.arange(10))


def test_lost_frames_become_nan() -> None:
    t = 0.1 * np.array([0, 1, 2, 5, 6, 7, 8])
    tr = regular_trajectory(np.arange(7.0), t_s=t)
    assert tr.x_um.size == 9 and tr.n_lost == 2
    assert np.isnan(tr.x_um[3:5]).all() and tr.x_um[5] == 3.0


def test_irregular_time_needs_frame_time(tmp_path: Path) -> None:
    t = np.cumsum(np.r_[0.0, np.random.default_rng(0).uniform(0.01, 0.03, 99)])
    p = tmp_path / "irregular.csv"
    pd.DataFrame({"t_s": t, "x_um": np.sin(t)}).to_csv(p, index=False)
    with pytest.raises(AnalysisInputError, match="irregular.*--frame-ms"):
        load_dataset(p)
    ds = load_dataset(p, frame_s=0.005)  # finer than any interval: all samples placed
    assert isinstance(ds, TableDataset)
    assert np.isfinite(ds.trajectory.x_um).sum() == 100
    with pytest.raises(AnalysisInputError, match="two samples fall in one frame"):
        load_dataset(p, frame_s=0.04)


def test_missing_column_is_named(tmp_path: Path) -> None:
    p = tmp_path / "bad.csv"
    pd.DataFrame({"t_s": [0.0, 1.0], "pos": [1.0, 2.0]}).to_csv(p, index=False)
    with pytest.raises(AnalysisInputError, match=r"missing column\(s\) x_um; found t_s, pos"):
        load_dataset(p)


def test_unknown_layouts(tmp_path: Path) -> None:
    (tmp_path / "empty").mkdir()
    with pytest.raises(AnalysisInputError, match="not an ekstretch run folder"):
        load_dataset(tmp_path / "empty")
    (tmp_path / "notes.docx").write_text("x")
    with pytest.raises(AnalysisInputError, match="unknown file type"):
        load_dataset(tmp_path / "notes.docx")
    with pytest.raises(AnalysisInputError, match="does not exist"):
        load_dataset(tmp_path / "nothing")
    run = tmp_path / "run"
    run.mkdir()
    (run / "run.json").write_text("{}")
    with pytest.raises(AnalysisInputError, match="run kind None has no analysis"):
        load_dataset(run)
    (run / "run.json").write_text('{"run_kind": "stretch", "settings": {}}')
    with pytest.raises(AnalysisInputError, match="no molecule recorded yet"):
        load_dataset(run)
