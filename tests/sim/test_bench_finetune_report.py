"""benchmarks/bench_finetune.py's paired report: the fine-tune against its warm start, episode
by episode (never by position in two separate lists)."""

from __future__ import annotations

import importlib.util
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[2]


def _bench():
    spec = importlib.util.spec_from_file_location("bench_finetune",
                                                  ROOT / "benchmarks/bench_finetune.py")
    mod = importlib.util.module_from_spec(spec)
    sys.modules["bench_finetune"] = mod
    spec.loader.exec_module(mod)
    return mod


def test_the_paired_gain_is_the_mean_of_per_episode_differences_with_its_interval():
    bench = _bench()
    rows = [{"route": "r", "seed": i, "before": {"ENS": 30.0 + 3 * i},
             "after": {"ENS": 30.0 + 3 * i + (2.0 if i % 2 else 4.0)}} for i in range(10)]
    g = bench.paired_gain(rows)
    assert g["ens_diff"] == pytest.approx(3.0)
    lo, hi = g["ens_diff_ci95"]
    assert 2.0 <= lo < 3.0 < hi <= 4.0  # every paired difference is 2 or 4
    assert g["held_out"] == rows
    assert bench.paired_gain(rows[:1]) == {"held_out": rows[:1]}  # one episode: no interval
