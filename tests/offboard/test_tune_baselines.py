"""`offboard tune-baselines`: each baseline's grid on the validation split, grown past an edge
peak until the peak is inside, the pick written where the suite's tuned rows read it."""

from __future__ import annotations

import json
import shutil
import subprocess
import sys

import pytest

import onboard.loop.routers
import sim.eval_suite
from offboard.tune_baselines import family, tune


def test_a_grid_grows_only_past_the_edge_its_peak_is_on():
    lidar, sq, periodic = family("lidar"), family("selective-query"), family("periodic")
    assert lidar.beyond([1.0, 2.0, 3.0], 3.0) == [3.5]
    assert lidar.beyond([1.0, 2.0, 3.0], 1.0) == [0.5]
    assert lidar.beyond([1.0, 2.0, 3.0], 2.0) == []
    assert lidar.beyond([0.25, 0.5], 0.25) == []  # no room below the bound
    assert sq.beyond([0.1, 0.5, 0.9], 0.9) == [0.95] and sq.beyond([0.1, 0.9], 0.1) == [0.05]
    assert sq.beyond([0.1, 0.5, 0.9], 0.5) == []
    assert periodic.beyond([2.0, 3.0], 3.0) == []  # 2..30 is the range: reported only
    assert periodic.grid == tuple(range(2, 31))
    assert (lidar.method(1.5), sq.method(0.975), periodic.method(7.0)) == \
        ("lidar1.5m", "selective-query@0.975", "periodic7")
    for name in ("lidar1.5m", "selective-query@0.975", "periodic7"):
        sim.eval_suite.family(name)  # the suite runs every name the tuner makes
    with pytest.raises(ValueError, match="unknown baseline"):
        family("oracle")


def _fake_suite(monkeypatch, ens_of):
    """The suite's evaluate, scoring each candidate by ``ens_of(method, pedestrians)``;
    records what it was asked to run."""
    calls = []

    def fake_evaluate(methods, setting, pairs, workers, progress=True):
        calls.append((list(methods), setting.routes, list(pairs)))
        return [{"method": m, "ENS": ens_of(m, setting.pedestrians), "NS": 90.0,
                 "cloud_fraction": 0.2} for m in methods]

    monkeypatch.setattr(sim.eval_suite, "evaluate", fake_evaluate)
    monkeypatch.setattr("sim.config.DENSITIES", {"a": 10, "b": 70})
    return calls


def test_the_peak_outside_the_first_grid_is_found_and_written(exported_bundle, tmp_path,
                                                              monkeypatch):
    from onboard.bundle import load_bundle

    bundle = tmp_path / "b"
    shutil.copytree(exported_bundle, bundle)
    # ENS peaks at 5 m at both densities, beyond the grid's 4 m
    calls = _fake_suite(monkeypatch, lambda m, p: 60.0 - abs(float(m[5:-1]) - 5.0) * (p / 10))
    got = tune(bundle, ["lidar"], ["a", "b"], 2, 2, 1, {"lidar": [1.0, 3.0, 4.0]},
               progress=False)["lidar"]
    assert got["method"] == "lidar5m" and got["peak_inside"] and got["extensions"] == 3
    assert list(got["candidates"]) == ["lidar1m", "lidar3m", "lidar4m", "lidar4.5m", "lidar5m",
                                       "lidar5.5m"]
    # every candidate on the validation split's episodes, the same ones each time
    assert {routes for _, routes, _ in calls} == {"validation"}
    assert len({tuple(p) for _, _, p in calls}) == 1
    assert calls[0][2] == [("val_straight", 2000), ("val_s_tight", 2001)]
    written = load_bundle(bundle).manifest["baselines"]["lidar"]
    assert written["method"] == "lidar5m" and written["plan"]["split"] == "validation"
    assert onboard.loop.routers.resolve_tuned("lidar-tuned", load_bundle(bundle)) == "lidar5m"


