"""A tiny twin run (45 s, one molecule) with its truth: the replay is exact, and
``ekstretch classify`` labels it."""

import json

import numpy as np
import pandas as pd
import pytest
from click.testing import CliRunner

from ekstretch.commands.classify import classify
from ekstretch.conformations.labels import CLASSES, chain_label
from ekstretch.conformations.twin import TRUTH_CHAIN, TRUTH_LABELS, generate_run, replay_truth


@pytest.fixture(scope="module")
def tiny_run(tmp_path_factory):
    from ekstretch.config import load_settings
    from ekstretch.physics.microscope import SimulatedMicroscope
    from ekstretch.protocols.calibrate import truth_calibration

    s = load_settings("t4", overrides={"seed": 4242})
    cal = truth_calibration(SimulatedMicroscope(s, inflow=False, prefill=False))
    run = tmp_path_factory.mktemp("conf") / "run"
    generate_run(run, "t4", 4242, 45.0, 50.0, cal)
    return run


def _folders(run):
    return sorted(f for f in (run / "molecules").glob("mol_*")
                  if (f / "trajectory.parquet").exists())


def test_truth_files_are_consistent_and_the_replay_is_exact(tiny_run):
    folders = _folders(tiny_run)
    assert folders, "the 45 s run recorded no molecule"
    before = {}
    for f in folders:
        traj = pd.read_parquet(f / "trajectory.parquet")
        lab = pd.read_parquet(f / TRUTH_LABELS)
        chain = pd.read_parquet(f / TRUTH_CHAIN)
        assert set(lab["frame"]) <= set(traj["frame"]) and len(lab) >= 0.9 * len(traj)
        for _, row in lab.iloc[:: max(len(lab) // 5, 1)].iterrows():
            nodes = chain[chain["frame"] == row["frame"]].sort_values("bead")[
                ["x_um", "y_um"]].to_numpy()
            assert chain_label(nodes, row["contour_um"]) == row["label"]
            assert np.isclose(np.ptp(nodes[:, 0]), row["true_extension_um"])
        before[f.name] = lab
    replay_truth(tiny_run)  # checks the replayed trajectories equal the recorded ones
    for f in folders:
        pd.testing.assert_frame_equal(pd.read_parquet(f / TRUTH_LABELS), before[f.name])


def test_classify_cli_labels_the_run_and_scores_it(tiny_run):
    res = CliRunner().invoke(classify, [str(tiny_run), "--json"], catch_exceptions=False)
    assert res.exit_code == 0, res.output
    out = json.loads(res.output)
    folders = _folders(tiny_run)
    assert out["molecules_labelled"] == len(folders) and out["truth"] is True
    assert out["accuracy"] >= 0.8 and out["accuracy_coarse"] >= 0.9
    per = pd.read_parquet(folders[0] / "conformations.parquet")
    p = per[[f"p_{c}" for c in CLASSES]].to_numpy()
    np.testing.assert_allclose(p.sum(axis=1), 1.0, atol=1e-9)
    assert set(per["label"]) <= set(CLASSES)
    table = pd.read_parquet(tiny_run / "conformations.parquet")
    assert len(table) == len(folders) and table["conformation"].notna().all()
    human = CliRunner().invoke(classify, [str(tiny_run)])
    assert "against the twin's truth" in human.output
    # the stretch report shows the learned classes
    from ekstretch.analysis.datasets import load_dataset
    from ekstretch.analysis.report import _learned_conformations

    html = _learned_conformations(load_dataset(tiny_run))
    assert 'id="fig-conformation-classes"' in html
    assert all(str(c) in html for c in table["conformation"].unique())


def test_classify_refuses_a_folder_that_is_not_a_run(tmp_path):
    res = CliRunner().invoke(classify, [str(tmp_path)])
    assert res.exit_code != 0 and "not a run folder" in res.output
