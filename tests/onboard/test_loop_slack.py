"""The learner works only in the loop's slack: never while a tick runs, never past the next."""

import threading
import time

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
