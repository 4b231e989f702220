"""Property tests of the fine-tuning guard (onboard.learn.swap_guard), driven with seeded random
sequences of snapshots: better, worse, slowly worse, faster than the window, NaN.

A small simulation plays the car: each snapshot has a true quality (its mean reward per tick);
a tick's reward is the driving router's quality plus noise, plus (in ``check_context``) the
road's: a level that changes every few hundred ticks for every router alike, as a route's
stretches and crowds do. The learner hands the guard a new
snapshot every ``period`` ticks and rolls back when told. Each ``check_*`` takes a factory of
``Harness`` drivers, so the same properties can be run against another guard (the one at
929bccb fails every one of them; see the report in the commit message)."""

from __future__ import annotations

import math

import numpy as np
import pytest

from onboard.learn.swap_guard import RouterSnapshot, SwapGuard

WINDOW, BLOCK, MARGIN, NOISE = 200, 20, 0.1, 0.3
SEEDS = range(12)


class GuardDriver:
    """Drives ``onboard.learn.swap_guard.SwapGuard`` for the harness."""

    def __init__(self, margin: float, window: int) -> None:
        self.guard = SwapGuard(RouterSnapshot(0, 0), margin, window, BLOCK)
        self.driving = 0
        self.told_rollback: list[int] = []  # the learner was told: back to these snapshots
        self.verdicts: list = []
        self.learner_generation = 0

    def _apply(self, step) -> None:
        if step.drive is not None:
            self.driving = step.drive.model
        self.verdicts += step.verdicts
        if any(v.kind == "rejected" for v in step.verdicts):
            self.told_rollback.append(step.drive.id)
            self.learner_generation = self.guard.generation

    def offer(self, sid: int, fault: str | None) -> None:
        snap = RouterSnapshot(sid, sid, generation=self.learner_generation)
        self._apply(self.guard.offer(snap, fault))

    def observe(self, reward: float, output_finite: bool) -> None:
        self._apply(self.guard.observe(reward, output_finite))


def road(rng: np.random.Generator, ticks: int, spread: float) -> np.ndarray:
    """Every router's reward level along the road: constant over stretches of 150-400 ticks,
    each drawn with sd ``spread`` (0: a flat road)."""
    level, k = np.zeros(ticks + 1), 0
    while k <= ticks and spread > 0:
        n = int(rng.integers(150, 400))
        level[k:k + n] = spread * rng.standard_normal()
        k += n
    return level


def simulate(driver, qualities: list[float], period: int, seed: int, tail: int = 4 * WINDOW,
             faults: dict[int, str] | None = None, spread: float = 0.0) -> dict:
    """Snapshot i + 1 (quality ``qualities[i]``, the start's is 0.0) arrives at tick
    (i + 1) * period; NaN quality: its output and rewards are NaN. Returns who drove when."""
    rng = np.random.default_rng(seed)
    quality = {0: 0.0, **{i + 1: q for i, q in enumerate(qualities)}}
    ticks = period * len(qualities) + tail
    level = road(np.random.default_rng(seed + 1000), ticks, spread)
    drove = []
    for k in range(1, ticks + 1):
        sid, left = divmod(k, period)
        if left == 0 and 1 <= sid <= len(qualities):
            driver.offer(sid, (faults or {}).get(sid))
        q = quality[driver.driving]
        drove.append(driver.driving)
        reward = q + level[k] + NOISE * rng.standard_normal()
        driver.observe(reward, math.isfinite(q))
    return {"drove": np.array(drove), "quality": quality, "final": driver.driving}


def ticks_on_unjudged(drove: np.ndarray) -> int:
    """The longest run of ticks any one router drove: a guard that judges each new router
    within its window never lets one drive longer unless it kept it."""
    longest, run = 0, 1
    for a, b in zip(drove[:-1], drove[1:], strict=True):
        run = run + 1 if a == b else 1
        longest = max(longest, run)
    return longest


def cadence(rng: np.random.Generator) -> int:
    """Ticks between snapshots a little over a trial (the snapshot's window and the best's
    beside it), as at the defaults (a swap every 500 updates comes about every 250 ticks at
    20 Hz, a trial is 2 x 100)."""
    return int(rng.integers(2 * WINDOW + 20, 2 * WINDOW + 100))


# -- the properties --------------------------------------------------------------------------


