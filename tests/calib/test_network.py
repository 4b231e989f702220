"""calib network: the car's cloud client against ``offboard serve`` behind a known emulated
delay (tests/calib/delay_proxy.py) gives back that delay's parameters."""

from __future__ import annotations

import itertools
import math

import numpy as np
import pytest

from calib.network import NoReply, cloud_infer, fit_gaussian, fit_pareto, measure
from calib.profile_edit import update_profile
from onboard.cloud.netem import Gaussian, Pareto, parse_latency
from onboard.profile import init_profile, load_profile
from tests.calib.conftest import one_line_error, run_cli, within
from tests.calib.delay_proxy import (
    DelayProxy,
    gaussian_quantile,
    pareto_quantile,
    stratified,
)

WARMUP = 5


@pytest.fixture(scope="module")
def proxy(cloud_server):
    p = DelayProxy(cloud_server).start()
    yield p
    p.close()


def base_rtt(proxy: DelayProxy, rate: float = 40.0, n: int = 20) -> np.ndarray:
    """Round trips through the proxy with no delay added, right before a test's run: what the
    emulated delay adds to (the machine's load changes it over a session)."""
    proxy.set_delays(itertools.repeat(0.0))
    infer, close = cloud_infer(proxy.address, None, None, True, 2.0)
    try:
        return measure(infer, n / rate, rate, warmup=WARMUP).replies
    finally:
        close()


def robust_std(x: np.ndarray) -> float:
    return 1.4826 * float(np.median(np.abs(x - np.median(x))))


def delays(values: list[float]):
    return itertools.chain([0.0] * WARMUP, values)


def test_estimators_recover_known_distributions():
    rng = np.random.default_rng(1)
    g = fit_gaussian(rng.normal(0.5, 0.1, 20000))
    assert within(g.params["mean_s"], 0.5, 0.01) and within(g.params["std_s"], 0.1, 0.02)
    x = 0.2 * (1.0 - rng.random(20000)) ** (-1 / 2.5)
    p = fit_pareto(x)
    assert within(p.params["shape"], 2.5, 0.03) and within(p.params["scale_s"], 0.2, 0.01)
    # the right family fits, the wrong one is refused
    assert p.p_value > 0.01 and fit_gaussian(x).p_value < 1e-6
    assert g.p_value > 0.01 and fit_pareto(rng.normal(0.5, 0.05, 20000)).p_value < 1e-6


def test_gaussian_delay_is_measured_and_written(proxy, rover_profile, tmp_path, capsys):
    # delays long beside a loaded machine's scheduling hiccups (a few ms): the fit's 10 %
    # tolerance is then the estimator's, not the scheduler's
    mean, std, n, rate = 0.090, 0.024, 60, 15.0
    link = base_rtt(proxy)
    proxy.set_delays(delays(stratified(gaussian_quantile(mean, std), n, seed=3)))
    trace = tmp_path / "car" / "rtt.txt"
    code, out, _ = run_cli(capsys, "network", "--address", proxy.address, "--seconds",
                           n / rate, "--rate", rate, "--warmup", WARMUP, "--out", trace,
                           "--profile", rover_profile, "--model", "gaussian", "--set-latency",
                           "--json")
    assert code == 0
    assert set(out) == {"p50_ms", "p99_ms", "loss", "gaussian", "pareto", "samples"}
    assert out["samples"] == n and out["loss"] == 0.0
    applied = np.array(proxy.applied[WARMUP:])
    assert len(applied) == n and within(float(np.std(applied, ddof=1)), std, 0.01)
    g = out["gaussian"]
    # the fit is the samples' moments (the estimator, exact) ...
    samples = parse_latency(f"trace:{trace}").base.samples
    assert len(samples) == n
    assert g["mean_s"] == pytest.approx(float(np.mean(samples)), rel=1e-4)
    assert g["std_s"] == pytest.approx(float(np.std(samples, ddof=1)), rel=1e-4)
    # ... and each sample is its request's emulated delay plus the link's own round trip
    # (requests go one at a time, so they pair in order). A loaded machine adds a scheduling
    # hiccup now and then, which is not the link: most samples, not all, sit on the delay.
    base = float(np.median(link))
    residual = np.asarray(samples) - applied
    assert abs(float(np.median(residual)) - base) < 0.1 * mean, (base, residual)
    steady = np.abs(residual - np.median(residual)) < max(5 * robust_std(link), 0.005)
    assert steady.mean() >= 0.8, residual
    kept = np.asarray(samples)[steady]
    assert within(float(np.mean(kept)) - base, mean, 0.10), (g, base)
    expected = math.hypot(float(np.std(applied[steady], ddof=1)), robust_std(link))
    assert within(float(np.std(kept, ddof=1)), expected, 0.10), (g, residual)
    assert g["p_value"] > out["pareto"]["p_value"]
    assert out["p50_ms"] <= out["p99_ms"]
    # the profile's cloud latency is that Gaussian, the trace replays the samples
    spec = load_profile(rover_profile).cloud.latency
    base = parse_latency(spec).base
    assert isinstance(base, Gaussian)
    assert base.mu == pytest.approx(g["mean_s"], rel=1e-4)
    assert base.std == pytest.approx(g["std_s"], rel=1e-4)
    lines = rover_profile.read_text().splitlines()
    at = next(i for i, line in enumerate(lines) if line.startswith("latency = "))
    assert lines[at - 1].startswith("# ")  # its help comment stays above it


