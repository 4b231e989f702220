"""Lateness against the schedule and the cause of each overrun, at the real 20 Hz on an injected
clock; and the learner's slack gate holding the loop to its schedule (it fails without it)."""

from __future__ import annotations

import numpy as np
import pytest

from onboard.loop.schedule import CAUSES, LoopSlack, RateLoop, TickPhases
from tests.onboard.test_finetune_car import car, finetune_args  # noqa: F401  (fixture)

RATE = 20.0
PERIOD = 1.0 / RATE


class Clock:
    def __init__(self) -> None:
        self.t = 1000.0

    def __call__(self) -> float:
        return self.t

    def advance(self, dt: float) -> None:
        self.t += dt


def test_lateness_is_each_start_against_the_schedule_not_the_spread_of_periods():
    """A loop whose every start is 4 ms late has no jitter in its achieved period, yet every
    tick is 4 ms behind the schedule: lateness says so, jitter cannot."""
    clock = Clock()
    first = [True]

    def sleep(dt: float) -> None:
        clock.advance(dt + (0.004 if first[0] else 0.0))  # one late wake-up, then on time
        first[0] = False

    loop = RateLoop(RATE, clock=clock, sleep=sleep)
    loop.run(lambda k, t: clock.advance(0.002), max_ticks=200)
    # the first start is on time (t0), the second 4 ms late; later ones sleep from a late
    # start to the grid again: lateness 0 but the period after the late one is 4 ms short
    late = np.asarray(loop.lateness.late_s)
    assert late[1] == pytest.approx(0.004) and np.allclose(late[2:], 0.0)
    assert loop.lateness_ms()["max"] == pytest.approx(4.0)

    clock, late_by = Clock(), 0.004
    loop = RateLoop(RATE, clock=clock, sleep=lambda dt: clock.advance(dt + late_by))
    loop.run(lambda k, t: clock.advance(0.002), max_ticks=200)
    assert loop.jitter_ms()["p99"] == pytest.approx(0.0, abs=1e-6)  # every period exact
    assert loop.lateness_ms()["p50"] == pytest.approx(4.0)  # every tick 4 ms behind


def scripted_overruns(clock, slack, phases, script):
    """Tick k runs ``script[k]``: a dict of phase -> seconds, and optionally "learner": a
    piece of learner work of that many seconds just before the tick (in the slack, marked)."""

    def sleep(dt: float) -> None:
        clock.advance(dt)

    def tick(k: int, now: float) -> bool:
        for name, secs in script[k].items():
            if name == "learner":
                continue
            with phases(name if name != "untimed" else "other"):
                clock.advance(secs)
        return True

    loop = RateLoop(RATE, clock=clock, sleep=sleep, slack=slack, phases=phases)
    real_sleep = loop.sleep

    def sleep_with_learner(dt: float) -> None:
        k = loop.stats.ticks
        work = script[k].get("learner", 0.0) if k < len(script) else 0.0
        if work:  # the learner starts late in the slack and runs into the tick's due time
            real_sleep(dt - work / 2)
            with slack.working():
                clock.advance(work)
        else:
            real_sleep(dt)

    loop.sleep = sleep_with_learner
    loop.run(tick, max_ticks=len(script))
    return loop


def test_every_overrun_is_put_down_to_its_cause():
    """Over a random sequence of ticks, each overrun goes to the learner when its work
    overlapped the tick's due time, else to the tick's largest phase; ticks within their
    period are no overrun at all."""
    rng = np.random.default_rng(25)
    script, want = [], dict.fromkeys(CAUSES, 0)
    for _ in range(400):
        kind = rng.choice(["ok", "twin", "reset", "cloud", "other", "learner"])
        base = {"twin": 0.004, "cloud": 0.002}
        if kind == "ok":
            script.append(base)
            continue
        if kind == "learner":
            script.append({**base, "learner": 0.12})  # 60 ms into the tick's period
        elif kind == "other":
            script.append({**base, "untimed": 0.07})
        else:
            script.append({**base, kind: base.get(kind, 0.0) + 0.07})
        want[kind] += 1
        script.append(base)  # the late tick after an overrun catches up within its period
    clock = Clock()
    slack, phases = LoopSlack(clock=clock), TickPhases(clock)
    loop = scripted_overruns(clock, slack, phases, script)
    assert loop.lateness.overruns_by_cause == want
    assert loop.stats.overruns == sum(want.values())
    assert loop.report()["learner_overruns_by_piece"] == {"work": want["learner"]}