def check_better(make, seed: int) -> None:
    """Each snapshot clearly better: all kept, the car ends on the newest."""
    rng = np.random.default_rng(seed)
    qualities = list(np.cumsum(rng.uniform(0.15, 0.4, 6)))
    d = make(MARGIN, WINDOW)
    out = simulate(d, qualities, cadence(rng), seed)
    assert out["final"] == len(qualities), "a better router was not kept"
    assert not d.told_rollback
    kept = [v for v in d.verdicts if v.kind == "kept"]
    assert [v.snapshot for v in kept] == list(range(1, len(qualities) + 1)), \
        "a router was kept without a verdict"
    assert all(v.ticks == WINDOW for v in kept), "kept on a partial window"
    assert all(a.best_mean < b.best_mean for a, b in zip(kept[:-1], kept[1:], strict=True)), \
        "the reference is not the best kept router's"


def check_worse(make, seed: int) -> None:
    """Each snapshot clearly worse than the start: none is kept, the car ends on the start, and
    no worse router drives longer than its one trial window."""
    rng = np.random.default_rng(seed)
    qualities = list(-rng.uniform(0.25, 0.6, 8))
    d = make(MARGIN, WINDOW)
    out = simulate(d, qualities, cadence(rng), seed)
    assert out["final"] == 0, f"the car ends on worse router {out['final']}"
    bad = out["drove"] != 0
    assert bad.sum() <= WINDOW * len(qualities)
    for sid in range(1, len(qualities) + 1):
        assert (out["drove"] == sid).sum() <= WINDOW, f"worse router {sid} drove past its trial"
    assert len(d.told_rollback) == len(qualities), "the learner was not told of each revert"
    assert set(d.told_rollback) == {0}


def check_slowly_worse(make, seed: int) -> None:
    """Each snapshot a little worse than the last (less than the margin): the car never ends
    more than the margin below the best it had."""
    rng = np.random.default_rng(seed)
    qualities = list(-np.cumsum(rng.uniform(0.02, 0.06, 12)))
    d = make(MARGIN, WINDOW)
    out = simulate(d, qualities, cadence(rng), seed)
    final_q = out["quality"][out["final"]]
    # judged on noisy means (sd 0.3 / sqrt(200) = 0.02 each): allow three of them
    assert final_q >= -MARGIN - 0.065, f"drifted to {final_q:.3f}"
    assert d.told_rollback, "a drift past the margin was never reverted"