def twin_profile_file(folder):
    """A profile whose sensors all come from the twin: cloud.latency is then the twin's."""
    try:
        path = init_profile(folder, "mavlink", twin=True)
    except TypeError:  # an init without twin profiles: make one from a car's
        path = init_profile(folder, "mavlink")
        update_profile(path, {"camera": {"source": "twin"}, "lidar": {"source": "twin"},
                              "odometry": {"source": "twin"}})
    assert load_profile(path).is_twin
    return path


def test_pareto_delay_is_measured_and_written(proxy, tmp_path, capsys):
    twin = twin_profile_file(tmp_path / "twin")
    shape, scale, n, rate = 3.0, 0.120, 40, 12.0  # long delays: see the Gaussian's test
    link = float(np.median(base_rtt(proxy)))
    proxy.set_delays(delays(stratified(pareto_quantile(shape, scale), n, seed=4)))
    code, out, _ = run_cli(capsys, "network", "--address", proxy.address, "--seconds",
                           n / rate, "--rate", rate, "--warmup", WARMUP, "--out",
                           tmp_path / "rtt.txt", "--profile", twin, "--json")
    assert code == 0
    applied = np.array(proxy.applied[WARMUP:])
    assert len(applied) == out["samples"]
    # a round trip is the delay plus the link's floor: the same estimator on the emulated
    # delays shifted by the measured floor is what the measurement must give back
    expected = fit_pareto(applied + link).params
    p = out["pareto"]
    # the shape (from the logs of x / min x) feels the link's jitter around its median: a
    # loaded machine moved it 11 % at n = 40; a wrong estimator or delay is far outside 20 %
    assert within(p["shape"], expected["shape"], 0.20), (p, expected, link)
    assert within(p["scale_s"], expected["scale_s"], 0.10), (p, expected, link)
    assert within(p["scale_s"] - link, scale, 0.10), (p, link)
    assert p["p_value"] > out["gaussian"]["p_value"]  # --model best picks the Pareto
    base = parse_latency(load_profile(twin).cloud.latency).base
    assert isinstance(base, Pareto) and base.shape == pytest.approx(p["shape"], rel=1e-4)


def test_a_cars_profile_keeps_its_real_link(cloud_server, rover_profile, tmp_path, capsys):
    """On a car, cloud.latency is emulated on top of the real link: the measured delay goes to
    cloud.measured_latency (for the twin and training), not there (it would count twice)."""
    code, out, err = run_cli(capsys, "network", "--address", cloud_server, "--seconds", 0.4,
                             "--rate", 30, "--out", tmp_path / "rtt.txt", "--profile",
                             rover_profile, "--json")
    assert code == 0 and out["samples"] == 12, err
    cloud = load_profile(rover_profile).cloud
    assert cloud.latency == "none"
    assert cloud.measured_latency.startswith(("gaussian:", "pareto:"))
    assert "cloud.latency not set" in err and "cloud.measured_latency holds it" in err


