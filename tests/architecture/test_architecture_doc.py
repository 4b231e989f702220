"""docs/architecture.md stays true: every file it names exists, and its figures for one car
tick are what tools/count_tick.py counts."""

from __future__ import annotations

import re
import runpy
from pathlib import Path

ROOT = Path(__file__).resolve().parents[2]
TOP = ("firmware_bridge", "onboard", "sim", "offboard", "calib", "tests", "tools", "docs",
       "benchmarks", "models")
DOC = (ROOT / "docs" / "architecture.md").read_text()
TICK = re.compile(r"a local tick passes (\d+) files and (\d+)\s+functions, a cloud tick (\d+) "
                  r"files and about (\d+) functions")


def named_paths(text: str) -> set[str]:
    """Backticked repository paths: ``onboard/loop/control.py``, ``onboard/cloud/oip/``."""
    top = "|".join(TOP)
    return {m.group(1) for m in re.finditer(rf"`((?:{top})/[\w./-]*)`", text)}


def test_every_file_the_doc_names_exists():
    paths = named_paths(DOC)
    assert len(paths) > 30, paths  # the page names its files
    missing = sorted(p for p in paths if not (ROOT / p).exists())
    assert not missing, f"docs/architecture.md names files that do not exist: {missing}"


def test_a_renamed_file_is_caught():
    assert "onboard/car.py" in named_paths("the loop (`onboard/car.py`) ...")
    assert not (ROOT / "onboard/car.py").exists()


def test_the_tick_figures_are_the_scripts():
    m = TICK.search(DOC)
    assert m, "the tick's figures are not where the test looks for them"
    local_files, local_functions, cloud_files, cloud_about = map(int, m.groups())
    counted = runpy.run_path(str(ROOT / "tools" / "count_tick.py"))
    local, cloud = counted["count"]("local"), counted["count"]("cloud")
    assert (local["files"], local["functions"]) == (local_files, local_functions)
    assert cloud["files"] == cloud_files
    assert abs(cloud["functions"] - cloud_about) <= 5  # timing: is the reply already there
