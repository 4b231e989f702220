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


@pytest.mark.parametrize("split, cap, margin", [("validation", "period", 0.05),
                                                ("evaluation", "step", 0.0)])
def test_each_run_hands_finetune_the_split_cap_and_margin_it_was_given(monkeypatch, tmp_path,
                                                                       split, cap, margin):
    """Driven from both ends: the bench's command line, read back by finetune's own parser."""
    from onboard.cli import build_parser

    bench = _bench()
    sent = []
    monkeypatch.setattr(bench, "run_json", lambda cmd, what: sent.append(cmd) or {
        "ens_before": 1.0, "ens_after": 1.0})
    args = bench.argparse.Namespace(minutes=1.0, eval_episodes=3, split=split, energy_cap=cap,
                                    guard_margin=margin)
    bench.finetune_run(tmp_path / "twin.toml", 2, "onboard", args, bench.SHIFTS["dense"],
                       tmp_path / "run")
    read = build_parser("finetune").parse_args(sent[0][sent[0].index("finetune"):])
    assert (read.split, read.energy_cap, read.guard_margin, read.seed, read.eval_episodes) == (
        split, cap, margin, 2, 3)


def test_baselines_from_another_split_are_refused(tmp_path):
    bench = _bench()
    doc = {"shift": "overexposed", "eval_episodes": 10, "split": "validation",
           "local_only": {"ENS": 1.0}, "cloud_only": {"ENS": 0.0}}
    path = tmp_path / "val.json"
    path.write_text("progress\n" + bench.json.dumps(doc))

    def args(split):
        return bench.argparse.Namespace(shift="overexposed", eval_episodes=10, split=split)

    assert bench.earlier_baselines(path, args("validation"))["local"] == {"ENS": 1.0}
    with pytest.raises(SystemExit, match="validation episodes, not overexposed with 10 "
                                          "evaluation"):
        bench.earlier_baselines(path, args("evaluation"))
