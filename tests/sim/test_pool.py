"""The one process pool (sim.pool.map_jobs): in-process with one worker (init once, finish even
when a job fails), spawned workers otherwise, in job order unless asked otherwise."""

from __future__ import annotations

import pytest

from sim.pool import map_jobs


def test_in_process_inits_once_keeps_order_and_always_finishes():
    calls: list[str] = []
    out = list(map_jobs(lambda j: (calls.append(f"job{j}"), j * j)[1], range(5), 1,
                        init=calls.append, initargs=("init",), finish=lambda: calls.append("end")))
    assert out == [0, 1, 4, 9, 16]
    assert calls == ["init", "job0", "job1", "job2", "job3", "job4", "end"]

    def bad(j):
        if j == 2:
            raise RuntimeError("episode 2 broke")
        return j

    ended = []
    with pytest.raises(RuntimeError, match="episode 2"):
        list(map_jobs(bad, range(5), 0, finish=lambda: ended.append(True)))
    assert ended == [True]


def test_spawned_workers_give_every_result_in_order_or_as_they_finish():
    jobs = [-k for k in range(12)]
    assert list(map_jobs(abs, jobs, 2)) == list(range(12))
    assert sorted(map_jobs(abs, jobs, 2, ordered=False)) == list(range(12))
