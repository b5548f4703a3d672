"""``ekstretch simulate``: OME-TIFF stack, ground truth and summary."""

from __future__ import annotations

import json

import numpy as np
import pandas as pd
import tifffile
from click.testing import CliRunner

from ekstretch.cli import main


def test_simulate_writes_stack_truth_and_summary(tmp_path):
    out = tmp_path / "sim"
    args = ["simulate", "--preset", "bead190", "--voltage", "20", "--duration", "1",
            "--roi", "128", "--no-inflow", "--seed", "3", "--out", str(out)]
    r = CliRunner().invoke(main, args)
    assert r.exit_code == 0, r.output
    with tifffile.TiffFile(out / "stack.ome.tif") as tif:
        assert tif.is_ome
        stack = tif.asarray()
        assert 'PhysicalSizeX="0.18333' in tif.ome_metadata
    n = int(1 / 0.035)  # whole frames within the duration
    assert stack.shape == (n, 128, 128) and stack.dtype == np.uint16
    truth = pd.read_parquet(out / "truth.parquet")
    assert {"t_s", "object_id", "x_um", "y_um", "extension_um"} <= set(truth.columns)
    assert len(truth) == n and truth["object_id"].nunique() == 1
    summary = json.loads((out / "summary.json").read_text())
    assert summary["strain_rate_per_s"] == summary["strain_rate_per_s_per_V"] * 20
    assert summary["frames"] == n
    # same seed → same images; another seed → different ones
    out2 = tmp_path / "sim2"
    CliRunner().invoke(main, args[:-1] + [str(out2)])
    assert np.array_equal(tifffile.imread(out2 / "stack.ome.tif"), stack)
    out3 = tmp_path / "sim3"
    CliRunner().invoke(main, [a if a != "3" else "4" for a in args[:-1]] + [str(out3)])
    assert not np.array_equal(tifffile.imread(out3 / "stack.ome.tif"), stack)


def test_simulate_rejects_out_of_range_voltages(tmp_path):
    r = CliRunner().invoke(main, ["simulate", "--voltage", "190", "--dv", "20", "--out",
                                  str(tmp_path / "s")])
    assert r.exit_code != 0 and "V1=210" in r.output