def check_faster_than_window(make, seed: int) -> None:
    """Snapshots every third of a window, all worse: each still gets a full judged trial (or
    waits), none drives unjudged, the car ends on the start."""
    rng = np.random.default_rng(seed)
    qualities = list(-rng.uniform(0.25, 0.6, 15))
    d = make(MARGIN, WINDOW)
    out = simulate(d, qualities, int(rng.integers(WINDOW // 4, WINDOW // 2)), seed)
    assert out["final"] == 0, f"the car ends on worse router {out['final']}"
    judged = [v for v in d.verdicts if v.kind in ("kept", "rejected")]
    assert judged and all(v.ticks == WINDOW for v in judged), "a verdict on a partial window"


def check_context(make, seed: int) -> None:
    """The road's level (sd 0.25, in stretches of 150-400 ticks) moves every router's reward
    more than the routers differ: each snapshot 0.15 better than the last is still kept, none
    is reverted. A reference measured once, over another stretch, rejects some of them."""
    rng = np.random.default_rng(seed)
    qualities = [0.15 * (i + 1) for i in range(6)]
    d = make(MARGIN, WINDOW)
    out = simulate(d, qualities, cadence(rng), seed, spread=0.25)
    assert not d.told_rollback, "a better router was reverted"
    assert out["final"] == len(qualities), f"the car ends on {out['final']}"


def check_nan(make, seed: int) -> None:
    """A snapshot whose output and rewards are NaN is rejected at its first tick, whether or
    not its weights were flagged; one flagged faulty never drives."""
    rng = np.random.default_rng(seed)
    qualities = [0.2, float("nan"), 0.4, float("nan")]
    d = make(MARGIN, WINDOW)
    out = simulate(d, qualities, cadence(rng), seed,
                   faults={4: "non-finite weights (actor.mu.weight)"})
    drove = out["drove"]
    assert (drove == 2).sum() <= 1, "a NaN router drove past its first tick"
    assert (drove == 4).sum() == 0, "a snapshot flagged faulty drove"
    assert math.isfinite(out["quality"][out["final"]])
    reasons = [v.reason for v in d.verdicts if v.kind == "rejected"]
    assert any("non-finite" in r for r in reasons) and len(d.told_rollback) == 2


PROPERTIES = [check_better, check_worse, check_slowly_worse, check_faster_than_window,
              check_context, check_nan]


@pytest.mark.parametrize("prop", PROPERTIES, ids=lambda p: p.__name__)
def test_guard_property_over_random_sequences(prop):
    for seed in SEEDS:
        prop(GuardDriver, seed)


def test_a_snapshot_made_from_rejected_weights_is_dropped_and_the_newest_waiting_one_wins():
    g = SwapGuard(RouterSnapshot(0, "start"), MARGIN, 4, 2)
    assert g.observe(0.0).drive is None  # no trial: nothing to judge
    first = g.offer(RouterSnapshot(1, "one"))
    assert first.drive.id == 1 and first.trial_begins
    step = g.offer(RouterSnapshot(2, "two"))  # while 1 is on trial: waits
    assert step.drive is None
    step = g.offer(RouterSnapshot(3, "three"))
    assert [v.kind for v in step.verdicts] == ["superseded"] and step.verdicts[0].snapshot == 2
    turns = []
    for r in (-1.0, -1.0, 0.0, 0.0, -1.0, -1.0, 0.0):  # turns of 2: one, start, one, start
        step = g.observe(r)
        turns.append(None if step.drive is None else step.drive.id)
        assert not step.verdicts and not step.trial_begins  # turns, not a new trial
    assert turns == [None, 0, None, 1, None, 0, None]
    step = g.observe(0.0)  # each has driven 4 ticks: 1 judged beside 0, rejected; 3 goes too
    assert [(v.kind, v.snapshot) for v in step.verdicts] == [("rejected", 1), ("dropped", 3)]
    assert step.verdicts[0].mean == -1.0 and step.verdicts[0].best_mean == 0.0
    assert step.drive.id == 0 and g.generation == 1
    stale = g.offer(RouterSnapshot(4, "four", generation=0))  # trained before the rollback
    assert stale.drive is None and stale.verdicts[0].kind == "dropped"
    assert g.offer(RouterSnapshot(5, "five", generation=1)).drive.id == 5


def test_the_guard_refuses_a_bad_configuration():
    with pytest.raises(ValueError, match="guard window"):
        SwapGuard(RouterSnapshot(0, None), 0.1, 0)
    with pytest.raises(ValueError, match="block"):
        SwapGuard(RouterSnapshot(0, None), 0.1, 10, 0)
    with pytest.raises(ValueError, match="margin"):
        SwapGuard(RouterSnapshot(0, None), float("nan"), 10)


def test_a_run_that_ends_during_a_trial_keeps_the_last_kept_router():
    g = SwapGuard(RouterSnapshot(0, "start"), MARGIN, 4)  # block 20 > window: turns of 4
    assert g.end().drive is None  # nothing on trial: nothing to do
    g.offer(RouterSnapshot(1, "one"))
    steps = [g.observe(r) for r in (-0.05,) * 4 + (0.0,) * 4]
    assert steps[3].drive.id == 0  # the best's turn
    # kept (within the margin), below the best: it drives, 0 stays the best
    assert steps[-1].verdicts[0].kind == "kept" and steps[-1].drive.id == 1
    assert g.kept_router.id == 1 and g.best.id == 0
    g.offer(RouterSnapshot(2, "two"))
    g.observe(1.0)
    step = g.end()
    assert step.drive.id == 1 and step.verdicts[0].kind == "abandoned"
    assert step.verdicts[0].ticks == 1 and g.trial is None


def test_a_non_finite_output_rejects_a_trial_at_once_and_is_ignored_outside_its_turns():
    g = SwapGuard(RouterSnapshot(0, "start"), MARGIN, 4, 2)
    assert g.output(False).verdicts == []  # the kept router: nothing on trial to reject
    g.offer(RouterSnapshot(1, "one"))
    assert g.output(True).drive is None
    g.observe(0.0)
    assert g.observe(0.0).drive.id == 0  # the best's turn: its faults are not the trial's
    assert g.output(False).verdicts == [] and g.observe(float("nan")).verdicts == []
    assert g.nonfinite_rewards == 1
    g.observe(0.0)
    assert g.observe(0.0).drive.id == 1
    step = g.output(False)
    assert step.drive.id == 0 and step.verdicts[0].reason == "non-finite router output on trial"
