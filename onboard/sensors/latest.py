"""The newest value a driver thread produced: readers never block, start-up may wait.

Camera and LiDAR drivers run their own threads and publish into one of these; the control loop
reads the newest value and checks its timestamp (a stale value is the loop's business, not the
driver's).
"""

from __future__ import annotations

import threading
import time
from collections.abc import Callable
from typing import Generic, TypeVar

T = TypeVar("T")


class Latest(Generic[T]):
    def __init__(self) -> None:
        self._value: T | None = None
        self._cond = threading.Condition()
        self.count = 0  # values published so far

    def put(self, value: T) -> None:
        with self._cond:
            self._value = value
            self.count += 1
            self._cond.notify_all()

    def get(self) -> T | None:
        """The newest value (None before the first); never blocks."""
        return self._value

    def wait(self, timeout: float, after: float | None = None,
             alive: Callable[[], bool] = lambda: True) -> T | None:
        """Block up to ``timeout`` s for a value stamped (``.t``) later than ``after``; gives up
        early when the producer is no longer ``alive``."""
        deadline = time.monotonic() + timeout
        with self._cond:
            while True:
                value = self._value
                if value is not None and (after is None or value.t > after):
                    return value
                left = deadline - time.monotonic()
                if left <= 0 or not alive():
                    return None
                self._cond.wait(left)

    def wake(self) -> None:
        """Wake waiters (the producer is stopping)."""
        with self._cond:
            self._cond.notify_all()
