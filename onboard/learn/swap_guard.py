"""The fine-tuning guard: a new router drives only on trial, and is kept only if it earns, over a
full window of ticks, no less than the best router kept so far, driving beside it, minus a margin.

What it promises (docs/finetune.md):

- every snapshot is judged over exactly ``window`` ticks of its own driving before it is kept;
  one that arrives while another is on trial waits (the newest waiting one replaces an older
  one, which is then ``superseded``); none is ever adopted unjudged;
- the comparison is paired: during a trial the snapshot and the best router kept so far take
  turns, ``block`` ticks each, until each has driven ``window`` ticks, and the snapshot's mean
  reward is compared with the best's over the same stretch of road and crowd. A window's mean
  on its own moves with the route and the crowd far more than with the router (on the twin,
  0.44 over the warm start's first window, 0.16-0.23 over later ones), so a reference measured
  once, elsewhere, would hold off every later router, however good;
- the reference is the best router kept so far, never the last one, so a router that gets
  slowly worse is reverted once it is ``margin`` below the best, however small each step;
- a rejected snapshot hands the car back to the best router and asks the learner to roll back
  to its weights; snapshots the learner made from the rejected weights (an older
  ``generation``) are dropped when they arrive;
- a snapshot with non-finite weights or outputs (``fault``), or one whose own turns see a
  non-finite reward or router output, is rejected at once and the verdict says why.

The class is pure: it counts ticks (one ``observe`` per tick of the router it last said to
drive), reads no clock and touches no model, so property tests drive it with sequences
(tests/onboard/test_swap_guard.py).
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field


@dataclass(frozen=True)
class RouterSnapshot:
    """One router the learner made: what the car runs (``model``), what the learner can roll
    back to (``weights``), and the ``generation`` of kept weights it was trained from."""

    id: int
    model: object
    weights: object = None
    generation: int = 0


@dataclass(frozen=True)
class Verdict:
    """The guard's judgement of one snapshot."""

    kind: str  # "kept" | "rejected" | "abandoned" | "superseded" | "dropped"
    snapshot: int
    reason: str
    mean: float | None = None  # its mean reward over its turns
    best_mean: float | None = None  # the best kept router's over its turns beside it
    ticks: int = 0  # ticks it was on trial
    back_to: int | None = None  # rejected: the snapshot the car drives again

    def as_dict(self) -> dict:
        return {k: v for k, v in self.__dict__.items() if v is not None}


@dataclass
class GuardStep:
    """What the loop does now: drive ``drive`` (None: keep the router it has), and record the
    ``verdicts`` (a rejection also means: roll the learner back to ``drive.weights``).
    ``trial_begins``: ``drive`` is a snapshot's first turn (later turns change hands only)."""

    drive: RouterSnapshot | None = None
    verdicts: list[Verdict] = field(default_factory=list)
    trial_begins: bool = False


def _no_rewards() -> dict[str, list[float]]:
    """A trial's rewards so far, by who earned them: the snapshot or the best beside it."""
    return {"trial": [], "best": []}


# the defaults finetune runs with: the margin 0 (a snapshot no worse than the best beside it)
# was chosen over 0.1 on validation episodes (BENCHMARKS.md, "bench_finetune with --energy-cap
# step")
MARGIN = 0.0
WINDOW = 100  # ticks a snapshot drives on trial
BLOCK = 20  # ticks per turn during a trial


