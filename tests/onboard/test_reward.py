"""The router's reward (PAPER.md Eq. 2-6), pinned term by term."""

import math

import numpy as np
import pytest

from onboard.learn.reward import COLLISION_PENALTY, step_reward, terms


def test_each_term_of_the_paper_reward():
    g, s, e, a, c = terms(d_geo_m=0.5, speed_mps=0.9, energy_J=0.15, max_energy_J=1.65,
                          steering_norm=0.2, command_speed_mps=1.0, collided=False)
    assert g == pytest.approx(1 - math.tanh(0.5))
    assert s == pytest.approx(0.9 / 1.5)
    assert e == pytest.approx(1 - 0.15 / 1.65)
    assert (a, c) == (1.0, 0.0)
    r = step_reward("paper", 0.5, 0.9, 0.15, 1.65, 0.2, 1.0, False)
    assert r.reward == pytest.approx((g * s * e * a) ** 0.25)


@pytest.mark.parametrize("speed, steer, saturated", [(1.5, 0.0, True), (1.46, 0.0, True),
                                                      (1.45, 0.0, False), (0.5, 0.98, True),
                                                      (0.5, -0.98, True), (0.5, 0.96, False)])
def test_saturated_actions_earn_nothing(speed, steer, saturated):
    r = step_reward("paper", 0.0, 1.0, 0.15, 1.65, steer, speed, False)  # the command saturates
    assert (r.action == 0.0) == saturated and (r.reward == 0.0) == saturated
    measured = step_reward("paper", 0.0, speed, 0.15, 1.65, 0.0, 1.0, False)
    assert measured.action == 1.0  # the car's measured speed does not make an action saturated


def test_a_cloud_step_costs_its_whole_reward_when_it_is_the_most_a_step_can_cost():
    local = step_reward("paper", 0.1, 1.0, 0.15, 1.65, 0.0, 0.5, False)
    cloud = step_reward("paper", 0.1, 1.0, 1.65, 1.65, 0.0, 0.5, False)
    assert cloud.energy == 0.0 and cloud.reward == 0.0 and local.reward > 0.8


def test_collision_is_subtracted_and_terms_stay_in_unit_range():
    hit = step_reward("paper", 0.2, 1.0, 0.15, 1.65, 0.0, 0.5, True)
    free = step_reward("paper", 0.2, 1.0, 0.15, 1.65, 0.0, 0.5, False)
    assert hit.reward == pytest.approx(free.reward - COLLISION_PENALTY)
    odd = step_reward("paper", -1.0, -0.5, 5.0, 1.65, 0.0, 0.5, False)  # reversing, over budget
    assert 0.0 <= odd.geo <= 1.0 and odd.speed == 0.0 and odd.energy == 0.0
    assert odd.reward == 0.0


def test_the_additive_ablation():
    r = step_reward("additive", 0.0, 0.75, 0.15, 1.65, 0.0, 0.5, False)
    assert r.reward == pytest.approx(0.4 * 1.0 + 0.3 * 0.5 + 0.3 * (1 - 0.15 / 1.65))
    hit = step_reward("additive", 0.0, 0.75, 0.15, 1.65, 0.0, 0.5, True)
    assert hit.reward == pytest.approx(r.reward - 10.0) and hit.collision == 10.0
    with pytest.raises(ValueError, match="unknown reward 'sum'"):
        step_reward("sum", 0, 0, 0, 1, 0, 0, False)


