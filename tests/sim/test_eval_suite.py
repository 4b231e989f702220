"""`sim eval --suite paper`: the JSON contract, the same episodes for every method, CI, plot."""

from __future__ import annotations

import json
import subprocess
import sys

import numpy as np
import pytest

from sim.eval_suite import family, plan, row

ROW_KEYS = {"method", "split", "ENS", "NS", "SR", "RC", "infractions_per_m", "energy_J_per_m",
            "fps", "cloud_fraction", "episodes", "ci95", "ends", "endings", "per_episode"}
EPISODE_KEYS = {"route", "seed", "reason", "ending", "moved_last_m", "steps", "ENS", "NS", "SR", "RC", "time_to_goal_s",
                "infractions", "infractions_per_m", "J", "J_per_m", "cloud_fraction"}


def test_the_plan_gives_every_seed_its_own_episodes():
    pairs = plan("eval", 7, [0, 1])
    assert len(pairs) == 14 and len(set(pairs)) == 14
    assert {s for _, s in pairs} == set(range(7)) | set(range(1000, 1007))


def test_rows_pool_per_metre_rates_and_carry_intervals():
    eps = [{"route_length_m": 10.0, "progress_m": p, "distance_m": p, "collisions": c,
            "max_deviation_m": 0.1, "success": p == 10.0, "n_local": 90, "n_cloud": 10,
            "energy_J": 28.5, "max_step_J": 1.65, "decision_s": 1.0,
            "reason": "goal" if p == 10.0 else "timeout", "route": f"r{c}", "seed": 7 - c,
            "steps": 100, "sim_time_s": 5.0}
           for p, c in ((10.0, 0), (5.0, 1))]
    r = row("x", eps, "validation")
    assert set(r) == ROW_KEYS and r["episodes"] == 2 and r["split"] == "validation"
    assert r["infractions_per_m"] == pytest.approx(1 / 15, abs=1e-6)  # pooled over 15 m
    assert r["RC"] == pytest.approx(75.0) and r["ci95"]["RC"] > 0
    # half-width of two RCs 100 and 50: t(0.975, 1) sd / sqrt 2
    assert r["ci95"]["RC"] == pytest.approx(12.7062047 * np.std([100, 50], ddof=1) / np.sqrt(2),
                                            rel=1e-6)
    slow, fast = r["per_episode"]  # by seed
    assert set(slow) == EPISODE_KEYS and (slow["route"], slow["seed"]) == ("r1", 6)
    assert (slow["time_to_goal_s"], fast["time_to_goal_s"]) == (None, 5.0)
    assert (slow["infractions"], slow["RC"], slow["SR"], fast["SR"]) == (1, 50.0, 0.0, 100.0)
    assert slow["J"] == 28.5 and slow["J_per_m"] == pytest.approx(28.5 / 5)
    assert fast["cloud_fraction"] == pytest.approx(0.1)
    assert row("x", eps, "eval")["split"] == "evaluation"
    assert row("x", eps, "my_routes.json")["split"] == "custom"
    assert r["endings"] == {"goal": 1, "time-out": 1}  # no last stretch recorded: unclassified


def test_a_time_out_is_stuck_when_the_last_ten_seconds_went_nowhere():
    from sim.eval_suite import STUCK_M, STUCK_WINDOW_S, ending, moved_last_m

    t = np.arange(0.0, 75.0, 0.05)
    creep = np.stack([t, np.where(t < 60, t * 0.5, 30.0 + (t - 60) * 0.01), 0 * t, 0 * t], 1)
    drive = np.stack([t, t * 0.5, 0 * t, 0 * t], 1)
    assert STUCK_WINDOW_S == 10.0
    assert moved_last_m(creep, 10.0) == pytest.approx(0.1, abs=0.01)  # 15 s creeping at 1 cm/s
    assert moved_last_m(drive, 10.0) == pytest.approx(5.0, abs=0.05)
    assert moved_last_m(drive[:1], 10.0) == 0.0
    stuck = {"reason": "timeout", "moved_last_m": moved_last_m(creep, STUCK_WINDOW_S)}
    slow = {"reason": "timeout", "moved_last_m": moved_last_m(drive, STUCK_WINDOW_S)}
    assert (ending(stuck), ending(slow)) == ("stuck", "slow")
    assert ending({"reason": "timeout", "moved_last_m": STUCK_M}) == "slow"
    assert [ending({"reason": r}) for r in ("goal", "collision", "deviation", "timeout")] == \
        ["goal", "collision", "off route", "time-out"]


def test_candidate_names_belong_to_their_kind_and_others_are_refused():
    assert family("periodic17") == "periodic10" and family("lidar2.25m") == "lidar3m"
    assert family("selective-query@0.35") == "selective-query" == family("selective-query")
    for bad in ("periodic", "periodicx", "lidar2", "selective-query@1.5", "oracle2"):
        with pytest.raises(ValueError, match="unknown method"):
            family(bad)