def test_lost_replies_are_counted_and_an_unreachable_server_is_one_line(tmp_path, capsys,
                                                                         rover_profile):
    line = one_line_error(capsys, "network", "--address", "127.0.0.1:9", "--seconds", 0.3,
                          "--rate", 10, "--warmup", 0, "--timeout-ms", 50, "--out",
                          tmp_path / "t.txt", "--profile", rover_profile)
    assert "0 of 3 requests got a reply" in line
    assert (tmp_path / "t.txt").read_text().splitlines()[1:] == ["lost"] * 3
    assert "no such file" in one_line_error(capsys, "network", "--address", "127.0.0.1:9",
                                            "--token-file", tmp_path / "nope", "--seconds", 1,
                                            "--rate", 1, "--out", tmp_path / "t.txt")
    assert "must be > 0" in one_line_error(capsys, "network", "--address", "127.0.0.1:9",
                                           "--seconds", 0, "--rate", 1, "--out",
                                           tmp_path / "t.txt")


class FakeClock:
    """Simulated time: ``sleep`` and each request advance it, nothing waits."""

    def __init__(self) -> None:
        self.t = 0.0

    def __call__(self) -> float:
        return self.t

    def sleep(self, s: float) -> None:
        self.t += s


def test_a_server_that_never_answers_is_said_within_the_first_reply_deadline():
    """60 s at 20 Hz with 2 s timeouts would be 1210 lost requests, 40 minutes: it stops after
    the 5 s deadline, three requests in."""
    clock, calls = FakeClock(), []

    def lost() -> bool:
        calls.append(clock.t)
        clock.sleep(2.0)
        return False

    with pytest.raises(NoReply) as e:
        measure(lost, 60.0, 20.0, warmup=10, clock=clock, sleep=clock.sleep, first_reply_s=5.0)
    assert len(calls) == 3 and clock.t == 6.0
    assert "no reply within 5 s (3 requests sent)" in str(e.value)


def test_the_first_reply_deadline_over_random_sequences():
    """Property: the measurement stops exactly when a request ends past the deadline with no
    reply before it (warm-up included); after one reply, losses are measured, never stopped."""
    rng = np.random.default_rng(7)
    for _ in range(300):
        n_warm, n = int(rng.integers(0, 4)), int(rng.integers(1, 30))
        outcomes = list(rng.random(n_warm + n) < rng.choice([0.0, 0.05, 0.3]))
        durations = list(rng.uniform(0.01, 1.5, n_warm + n))
        limit = float(rng.uniform(0.5, 8.0))
        t, expect_stop_after = 0.0, None
        for k, (ok, d) in enumerate(zip(outcomes, durations, strict=True)):
            t += d
            if ok:
                break
            if t >= limit:
                expect_stop_after = k + 1
                break
        clock, calls = FakeClock(), []

        def infer(clock=clock, calls=calls, outcomes=outcomes, durations=durations) -> bool:
            k = len(calls)
            calls.append(k)
            clock.sleep(durations[k])
            return bool(outcomes[k])

        try:
            m = measure(infer, n / 1e6, 1e6, warmup=n_warm, clock=clock, sleep=clock.sleep,
                        first_reply_s=limit)
        except NoReply:
            assert expect_stop_after == len(calls), (outcomes, durations, limit)
            continue
        assert expect_stop_after is None and len(calls) == n_warm + n
        assert len(m.samples) == n


def test_an_address_with_no_server_is_one_line_within_the_deadline(tmp_path, capsys,
                                                                  rover_profile):
    before = rover_profile.read_text()
    line = one_line_error(capsys, "network", "--address", "127.0.0.1:9", "--seconds", 30,
                          "--rate", 2, "--timeout-ms", 50, "--connect-timeout-ms", 300,
                          "--out", tmp_path / "t.txt", "--profile", rover_profile)
    assert line.startswith("error: 127.0.0.1:9: no reply within 0.3 s (")
    assert "offboard serve" in line and "nothing written" in line
    assert rover_profile.read_text() == before and not (tmp_path / "t.txt").exists()