def test_the_reward_energy_cap_is_a_cloud_step_waiting_out_its_period():
    from onboard.learn.reward import energy_cap_J
    from onboard.score.energy import EMBEDDING_BYTES_FP16, EnergyModel
    e = EnergyModel(idle_W=3.0)
    cap = energy_cap_J(e, EMBEDDING_BYTES_FP16, 0.05)
    assert cap == pytest.approx(1.5 + 0.15 + 3.0 * 0.05)  # 1.80 J with the paper's constants
    assert energy_cap_J(EnergyModel(idle_W=0.0), EMBEDDING_BYTES_FP16, 0.05) == \
        pytest.approx(1.65)
    cloud = step_reward("paper", 0.0, 1.0, e.step_J(True, EMBEDDING_BYTES_FP16), cap, 0.0, 0.5,
                        False)
    local = step_reward("paper", 0.0, 1.0, 0.15, cap, 0.0, 0.5, False)
    assert 0.0 < cloud.reward < 0.6 * local.reward  # a cloud step costs, what it buys counts
    late = step_reward("paper", 0.0, 1.0, e.step_J(True, EMBEDDING_BYTES_FP16) + e.wait_J(0.05),
                       cap, 0.0, 0.5, False)
    assert late.energy == pytest.approx(0.0, abs=1e-12)  # waiting the whole period earns nothing
    step_cap = energy_cap_J(e, EMBEDDING_BYTES_FP16, 0.05, "step")
    assert step_cap == pytest.approx(1.65)  # the cloud step alone: the metric's m_e
    assert step_reward("paper", 0.0, 1.0, e.step_J(True, EMBEDDING_BYTES_FP16), step_cap, 0.0,
                       0.5, False).reward == pytest.approx(0.0, abs=1e-12)
    with pytest.raises(ValueError, match="energy cap"):
        energy_cap_J(e, EMBEDDING_BYTES_FP16, 0.05, "both")


def test_paper_goal_is_the_paper_reward_plus_the_bonus_on_arrival():
    from onboard.learn.reward import GOAL_BONUS

    args = (0.3, 1.2, 0.15, 1.65, 0.1, 1.2, False)
    paper, goal = step_reward("paper", *args), step_reward("paper-goal", *args)
    assert goal == paper  # no bonus on the way
    assert step_reward("paper", *args, reached_goal=True) == paper  # the paper's ignores it
    arrived = step_reward("paper-goal", *args, reached_goal=True)
    assert arrived.reward == pytest.approx(paper.reward + GOAL_BONUS)


def test_the_goal_bonus_makes_arriving_worth_more_than_lingering():
    """With the paper's reward, a car that arrives after n steps earns less (discounted, as PPO
    counts it) than one that keeps driving on at the best reward and is truncated: the
    critic bootstraps the truncated one. The bonus is what continuing forever at 1 is worth."""
    from offboard.train_router import PPO_PARAMS
    from onboard.learn.reward import GOAL_BONUS

    gamma = PPO_PARAMS["gamma"]
    assert pytest.approx(1.0 / (1.0 - gamma)) == GOAL_BONUS
    rng = np.random.default_rng(0)
    for _ in range(200):
        n = int(rng.integers(1, 800))
        way = rng.uniform(0, 1, n)  # the same road to the goal for both
        shared = float(np.sum(way * gamma ** np.arange(n)))
        linger_best = shared + gamma ** n / (1 - gamma)  # reward 1 every step from then on
        paper_arrival = shared + gamma ** n * rng.uniform(0, 1)
        goal_arrival = paper_arrival + gamma ** n * GOAL_BONUS
        assert paper_arrival < linger_best <= goal_arrival + 1e-9


def test_the_ens_reward_is_the_scaled_change_of_ens_less_the_collision_penalty():
    from onboard.learn.reward import COLLISION_PENALTY, ENS_SCALE

    args = (0.3, 0.0, 1.65, 1.65, 0.1, 0.0, False)  # a cloud step of a car standing still
    assert step_reward("paper", *args).reward == 0.0  # the paper's product: free
    r = step_reward("ens", *args, ens_delta=-0.04)  # the metric: it costs
    assert r.reward == pytest.approx(-0.04 * ENS_SCALE)
    crash = step_reward("ens", 0.3, 0.0, 0.15, 1.65, 0.1, 0.0, True, ens_delta=0.01)
    assert crash.reward == pytest.approx(0.01 * ENS_SCALE - COLLISION_PENALTY)
    for bad in (None, float("nan"), float("inf")):
        with pytest.raises(ValueError, match="ENS change"):
            step_reward("ens", *args, ens_delta=bad)
