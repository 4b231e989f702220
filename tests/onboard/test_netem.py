"""Latency profiles: parsing, statistics, determinism, trace replay, loss, bandwidth (the
real-time emulation is the cloud client's: tests/onboard/test_cloud_client.py)."""

from __future__ import annotations

import math

import numpy as np
import pytest

from onboard.cloud.netem import (
    Gaussian,
    LatencySpecError,
    NetworkEmulator,
    Pareto,
    parse_latency,
)

N = 200_000


def draws(spec: str, n: int = N, payload: int = 0, seed: int = 0) -> np.ndarray:
    profile = parse_latency(spec)
    rng = np.random.default_rng(seed)
    out = [profile.sample(rng, payload) for _ in range(n)]
    return np.array([np.nan if x is None else x for x in out])


def test_gaussian_by_std_has_the_asked_mean_and_variance():
    x = draws("gaussian:mean=0.5,std=0.1")
    assert abs(x.mean() - 0.5) < 0.002
    assert abs(x.var() - 0.01) < 0.0003
    assert x.min() >= 0


def test_paper_gaussian_second_number_is_a_variance_truncated_at_zero():
    p = parse_latency("gaussian:0.5,0.1")
    assert p.base == Gaussian(0.5, math.sqrt(0.1), 0.0)
    x = draws("gaussian:0.5,0.1")
    assert x.min() >= 0  # redrawn, not clipped: no pile at 0
    assert (x < 1e-3).mean() < 0.002
    assert abs(x.mean() - p.mean()) < 0.003 and abs(p.mean() - 0.538) < 0.001
    assert parse_latency("gaussian").base == p.base  # the paper's numbers are the default


def test_pareto_default_matches_the_papers_mean_and_variance_with_a_heavy_tail():
    p = parse_latency("pareto")
    assert isinstance(p.base, Pareto)
    assert abs(p.base.mean() - 0.5) < 1e-12 and abs(p.base.variance() - 0.1) < 1e-12
    x = draws("pareto")
    assert x.min() >= p.base.scale
    assert abs(x.mean() - 0.5) < 0.005
    for q in (1.0, 2.0):  # P(X > q) = (scale / q) ** shape
        assert abs((x > q).mean() - (p.base.scale / q) ** p.base.shape) < 0.002
    gauss = draws("gaussian:0.5,0.1")
    assert (x > 2.0).mean() > 20 * (gauss > 2.0).mean()  # the tail is much heavier


def test_pareto_parameterisations():
    assert parse_latency("pareto:3,0.25").base == Pareto(3.0, 0.25)
    assert parse_latency("pareto:shape=3,scale=250ms").base == Pareto(3.0, 0.25)
    b = parse_latency("pareto:mean=0.2,shape=4").base
    assert abs(b.mean() - 0.2) < 1e-12
    b = parse_latency("pareto:mean=0.3,var=0.05").base
    assert abs(b.mean() - 0.3) < 1e-12 and abs(b.variance() - 0.05) < 1e-12


def test_const_uniform_none_and_units():
    assert (draws("const:50ms", 10) == 0.05).all()
    assert (draws("none", 10) == 0).all()
    x = draws("uniform:0,0.2", 50_000)
    assert x.min() >= 0 and x.max() <= 0.2 and abs(x.mean() - 0.1) < 0.002


def test_same_seed_same_delays():
    assert np.array_equal(draws("gaussian:0.5,0.1,loss=0.1", 500, seed=7),
                          draws("gaussian:0.5,0.1,loss=0.1", 500, seed=7), equal_nan=True)
    assert not np.array_equal(draws("pareto", 50, seed=1), draws("pareto", 50, seed=2))
    e1, e2 = NetworkEmulator("pareto", seed=3), NetworkEmulator("pareto", seed=3)
    assert [e1.delay(100) for _ in range(20)] == [e2.delay(100) for _ in range(20)]


def test_loss_rate():
    x = draws("const:0.1,loss=0.05", 100_000)
    assert abs(np.isnan(x).mean() - 0.05) < 0.003
    assert (x[~np.isnan(x)] == 0.1).all()


