"""Offline stack tracking and the ``track`` / ``bench tracker`` click commands."""

from __future__ import annotations

import json
import math

import numpy as np
import pandas as pd
import pytest
import tifffile
from click.testing import CliRunner

from ekstretch.commands.bench import bench
from ekstretch.commands.track import track
from ekstretch.tracking.offline import TRACK_COLUMNS, track_stack

from .synthetic import camera, gaussian_spot

PIXEL_UM = 0.183


def _stack(rng, n=12, shape=(64, 80), blank=(4, 5)):
    """A bead drifting +0.6 px/frame along x from the centre; some frames without it."""
    ny, nx = shape
    frames, truth = [], []
    for k in range(n):
        x, y = (nx - 1) / 2 + 0.6 * k, (ny - 1) / 2 - 0.2 * k
        photons = np.zeros(shape) if k in blank else gaussian_spot(shape, x, y, 1.4, 6000.0)
        frames.append(camera(photons, rng))
        truth.append((x, y))
    return np.stack(frames), np.array(truth)


def test_track_stack_follows_the_object_and_marks_empty_frames():
    rng = np.random.default_rng(51)
    stack, truth = _stack(rng)
    df = track_stack(stack, PIXEL_UM, 0.05)
    assert tuple(df.columns) == TRACK_COLUMNS and len(df) == len(stack)
    assert df["t_s"].tolist() == pytest.approx([0.05 * k for k in range(len(stack))])
    assert df["found"].tolist() == [k not in (4, 5) for k in range(len(stack))]
    missing = df[~df["found"]]
    assert missing["x_um"].isna().all() and (missing["n_pixels"] == 0).all()
    found = df[df["found"]]
    xs = (stack.shape[2] - 1) / 2
    want = (truth[found.index, 0] - xs) * PIXEL_UM
    assert np.abs(found["x_um"].to_numpy() - want).max() < 0.03


def test_track_stack_follows_from_the_previous_centroid():
    # two beads; the tracked one starts nearest the stagnation point then moves past the
    # midpoint towards the other: following keeps it, restarting at the stagnation point would not
    shape = (48, 96)
    rng = np.random.default_rng(52)
    frames = []
    for k in range(10):
        photons = gaussian_spot(shape, 50.0 + 2.5 * k, 24.0, 1.4, 6000.0)
        photons += gaussian_spot(shape, 30.0, 24.0, 1.4, 6000.0)
        frames.append(camera(photons, rng))
    df = track_stack(np.stack(frames), 1.0, 1.0, stagnation_px=(45.0, 24.0), threshold=160.0)
    assert df["found"].all()
    assert df["x_um"].to_numpy() == pytest.approx(5.0 + 2.5 * np.arange(10), abs=0.15)


def test_track_stack_bad_input():
    with pytest.raises(TypeError, match="numpy.ndarray"):
        track_stack([[1]], 0.1, 0.05)
    with pytest.raises(ValueError, match="3-D"):
        track_stack(np.zeros((2, 2, 8, 8)), 0.1, 0.05)
    with pytest.raises(ValueError, match="frame_s"):
        track_stack(np.zeros((2, 8, 8)), 0.1, 0.0)
    with pytest.raises(TypeError, match="dtype"):
        track_stack(np.zeros((2, 8, 8), dtype=bool), 0.1, 0.05)
    df = track_stack(np.zeros((8, 8), dtype=np.uint16), 0.1, 0.05)  # 2-D: one frame, no object
    assert len(df) == 1 and not df["found"].any()


def _write(path, stack, ome=True):
    if ome:
        tifffile.imwrite(
            path,
            stack,
            ome=True,
            metadata={
                "axes": "TYX",
                "PhysicalSizeX": PIXEL_UM,
                "PhysicalSizeY": PIXEL_UM,
                "TimeIncrement": 50.0,
                "TimeIncrementUnit": "ms",
            },
        )
    else:
        tifffile.imwrite(path, stack, photometric="minisblack")


def test_cli_track_reads_ome_metadata_and_writes_parquet(tmp_path):
    rng = np.random.default_rng(53)
    stack, _ = _stack(rng, n=6, blank=())
    path = tmp_path / "stack.ome.tif"
    _write(path, stack)
    out = tmp_path / "tracks.parquet"
    result = CliRunner().invoke(track, [str(path), "--out", str(out), "--no-progress"])
    assert result.exit_code == 0, result.output
    assert "tracked 6 frames" in result.output and "0.183 µm/px, 50 ms/frame" in result.output
    df = pd.read_parquet(out)
    assert len(df) == 6 and df["found"].all()
    assert df["t_s"].iloc[1] == pytest.approx(0.05)
    assert df["x_um"].iloc[0] == pytest.approx(0.0, abs=0.03)


