"""``ekstretch view``: the dataset viewer's API and the command."""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import urllib.request

import pytest
from click.testing import CliRunner

from ekstretch.commands.view import view
from ekstretch.dashboard.viewer import DatasetViewer, ViewerError


def test_viewer_lists_molecules_trajectories_and_frames(dataset):
    v = DatasetViewer(dataset)
    try:
        mols = v.molecules()
        assert [m["molecule_id"] for m in mols] == [1, 2]
        assert [m["flags"] for m in mols] == ["", "perturbed"] and all(m["has_video"]
                                                                       for m in mols)
        m = v.molecule(2)
        assert m["flags"] == ["perturbed"] and m["n_frames"] == 12
        assert len(m["trajectory"]["t_s"]) == 12 and m["trajectory"]["V1_V"][3] == 53.0
        img, meta = v.frame(2, 5)
        assert img.shape == (48, 48) and img.max() > 900
        # the centroid overlay lands on the drawn line's centre (27, 22) in the frame
        assert meta["centroid_px"] == pytest.approx((27.0, 22.0))
        with pytest.raises(ViewerError, match="outside"):
            v.frame(2, 12)
        with pytest.raises(ViewerError, match="no molecule 9"):
            v.molecule(9)
        info = v.run_info()
        assert info["seed"] == 7 and info["summary"]["molecules"] == 2
        json.dumps(info, allow_nan=False)
    finally:
        v.close()


def test_view_refuses_a_folder_without_a_dataset(tmp_path):
    res = CliRunner().invoke(view, [str(tmp_path), "--port", "0"])
    assert res.exit_code == 2 and "holds no dataset (run.json missing)" in res.output


def test_view_command_serves_until_interrupted(dataset):
    code = "from ekstretch.commands.view import view; view()"
    proc = subprocess.Popen([sys.executable, "-c", code, str(dataset), "--port", "0"],
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
                            env={**os.environ, "PYTHONUNBUFFERED": "1"})
    try:
        line = proc.stdout.readline()
        assert "(2 molecules)" in line, line
        url = line.rsplit(" ", 1)[1].strip()
        assert url.startswith("http://127.0.0.1:")
        with urllib.request.urlopen(url + "api/molecules", timeout=10) as r:
            assert [m["molecule_id"] for m in json.load(r)["molecules"]] == [1, 2]
        with urllib.request.urlopen(url + "api/info", timeout=10) as r:
            assert json.load(r)["mode"] == "view"
        proc.send_signal(signal.SIGINT)
        assert proc.wait(10) == 0
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait()
        proc.stdout.close()
        proc.stderr.close()
