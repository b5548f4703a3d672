"""Studies on a real Dask LocalCluster (2 worker processes, nothing mocked): each cell an
ordinary run folder, identical to the same command run by hand; a failed cell does not stop
the others; a re-run skips the finished cells."""

from __future__ import annotations

import json
import subprocess

import pandas as pd
import pytest

from ekstretch.protocols.calibrate import write_truth_calibration
from ekstretch.study import (
    Cell,
    StudyError,
    cell_command,
    load_study,
    make_cells,
    run_study,
    to_toml,
)
from test_determinism import dataset_differences, strip_wall_clock  # the run comparer


def test_cells_are_the_grid_product_times_the_seeds_and_named_by_their_spec(tmp_path):
    cells = make_cells("trap", {"duration": "2s"}, {"control": {"stretch_voltage_V": 20.0}},
                       {"--gain": [3, 4], "control.timing": ["frame", "asap"]},
                       seeds=[1, 2])
    assert len(cells) == 8 and len({c.name for c in cells}) == 8
    c = cells[0]
    assert c.options == {"--duration": "2s", "--gain": 3}
    assert c.settings == {"control.stretch_voltage_V": 20.0, "control.timing": "frame"}
    again = make_cells("trap", {"duration": "2s"}, {"control.stretch_voltage_V": 20.0},
                       {"--gain": [3, 4], "control.timing": ["frame", "asap"]}, seeds=[1, 2])
    assert [x.name for x in again] == [x.name for x in cells]  # stable across runs
    cmd = cell_command(c, tmp_path)
    assert cmd[3:] == ["trap", "--out", str(tmp_path / "cells" / c.name), "--seed", "1",
                       "--config", str(tmp_path / "configs" / f"{c.name}.toml"), "--force",
                       "--json", "--duration", "2s", "--gain", "3"]
    with pytest.raises(StudyError, match="--seed"):
        make_cells("trap", {"seed": 3})
    with pytest.raises(StudyError, match="one of"):
        make_cells("calibrate")
    study = tmp_path / "s.toml"
    study.write_text('command = "trap"\nseeds = [5]\n[options]\nduration = "1s"\n'
                     '[grid]\n"--gain" = [1.5, 2.5]\n')
    spec = load_study(study)
    assert [c.options["--gain"] for c in make_cells(**spec)] == [1.5, 2.5]


def test_toml_of_the_cell_settings_reads_back():
    import tomllib

    nested = {"control": {"timing": "frame", "gain_V_per_um": 2.5, "n": 3, "on": True},
              "tracking": {"roi_px": 96, "xs": [1.0, 2.0]}}
    assert tomllib.loads(to_toml(nested)) == nested


@pytest.mark.slow
def test_a_study_on_a_local_cluster_matches_the_cells_run_by_hand(tmp_path):
    from dask.distributed import Client, LocalCluster

    cal = write_truth_calibration(tmp_path / "cal.json", "bead190", seed=1)
    opts = {"object": "bead190", "duration": "1s", "voltage": 20, "calibration": str(cal)}
    cells = make_cells("trap", opts, {}, {"--gain": [1.5]}, seeds=[2])
    bad = Cell("trap", {**{f"--{k}": v for k, v in opts.items()},
                        "--calibration": str(tmp_path / "missing.json")}, {}, 2,
               {"--gain": -1})
    study = tmp_path / "study"
    seen: list[tuple[int, int]] = []
    with LocalCluster(n_workers=2, threads_per_worker=1, processes=True,
                      dashboard_address=":0") as cluster, Client(cluster) as client:
        res = run_study([*cells, bad], study, client=client,
                        progress=lambda d, t, r: seen.append((d, t)))
        assert (res.ran, res.skipped, res.failed) == (2, 0, 1)
        assert sorted(seen) == [(1, 2), (2, 2)]
        table = pd.read_parquet(study / "study.parquet")
        assert table["status"].tolist() == ["ok", "failed"]
        assert "missing.json" in table["error"].iloc[1]  # the failing cell's own error
        assert table["gain"].tolist() == [1.5, -1]
        assert table["stop_reason"].iloc[0] == "completed"
        # a re-run skips the finished cells (and would retry the failed one)
        again = run_study(cells, study, client=client)
        assert (again.ran, again.skipped, again.failed) == (0, 1, 0)
        assert again.table["reused"].tolist() == [True]
        assert again.table["sigma_x_um"].tolist() == table["sigma_x_um"].iloc[:1].tolist()
    # a cell is the command run by hand: the same summary but for the wall-clock keys
    by_hand = tmp_path / "by_hand"
    cmd = cell_command(cells[0], study)
    cmd[cmd.index("--out") + 1] = str(by_hand)
    subprocess.run(cmd, check=True, capture_output=True, timeout=300)
    a = json.loads((study / "cells" / cells[0].name / "summary.json").read_text())
    b = json.loads((by_hand / "summary.json").read_text())
    assert strip_wall_clock(a) == strip_wall_clock(b)
    assert dataset_differences(study / "cells" / cells[0].name, by_hand) == []
    assert table["sigma_x_um"].iloc[0] == a["sigma_x_um"]
