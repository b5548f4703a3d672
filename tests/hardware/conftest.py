"""The real C++ Micro-Manager core in tests: Micro-Manager's DemoCamera adapter, built once.

``../shared/tools/build-mm-demo-adapter`` (beside the checkout, as in CI) compiles the
DemoCamera adapter from ``../shared/third_party/micro-manager-demo`` with g++ (~25 s) into
``.cache/mm-demo/``; the build is skipped when that copy is up to date.
"""

from __future__ import annotations

import os
import shutil
import subprocess
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[2]
SHARED = REPO.parent / "shared"
BUILD = SHARED / "tools" / "build-mm-demo-adapter"
SOURCES = SHARED / "third_party" / "micro-manager-demo"
CACHE = REPO / ".cache" / "mm-demo"
LIB = "libmmgr_dal_DemoCamera.so.0"


@pytest.fixture(scope="session")
def mm_demo_dir() -> Path:
    """Folder holding the DemoCamera adapter (built on first use, cached)."""
    have_sources = BUILD.is_file() and SOURCES.is_dir()
    have_cxx = shutil.which(os.environ.get("CXX", "g++")) is not None
    if not have_sources or not have_cxx:
        if (CACHE / LIB).is_file():
            return CACHE
        missing = [name for name, ok in (("the DemoCamera sources (../shared/third_party/"
                                          "micro-manager-demo and ../shared/tools)",
                                          have_sources), ("g++", have_cxx)) if not ok]
        pytest.skip(f"real Micro-Manager core tests need {' and '.join(missing)} to build "
                    "the DemoCamera adapter")
    res = subprocess.run([str(BUILD), str(CACHE)], capture_output=True, text=True,
                         timeout=600, check=False)
    if res.returncode != 0 or not (CACHE / LIB).is_file():
        pytest.fail(f"building the DemoCamera adapter failed ({res.returncode}):\n"
                    f"{res.stdout}\n{res.stderr}")
    return CACHE
