"""The one drift-free scheduler (firmware_bridge.schedule.Deadlines), over random sequences of
tick lengths: deadlines stay on the grid, never go backwards, never burst after an overrun, and
the skipped count is the whole periods lost."""

from __future__ import annotations

import numpy as np
import pytest

from firmware_bridge.schedule import Deadlines


def walk(seed: int, period: float = 0.05, n: int = 400):
    """(deadline before, tick end, result, deadline after) for ticks that start at their deadline
    and last 0 to 4 periods (most short)."""
    rng = np.random.default_rng(seed)
    due = Deadlines(period, start=10.0)
    now = 10.0
    for _ in range(n):
        now = max(now, due.next_t)  # the loop waits for the deadline
        before = due.next_t
        now += period * (rng.exponential(0.3) if rng.random() < 0.9 else rng.uniform(0, 4))
        yield before, now, due.advance(now), due.next_t


@pytest.mark.parametrize("seed", range(20))
def test_deadlines_keep_the_grid_and_never_burst(seed):
    period = 0.05
    overruns = 0
    for before, end, skipped, after in walk(seed, period):
        steps = (after - before) / period
        assert steps == pytest.approx(round(steps), abs=1e-6)  # on the grid: no drift
        assert after > before
        if skipped is None:  # on time: the very next period, still ahead
            assert round(steps) == 1 and after >= end
        else:  # late: whole lost periods skipped, the next runs at once, never two at once
            overruns += 1
            assert round(steps) == 1 + skipped
            assert end - period < after <= end + 1e-12
    assert overruns > 0


def test_no_drift_over_many_ticks():
    due = Deadlines(0.01, start=0.0)
    for _ in range(100_000):
        due.advance(due.next_t)  # each tick takes no time
    assert due.next_t == pytest.approx(1000.0, abs=1e-6)


def test_restart_and_bad_period():
    due = Deadlines(0.1, start=0.0)
    due.restart(5.03)
    assert due.advance(5.03) is None and due.next_t == pytest.approx(5.13)
    with pytest.raises(ValueError, match="period"):
        Deadlines(0.0, start=0.0)


@pytest.mark.parametrize("seed", range(10))
def test_polling_take_is_once_per_deadline_and_one_after_a_stall(seed):
    rng = np.random.default_rng(seed)
    period, due, now, last = 0.1, Deadlines(0.1, start=0.0), 0.0, None
    for _ in range(500):
        now += rng.exponential(0.04) if rng.random() < 0.95 else rng.uniform(0.2, 2.0)
        before = due.next_t
        if due.take(now):
            assert before <= now + 1e-9 < due.next_t <= now + period + 1e-9  # one, not a burst
            steps = (due.next_t - before) / period
            assert steps == pytest.approx(round(steps), abs=1e-6)  # still on the grid
            assert last is None or now > last
            last = now
        else:
            assert due.next_t == before