def test_bandwidth_makes_big_payloads_slower():
    profile = parse_latency("const:0.01,bw=1M")
    rng = np.random.default_rng(0)
    embedding = profile.sample(rng, 1152)
    image = profile.sample(rng, 480 * 480 * 3)
    assert embedding == pytest.approx(0.01 + 1152 / 1e6)
    assert image == pytest.approx(0.01 + 691200 / 1e6)
    assert parse_latency("none,bw=8Mbit").bandwidth == 1e6
    assert parse_latency("none,bw=250k").bandwidth == 250e3
    assert profile.mean(1152) == pytest.approx(0.01 + 1152 / 1e6)


def test_trace_replays_in_order_and_wraps(tmp_path):
    f = tmp_path / "rtt.txt"
    f.write_text("# measured on the lab wifi\n0.010\n12ms\n\nlost\n0.5s  # a spike\n")
    profile = parse_latency(f"trace:{f}")
    rng = np.random.default_rng(0)
    got = [profile.sample(rng) for _ in range(9)]
    assert got == [0.010, 0.012, None, 0.5, 0.010, 0.012, None, 0.5, 0.010]
    ms = tmp_path / "ms.txt"
    ms.write_text("10\n20\n")
    p = parse_latency(f"trace:{ms},unit=ms,bw=1k")
    assert p.sample(rng, 1000) == pytest.approx(1.010)


@pytest.mark.parametrize("spec,words", [
    ("", "empty"),
    ("weibull:1,2", "unknown latency profile kind"),
    ("gaussian:a,0.1", "not a number"),
    ("gaussian:0.5,0.1,3", "too many values"),
    ("gaussian:0.5,var=0.1,std=0.2", "either a variance or std"),
    ("gaussian:0.5,-0.1", "variance must be >= 0"),
    ("gaussian:0.5,0.1,loss=1.5", "loss must be a probability"),
    ("gaussian:0.5,0.1,jitter=3", "unknown option 'jitter'"),
    ("gaussian:loss=0.1,0.5", "positional value"),
    ("pareto:0.9,0.3", "shape must be > 1"),
    ("pareto:mean=0.5", "give two of"),
    ("const", "needs a delay"),
    ("uniform:0.3,0.1", "low <= high"),
    ("none,bw=fast", "bandwidth"),
    ("trace:", "needs a file"),
    ("trace:/nonexistent/rtt.txt", "cannot read latency trace"),
])
def test_bad_specs_say_what_is_wrong(spec, words):
    with pytest.raises(LatencySpecError, match=words):
        parse_latency(spec)


def test_bad_trace_lines_are_located(tmp_path):
    f = tmp_path / "bad.txt"
    f.write_text("0.1\nfast\n")
    with pytest.raises(LatencySpecError, match=r"bad.txt:2: 'fast'"):
        parse_latency(f"trace:{f}")
    (tmp_path / "empty.txt").write_text("# nothing\n")
    with pytest.raises(LatencySpecError, match="no samples"):
        parse_latency(f"trace:{tmp_path / 'empty.txt'}")


# -- the real-time wrapper, around a fake client on a fake clock ------------------------------


def test_a_trace_in_random_order_is_an_empirical_distribution(tmp_path):
    (tmp_path / "rtt.txt").write_text("0.01\n0.02\n0.5\nlost\n")
    spec = f"trace:{tmp_path / 'rtt.txt'},order=random"
    a = [NetworkEmulator(spec, 1).delay() for _ in range(1)]
    e1, e2 = NetworkEmulator(spec, 1), NetworkEmulator(spec, 2)
    s1, s2 = [e1.delay() for _ in range(400)], [e2.delay() for _ in range(400)]
    assert s1 != s2 and s1[:1] == a  # seeded: each episode its own sequence, reproducible
    assert set(s1) == {0.01, 0.02, 0.5, None} and 60 < s1.count(None) < 140
    replay = NetworkEmulator(f"trace:{tmp_path / 'rtt.txt'}", 5)
    assert [replay.delay() for _ in range(5)] == [0.01, 0.02, 0.5, None, 0.01]
    with pytest.raises(LatencySpecError, match="order must be 'replay' or 'random'"):
        parse_latency(f"trace:{tmp_path / 'rtt.txt'},order=shuffle")