def test_cli_track_options_override_and_json_summary(tmp_path):
    rng = np.random.default_rng(54)
    stack, _ = _stack(rng, n=4, blank=(3,))
    path = tmp_path / "plain.tif"
    _write(path, stack, ome=False)
    out = tmp_path / "sub" / "t.parquet"
    args = [
        str(path),
        "--out",
        str(out),
        "--pixel-um",
        "0.1",
        "--frame-ms",
        "20",
        "--stagnation-point",
        "39.5,31.5",
        "--threshold",
        "160",
        "--json",
    ]
    result = CliRunner().invoke(track, args)
    assert result.exit_code == 0, result.output
    summary = json.loads(result.stdout)  # the progress bar goes to stderr
    assert summary["frames"] == 4 and summary["frames_found"] == 3
    assert summary["pixel_um"] == 0.1 and summary["frame_s"] == pytest.approx(0.02)
    df = pd.read_parquet(out)
    assert df["threshold"].eq(160.0).all() and math.isnan(df["x_um"].iloc[3])


def test_cli_track_errors(tmp_path):
    runner = CliRunner()
    missing = runner.invoke(track, [str(tmp_path / "nope.tif"), "--out", "x.parquet"])
    assert missing.exit_code == 2 and "does not exist" in missing.output
    path = tmp_path / "plain.tif"
    _write(path, np.zeros((2, 16, 16), dtype=np.uint16), ome=False)
    out = str(tmp_path / "o.parquet")
    bad_point = runner.invoke(track, [str(path), "--out", out, "--stagnation-point", "12"])
    assert bad_point.exit_code == 2 and "X,Y" in bad_point.output
    no_cal = runner.invoke(track, [str(path), "--out", out])
    assert no_cal.exit_code == 2 and "--pixel-um" in no_cal.output
    no_dt = runner.invoke(track, [str(path), "--out", out, "--pixel-um", "0.1"])
    assert no_dt.exit_code == 2 and "--frame-ms" in no_dt.output
    even = runner.invoke(track, [str(path), "--out", out, "--neighborhood", "4"])
    assert even.exit_code == 2 and "odd" in even.output
    not_tiff = tmp_path / "junk.tif"
    not_tiff.write_text("not a tiff")
    junk = runner.invoke(
        track, [str(not_tiff), "--out", out, "--pixel-um", "0.1", "--frame-ms", "10"]
    )
    assert junk.exit_code == 1 and "cannot read" in junk.output


def test_cli_bench_tracker_json():
    result = CliRunner().invoke(
        bench, ["tracker", "--repeats", "10", "--slow-repeats", "1", "--json"]
    )
    assert result.exit_code == 0, result.output
    r = json.loads(result.stdout)
    for key in (
        "dna_median_us",
        "bead_median_us",
        "dna_512_median_us",
        "python_dna_median_us",
        "dbscan_dna_median_us",
        "python_over_numba_dna",
        "dbscan_over_numba_dna",
    ):
        assert r[key] > 0
    assert 500 <= r["dna_n_pixels"] <= 600 and 20 <= r["bead_n_pixels"] <= 45
    assert r["dna_agrees_with_python"] and r["dna_agrees_with_dbscan"]


def test_cli_track_reports_merged_frames_of_a_dna_next_to_a_crowd(tmp_path):
    """Offline tracking uses the live defaults: the crowd scene of test_tracking_identity
    (every 2nd frame) is flagged merged and recovered in the table and the summary."""
    from .test_tracking_identity import DNA_PX, STAG, _crowd_frame

    rng = np.random.default_rng(55)
    stack = np.stack([_crowd_frame(rng, k) for k in range(0, 45, 2)])
    path = tmp_path / "crowd.ome.tif"
    _write(path, stack)
    out = tmp_path / "crowd.parquet"
    args = [str(path), "--out", str(out), "--stagnation-point", f"{STAG[0]},{STAG[1]}",
            "--json", "--no-progress"]
    result = CliRunner().invoke(track, args)
    assert result.exit_code == 0, result.output
    summary = json.loads(result.stdout)
    df = pd.read_parquet(out)
    contact = df[df["frame"] >= 15]  # source frames ≥ 30: in contact
    assert contact["merged"].all() and contact["recovered"].all() and contact["found"].all()
    assert (contact["track_flags"] == "merged|recovered").all()
    assert contact["extension_x_um"].median() == pytest.approx(DNA_PX * PIXEL_UM, rel=0.15)
    assert summary["frames_merged"] >= len(contact) and summary["frames_recovered"] >= 8
    assert summary["status_counts"] == {"ok": len(df)}
    plain = CliRunner().invoke(track, [*args, "--no-identity-check"])
    assert json.loads(plain.stdout)["frames_merged"] == 0
    df = pd.read_parquet(out)
    assert df[df["frame"] >= 15]["n_pixels"].median() > 2 * contact["n_pixels"].median()
