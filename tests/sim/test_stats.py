"""sim/stats.py: the t quantile against published values and closed forms, the interval of a
mean, and the paired bootstrap's exact small cases and coverage on synthetic data."""

from __future__ import annotations

import math
from statistics import NormalDist

import numpy as np
import pytest

from sim.stats import (
    RESAMPLES,
    mean_ci95,
    paired_bootstrap,
    paired_values,
    regularized_beta,
    t_cdf,
    t_quantile,
)

# 97.5 % points of Student's t (scipy.stats.t.ppf(0.975, df), 10 digits)
T975 = {1: 12.7062047362, 2: 4.3026527297, 5: 2.5705818356, 10: 2.2281388520,
        30: 2.0422724563, 60: 2.0002978220, 120: 1.9799304051, 1000: 1.9623390808}


@pytest.mark.parametrize("df", sorted(T975))
def test_t_quantile_matches_published_values(df):
    assert t_quantile(0.975, df) == pytest.approx(T975[df], abs=1e-9)


@pytest.mark.parametrize("p", [0.001, 0.05, 0.3, 0.5, 0.77, 0.975, 0.9999])
def test_t_quantile_matches_the_closed_forms_of_one_and_two_degrees(p):
    assert t_quantile(p, 1) == pytest.approx(math.tan(math.pi * (p - 0.5)), rel=1e-10, abs=1e-12)
    two = (2 * p - 1) * math.sqrt(2 / (4 * p * (1 - p)))
    assert t_quantile(p, 2) == pytest.approx(two, rel=1e-10, abs=1e-12)


def test_t_quantile_inverts_the_cdf_and_tends_to_the_normal():
    for df in (1, 3, 7.5, 29, 31, 59, 500):
        for p in (0.01, 0.2, 0.6, 0.975):
            assert t_cdf(t_quantile(p, df), df) == pytest.approx(p, abs=1e-12)
    z = NormalDist().inv_cdf(0.975)
    assert t_quantile(0.975, math.inf) == z
    assert t_quantile(0.975, 100_000) == pytest.approx(z, abs=1e-4)
    assert t_quantile(0.975, 31) > t_quantile(0.975, 100) > z  # no jump to 1.96 above 30


def test_regularized_beta_has_its_known_values_and_symmetry():
    assert regularized_beta(0.3, 1, 1) == pytest.approx(0.3, abs=1e-14)  # uniform
    assert regularized_beta(0.3, 2, 1) == pytest.approx(0.09, abs=1e-14)  # x^a for b = 1
    assert regularized_beta(0.4, 2.5, 4) == pytest.approx(1 - regularized_beta(0.6, 4, 2.5))
    with pytest.raises(ValueError, match="x must be"):
        regularized_beta(1.5, 1, 1)


def test_mean_ci95_is_the_t_half_width_at_any_count():
    v = [1.0, 2.0, 3.0, 4.0, 5.0]
    assert mean_ci95(v) == pytest.approx(2.7764451052 * np.std(v, ddof=1) / math.sqrt(5))
    for n in (31, 61):  # 30 and 60 degrees of freedom: t, not 1.96
        w = list(np.random.default_rng(n).normal(size=n))
        assert mean_ci95(w) == pytest.approx(T975[n - 1] * np.std(w, ddof=1) / math.sqrt(n))
    assert math.isnan(mean_ci95([3.0]))


def test_the_bootstrap_of_a_two_episode_example_is_exact():
    # resampled means of a - b = [1, 3]: 1, 2, 3 with probabilities 1/4, 1/2, 1/4
    c = paired_bootstrap([1.0, 3.0], [0.0, 0.0])
    assert c.diff == 2.0 and c.diff_ci95 == (1.0, 3.0) and c.resamples == RESAMPLES
    assert c.ratio is None and c.ratio_ci95 is None  # b's mean is 0: no ratio


def test_pairing_cancels_what_episodes_share():
    rng = np.random.default_rng(0)
    difficulty = rng.uniform(10, 90, size=60)  # what an episode costs every method
    c = paired_bootstrap(difficulty + 2.0, difficulty)
    assert c.diff_ci95 == pytest.approx((2.0, 2.0))
    r = paired_bootstrap(1.25 * difficulty, difficulty)
    assert r.ratio == pytest.approx(1.25) and r.ratio_ci95 == pytest.approx((1.25, 1.25))
    # the same seed gives the same interval; another seed another one
    a, b = difficulty + rng.normal(0, 5, 60), difficulty
    assert paired_bootstrap(a, b).diff_ci95 == paired_bootstrap(a, b).diff_ci95
    assert paired_bootstrap(a, b, seed=1).diff_ci95 != paired_bootstrap(a, b).diff_ci95


def test_the_intervals_cover_the_true_difference_and_ratio_95_percent_of_the_time():
    """Synthetic paired episodes (a shared difficulty, method noise) with known means."""
    rng = np.random.default_rng(12345)
    trials, n = 300, 60
    hit_diff = hit_ratio = 0
    widths = []
    for _ in range(trials):
        base = rng.gamma(4.0, 10.0, size=n)  # mean 40
        b = base + rng.normal(0, 6, n)
        a = 1.2 * base + rng.normal(0, 6, n)  # mean 48: diff 8, ratio 1.2
        c = paired_bootstrap(a, b, seed=int(rng.integers(1 << 30)))
        hit_diff += c.diff_ci95[0] <= 8.0 <= c.diff_ci95[1]
        hit_ratio += c.ratio_ci95[0] <= 1.2 <= c.ratio_ci95[1]
        widths.append(c.diff_ci95[1] - c.diff_ci95[0])
    # binomial sd of a 95 % coverage over 300 trials is 1.3 %
    assert 0.91 <= hit_diff / trials <= 0.985
    assert 0.91 <= hit_ratio / trials <= 0.985
    assert np.mean(widths) > 0


def test_the_bootstrap_refuses_unpaired_or_tiny_samples():
    with pytest.raises(ValueError, match="same episodes"):
        paired_bootstrap([1.0, 2.0, 3.0], [1.0, 2.0])
    with pytest.raises(ValueError, match="at least 2 episodes"):
        paired_bootstrap([1.0], [1.0])
    with pytest.raises(ValueError, match="resamples"):
        paired_bootstrap([1.0, 2.0], [1.0, 2.0], resamples=100)


def test_an_unbounded_ratio_has_no_upper_bound():
    # b is 0 on most episodes: some resamples have b's mean 0, the ratio has no upper bound
    c = paired_bootstrap([5.0, 5.0, 5.0, 5.0], [0.0, 0.0, 0.0, 1.0])
    assert c.ratio == pytest.approx(20.0) and c.ratio_ci95[1] is None
    assert c.to_json()["ratio_ci95"][1] is None


def test_paired_values_match_episodes_by_route_and_seed():
    a = [{"route": "r1", "seed": 1, "ENS": 3.0}, {"route": "r0", "seed": 0, "ENS": 1.0}]
    b = [{"route": "r0", "seed": 0, "ENS": 2.0}, {"route": "r1", "seed": 1, "ENS": 5.0}]
    assert paired_values(a, b, "ENS") == ([1.0, 3.0], [2.0, 5.0])
    with pytest.raises(ValueError, match="different episodes"):
        paired_values(a, [b[0], {"route": "r1", "seed": 2, "ENS": 5.0}], "ENS")
    with pytest.raises(ValueError, match="twice"):
        paired_values(a + a[:1], b, "ENS")
