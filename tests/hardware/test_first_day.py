"""docs/hardware.md "The first day on the microscope", run as written against the twin through
the hardware code path (real time) — only the overnight duration is shortened."""

from __future__ import annotations

import os
import re
import shlex
import subprocess
import sys
from pathlib import Path

import pytest

pytest.importorskip("pymmcore_plus")

DOC = Path(__file__).resolve().parents[2] / "docs" / "hardware.md"


def first_day_commands() -> list[list[str]]:
    """The ekstretch commands of the section's code block (continuation lines joined)."""
    text = DOC.read_text()
    sec = text[text.index("## The first day on the microscope"):]
    block = sec[sec.index("```bash") + 7: sec.index("```", sec.index("```bash") + 7)]
    block = block.replace("\\\n", " ")
    cmds = []
    for line in block.splitlines():
        line = line.split("#", 1)[0].strip()
        if line.startswith("ekstretch "):
            cmds.append(shlex.split(line)[1:])
    return cmds


@pytest.mark.slow
def test_the_first_day_runs_as_written(tmp_path):
    cmds = first_day_commands()
    assert [c[0] for c in cmds] == ["hardware", "calibrate", "calibrate", "trap", "report",
                                    "tune", "stretch"]
    env = {**os.environ, "PYTHONWARNINGS": "ignore"}
    for args in cmds:
        args = [re.sub(r"^8h$", "90s", a) for a in args]
        args = [a for a in args if a != "--dashboard"]
        r = subprocess.run([sys.executable, "-m", "ekstretch", *args], cwd=tmp_path, env=env,
                           capture_output=True, text=True, timeout=900)
        assert r.returncode == 0, f"ekstretch {' '.join(args)}:\n{r.stderr[-3000:]}"
    assert (tmp_path / "runs" / "cal" / "calibration.json").exists()
    assert (tmp_path / "runs" / "trap1" / "report.html").exists()
    assert (tmp_path / "runs" / "night" / "summary.json").exists()
