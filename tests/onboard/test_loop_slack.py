"""The learner works only in the loop's slack: never while a tick runs, never past the next."""

import threading
import time

import numpy as np

from onboard.loop.schedule import LoopSlack, RateLoop


def test_wait_holds_off_during_a_tick_and_for_work_that_would_reach_the_next():
    slack = LoopSlack()
    slack.begin_tick()
    t0 = time.monotonic()
    assert not slack.wait(0.001, timeout=0.05)  # a tick is running
    assert time.monotonic() - t0 >= 0.05
    slack.end_tick(time.monotonic() + 0.2)
    assert slack.wait(0.05, timeout=0.01)  # room before the next tick
    slack.end_tick(time.monotonic() + 0.02)
    assert not slack.wait(0.05, timeout=0.03)  # 50 ms of work does not fit in 20 ms


def test_a_waiter_is_released_when_the_tick_ends():
    slack = LoopSlack()
    slack.begin_tick()
    got = []
    th = threading.Thread(target=lambda: got.append((slack.wait(0.001, timeout=1.0),
                                                     time.monotonic())))
    th.start()
    time.sleep(0.05)
    ended = time.monotonic()
    slack.end_tick(ended + 0.5)
    th.join(1.0)
    assert got and got[0][0] and 0.0 <= got[0][1] - ended < 0.02


def test_the_rate_loop_marks_every_tick():
    slack = LoopSlack()
    seen = []
    loop = RateLoop(200.0, slack=slack)
    loop.run(lambda k, t: seen.append(slack._busy), max_ticks=3)
    assert seen == [True, True, True] and not slack._busy
    assert slack._next_at > time.monotonic() - 0.01  # the next tick's due time was published


# -- property tests on an injected clock -----------------------------------------------------


class ScriptedLoop:
    """A fake clock and a scripted loop: ticks (start, end, next due time), each marked on
    ``slack`` when the clock reaches it. ``block`` is the slack's sleep: it advances the clock
    to the next tick event (which may wake the waiter) or the end of the wait."""

    def __init__(self, ticks: list[tuple[float, float, float]]) -> None:
        self.t = 0.0
        # at one instant a tick's end comes before the next one's start
        self.events = sorted([(s, 1, "begin", 0.0) for s, _, _ in ticks]
                             + [(e, 0, "end", due) for _, e, due in ticks])
        self.slack = LoopSlack(clock=lambda: self.t, block=self.block)
        self.slack.end_tick(0.0)

    def block(self, cv, seconds: float) -> None:
        until = self.t + seconds
        if self.events and self.events[0][0] <= until:
            self.t = max(self.t, self.events[0][0])
            self._fire()
        else:
            self.t = until

    def _fire(self) -> None:
        while self.events and self.events[0][0] <= self.t:
            _, _, kind, next_at = self.events.pop(0)
            if kind == "begin":
                self.slack.begin_tick()
            else:
                self.slack.end_tick(next_at)



def random_ticks(rng, n: int, period: float) -> list[tuple[float, float, float]]:
    """n ticks due on a ``period`` grid, each lasting 1 ms to 1.5 periods (an overrun delays
    the next start: it runs at once when it ends, as RateLoop does)."""
    ticks, t = [], 0.0
    for k in range(n):
        start = max(t, k * period)
        dur = float(rng.choice([rng.uniform(0.001, 0.02), rng.uniform(0.02, 0.075)],
                               p=[0.8, 0.2]))
        ticks.append((start, start + dur, (k + 1) * period))
        t = start + dur
    return ticks


def test_wait_keeps_its_timeout_and_says_true_only_with_room_over_random_windows():
    """Over random sequences of tick windows and random (need, timeout, start): a True comes
    only at a moment with no tick running and ``need`` before the next one is due; a False
    comes only once the timeout has passed, and no later than that (the timeout is kept: the
    waiter is never held past it, however the ticks fall); and a wait that returns False had
    no room at any tick boundary before its timeout."""
    rng = np.random.default_rng(25)
    period = 0.05
    for _ in range(300):
        ticks = random_ticks(rng, 40, period)
        loop = ScriptedLoop(ticks)
        start = float(rng.uniform(0, 1.5))
        loop.t = start
        loop._fire()
        need, timeout = float(rng.uniform(0.0, 0.06)), float(rng.uniform(0.0, 0.3))
        got = loop.slack.wait(need, timeout)
        t = loop.t
        if got:
            assert not any(s <= t < e for s, e, _ in ticks), "said yes while a tick ran"
            assert t + need <= loop.slack._next_at + 1e-12, "said yes without room"
            assert t <= start + timeout + 1e-12
            continue
        assert t >= start + timeout - 1e-12, "gave up before its timeout"
        assert t <= start + timeout + 1e-9, f"held {t - start - timeout:.4f} s past it"
        for _, e, due in ticks:  # after each tick, room from its end to the next's due time
            lo, hi = max(e, start), min(due - need, start + timeout)
            assert lo > hi + 1e-12, f"missed room at {lo:.3f} s for {need:.3f} s"


def test_the_learner_does_no_work_when_the_slack_wait_times_out(tmp_path):
    """929bccb updated anyway after the 0.25 s timeout, inside whatever tick was running:
    over sequences of busy and idle loops, a piece runs only when the slack said yes."""
    from onboard.learn.learner import Learner, LearnerConfig, make_crossq

    width = 5
    clock = [0.0]
    slack = LoopSlack(clock=lambda: clock[0], block=lambda cv, s: clock.__setitem__(
        0, clock[0] + s))
    cfg = LearnerConfig(learning_starts=8, worker=False, slack_wait_s=0.25,
                        swap_every=10**9, checkpoint_s=1e9)
    learner = Learner(make_crossq(width, 0, cfg), width, tmp_path, lambda s, f: None, cfg,
                      slack=slack, clock=lambda: clock[0])
    x = np.zeros(width, np.float32)
    for _ in range(64):
        learner.offer(x, 0.0, 0.0, x, False, False)
    ran = []
    learner._update = lambda: ran.append(clock[0])  # what matters is whether it runs
    rng = np.random.default_rng(3)
    for _ in range(200):  # (the fake update takes no time and counts nothing: budget stays)
        busy = bool(rng.random() < 0.5)
        if busy:
            slack.begin_tick()  # a tick that never ends within the wait
        else:
            slack.end_tick(clock[0] + float(rng.uniform(0.0, 0.05)))
        before = len(ran)
        room = not busy and slack.fits(1.2 * learner.cost["update"])
        learner.run_once()
        assert (len(ran) > before) == room, f"busy={busy}: ran {len(ran) - before}"
    assert learner.stats.slack_timeouts > 50 and len(ran) > 20
