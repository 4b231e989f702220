"""evaluate-models: the same episodes for every policy, figures in the manifest, a chart."""

from __future__ import annotations

import json
import shutil
from pathlib import Path

import pytest

pytest.importorskip("pybullet")

from offboard.evaluate import evaluate_models, plan_jobs, tradeoff_checks  # noqa: E402
from onboard.bundle import load_bundle  # noqa: E402
from sim.config import TwinConfig  # noqa: E402


def test_plan_gives_every_policy_the_same_episodes() -> None:
    jobs = plan_jobs(("local", "cloud"), ("low", "crowd"), 3,
                     extra=[("cloud", "high", "gaussian:0.5,0.1")])
    rows = {}
    for j in jobs:
        rows.setdefault(j.row, []).append(j.index)
    assert set(rows) == {"local@low", "cloud@low", "local@crowd", "cloud@crowd",
                         "cloud@high@gaussian:0.5,0.1"}
    assert all(sorted(v) == [0, 1, 2] for v in rows.values())
    assert jobs[0].density == "crowd"  # the slowest first, for the workers' balance


def test_tradeoff_checks() -> None:
    s = {"local@high": {"NS": 60.0, "infractions_per_m": 0.04, "RC": 70.0, "SR": 50.0},
         "cloud@high": {"NS": 90.0, "infractions_per_m": 0.01, "RC": 95.0, "SR": 90.0},
         "local@low": {"NS": 85.0, "infractions_per_m": 0.0, "RC": 79.0, "SR": 80.0}}
    got = {c["check"]: c["ok"] for c in tradeoff_checks(s)}
    assert got == {"high: cloud NS >= local NS + 15": True,
                   "high: cloud infractions/m <= local / 2": True,
                   "low: local RC >= 80": False, "high: cloud SR >= 85": True}


def test_evaluate_records_figures_in_a_valid_manifest(exported_bundle: Path,
                                                      tmp_path: Path) -> None:
    bundle = tmp_path / "b"
    shutil.copytree(exported_bundle, bundle)
    before = load_bundle(bundle).manifest
    twin = TwinConfig(max_steps=10)
    cache = tmp_path / "episodes.jsonl"
    ev = evaluate_models(bundle, episodes=1, densities=("low",), progress=False,
                         report_path=tmp_path / "report.json", twin_config=twin, cache=cache)
    assert len(cache.read_text().splitlines()) == 3
    assert set(ev["summary"]) == {"local@low", "cloud@low", "cloud-raw@low"}
    assert ev["summary"]["local@low"]["cloud_fraction"] == 0.0
    assert ev["summary"]["cloud@low"]["cloud_fraction"] == 1.0
    after = load_bundle(bundle).manifest  # digests still valid
    assert after["evaluation"]["summary"] == ev["summary"]
    assert after["models"] == before["models"] and after["training"] == before["training"]
    assert (bundle / "evaluation.png").stat().st_size > 1000
    episodes = json.loads((tmp_path / "report.json").read_text())["episodes"]
    seeds = {row: [(e["route"], e["seed"]) for e in eps] for row, eps in episodes.items()}
    assert len({json.dumps(v) for v in seeds.values()}) == 1  # same routes and seeds
    # a longer run reuses the finished episodes (same plan) and runs only the new ones
    ev2 = evaluate_models(bundle, episodes=2, densities=("low",), progress=False, record=False,
                          chart=False, report_path=tmp_path / "r2.json", twin_config=twin,
                          cache=cache)
    assert len(cache.read_text().splitlines()) == 6 and ev2["summary"]["local@low"]["episodes"] == 2
    first = json.loads((tmp_path / "r2.json").read_text())["episodes"]["cloud@low"][0]
    assert first == episodes["cloud@low"][0]