def test_a_peak_left_on_the_edge_is_said(exported_bundle, tmp_path, monkeypatch):
    bundle = tmp_path / "b"
    shutil.copytree(exported_bundle, bundle)
    _fake_suite(monkeypatch, lambda m, p: float(m[5:-1]))  # always better further out
    got = tune(bundle, ["lidar"], ["a"], 1, 2, 1, {"lidar": [1.0, 2.0]}, max_extensions=2,
               progress=False)["lidar"]
    assert got["method"] == "lidar3m" and not got["peak_inside"] and got["extensions"] == 2


def test_selective_query_threshold_goes_into_its_manifest_entry(exported_bundle, tmp_path,
                                                                monkeypatch):
    import torch

    from offboard.train_selective import export, update_entry
    from onboard.bundle import load_bundle

    bundle = tmp_path / "b"
    shutil.copytree(exported_bundle, bundle)
    export(torch.nn.Linear(8, 1), 8, bundle / "selective_query.onnx")
    update_entry(str(bundle), width=8, threshold=0.5)
    # peak at 0.97: beyond the default grid's 0.9 at both densities
    _fake_suite(monkeypatch, lambda m, p: 50.0 - 100 * abs(float(m.split("@")[1]) - 0.97))
    got = tune(bundle, ["selective-query"], ["a", "b"], 1, 2, 1, progress=False)
    pick = got["selective-query"]
    assert pick["value"] == 0.975 and pick["peak_inside"]
    b = load_bundle(bundle)
    assert b.manifest["models"]["selective_query"]["threshold"] == 0.975
    assert b.manifest["baselines"]["selective_query"]["method"] == "selective-query@0.975"


def test_tuning_selective_query_without_its_model_is_one_clear_error(exported_bundle):
    with pytest.raises(ValueError, match="no selective_query model to tune"):
        tune(exported_bundle, ["selective-query"], ["low"], 1, 2, 1, progress=False)


def test_the_command_tunes_on_a_tiny_grid_and_the_suite_runs_the_picks(exported_bundle,
                                                                       tmp_path):
    bundle = tmp_path / "b"
    shutil.copytree(exported_bundle, bundle)
    r = subprocess.run([sys.executable, "-m", "offboard", "tune-baselines", "--models",
                        str(bundle), "--baselines", "periodic,lidar", "--periods", "2-3",
                        "--lidar-grid", "1,2", "--max-extensions", "0", "--density", "low",
                        "--episodes", "1", "--workers", "1", "--no-progress", "--json"],
                       capture_output=True, text=True, timeout=600)
    assert r.returncode == 0, r.stderr[-3000:]
    picks = json.loads(r.stdout.strip().splitlines()[-1])
    assert set(picks["periodic"]["candidates"]) == {"periodic2", "periodic3"}
    assert picks["periodic"]["value"] in (2, 3)
    r = subprocess.run([sys.executable, "-m", "sim", "eval", "--models", str(bundle),
                        "--split", "validation", "--density", "low", "--episodes", "1",
                        "--seeds", "2", "--methods", "periodic-tuned,lidar-tuned", "--workers",
                        "1", "--json", "--no-progress"],
                       capture_output=True, text=True, timeout=600)
    assert r.returncode == 0, r.stderr[-3000:]
    rows = {x["method"]: x for x in json.loads(r.stdout)["rows"]}
    p = picks["periodic"]
    assert rows["periodic-tuned"]["ENS"] == pytest.approx(p["candidates"][p["method"]]["low"]
                                                          ["ENS"], abs=1e-3)
    bad = subprocess.run([sys.executable, "-m", "offboard", "tune-baselines", "--models",
                          str(bundle), "--sq-grid", "0.5,1.5"], capture_output=True, text=True,
                         timeout=120)
    assert bad.returncode != 0 and "--sq-grid: thresholds are probabilities" in bad.stderr