class SwapGuard:
    """See the module docstring. ``start`` is the router the car drives first (the warm
    start): the first best, and the first reference."""

    def __init__(self, start: RouterSnapshot, margin: float = MARGIN, window: int = WINDOW,
                 block: int = BLOCK) -> None:
        if window < 1 or block < 1 or not math.isfinite(margin) or margin < 0:
            raise ValueError(f"guard window and block must be >= 1 tick and margin finite and "
                             f">= 0, got {window}, {block}, {margin}")
        self.margin, self.window, self.block = margin, window, min(block, window)
        self.best: RouterSnapshot = start
        self.kept_router: RouterSnapshot = start  # what drives between trials
        self.trial: RouterSnapshot | None = None
        self.waiting: RouterSnapshot | None = None
        self.generation = start.generation
        self._turn: RouterSnapshot | None = None  # who drives now, during a trial
        self._rewards = _no_rewards()
        self._in_turn = 0
        self.reverts = 0
        self.kept = 0
        self.nonfinite_rewards = 0  # not the trial's: not its fault, not counted

    @property
    def trial_driving(self) -> bool:
        """Whether the snapshot on trial (not the best, on its turn) drives now."""
        return self.trial is not None and self._turn is self.trial

    # -- the learner's side --------------------------------------------------------------------

    def offer(self, snap: RouterSnapshot, fault: str | None = None) -> GuardStep:
        """A new snapshot from the learner; ``fault``: why it must not drive at all."""
        if snap.generation < self.generation:
            return GuardStep(verdicts=[Verdict("dropped", snap.id, "trained from weights "
                                               "the guard rejected")])
        if fault is not None:
            return self._reject(snap, fault, ticks=0)
        step = GuardStep()
        if self.waiting is not None:
            step.verdicts.append(Verdict("superseded", self.waiting.id,
                                         f"snapshot {snap.id} came before its trial began"))
        self.waiting = snap
        return self._start_waiting(step)

    # -- the loop's side -----------------------------------------------------------------------

    def output(self, finite: bool) -> GuardStep:
        """This tick's router output, as soon as it is made (its reward comes a tick later):
        a non-finite one from the snapshot on trial rejects it at once."""
        if finite or not self.trial_driving:
            return GuardStep()
        return self._reject(self.trial, "non-finite router output on trial",
                            ticks=len(self._rewards["trial"]) + 1)

    def observe(self, reward: float, output_finite: bool = True) -> GuardStep:
        """This tick's reward of the router now driving, and whether its output was finite."""
        if self.trial_driving and not (output_finite and math.isfinite(reward)):
            what = "reward" if output_finite else "router output"
            return self._reject(self.trial, f"non-finite {what} on trial",
                                ticks=len(self._rewards["trial"]) + 1)
        if not math.isfinite(reward):
            self.nonfinite_rewards += 1
            return GuardStep()
        if self.trial is None:
            return GuardStep()
        who, other = ("trial", "best") if self.trial_driving else ("best", "trial")
        self._rewards[who].append(float(reward))
        self._in_turn += 1
        full = {k: len(v) >= self.window for k, v in self._rewards.items()}
        if full[who] and full[other]:
            return self._judge()
        if self._in_turn >= self.block or full[who]:  # the other's turn, unless it is done
            turn = who if full[other] else other
            self._turn = self.trial if turn == "trial" else self.best
            self._in_turn = 0
            return GuardStep(drive=self._turn)
        return GuardStep()

    # -- inside --------------------------------------------------------------------------------

    def _start_waiting(self, step: GuardStep) -> GuardStep:
        if self.trial is None and self.waiting is not None:
            self.trial, self.waiting = self.waiting, None
            self._rewards = _no_rewards()
            self._turn, self._in_turn = self.trial, 0
            step.drive, step.trial_begins = self.trial, True
        return step

    def _judge(self) -> GuardStep:
        snap = self.trial
        mean = sum(self._rewards["trial"]) / self.window
        best_mean = sum(self._rewards["best"]) / self.window
        if mean < best_mean - self.margin:
            return self._reject(snap, f"mean reward {mean:.4f} is below the best kept "
                                f"router's {best_mean:.4f} beside it minus the margin "
                                f"{self.margin:g}", ticks=self.window, mean=mean,
                                best_mean=best_mean)
        verdict = Verdict("kept", snap.id, "within the margin of the best kept router beside "
                          "it", mean, best_mean, self.window)
        self.kept += 1
        self.trial, self._turn, self.kept_router = None, None, snap
        if mean > best_mean:  # else it drives; the best stays reference and fallback
            self.best = snap
        step = GuardStep(drive=snap, verdicts=[verdict])
        return self._start_waiting(step)

    def _reject(self, snap: RouterSnapshot, reason: str, ticks: int,
                mean: float | None = None, best_mean: float | None = None) -> GuardStep:
        """Back to the best router; the learner rolls back to its weights, so whatever was on
        trial or waiting (made from the weights now voided) goes too."""
        self.reverts += 1
        self.generation += 1
        verdicts = [Verdict("rejected", snap.id, reason, mean, best_mean, ticks,
                            back_to=self.best.id)]
        for other, kind in ((self.trial, "abandoned"), (self.waiting, "dropped")):
            if other is not None and other.id != snap.id:
                verdicts.append(Verdict(kind, other.id, f"the learner rolls back to snapshot "
                                        f"{self.best.id} (snapshot {snap.id}: {reason})",
                                        back_to=self.best.id))
        self.trial = self.waiting = self._turn = None
        self.kept_router = self.best
        self._rewards = _no_rewards()
        return GuardStep(drive=self.best, verdicts=verdicts)

    def end(self) -> GuardStep:
        """The run ends: a snapshot still on trial was never judged, so the car goes back to
        the router kept before it (the learner is not rolled back: it stops)."""
        if self.trial is None:
            return GuardStep()
        v = Verdict("abandoned", self.trial.id, "the run ended during its trial",
                    ticks=len(self._rewards["trial"]), back_to=self.kept_router.id)
        self.trial, self._turn = None, None
        self._rewards = _no_rewards()
        return GuardStep(drive=self.kept_router, verdicts=[v])
