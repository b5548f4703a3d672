"""The run-folder reader under damage: random bytes in run.json, events.jsonl and
molecules.parquet, files cut at random points — a clear RunFolderError or a readable run,
never another exception (seeded, bounded)."""

from __future__ import annotations

import shutil

import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from ekstretch.data.reader import open_run
from ekstretch.data.runfolder import RunFolderError


def _write_run(root):
    import importlib.util
    from pathlib import Path

    spec = importlib.util.spec_from_file_location(
        "dataset_cases", Path(__file__).with_name("test_dataset.py"))
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod._write_run(root)


@pytest.fixture(scope="module")
def good_run(tmp_path_factory):
    root = tmp_path_factory.mktemp("fuzz") / "run"
    _write_run(root)
    return root


FILES = ["run.json", "events.jsonl", "molecules.parquet", "frames/frames-00001-00003.parquet",
         "molecules/mol_00001/trajectory.parquet"]


@settings(max_examples=60, deadline=5000, derandomize=True,
          suppress_health_check=[HealthCheck.function_scoped_fixture])
@given(which=st.sampled_from(FILES), cut=st.floats(0.0, 1.0),
       junk=st.binary(min_size=0, max_size=64), mode=st.sampled_from(["cut", "junk", "flip"]))
def test_damaged_files_give_a_clear_error_or_a_readable_run(good_run, tmp_path_factory, which,
                                                            cut, junk, mode):
    root = tmp_path_factory.mktemp("case") / "run"
    shutil.copytree(good_run, root)
    p = root / which
    data = p.read_bytes()
    if mode == "cut":
        data = data[: int(len(data) * cut)]
    elif mode == "junk":
        k = int(len(data) * cut)
        data = data[:k] + junk + data[k:]
    else:
        k = min(int(len(data) * cut), max(len(data) - 1, 0))
        data = data[:k] + bytes([data[k] ^ 0xFF]) + data[k + 1:] if data else data
    p.write_bytes(data)
    try:
        run = open_run(root)
    except RunFolderError as exc:
        assert str(exc) and "\n" not in str(exc).strip()
        return
    # readable: what it gives is a run (the journal stands in for a damaged table)
    assert run.run_kind == "stretch"
    assert len(run.molecules) in (0, 1)
