"""The one episode loop (``onboard.loop.episodes``): reset, decide, send, settle, books, the end;
driven with fake ports and drivers, so every rule is checked without a twin."""

from __future__ import annotations

import threading
from dataclasses import dataclass
from types import SimpleNamespace

import numpy as np
import pytest

from onboard.loop.episodes import (
    REFUSED_TICKS_MAX,
    Episode,
    LoopDriver,
    VehicleRefusedError,
    run_episode,
)
from onboard.score.metrics import Decision, DecisionBook
from onboard.types import Command


@dataclass
class FakeReading:
    k: int
    t: float
    done: bool
    reason: str | None
    truth: SimpleNamespace
    progress: SimpleNamespace
    barrier_timeouts: int = 0


class FakePorts:
    """A twin that moves the car 0.1 m per period along x and ends after ``length`` periods."""

    def __init__(self, length: int = 5, reason: str = "goal") -> None:
        self.length, self.reason = length, reason
        self.log: list = []
        self.k = 0
        self.pending = None

    def _reading(self) -> FakeReading:
        done = self.k >= self.length
        return FakeReading(self.k, 0.05 * self.k, done, self.reason if done else None,
                           SimpleNamespace(x=0.1 * self.k, y=0.0),
                           SimpleNamespace(route_length_m=10.0, progress_m=0.1 * self.k,
                                           distance_m=0.1 * self.k, collisions=0,
                                           max_deviation_m=0.0))

    @property
    def now(self) -> float:
        return 0.05 * self.k

    def reset(self, seed, route, pedestrians=None, scenario=None):
        self.log.append(("reset", seed, route, pedestrians, scenario))
        self.k = 0
        return self._reading()

    def request(self, command):
        assert self.pending is None, "two requests without a receive"
        self.pending = command
        self.log.append(("request", command))

    def receive(self):
        assert self.pending is not None, "receive without a request"
        self.pending = None
        self.k += 1
        return self._reading()


class FakeDriver:
    """Steers k / 100 at tick k; goes to the cloud on odd ticks."""

    payload_bytes = 100

    def __init__(self, ports: FakePorts) -> None:
        self.ports = ports
        self.book = DecisionBook()

    def reset(self, seed: int) -> None:
        self.ports.log.append(("driver reset", seed))
        self.book = DecisionBook()

    def act(self, k: int, now: float) -> Decision:
        self.ports.log.append(("act", k, now))
        d = Decision(Command(k / 100, 1.0), cloud=bool(k % 2), source="cloud" if k % 2 else
                     "local")
        self.book.add(d)
        return d


def test_an_episode_resets_the_twin_then_the_driver_and_runs_until_the_twin_ends_it():
    ports = FakePorts(length=4)
    o = run_episode(ports, FakeDriver(ports), "r1", 7, pedestrians=30)
    assert ports.log[:2] == [("reset", 7, "r1", 30, None), ("driver reset", 7)]
    acts = [e for e in ports.log if e[0] == "act"]
    assert [a[1] for a in acts] == [0, 1, 2, 3]  # tick numbers count from the reset
    assert [a[2] for a in acts] == pytest.approx([0.0, 0.05, 0.1, 0.15])  # on the twin's clock
    # each period sends exactly the command decided in it, and only then asks again
    sent = [e[1].steering_rad for e in ports.log if e[0] == "request"]
    assert sent == [0.0, 0.01, 0.02, 0.03]
    assert (o.route, o.seed, o.reason, o.steps, o.pedestrians) == ("r1", 7, "goal", 4, 30)
    assert o.sim_time_s == pytest.approx(0.2)
    # the books are the driver's; the progress the twin's last reading
    assert (o.stats.n_local, o.stats.n_cloud) == (2, 2)
    assert o.stats.progress_m == pytest.approx(0.4) and o.stats.success
    # one trajectory point per reading, cloud-marked by the decision that led there
    np.testing.assert_allclose(o.trajectory[:, 1], [0.0, 0.1, 0.2, 0.3, 0.4])
    np.testing.assert_array_equal(o.trajectory[:, 3], [0, 0, 1, 0, 1])


def test_a_stopped_episode_ends_at_once_and_says_so():
    ports = FakePorts(length=100)
    stop = threading.Event()
    o = run_episode(ports, FakeDriver(ports), "r", 0, 5, stop=stop,
                    on_step=lambda ep: stop.set() if ep.k == 3 else None)
    assert o.steps == 3 and o.reason == "stopped" and not o.stats.success


def test_a_period_at_a_time_the_caller_works_between_send_and_settle():
    ports = FakePorts(length=3)
    ep = Episode(ports, FakeDriver(ports), "r", 1, 5)
    seen = []
    while not ep.done:
        before = ep.sensors
        ep.decide()
        ep.send()
        assert ports.pending is not None  # the twin has the command while the learner works
        ep.settle()
        assert ep.previous is before  # what the decision was made on
        seen.append(ep.sensors.k)
    assert seen == [1, 2, 3] and ep.outcome().steps == 3
    with pytest.raises(AssertionError, match="receive without a request"):
        ep.settle()


class RefusingLoop:
    """Enough of a ControlLoop for LoopDriver: the vehicle refuses where ``refusals`` says."""

    def __init__(self, refusals) -> None:
        self.refusals = iter(refusals)
        self.counts = {"refused": 0, "errors": 0}
        self.sent = Command(0.0, 0.0)
        self.last_error = None
        self.book = DecisionBook()
        self.vehicle = SimpleNamespace(wait_sent=lambda timeout_s: True)
        self.agent = SimpleNamespace(cloud=None, reset=lambda seed: None)

    def reset_episode(self) -> None:
        self.book = DecisionBook()

    def tick(self, k, now):
        if next(self.refusals):
            self.counts["refused"] += 1
            self.last_error = "e-stop is latched"
        return None


@pytest.mark.parametrize("seed", range(20))
def test_the_driver_gives_up_on_a_vehicle_exactly_when_it_refuses_20_ticks_in_a_row(seed):
    rng = np.random.default_rng(seed)
    pattern = list(rng.random(300) < rng.uniform(0.5, 0.99))
    run, first = 0, None  # where the first run of REFUSED_TICKS_MAX refusals completes
    for i, r in enumerate(pattern):
        run = run + 1 if r else 0
        if run >= REFUSED_TICKS_MAX and first is None:
            first = i
    driver = LoopDriver(RefusingLoop(pattern))
    driver.reset(0)
    for k in range(len(pattern)):
        if k == first:
            with pytest.raises(VehicleRefusedError, match="refused 20 commands in a row"):
                driver.act(k, 0.0)
            return
        driver.act(k, 0.0)
    assert first is None


def test_an_evaluation_driver_raises_where_a_car_goes_on():
    class FailingLoop(RefusingLoop):
        def tick(self, k, now):
            self.counts["errors"] += 1
            self.last_error = "ValueError: no camera"
            return None

    LoopDriver(FailingLoop([])).act(0, 0.0)  # a car: the tick stopped the car; the loop goes on
    with pytest.raises(RuntimeError, match="the agent failed: ValueError: no camera"):
        LoopDriver(FailingLoop([]), fail_on_error=True).act(0, 0.0)


def test_a_stale_tick_sends_what_the_bridge_holds_and_books_nothing():
    loop = RefusingLoop([False])
    loop.sent = Command(0.0, 0.0)
    d = LoopDriver(loop).act(0, 0.0)
    assert d.command == loop.sent and not d.new_decision and d.source == "stale"
    assert loop.book.n_local == loop.book.n_cloud == 0
