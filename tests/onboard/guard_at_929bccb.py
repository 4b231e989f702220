"""The guard's property tests (test_swap_guard.py) run against the guard at 929bccb, to show
that each of them fails on it:

    PYTHONPATH=$PWD .venv/bin/python tests/onboard/guard_at_929bccb.py

The old ``SwapGuard`` is read from git (``git show 929bccb:onboard/finetune.py``) and driven as
finetune.py drove it then: a snapshot is adopted at once (``swapped``), ``observe`` may hand back
a model to revert to, and the learner is never told. Exit status 1 unless every property fails.
"""

from __future__ import annotations

import subprocess
import sys
import types
from pathlib import Path

ROOT = Path(__file__).resolve().parents[2]
sys.path.insert(0, str(ROOT))

from tests.onboard import test_swap_guard as T  # noqa: E402


def old_guard_class():
    src = subprocess.run(["git", "-C", str(ROOT), "show", "929bccb:onboard/finetune.py"],
                         capture_output=True, text=True, check=True).stdout
    module = types.ModuleType("finetune_929bccb")
    exec(compile(src, "finetune_929bccb.py", "exec"), module.__dict__)
    return module.SwapGuard


class Judged:
    def __init__(self, ticks: int) -> None:
        self.kind, self.ticks, self.reason, self.snapshot = "rejected", ticks, "", None


class OldDriver:
    Guard = None

    def __init__(self, margin: float, window: int) -> None:
        self.guard = self.Guard(margin, window)
        self.driving, self.told_rollback, self.verdicts = 0, [], []

    def offer(self, sid: int, fault) -> None:  # it had no notion of a faulty snapshot
        self.guard.swapped(self.driving)
        self.driving = sid

    def observe(self, reward: float, output_finite: bool) -> None:
        ticks = self.guard.since_swap + 1
        back = self.guard.observe(reward)
        if back is not None:
            self.driving = back
            self.verdicts.append(Judged(ticks))


def main() -> int:
    OldDriver.Guard = old_guard_class()
    failing = 0
    for prop in T.PROPERTIES:
        bad = []
        for seed in T.SEEDS:
            try:
                prop(OldDriver, seed)
            except AssertionError as e:
                bad.append((seed, str(e).splitlines()[0]))
        failing += bool(bad)
        first = f": seed {bad[0][0]}: {bad[0][1]}" if bad else ""
        print(f"{prop.__name__}: {'FAILS' if bad else 'passes'} on the 929bccb guard "
              f"({len(bad)}/{len(T.SEEDS)} seeds){first}")
    print(f"{failing}/{len(T.PROPERTIES)} properties fail on the 929bccb guard")
    return 0 if failing == len(T.PROPERTIES) else 1


if __name__ == "__main__":
    sys.exit(main())