def test_the_suite_cli_json_table_and_plot(exported_bundle, tmp_path):
    r = subprocess.run([sys.executable, "-m", "sim", "eval", "--suite", "paper", "--models",
                        str(exported_bundle), "--pedestrians", "2", "--episodes", "2",
                        "--split", "validation",
                        "--seeds", "0", "--methods", "local,periodic2,oracle,random,periodic7",
                        "--random-p", "0.5", "--workers", "2", "--json", "--table",
                        str(tmp_path / "t.md"), "--plot", str(tmp_path / "p.png"),
                        "--no-progress"], capture_output=True, text=True, timeout=600)
    assert r.returncode == 0, r.stderr[-3000:]
    doc = json.loads(r.stdout)
    assert doc["condition"]["name"] == "none" and doc["condition"]["timing"] == "modelled"
    assert doc["condition"]["split"] == "validation" and doc["condition"]["seeds"] == [0]
    rows = {x["method"]: x for x in doc["rows"]}
    assert list(rows) == ["local", "periodic2", "periodic7", "random", "oracle"]  # suite order
    for x in rows.values():
        assert set(x) == ROW_KEYS and x["episodes"] == 2 and set(x["ci95"]) > {"ENS", "NS"}
        assert x["split"] == "validation"
        assert [(e["route"], e["seed"]) for e in x["per_episode"]] == \
            [("val_straight", 0), ("val_s_tight", 1)]
    assert rows["periodic7"]["cloud_fraction"] == pytest.approx(1 / 7, abs=0.01)
    assert rows["local"]["cloud_fraction"] == 0.0
    assert rows["periodic2"]["cloud_fraction"] == pytest.approx(0.5, abs=0.01)
    assert 0.3 < rows["random"]["cloud_fraction"] < 0.7
    assert (tmp_path / "t.md").read_text().startswith("| method | ENS")
    assert (tmp_path / "p.png").stat().st_size > 10_000


def test_a_method_the_bundle_cannot_run_is_one_clear_line(exported_bundle):
    r = subprocess.run([sys.executable, "-m", "sim", "eval", "--models", str(exported_bundle),
                        "--methods", "selective-query", "--episodes", "1"],
                       capture_output=True, text=True, timeout=120)
    assert r.returncode == 2 and "no selective_query model" in r.stderr
    assert "Traceback" not in r.stderr


@pytest.mark.parametrize("flag", ["--seed", "--camera", "--max-speed", "--routes"])
def test_a_flag_the_suite_does_not_apply_is_an_error(flag):
    from sim.eval_suite import REFUSED_FLAGS

    r = subprocess.run([sys.executable, "-m", "sim", "eval", flag, "3", "--episodes", "1"],
                       capture_output=True, text=True, timeout=120)
    assert r.returncode == 2 and f"{flag} is not applied by the suite" in r.stderr
    assert REFUSED_FLAGS[flag] in r.stderr and "Traceback" not in r.stderr


def test_a_tuned_baseline_the_bundle_lacks_is_one_clear_line(exported_bundle):
    r = subprocess.run([sys.executable, "-m", "sim", "eval", "--models", str(exported_bundle),
                        "--methods", "periodic-tuned", "--episodes", "1"],
                       capture_output=True, text=True, timeout=120)
    assert r.returncode == 2 and "no tuned periodic baseline" in r.stderr
    assert "offboard tune-baselines" in r.stderr and "Traceback" not in r.stderr


def test_the_rule_references_are_the_routers_their_names_say(exported_bundle):
    from onboard.bundle import load_bundle
    from onboard.loop.routers import PATIENT_PROBE, StallProbeRouter, make_router

    b = load_bundle(exported_bundle)
    plain, patient = (make_router(m, bundle=b) for m in ("stall-probe", "patient-probe"))
    assert isinstance(plain, StallProbeRouter) and plain.patience == plain.busy_patience == 0
    assert (patient.patience, patient.busy_patience, patient.busy_rate) == \
        tuple(PATIENT_PROBE[k] for k in ("patience", "busy_patience", "busy_rate"))
    with pytest.raises(ValueError, match="unknown router"):
        make_router("patient", bundle=b)


def test_by_default_every_method_the_bundle_can_run_and_the_rest_named(exported_bundle,
                                                                      capsys):
    from sim.eval_suite import METHODS, runnable

    got = runnable(str(exported_bundle))
    err = capsys.readouterr().err
    assert "periodic-tuned" not in got and "leaving out periodic-tuned: the bundle has no " \
        "tuned periodic baseline" in err
    assert "selective-query" not in got and "leaving out selective-query" in err
    assert {"local", "periodic2", "stall-probe", "patient-probe", "oracle"} <= set(got)
    assert got == [m for m in METHODS if m in got]  # the suite's order