class FakeUpdateLearner:
    """Build a real ``Learner`` on ``clock`` whose update costs ``cost`` s of that clock (and
    nothing else): only its gate decides when the work runs."""

    @staticmethod
    def make(tmp_path, clock, slack, cost: float):
        from onboard.learn.learner import Learner, LearnerConfig, make_crossq

        width = 5
        cfg = LearnerConfig(learning_starts=8, worker=False, slack_wait_s=0.0,
                            swap_every=10**9, checkpoint_s=1e9)
        learner = Learner(make_crossq(width, 0, cfg), width, tmp_path, lambda s, f: None, cfg,
                          slack=slack, clock=clock)

        def update() -> None:
            clock.advance(cost)
            learner.stats.updates += 1

        learner._update = update
        return learner, width


def run_with_learner(tmp_path, ticks: int, cost: float = 0.025, tick_s: float = 0.007):
    """A 20 Hz loop on the injected clock whose tick takes ``tick_s`` and hands the learner a
    transition; the learner runs in the loop's sleep (the only time it may), a pass at a time,
    as its thread would."""
    clock = Clock()
    slack = LoopSlack(clock=clock)
    learner, width = FakeUpdateLearner.make(tmp_path, clock, slack, cost)
    x = np.zeros(width, np.float32)

    def sleep(dt: float) -> None:
        end = clock.t + dt
        while clock.t < end:
            if not learner.run_once():
                clock.t = max(clock.t, end)  # nothing fits: the thread waits for the tick

    def tick(k: int, now: float) -> bool:
        clock.advance(tick_s)
        learner.offer(x, 0.0, 0.0, x, False, False)
        return True

    loop = RateLoop(RATE, clock=clock, sleep=sleep, slack=slack)
    loop.run(tick, max_ticks=ticks)
    return loop, learner


def test_at_20_hz_the_learner_works_only_in_the_slack_and_the_loop_keeps_its_schedule(
        tmp_path):
    """6000 ticks at 20 Hz on the injected clock, a 25 ms update and a 7 ms tick: one update
    fits in each 43 ms of slack, a second would run 7 ms into the next tick. With the gate
    the loop is never late and no overrun is the learner's; the learner still trains at
    about one update a tick."""
    loop, learner = run_with_learner(tmp_path, 6000)
    lat = loop.lateness_ms()
    assert lat["max"] == pytest.approx(0.0, abs=1e-9), lat
    assert loop.lateness.overruns_by_cause["learner"] == 0 and loop.stats.overruns == 0
    assert learner.stats.updates >= 0.95 * (6000 - 8)


def test_without_the_gate_the_learner_makes_the_loop_late(tmp_path, monkeypatch):
    """The same run with the slack gate removed (work starts whenever the thread is free):
    updates run into the ticks' due times, and the test above would fail."""
    monkeypatch.setattr(LoopSlack, "wait", lambda self, need, timeout: True)
    loop, _ = run_with_learner(tmp_path, 600)
    assert loop.lateness_ms()["max"] > 5.0


def test_train_on_car_at_20_hz_reports_lateness_and_causes_with_the_learner_in_the_slack(
        car, tmp_path):  # noqa: F811
    """``Finetune.train_on_car`` at the profile's 20 Hz on the injected clock, the learner
    (its real gate, a 25 ms update on that clock) running in the loop's sleep: the JSON's
    schedule says no tick was late and no overrun was the learner's, and it learned."""
    from types import SimpleNamespace

    from onboard.learn.finetune import Finetune, router_layout

    layout = router_layout(car.parts, SimpleNamespace(network=False))
    ft = Finetune(car.parts, car.ports, finetune_args(tmp_path, layout.width), tmp_path / "o")
    learner, clock = ft.learner, car.clock
    learner.cfg.learning_starts, learner.cfg.slack_wait_s = 8, 0.0

    def update() -> None:
        clock.t += 0.025
        learner.stats.updates += 1

    learner._update = update

    def sleep(dt: float) -> None:
        end = clock.t + dt
        while clock.t < end:
            if not learner.run_once():
                clock.t = max(clock.t, end)

    got = ft.train_on_car(3.0 / 60.0, clock=clock, sleep=sleep)
    ft.recorder.close()
    assert got["steps"] >= 60 and set(got["lateness_ms"]) == {"p50", "p99", "max"}
    assert got["lateness_ms"]["max"] == 0.0 and got["overruns"] == 0
    assert got["overruns_by_cause"] == dict.fromkeys(CAUSES, 0)
    assert learner.stats.updates >= got["steps"] - 12  # one update in each period's slack
