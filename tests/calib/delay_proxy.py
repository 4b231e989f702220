"""A TCP proxy that holds client-to-server requests back by a known delay: an emulated network.

Put between the car's cloud client and ``offboard serve``, it adds the next delay of a given
sequence to every request. A burst of bytes counts as a request when it carries at least
``min_bytes`` (a gRPC request with a 24x24 embedding is > 1 kB); HTTP/2 control frames (pings,
window updates, a request's separate header frame) pass without delay but never overtake
delayed data, so the stream stays in order. Replies come back undelayed.

``stratified(quantile, n, seed)`` gives n delays at the quantiles (i + 0.5) / n of a distribution,
shuffled: a draw whose moments match the distribution, so that a test of the fit measures the
fitting tool and not the luck of a random draw.
"""

from __future__ import annotations

import contextlib
import heapq
import itertools
import math
import queue
import socket
import threading
import time
from collections.abc import Callable, Iterator

import numpy as np


def stratified(quantile: Callable[[float], float], n: int, seed: int = 0) -> list[float]:
    values = [quantile((i + 0.5) / n) for i in range(n)]
    order = np.random.default_rng(seed).permutation(n)
    return [values[i] for i in order]


def gaussian_quantile(mean: float, std: float) -> Callable[[float], float]:
    def q(p: float) -> float:
        return mean + std * math.sqrt(2.0) * _erfinv(2.0 * p - 1.0)

    return q


def pareto_quantile(shape: float, scale: float) -> Callable[[float], float]:
    return lambda p: scale * (1.0 - p) ** (-1.0 / shape)


def _erfinv(y: float) -> float:
    """Inverse error function: Giles' approximation refined by two Newton steps."""
    w = -math.log((1.0 - y) * (1.0 + y))
    if w < 5.0:
        w -= 2.5
        p = 2.81022636e-08
        for c in (3.43273939e-07, -3.5233877e-06, -4.39150654e-06, 0.00021858087,
                  -0.00125372503, -0.00417768164, 0.246640727, 1.50140941):
            p = c + p * w
    else:
        w = math.sqrt(w) - 3.0
        p = -0.000200214257
        for c in (0.000100950558, 0.00134934322, -0.00367342844, 0.00573950773,
                  -0.0076224613, 0.00943887047, 1.00167406, 2.83297682):
            p = c + p * w
    x = p * y
    for _ in range(2):
        x -= (math.erf(x) - y) / (2.0 / math.sqrt(math.pi) * math.exp(-x * x))
    return x


class DelayProxy:
    """``DelayProxy(upstream).start()``; ``address`` is where clients connect."""

    def __init__(self, upstream: str, delays: Iterator[float] | None = None,
                 min_bytes: int = 200) -> None:
        host, _, port = upstream.rpartition(":")
        self.upstream = (host, int(port))
        self.delays = delays if delays is not None else itertools.repeat(0.0)
        self.min_bytes = min_bytes
        self.applied: list[float] = []
        self._lock = threading.Lock()
        self._listener = socket.create_server(("127.0.0.1", 0))
        self.address = f"127.0.0.1:{self._listener.getsockname()[1]}"
        self._stop = threading.Event()
        self._sockets: list[socket.socket] = []

    def set_delays(self, delays: Iterator[float]) -> None:
        with self._lock:
            self.delays = delays
            self.applied = []

    def start(self) -> DelayProxy:
        threading.Thread(target=self._accept, daemon=True).start()
        return self

    def close(self) -> None:
        self._stop.set()
        for s in [self._listener, *self._sockets]:
            with contextlib.suppress(OSError):
                s.close()

    def _accept(self) -> None:
        while not self._stop.is_set():
            try:
                client, _ = self._listener.accept()
            except OSError:
                return
            server = socket.create_connection(self.upstream)
            for s in (client, server):
                s.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)
            self._sockets += [client, server]
            out: queue.Queue = queue.Queue()
            threading.Thread(target=self._read_delayed, args=(client, out), daemon=True).start()
            threading.Thread(target=self._write_delayed, args=(server, out), daemon=True).start()
            threading.Thread(target=self._pump, args=(server, client), daemon=True).start()

    def _next_delay(self, nbytes: int) -> float:
        if nbytes < self.min_bytes:
            return 0.0
        with self._lock:
            d = next(self.delays, 0.0)
            self.applied.append(d)
            return d

    def _read_delayed(self, src: socket.socket, out: queue.Queue) -> None:
        last_release = 0.0
        while True:
            try:
                data = src.recv(65536)
            except OSError:
                data = b""
            if not data:
                out.put(None)
                return
            release = max(time.monotonic() + self._next_delay(len(data)), last_release)
            last_release = release
            out.put((release, data))

    def _write_delayed(self, dst: socket.socket, out: queue.Queue) -> None:
        pending: list[tuple[float, int, bytes]] = []
        seq = itertools.count()
        eof = False
        while not (eof and not pending):
            wait = None if not pending else max(pending[0][0] - time.monotonic(), 0.0)
            if eof:
                time.sleep(wait or 0.0)
                item = _EMPTY
            else:
                item = _get(out, wait)
            if item is None:
                eof = True
            elif item is not _EMPTY:
                heapq.heappush(pending, (item[0], next(seq), item[1]))
            while pending and pending[0][0] <= time.monotonic():
                try:
                    dst.sendall(heapq.heappop(pending)[2])
                except OSError:
                    return
        with contextlib.suppress(OSError):
            dst.shutdown(socket.SHUT_WR)

    def _pump(self, src: socket.socket, dst: socket.socket) -> None:
        while True:
            try:
                data = src.recv(65536)
                if not data:
                    break
                dst.sendall(data)
            except OSError:
                break
        with contextlib.suppress(OSError):
            dst.shutdown(socket.SHUT_WR)


_EMPTY = object()


def _get(q: queue.Queue, timeout: float | None):
    try:
        return q.get(timeout=timeout)
    except queue.Empty:
        return _EMPTY
