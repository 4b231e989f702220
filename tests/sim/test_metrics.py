"""The paper's metrics on hand-computed episodes (PAPER.md, Metrics)."""

import math

import pytest

from onboard.score.energy import EnergyModel
from onboard.score.metrics import EpisodeStats, episode_metrics, summarize

E = EnergyModel()


def stats(**kw) -> EpisodeStats:
    base = dict(route_length_m=40.0, progress_m=40.0, distance_m=40.0, collisions=0,
                max_deviation_m=0.2, success=True, n_local=400, n_cloud=0,
                energy_J=400 * 0.15, max_step_J=E.max_step_J(), decision_s=4.0)
    base.update(kw)
    return EpisodeStats(**base)


def test_energy_model_uses_paper_constants():
    assert E.step_J(False) == pytest.approx(0.15)
    assert E.step_J(True, 24 * 24 * 2) == pytest.approx(1.65)  # local always runs + cloud
    raw = 96 * 96 * 3
    assert E.step_J(True, raw) == pytest.approx(1.65 + 6.94e-5 * (raw - 1152))
    assert E.max_step_J() == pytest.approx(1.65)


def test_hand_computed_episode():
    # 30 of 40 m, 32 m driven, one collision, deviated 2 m, 300 local + 100 cloud steps
    s = stats(progress_m=30.0, distance_m=32.0, collisions=1, max_deviation_m=2.0,
              success=False, n_local=300, n_cloud=100, energy_J=300 * 0.15 + 100 * 1.65,
              decision_s=300 * 0.01 + 100 * 0.51)
    m = episode_metrics(s)
    assert pytest.approx(75.0) == m.RC
    assert m.SR == 0.0
    assert m.infractions_per_m == pytest.approx(1 / 32)
    ns = 75.0 * 0.5 ** (1 / 32) * 0.8
    assert pytest.approx(ns) == m.NS
    assert m.energy_J_per_m == pytest.approx(210 / 32)
    assert pytest.approx((1 - 210 / (1.65 * 400)) * ns) == m.ENS
    assert m.fps == pytest.approx(400 / 54.0)
    assert m.cloud_fraction == pytest.approx(0.25)


def test_cloud_only_ens_is_zero_and_local_only_is_capped():
    cloud = episode_metrics(stats(n_local=0, n_cloud=400, energy_J=400 * 1.65))
    assert pytest.approx(100.0) == cloud.NS
    assert pytest.approx(0.0, abs=1e-9) == cloud.ENS
    local = episode_metrics(stats())
    assert pytest.approx(100 * (1 - 0.15 / 1.65)) == local.ENS


def test_deviation_penalty_threshold_is_strict():
    assert pytest.approx(100.0) == episode_metrics(stats(max_deviation_m=1.5)).NS
    assert pytest.approx(80.0) == episode_metrics(stats(max_deviation_m=1.51)).NS


def test_per_metre_figures_divide_by_distance_driven_not_route_length():
    m = episode_metrics(stats(progress_m=10.0, distance_m=20.0, collisions=1, success=False,
                              energy_J=30.0))
    assert m.infractions_per_m == pytest.approx(1 / 20)
    assert m.energy_J_per_m == pytest.approx(1.5)
    assert pytest.approx(25.0) == m.RC


def test_car_that_never_moves_gets_finite_rates():
    m = episode_metrics(stats(progress_m=0.0, distance_m=0.0, collisions=1, success=False))
    assert math.isfinite(m.infractions_per_m) and m.infractions_per_m == pytest.approx(1.0)
    assert m.RC == 0.0 and m.NS == 0.0


def test_summary_means_scores_and_pools_rates():
    a = stats()
    b = stats(progress_m=20.0, distance_m=20.0, collisions=1, success=False, n_local=200,
              energy_J=30.0, decision_s=2.0)
    out = summarize([a, b])
    assert out["episodes"] == 2
    assert out["SR"] == pytest.approx(50.0)
    assert out["RC"] == pytest.approx((100 + 50) / 2)
    assert out["infractions_per_m"] == pytest.approx(1 / 60)
    assert out["energy_J_per_m"] == pytest.approx((60 + 30) / 60)
    assert out["fps"] == pytest.approx(600 / 6.0)
    assert out["NS"] == pytest.approx((100 + 50 * 0.5 ** (1 / 20)) / 2)
    with pytest.raises(ValueError):
        summarize([])
