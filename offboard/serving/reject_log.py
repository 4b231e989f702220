"""Rejected requests in the server log: one line per cause per interval, with counts.

Under attack (thousands of malformed requests a second) a line, let alone a traceback, per
request floods the log; one line per cause per ``every_s`` keeps it bounded by the number of
causes, not of requests, while the counts say how much was refused. The first rejection of a
cause is logged at once (with its message, cut to ``MAX_MESSAGE`` characters: messages quote
what the client sent); later ones within the interval are counted, and reported by the next line
of that cause after the interval or by ``flush()`` (the server's periodic log line and its stop).
The clock is injected, for tests.
"""

from __future__ import annotations

import logging
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass

MAX_MESSAGE = 200
DEFAULT_EVERY_S = 5.0


@dataclass
class _Cause:
    logged_at: float
    pending: int = 0  # rejections since the last line of this cause
    total: int = 0
    last_message: str = ""


class RejectLog:
    def __init__(self, logger: logging.Logger, every_s: float = DEFAULT_EVERY_S,
                 clock: Callable[[], float] = time.monotonic) -> None:
        self.log = logger
        self.every_s = every_s
        self.clock = clock
        self._lock = threading.Lock()
        self._causes: dict[str, _Cause] = {}

    def note(self, cause: str, message: str) -> None:
        """One rejected request of ``cause``."""
        now = self.clock()
        with self._lock:
            c = self._causes.get(cause)
            if c is None:
                c = self._causes[cause] = _Cause(logged_at=now - self.every_s)
            c.pending += 1
            c.total += 1
            c.last_message = message
            if now - c.logged_at >= self.every_s:
                self._line_locked(cause, c, now)

    def flush(self) -> None:
        """Log the counts still pending (at the periodic summary and on stop)."""
        now = self.clock()
        with self._lock:
            for cause, c in self._causes.items():
                if c.pending:
                    self._line_locked(cause, c, now)

    def totals(self) -> dict[str, int]:
        with self._lock:
            return {cause: c.total for cause, c in self._causes.items()}

    def _line_locked(self, cause: str, c: _Cause, now: float) -> None:
        message = c.last_message
        if len(message) > MAX_MESSAGE:
            message = message[:MAX_MESSAGE] + "..."
        self.log.warning("rejected %d request(s) [%s] since the last such line (%d in all); "
                         "last: %s", c.pending, cause, c.total, message)
        c.pending = 0
        c.logged_at = now
