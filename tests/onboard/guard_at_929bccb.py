"""The guard's property tests (test_swap_guard.py) run against older guards, to show that each
fails on the guard it was written against:

    PYTHONPATH=$PWD .venv/bin/python tests/onboard/guard_at_929bccb.py

- the guard at 929bccb (``git show 929bccb:onboard/finetune.py``), driven as finetune.py drove
  it then: a snapshot is adopted at once (``swapped``), ``observe`` may hand back a model to
  revert to, and the learner is never told. Every property but ``check_context`` must fail;
- the unpaired guard of 0aff3a1 (each window's mean against the best's, measured once,
  elsewhere): ``check_context`` must fail on it.

Exit status 1 unless each fails where it should.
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


UNPAIRED = "0aff3a1"


def unpaired_driver():
    src = subprocess.run(["git", "-C", str(ROOT), "show",
                          f"{UNPAIRED}:onboard/learn/swap_guard.py"],
                         capture_output=True, text=True, check=True).stdout
    module = types.ModuleType("swap_guard_unpaired")
    sys.modules[module.__name__] = module  # dataclasses look their module up
    exec(compile(src, "swap_guard_unpaired.py", "exec"), module.__dict__)

    class Unpaired(T.GuardDriver):
        def __init__(self, margin: float, window: int) -> None:
            super().__init__(margin, window)
            self.guard = module.SwapGuard(module.RouterSnapshot(0, 0), margin, window)
    return Unpaired


def failures(prop, driver) -> list[tuple[int, str]]:
    bad = []
    for seed in T.SEEDS:
        try:
            prop(driver, seed)
        except AssertionError as e:
            bad.append((seed, str(e).splitlines()[0]))
    return bad


def report(prop, name: str, bad: list) -> None:
    first = f": seed {bad[0][0]}: {bad[0][1]}" if bad else ""
    print(f"{prop.__name__}: {'FAILS' if bad else 'passes'} on the {name} guard "
          f"({len(bad)}/{len(T.SEEDS)} seeds){first}")


def main() -> int:
    OldDriver.Guard = old_guard_class()
    expected = [p for p in T.PROPERTIES if p is not T.check_context]
    failing = 0
    for prop in expected:
        bad = failures(prop, OldDriver)
        failing += bool(bad)
        report(prop, "929bccb", bad)
    print(f"{failing}/{len(expected)} properties fail on the 929bccb guard")
    bad = failures(T.check_context, unpaired_driver())
    report(T.check_context, f"unpaired ({UNPAIRED})", bad)
    return 0 if failing == len(expected) and bad else 1


if __name__ == "__main__":
    sys.exit(main())
