"""The agent's cloud port: ask for an action, and learn whether the reply came in time.

Three adapters behind one interface:
- ``onboard.cloud.client.CloudClient``: the real thing, the v2 gRPC client, on the wall clock
  (optionally with emulated extra latency, also on the wall clock).
- ``EmulatedCloud``: the cloud head run in-process, with the reply delayed by the network
  emulator in the caller's (simulated) clock, for deterministic evaluation and RL in the twin.
- ``LockstepCloud``: the real client's answers timed like ``EmulatedCloud``'s, for the car
  driving the lockstep twin: the world stands still while the car waits, so the wall clock's
  round trip is no part of the run, and the run is the same however loaded the machine is.

``request(t, x, goal, deadline_s)`` sends now and returns a sequence number. ``reply(seq,
elapsed_s, wait_s)`` returns the action if the reply has arrived ``elapsed_s`` after the request
(the caller's clock), waiting at most ``wait_s`` more for it, else None. ``latency(seq)`` is the
request-to-reply time once known, so the caller can account what the decision cost.
"""

from __future__ import annotations

import math
from typing import Protocol

import numpy as np

from onboard.cloud.netem import NetworkEmulator

GOAL_BYTES = 2 * 4


class CloudLink(Protocol):
    payload: str  # "embedding" | "image"
    bytes_per_request: int

    def request(self, t: float, x: np.ndarray, goal: np.ndarray, deadline_s: float) -> int: ...

    def reply(self, seq: int, elapsed_s: float, wait_s: float) -> np.ndarray | None: ...

    def latency(self, seq: int) -> float | None: ...

    def reset(self, seed: int | None = None) -> None: ...


class EmulatedCloud:
    """In-process cloud head + emulated network delay in simulated time (no real waiting)."""

    def __init__(self, model, network: str = "none", payload: str = "embedding",
                 wire_dtype: str = "float16", seed: int = 0) -> None:
        self.model = model
        self.payload = payload
        self.wire_dtype = np.dtype(wire_dtype if payload == "embedding" else "uint8")
        self.network_spec = network
        self.net = NetworkEmulator(network, seed)
        self._input = "embedding" if payload == "embedding" else "image"
        shape = model.spec.input(self._input).shape[1:]
        self.bytes_per_request = math.prod(shape) * self.wire_dtype.itemsize + GOAL_BYTES
        self._pending: dict[int, tuple[float | None, np.ndarray]] = {}
        self._seq = 0

    def reset(self, seed: int | None = None) -> None:
        if seed is not None:
            self.net = NetworkEmulator(self.network_spec, seed)
        self._pending.clear()

    def request(self, t: float, x: np.ndarray, goal: np.ndarray, deadline_s: float) -> int:
        self._seq += 1
        action = self.answer(x, goal)
        self._pending = {self._seq: (self.net.delay(self.bytes_per_request), action)}
        return self._seq

    def answer(self, x: np.ndarray, goal: np.ndarray) -> np.ndarray:
        """The cloud head's action for this payload as it crosses the wire (no network)."""
        wire = x.astype(self.wire_dtype).astype(np.float32) if self.payload == "embedding" else x
        return self.model.run({self._input: wire, "goal": goal.reshape(1, 2)})["action"][0]

    def reply(self, seq: int, elapsed_s: float, wait_s: float) -> np.ndarray | None:
        delay, action = self._pending.get(seq, (None, None))
        return action if delay is not None and delay <= elapsed_s + wait_s + 1e-9 else None

    def latency(self, seq: int) -> float | None:
        return self._pending.get(seq, (None, None))[0]


class LockstepCloud:
    """A real ``CloudClient`` whose replies count in simulated time (the lockstep twin).

    Each request goes to the real server, and the car waits for the real answer however long
    the wall clock takes (at most ``answer_timeout_s``; the twin is paused meanwhile). Whether
    the answer came in time, and how long the car waited in simulated time, follow a delay drawn
    per request from ``network`` (seeded per episode by ``reset``), exactly as ``EmulatedCloud``
    times its in-process answers. A real reply that fails or never comes is a miss."""

    def __init__(self, client, network: str = "none", seed: int = 0,
                 answer_timeout_s: float = 5.0) -> None:
        self.client = client
        self.payload = client.payload
        self.network_spec = network
        self.net = NetworkEmulator(network, seed)
        self.answer_timeout_s = answer_timeout_s
        self._pending: dict[int, list] = {}  # seq -> [modelled delay or None (lost), action]
        self._unfetched = object()

    @property
    def bytes_per_request(self) -> int:
        return self.client.bytes_per_request

    def reset(self, seed: int | None = None) -> None:
        self.client.reset()
        if seed is not None:
            self.net = NetworkEmulator(self.network_spec, seed)
        self._pending.clear()

    def request(self, t: float, x: np.ndarray, goal: np.ndarray, deadline_s: float) -> int:
        # the RPC's own deadline is the wall-clock bound: the modelled one is applied in reply
        seq = self.client.request(t, x, goal, self.answer_timeout_s)
        self._pending = {seq: [self.net.delay(self.client.bytes_per_request), self._unfetched]}
        return seq

    def reply(self, seq: int, elapsed_s: float, wait_s: float) -> np.ndarray | None:
        entry = self._pending.get(seq)
        if entry is None or entry[0] is None:
            return None
        if entry[1] is self._unfetched:
            entry[1] = self.client.reply(seq, 0.0, self.answer_timeout_s)
        delay, action = entry
        return action if action is not None and delay <= elapsed_s + wait_s + 1e-9 else None

    def latency(self, seq: int) -> float | None:
        return self._pending.get(seq, (None,))[0]
