"""`onboard reward-check` (onboard/learn/reward_check.py): matching detections to collisions,
near misses as negatives, the navigation-only correlation, the forced plan, and a short run
against the lockstep twin with its JSON keys."""

from __future__ import annotations

import json
import subprocess
import sys
from types import SimpleNamespace

import numpy as np
import pytest

from onboard.learn.reward import RewardTerms, navigation_reward
from onboard.learn.reward_check import (
    COLLISION_SCENARIOS,
    RewardPair,
    alarmed,
    forced_plan,
    match,
    near_miss_events,
    score,
)

KEYS = {"corr", "corr_navigation", "collision_recall", "collision_precision", "lag_ticks",
        "collisions", "near_misses", "near_miss_alarms", "episodes", "steps"}


def test_detections_match_collisions_within_one_tick_either_way():
    tp, good, lags = match(detected=[9, 21, 40], truth=[10, 20, 30])
    assert (tp, good, lags) == (2, 2, [-1, 1])  # 30 missed, 40 false
    assert match([12], [10]) == (0, 0, [])  # two ticks late is no match


def test_a_near_miss_is_a_close_run_that_does_not_end_in_a_collision():
    inf = float("inf")
    clearance = [inf, 0.15, 0.1, 0.3, 0.05, 0.18, inf, 0.12, 0.02, 0.0]
    # ticks 2-3 and 5-6 are near misses; 8-9 is the approach to the collision at tick 10
    assert near_miss_events(clearance, collisions=[10]) == [(2, 3), (5, 6)]
    assert near_miss_events(clearance, collisions=[]) == [(2, 3), (5, 6), (8, 9)]
    assert near_miss_events([0.25, 0.2, 0.21], []) == []  # 0.2 is not inside 0.2
    assert alarmed([(2, 3), (5, 6)], detected=[7]) == 1  # one tick after the run still counts


def _pair(detected, truth, clearance, rewards=None) -> RewardPair:
    p = RewardPair(None, 1.8, 0.6)
    p.detected, p.truth, p.clearance = list(detected), list(truth), list(clearance)
    on, pr = rewards if rewards is not None else ([], [])
    p.onboard, p.privileged = list(on), list(pr)
    p.onboard_nav, p.privileged_nav = list(on), list(pr)
    return p


def test_precision_counts_a_detection_during_a_near_miss_against_the_reward():
    far, close = [float("inf")] * 20, [float("inf")] * 5 + [0.1] * 4 + [float("inf")] * 11
    pairs = [_pair([10], [10], far),  # a hit, detected
             _pair([], [12], far),  # a hit, missed
             _pair([7], [], close),  # a near miss, alarmed: a false positive
             _pair([], [], close)]  # a near miss, quiet
    got = score(pairs, normal=0)
    assert got["collisions"] == 2 and got["near_misses"] == 2 and got["near_miss_alarms"] == 1
    assert got["collision_recall"] == 0.5
    assert got["collision_precision"] == 0.5  # 1 good of 2 detections
    assert set(got) == KEYS


def test_correlations_are_over_the_normal_episodes_only():
    rng = np.random.default_rng(0)
    a = rng.normal(size=50)
    normal = _pair([], [], [float("inf")] * 50, (a, a + 0.01 * rng.normal(size=50)))
    forced = _pair([], [], [float("inf")] * 50, (a, -a))
    got = score([normal, forced], normal=1)
    assert got["corr"] > 0.99 and got["steps"] == 50
    assert score([forced], normal=0)["corr"] is None  # JSON's null, not NaN


def test_the_navigation_reward_leaves_out_the_shared_terms():
    """Energy and action do not move it; distance, speed and collision do."""
    base = RewardTerms(0.8, 0.5, 0.9, 1.0, 0.0, 0.0)
    assert navigation_reward(base) == pytest.approx(np.sqrt(0.4))
    assert navigation_reward(RewardTerms(0.8, 0.5, 0.1, 0.0, 0.0, 0.0)) == \
        navigation_reward(base)
    assert navigation_reward(RewardTerms(0.8, 0.5, 0.9, 1.0, 10.0, 0.0)) == \
        pytest.approx(np.sqrt(0.4) - 10)


def test_the_forced_plan_runs_until_both_counts_are_reached():
    counts = {"c": 0, "n": 0}
    args = SimpleNamespace(collisions=3, near_misses=2, max_forced=50, seed=0)
    seen = []
    for _route, _seed, scenario in forced_plan(["a", "b"], args,
                                               lambda: (counts["c"], counts["n"])):
        seen.append(scenario)
        if scenario == "near-miss":
            counts["n"] += 1
        else:
            counts["c"] += 1
    assert seen.count("near-miss") == 2
    assert sum(s in COLLISION_SCENARIOS for s in seen) == 3
    assert set(seen) == {"near-miss", *COLLISION_SCENARIOS}  # both collision kinds
    never = forced_plan(["a"], SimpleNamespace(collisions=5, near_misses=5, max_forced=4,
                                               seed=0), lambda: (0, 0))
    assert len(list(never)) == 4  # bounded when the twin never delivers


@pytest.mark.slow
@pytest.mark.timeout(900)
def test_reward_check_against_the_twin(exported_bundle, tmp_path):
    """Forced episodes until 2 collisions and 2 near misses (no normal episode, to stay short:
    the correlations are null then): every key, the counts reached, both collisions detected,
    no alarm on a brusher."""
    from sim.demo import Processes, start_cloud, start_twin, write_twin_profile

    procs = Processes()
    try:
        cloud = start_cloud(procs, str(exported_bundle))
        bus, link = start_twin(procs, "mavlink", "eval", "low")
        profile = write_twin_profile(tmp_path / "twin.toml", "mavlink", bus, link,
                                     str(exported_bundle), cloud)
        r = subprocess.run([sys.executable, "-m", "onboard", "reward-check", "--profile",
                            str(profile), "--episodes", "0", "--collisions", "2",
                            "--near-misses", "2", "--json"], capture_output=True, text=True,
                           timeout=800)
    finally:
        procs.stop_all()
    assert r.returncode == 0, r.stderr[-3000:]
    got = json.loads(r.stdout.strip().splitlines()[-1])
    assert set(got) == KEYS
    assert got["collisions"] >= 2 and got["near_misses"] >= 2
    assert got["collision_recall"] == 1.0 and got["near_miss_alarms"] == 0
    assert got["corr"] is None and got["corr_navigation"] is None and got["steps"] == 0
