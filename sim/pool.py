"""The one process pool for episode jobs (``sim eval``, ``offboard evaluate``, ``offboard
collect``): jobs run in this process with ``workers <= 1`` and otherwise in ``workers`` spawned
processes (spawn, not fork: a forked PyBullet or torch with threads can hang), each set up once
by ``init(*initargs)``."""

from __future__ import annotations

from collections.abc import Callable, Iterable, Iterator
from typing import Any


def map_jobs(fn: Callable[[Any], Any], jobs: Iterable[Any], workers: int, *,
             init: Callable[..., None] | None = None, initargs: tuple = (),
             finish: Callable[[], None] | None = None, ordered: bool = True) -> Iterator[Any]:
    """``fn(job)`` for every job, yielded in job order (``ordered``) or as each finishes.
    ``finish()`` releases what ``init`` made in this process (the in-process path only: a
    worker's go with it)."""
    if workers <= 1:
        if init is not None:
            init(*initargs)
        try:
            for job in jobs:
                yield fn(job)
        finally:
            if finish is not None:
                finish()
        return
    import multiprocessing as mp

    with mp.get_context("spawn").Pool(workers, initializer=init, initargs=initargs) as pool:
        yield from (pool.imap if ordered else pool.imap_unordered)(fn, jobs, chunksize=1)
