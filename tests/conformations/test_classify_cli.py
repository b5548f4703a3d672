"""A tiny twin run (45 s, one molecule): the truth it records at run time equals the chains of
the simulated world, and ``ekstretch classify`` labels it and scores it against that truth."""

import json

import numpy as np
import pandas as pd
import pytest
from click.testing import CliRunner

from ekstretch.commands.classify import classify
from ekstretch.conformations.labels import CLASSES, chain_label
from ekstretch.conformations.truth import truth_labels
from ekstretch.conformations.twin import generate_run
from ekstretch.data.writer import TRUTH_CHAIN


@pytest.fixture(scope="module")
def tiny_run(tmp_path_factory):
    """The run, and — captured independently of the recording, the way the former replay did —
    every DNA chain of the world right after each frame (the end of its exposure), relative to
    the true stagnation point: ``{frame_number: {object_id: (beads, contour_um)}}``."""
    from ekstretch.config import load_settings
    from ekstretch.physics.microscope import SimulatedMicroscope
    from ekstretch.protocols.calibrate import truth_calibration

    s = load_settings("t4", overrides={"seed": 4242})
    cal = truth_calibration(SimulatedMicroscope(s, inflow=False, prefill=False))
    run = tmp_path_factory.mktemp("conf") / "run"
    captured: dict[int, dict[int, tuple[np.ndarray, float]]] = {}
    original = SimulatedMicroscope.next_frame

    def next_frame(self):
        fr = original(self)
        sx, sy = self.stagnation_um
        captured[int(fr.frame_number)] = {
            int(oid): (o.pos - (sx, sy), float(o.contour_um))
            for oid, o in self.objects.items() if o.kind == "dna"}
        return fr

    with pytest.MonkeyPatch.context() as mp:
        mp.setattr(SimulatedMicroscope, "next_frame", next_frame)
        generate_run(run, "t4", 4242, 45.0, 50.0, cal)
    return run, captured


def _folders(run):
    return sorted(f for f in (run / "molecules").glob("mol_*")
                  if (f / "trajectory.parquet").exists())


def test_recorded_truth_is_the_simulated_chain(tiny_run):
    run, captured = tiny_run
    folders = _folders(run)
    assert folders, "the 45 s run recorded no molecule"
    for f in folders:
        traj = pd.read_parquet(f / "trajectory.parquet")
        chain = pd.read_parquet(f / TRUTH_CHAIN)
        lab = truth_labels(f)
        # every frame the tracker followed a chain has its truth, and only those
        followed = traj.loc[traj["true_id"] >= 0, "frame"]
        assert list(lab["frame"]) == list(followed) and len(lab) >= 0.9 * len(traj)
        for fnum, rows in chain.groupby("frame"):
            tid = int(traj.loc[traj["frame"] == fnum, "true_id"].iloc[0])
            beads, contour = captured[int(fnum)][tid]
            rows = rows.sort_values("bead")
            assert (rows["object_id"] == tid).all() and (rows["contour_um"] == contour).all()
            np.testing.assert_array_equal(rows[["x_um", "y_um"]].to_numpy(), beads)
        for _, row in lab.iloc[:: max(len(lab) // 7, 1)].iterrows():
            beads, contour = captured[int(row["frame"])][int(row["object_id"])]
            assert row["label"] == chain_label(beads, contour)
            assert row["true_extension_um"] == np.ptp(beads[:, 0])


def test_classify_cli_labels_the_run_and_scores_it(tiny_run):
    run, _ = tiny_run
    res = CliRunner().invoke(classify, [str(run), "--json"], catch_exceptions=False)
    assert res.exit_code == 0, res.output
    out = json.loads(res.output)
    folders = _folders(run)
    assert out["molecules_labelled"] == len(folders) and out["truth"] is True
    assert out["accuracy"] >= 0.8 and out["accuracy_coarse"] >= 0.9
    per = pd.read_parquet(folders[0] / "conformations.parquet")
    p = per[[f"p_{c}" for c in CLASSES]].to_numpy()
    np.testing.assert_allclose(p.sum(axis=1), 1.0, atol=1e-9)
    assert set(per["label"]) <= set(CLASSES)
    table = pd.read_parquet(run / "conformations.parquet")
    assert len(table) == len(folders) and table["conformation"].notna().all()
    human = CliRunner().invoke(classify, [str(run)])
    assert "against the twin's truth" in human.output
    # the stretch report shows the learned classes
    from ekstretch.analysis.datasets import load_dataset
    from ekstretch.analysis.report import _learned_conformations

    html = _learned_conformations(load_dataset(run))
    assert 'id="fig-conformation-classes"' in html
    assert all(str(c) in html for c in table["conformation"].unique())


def test_classify_refuses_a_folder_that_is_not_a_run(tmp_path):
    res = CliRunner().invoke(classify, [str(tmp_path)])
    assert res.exit_code != 0 and "not a run folder" in res.output
