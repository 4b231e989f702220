"""The fine-tuning guard: a new router drives only on trial, and is kept only if it earns, over a
full window of ticks, no less than the best router kept so far minus a margin.

What it promises (docs/finetune.md):

- every snapshot is judged over exactly ``window`` ticks of its own driving before it is kept;
  one that arrives while another is on trial waits (the newest waiting one replaces an older
  one, which is then ``superseded``); none is ever adopted unjudged;
- the reference is the best mean reward of any router kept so far (the warm start's is
  measured first, over a window of its own), never the last router's, so a router that gets
  slowly worse is reverted once it is ``margin`` below the best, however small each step;
- a rejected snapshot hands the car back to the best router and asks the learner to roll back
  to its weights; snapshots the learner made from the rejected weights (an older
  ``generation``) are dropped when they arrive;
- a snapshot with non-finite weights or outputs (``fault``), or one whose trial sees a
  non-finite reward or router output, is rejected at once and the verdict says why.

The class is pure: it counts ticks (one ``observe`` per tick), reads no clock and touches no
model, so property tests drive it with sequences (tests/onboard/test_swap_guard.py).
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
    mean: float | None = None  # its mean reward over its trial
    best_mean: float | None = None  # the best kept router's, at the time
    ticks: int = 0  # ticks it was on trial
    back_to: int | None = None  # rejected: the snapshot the car drives again

    def as_dict(self) -> dict:
        return {k: v for k, v in self.__dict__.items() if v is not None}


@dataclass
class GuardStep:
    """What the loop does now: drive ``drive`` (None: keep the router it has), and record the
    ``verdicts`` (a rejection also means: roll the learner back to ``drive.weights``)."""

    drive: RouterSnapshot | None = None
    verdicts: list[Verdict] = field(default_factory=list)


class SwapGuard:
    """See the module docstring. ``start`` is the router the car drives first (the warm
    start); its mean reward over the first ``window`` ticks is the first reference."""

    def __init__(self, start: RouterSnapshot, margin: float = 0.1, window: int = 200) -> None:
        if window < 1 or not math.isfinite(margin) or margin < 0:
            raise ValueError(f"guard window must be >= 1 tick and margin finite and >= 0, got "
                             f"{window}, {margin}")
        self.margin, self.window = margin, window
        self.best: RouterSnapshot = start
        self.best_mean: float | None = None  # None until the start has driven a window
        self.kept_router: RouterSnapshot = start  # what drives between trials
        self.trial: RouterSnapshot | None = None
        self.waiting: RouterSnapshot | None = None
        self.generation = start.generation
        self._rewards: list[float] = []
        self.reverts = 0
        self.kept = 0
        self.nonfinite_rewards = 0  # outside trials: not the router's fault, not counted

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
        a non-finite one on trial rejects the snapshot at once."""
        if finite or self.trial is None:
            return GuardStep()
        return self._reject(self.trial, "non-finite router output on trial",
                            ticks=len(self._rewards) + 1)

    def observe(self, reward: float, output_finite: bool = True) -> GuardStep:
        """This tick's reward of the router now driving, and whether its output was finite."""
        if self.trial is not None and not (output_finite and math.isfinite(reward)):
            what = "reward" if output_finite else "router output"
            return self._reject(self.trial, f"non-finite {what} on trial",
                                ticks=len(self._rewards) + 1)
        if not math.isfinite(reward):
            self.nonfinite_rewards += 1
            return GuardStep()
        self._rewards.append(float(reward))
        if len(self._rewards) < self.window:
            return GuardStep()
        n = len(self._rewards)
        mean = sum(self._rewards) / n
        self._rewards = []
        if self.trial is None:  # the start router's reference, or a re-measure between trials
            if self.best_mean is None:
                self.best_mean = mean
            return self._start_waiting(GuardStep())
        return self._judge(self.trial, mean, n)

    # -- inside --------------------------------------------------------------------------------

    def _start_waiting(self, step: GuardStep) -> GuardStep:
        if self.trial is None and self.best_mean is not None and self.waiting is not None:
            self.trial, self.waiting = self.waiting, None
            self._rewards = []
            step.drive = self.trial
        return step

    def _judge(self, snap: RouterSnapshot, mean: float, ticks: int) -> GuardStep:
        if mean < self.best_mean - self.margin:
            return self._reject(snap, f"mean reward {mean:.4f} is below the best kept "
                                f"router's {self.best_mean:.4f} minus the margin "
                                f"{self.margin:g}", ticks=ticks, mean=mean)
        verdict = Verdict("kept", snap.id, "within the margin of the best kept router",
                          mean, self.best_mean, ticks)
        self.kept += 1
        self.trial, self.kept_router = None, snap
        if mean > self.best_mean:  # else it drives; the best stays reference and fallback
            self.best, self.best_mean = snap, mean
        return self._start_waiting(GuardStep(verdicts=[verdict]))

    def _reject(self, snap: RouterSnapshot, reason: str, ticks: int,
                mean: float | None = None) -> GuardStep:
        """Back to the best router; the learner rolls back to its weights, so whatever was on
        trial or waiting (made from the weights now voided) goes too."""
        self.reverts += 1
        self.generation += 1
        verdicts = [Verdict("rejected", snap.id, reason, mean, self.best_mean, ticks,
                            back_to=self.best.id)]
        for other, kind in ((self.trial, "abandoned"), (self.waiting, "dropped")):
            if other is not None and other.id != snap.id:
                verdicts.append(Verdict(kind, other.id, f"the learner rolls back to snapshot "
                                        f"{self.best.id} (snapshot {snap.id}: {reason})",
                                        best_mean=self.best_mean, back_to=self.best.id))
        self.trial = self.waiting = None
        self.kept_router = self.best
        self._rewards = []
        return GuardStep(drive=self.best, verdicts=verdicts)

    def end(self) -> GuardStep:
        """The run ends: a snapshot still on trial was never judged, so the car goes back to
        the router kept before it (the learner is not rolled back: it stops)."""
        if self.trial is None:
            return GuardStep()
        v = Verdict("abandoned", self.trial.id, "the run ended during its trial",
                    best_mean=self.best_mean, ticks=len(self._rewards),
                    back_to=self.kept_router.id)
        self.trial, self._rewards = None, []
        return GuardStep(drive=self.kept_router, verdicts=[v])
