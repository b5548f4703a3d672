"""Batch analysis of many run folders on a real Dask LocalCluster (2 worker processes) equals
the serial path, and ``ekstretch analyze DIR DIR …`` writes the combined tables."""

from __future__ import annotations

import json

import pandas as pd
import pytest
from click.testing import CliRunner
from test_datasets import write_stretch_run, write_trap_run

from ekstretch.analysis.datasets import load_dataset
from ekstretch.analysis.summary import analyze
from ekstretch.batch import batch_analyze
from ekstretch.cli import main


def _runs(tmp_path):
    return [write_trap_run(tmp_path / "t1", seed=1), write_trap_run(tmp_path / "t2", seed=2),
            write_stretch_run(tmp_path / "s1", [0.5, 1.0], n_frames=40),
            write_stretch_run(tmp_path / "s2", [0.8], n_frames=40)]


@pytest.mark.slow
def test_batch_on_a_local_cluster_equals_the_serial_path_and_each_run_alone(tmp_path):
    from dask.distributed import LocalCluster

    from ekstretch.study import open_client

    paths = [*_runs(tmp_path), tmp_path / "missing"]
    runs, mols = batch_analyze(paths)
    with LocalCluster(n_workers=2, threads_per_worker=1, processes=True,
                      dashboard_address=":0") as cluster:
        # through its address, as `--scheduler tcp://HOST:PORT` connects
        with open_client(scheduler=cluster.scheduler_address) as client:
            assert len(client.scheduler_info()["workers"]) == 2
            d_runs, d_mols = batch_analyze(paths, client=client)
    pd.testing.assert_frame_equal(d_runs, runs)
    pd.testing.assert_frame_equal(d_mols, mols)
    assert runs["kind"].tolist()[:4] == ["trap", "trap", "stretch", "stretch"]
    assert runs["error"].iloc[:4].isna().all() and "missing" in runs["error"].iloc[4]
    # molecules × runs: every recorded molecule, named by its run
    assert mols["path"].tolist() == [str(paths[2])] * 2 + [str(paths[3])]
    assert mols["molecule_id"].tolist() == [1, 2, 1]
    # a row is the run's own analysis
    alone = analyze(load_dataset(paths[0]), progress=False).to_dict()
    assert runs["sigma_x_um"].iloc[0] == alone["sigma_x_um"]
    s1 = analyze(load_dataset(paths[2]), progress=False)
    assert mols["extension_time_s"].iloc[1] == s1.molecules[1].extension_time_s


def test_analyze_command_with_several_folders_writes_the_combined_tables(tmp_path):
    paths = [str(p) for p in _runs(tmp_path)[1:3]]
    out = tmp_path / "batch"
    r = CliRunner().invoke(main, ["analyze", *paths, "--out", str(out), "--json"])
    assert r.exit_code == 0, r.output
    rows = [json.loads(line) for line in r.output.splitlines()]
    assert [row["path"] for row in rows] == paths
    assert len(pd.read_parquet(out / "runs.parquet")) == 2
    assert len(pd.read_parquet(out / "molecules.parquet")) == 2
