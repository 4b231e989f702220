"""The car's cloud link: an Open Inference Protocol (KServe v2) gRPC client for the cloud head.

It is the agent's cloud port on a real network (``onboard.cloud.link.CloudLink``: ``request``,
``reply``, ``latency``, ``reset``); the deadline and blocking policies are the agent's. Ways to
use it:

- Non-blocking, for the 20 Hz control loop: ``seq = client.submit(embedding, goal, deadline_s)``
  returns at once; ``client.poll()`` returns the reply to the *newest* request if it has arrived,
  else None; ``client.wait_reply(seq, timeout_s)`` sleeps on a condition until that reply arrives
  or the timeout passes (no polling loop). A reply to an older request is dropped
  (``stats.stale``); submitting cancels the older requests still in flight
  (``cancel_superseded``). Nothing here raises into the loop: every failure (bad input, timeout,
  server down, load shed, circuit open) becomes a counted event in ``stats`` and ``last_error``.
- Blocking, for tools: ``client.infer(embedding, goal, timeout_s)`` is ``submit`` + ``wait_reply``.

Network emulation on the wall clock (the car profile's ``cloud.latency``): with
``emulate=NetworkEmulator(profile)`` every real reply is held back by a sampled delay on top of
its real round trip, or dropped when the profile loses it (``stats.emulated_lost``).

Credentials: a bearer token is only sent over TLS, or to a loopback address (a token in the
clear on a network is refused at construction).

Resilience: every RPC carries a gRPC deadline; the channel reconnects by itself with exponential
backoff (100 ms growing to ``max_backoff_s``); a circuit breaker stops sending after
``breaker_failures`` consecutive failures for ``breaker_open_s`` (doubling on every failed probe up
to ``max_backoff_s``), then lets one probe through (half-open) and closes on its success.

Energy accounting: ``stats.bytes_sent`` counts gRPC message bytes (the serialized request plus the
5-byte gRPC length prefix; HTTP/2 headers and TLS records are not counted), ``Reply.bytes_sent``
and ``last_request_bytes`` the same per request; ``stats.payload_bytes_sent`` only the tensors.
A 1x24x24 FP16 embedding is 1152 payload bytes.
"""

from __future__ import annotations

import heapq
import threading
import time
from collections import deque
from collections.abc import Callable, Sequence
from dataclasses import asdict, dataclass, field, replace
from pathlib import Path
from typing import Any

import grpc
import numpy as np

from onboard.cloud.netem import NetworkEmulator
from onboard.cloud.oip import open_inference_grpc_pb2 as pb
from onboard.cloud.oip import open_inference_grpc_pb2_grpc as pb_grpc
from onboard.cloud.tokens import is_loopback, read_tokens
from onboard.profile.schema import DEFAULT_DEADLINE_MS

_GRPC_PREFIX = 5  # compressed flag + 4-byte length in front of every gRPC message
_WIRE = {"FP16": np.dtype("<f2"), "FP32": np.dtype("<f4")}
_INPUT_FOR_MODEL = {"cloud_head": "embedding", "cloud_raw": "image"}
# Every failed RPC counts for the breaker, whatever its code: its job is to stop spending bytes
# and waiting on a link that keeps not delivering. Requests we cancel ourselves do not count.


@dataclass(frozen=True)
class Reply:
    seq: int
    action: np.ndarray  # (2,) float32: steering in [-1, 1], speed in [0, 1] (normalised)
    sent_t: float  # time.monotonic() when submitted
    recv_t: float  # time.monotonic() when the reply arrived
    bytes_sent: int  # gRPC message bytes of this request

    @property
    def rtt(self) -> float:
        return self.recv_t - self.sent_t


@dataclass
class ClientStats:
    submitted: int = 0  # submit() and infer() calls
    sent: int = 0  # RPCs actually sent
    replies: int = 0  # successful replies received
    delivered: int = 0  # replies handed to the caller
    stale: int = 0  # replies dropped because a newer request had been made
    superseded: int = 0  # in-flight requests cancelled by a newer one
    timeouts: int = 0  # DEADLINE_EXCEEDED
    rejected: int = 0  # RESOURCE_EXHAUSTED: the server shed load
    failed: int = 0  # every other RPC failure (UNAVAILABLE, UNAUTHENTICATED, ...)
    invalid: int = 0  # inputs refused before sending (shape, NaN, fp16 overflow)
    emulated_lost: int = 0  # replies the network emulation dropped
    short_circuited: int = 0  # not sent: circuit breaker open
    throttled: int = 0  # not sent: max_in_flight reached
    breaker_opens: int = 0
    bytes_sent: int = 0
    payload_bytes_sent: int = 0
    last_error: str | None = None

    def to_json(self) -> dict[str, Any]:
        return asdict(self)


class CircuitBreaker:
    """closed -> (``failures`` in a row) -> open for ``open_s`` -> half-open: one probe ->
    closed on success, or open again for twice as long (up to ``max_open_s``)."""

    CLOSED, OPEN, HALF_OPEN = "closed", "open", "half_open"

    def __init__(self, failures: int = 5, open_s: float = 0.5, max_open_s: float = 10.0,
                 clock: Callable[[], float] = time.monotonic) -> None:
        self.failures = failures  # 0 disables the breaker
        self.base_open_s = open_s
        self.max_open_s = max_open_s
        self._clock = clock
        self.state = self.CLOSED
        self.consecutive = 0
        self.open_s = open_s
        self.open_until = 0.0
        self.opens = 0
        self._probe_out = False

    def allow(self) -> bool:
        """May a request be sent now? (A True in half-open state is the probe.)"""
        if self.failures <= 0 or self.state == self.CLOSED:
            return True
        if self.state == self.OPEN:
            if self._clock() < self.open_until:
                return False
            self.state = self.HALF_OPEN
        if self._probe_out:
            return False
        self._probe_out = True
        return True

    def success(self) -> None:
        self.state = self.CLOSED
        self.consecutive = 0
        self.open_s = self.base_open_s
        self._probe_out = False

    def failure(self) -> None:
        if self.failures <= 0:
            return
        self.consecutive += 1
        if self.state == self.HALF_OPEN:
            self.open_s = min(2 * self.open_s, self.max_open_s)
            self._open()
        elif self.state == self.CLOSED and self.consecutive >= self.failures:
            self._open()

    def abandon_probe(self) -> None:
        """The probe ended without an answer either way (we cancelled it)."""
        self._probe_out = False

    def _open(self) -> None:
        self.state = self.OPEN
        self.open_until = self._clock() + self.open_s
        self.opens += 1
        self._probe_out = False


@dataclass
class _InFlight:
    call: Any
    sent_t: float
    nbytes: int
    probe: bool


@dataclass(order=True)
class _Held:
    """A reply the network emulation releases at ``ready_t``."""

    ready_t: float
    reply: Reply = field(compare=False)


class CloudClient:
    def __init__(self, address: str = "127.0.0.1:8001", *, model: str = "cloud_head",
                 input_name: str | None = None, fp16: bool = True,
                 token: str | None = None, token_file: str | Path | None = None,
                 tls: bool = False, tls_ca: str | Path | None = None,
                 tls_server_name: str | None = None, default_deadline_s: float = DEFAULT_DEADLINE_MS / 1e3,
                 breaker_failures: int = 5, breaker_open_s: float = 0.5,
                 max_backoff_s: float = 5.0, max_in_flight: int = 4,
                 cancel_superseded: bool = True, emulate: NetworkEmulator | None = None,
                 payload_bytes_hint: int = 0,
                 clock: Callable[[], float] = time.monotonic) -> None:
        """Raises ValueError for unusable options (unreadable token or CA file, a token that
        would travel in the clear); after that, nothing raises."""
        self.address = address
        self.model = model
        self.input_name = input_name or _INPUT_FOR_MODEL.get(model, "embedding")
        self.payload = "embedding" if self.input_name == "embedding" else "image"
        self.tls = tls or tls_ca is not None
        self.datatype = "FP16" if fp16 else "FP32"
        self.default_deadline_s = default_deadline_s
        self.max_in_flight = max_in_flight
        self.cancel_superseded = cancel_superseded
        self._clock = clock
        if token_file is not None:
            token = read_tokens(token_file)[0]
        if token and not self.tls and not is_loopback(address):
            raise ValueError(f"refusing to send the cloud token to {address} in the clear: "
                             "use TLS (cloud.tls_ca = the server's CA file, or cloud.tls = true)")
        self._metadata = (("authorization", f"Bearer {token}"),) if token else None
        self.stats = ClientStats()
        self.breaker = CircuitBreaker(breaker_failures, breaker_open_s, max_backoff_s, clock)
        self.last_request_bytes = 0
        self.payload_bytes_hint = payload_bytes_hint
        self.connectivity: str = "idle"
        self.emulate = emulate
        self._lock = threading.RLock()
        self._arrival = threading.Condition(self._lock)  # a reply arrived (or was released)
        self._held: list[_Held] = []
        self._got: Reply | None = None  # the last reply handed to the agent
        self._seq = 0
        self._newest = 0
        self._lost = 0  # the newest request whose reply the emulation dropped
        self._in_flight: dict[int, _InFlight] = {}
        self._replies: deque[Reply] = deque()
        self._channel = self._make_channel(max_backoff_s, self.tls, tls_ca, tls_server_name)
        self._channel.subscribe(self._on_connectivity, try_to_connect=True)
        self._stub = pb_grpc.GRPCInferenceServiceStub(self._channel)

    # -- the control-loop API ------------------------------------------------------------------

    def submit(self, x: np.ndarray, goal: Sequence[float] | np.ndarray,
               deadline_s: float | None = None) -> int:
        """Send one request without waiting; returns its sequence number (always)."""
        with self._lock:
            seq = self._next_seq()
            try:
                if self.cancel_superseded:
                    self._cancel_older(seq)
                if len(self._in_flight) >= self.max_in_flight:
                    self.stats.throttled += 1
                    return seq
                request = self._request(seq, x, goal)
                if request is None:
                    return seq
                if not self.breaker.allow():
                    self.stats.short_circuited += 1
                    return seq
                probe = self.breaker.state == CircuitBreaker.HALF_OPEN
                nbytes = self._count_sent(request)
                sent_t = self._clock()
                call = self._stub.ModelInfer.future(
                    request, timeout=deadline_s or self.default_deadline_s,
                    metadata=self._metadata, wait_for_ready=False)
                self._in_flight[seq] = _InFlight(call, sent_t, nbytes, probe)
            except Exception as e:  # never raise into the control loop
                self._fail(f"submit failed: {e!r}")
                return seq
        call.add_done_callback(lambda c, seq=seq: self._on_done(seq, c))
        return seq

    def poll(self) -> Reply | None:
        """The reply to the newest request, once, if it has arrived; else None."""
        with self._lock:
            self._release_held()
            best = None
            while self._replies:
                reply = self._replies.popleft()
                if reply.seq < self._newest:
                    self.stats.stale += 1
                else:
                    best = reply
            if best is not None:
                self.stats.delivered += 1
            return best

    def wait_reply(self, seq: int, timeout_s: float) -> Reply | None:
        """The reply to request ``seq`` if it arrives within ``timeout_s``; sleeps until it
        does (woken by its arrival or by the emulation's release time), never spins. Returns
        None at once when no reply can come: the request was never sent (throttled, refused,
        circuit open) or its RPC failed. A reply the emulation loses is waited for, as a car
        waits for a packet it cannot know is lost."""
        deadline = self._clock() + max(timeout_s, 0.0)
        with self._arrival:
            while True:
                reply = self.poll()
                if reply is not None and reply.seq == seq:
                    return reply
                now = self._clock()
                if now >= deadline or seq != self._newest or not self._awaiting(seq):
                    return None
                wake = min([deadline] + [h.ready_t for h in self._held[:1]])
                self._arrival.wait(max(wake - now, 0.0))

    # -- the agent's cloud port (onboard.cloud.link.CloudLink) ---------------------------------

    @property
    def bytes_per_request(self) -> int:
        """Bytes one request transmits (the last one's, or the hint before the first)."""
        return self.last_request_bytes or self.payload_bytes_hint

    def request(self, t: float, x: np.ndarray, goal: np.ndarray, deadline_s: float) -> int:
        return self.submit(x, goal, deadline_s)

    def reply(self, seq: int, elapsed_s: float, wait_s: float) -> np.ndarray | None:
        """The action for ``seq`` if its reply is here or arrives within ``wait_s`` (wall
        clock; ``elapsed_s`` is the caller's own bookkeeping and not needed here)."""
        got = self.wait_reply(seq, wait_s)
        if got is None:
            return None
        self._got = got
        return got.action

    def latency(self, seq: int) -> float | None:
        got = self._got
        return got.rtt if got is not None and got.seq == seq else None

    def reset(self, seed: int | None = None) -> None:
        """A new episode: forget replies, re-seed the emulation."""
        with self._lock:
            self._replies.clear()
            self._held.clear()
            self._got = None
            if self.emulate is not None and seed is not None:
                self.emulate = NetworkEmulator(self.emulate.profile, seed)

    @property
    def newest_seq(self) -> int:
        return self._newest

    @property
    def in_flight(self) -> int:
        return len(self._in_flight)

    @property
    def channel(self) -> grpc.Channel:
        """The gRPC channel (with this client's TLS settings), e.g. for the metrics service."""
        return self._channel

    @property
    def metadata(self) -> tuple[tuple[str, str], ...] | None:
        """The call metadata (the bearer token) this client sends."""
        return self._metadata

    # -- the blocking API ----------------------------------------------------------------------

    def infer(self, x: np.ndarray, goal: Sequence[float] | np.ndarray,
              timeout_s: float | None = None) -> Reply | None:
        """Wait up to ``timeout_s`` for the action; None on any failure (never raises)."""
        timeout = timeout_s or self.default_deadline_s
        return self.wait_reply(self.submit(x, goal, timeout), timeout)

    # -- connection ----------------------------------------------------------------------------

    def wait_ready(self, timeout_s: float = 5.0) -> bool:
        """Block until the channel is connected (for start-up and tests, not the loop)."""
        ready = grpc.channel_ready_future(self._channel)
        try:
            ready.result(timeout=timeout_s)
            return True
        except grpc.FutureTimeoutError:
            ready.cancel()  # unsubscribes it: a pending future would keep gRPC's poller alive
            return False

    def close(self) -> None:
        with self._lock:
            for entry in self._in_flight.values():
                entry.call.cancel()
        self._channel.unsubscribe(self._on_connectivity)  # stops gRPC's connectivity poller
        _await_poller_exit(self._channel)
        self._channel.close()

    def __enter__(self) -> CloudClient:
        return self

    def __exit__(self, *exc) -> None:
        self.close()

    # -- internals -----------------------------------------------------------------------------

    def _make_channel(self, max_backoff_s: float, tls: bool, tls_ca, server_name):
        options = [
            ("grpc.use_local_subchannel_pool", 1),  # one connection per client, as per car
            ("grpc.enable_retries", 0),  # a retried action would be stale: never retry
            ("grpc.initial_reconnect_backoff_ms", 100),
            ("grpc.min_reconnect_backoff_ms", 100),
            ("grpc.max_reconnect_backoff_ms", int(max_backoff_s * 1000)),
            ("grpc.keepalive_time_ms", 10_000),
            ("grpc.keepalive_timeout_ms", 3_000),
            ("grpc.keepalive_permit_without_calls", 1),
            ("grpc.max_receive_message_length", 1 << 20),
        ]
        if server_name:
            options.append(("grpc.ssl_target_name_override", server_name))
        if not tls:
            return grpc.insecure_channel(self.address, options=options)
        root = None
        if tls_ca is not None:
            try:
                root = Path(tls_ca).read_bytes()
            except OSError as e:
                raise ValueError(f"cannot read TLS CA file {tls_ca}: {e.strerror or e}") from None
        return grpc.secure_channel(self.address, grpc.ssl_channel_credentials(root),
                                   options=options)

    def _on_connectivity(self, state: grpc.ChannelConnectivity) -> None:
        self.connectivity = state.name.lower()

    def _next_seq(self) -> int:
        self._seq += 1
        self._newest = self._seq
        self.stats.submitted += 1
        return self._seq

    def _cancel_older(self, seq: int) -> None:
        for old, entry in list(self._in_flight.items()):
            if old < seq and entry.call.cancel():
                self.stats.superseded += 1

    def _request(self, seq: int, x, goal) -> pb.ModelInferRequest | None:
        wire = _WIRE[self.datatype]
        try:
            x = np.asarray(x)
            with np.errstate(over="ignore", invalid="ignore"):  # overflow -> inf -> refused below
                x = (x if x.ndim == 4 else x[None]).astype(wire, copy=False)
                g = np.asarray(goal, dtype=wire).reshape(1, 2)
        except (ValueError, TypeError) as e:
            self.stats.invalid += 1
            self.stats.last_error = f"invalid input: {e}"
            return None
        if x.ndim != 4 or x.shape[0] != 1 or not (np.isfinite(x).all() and np.isfinite(g).all()):
            self.stats.invalid += 1
            self.stats.last_error = (f"invalid input: {self.input_name} shape {list(x.shape)} "
                                     "(want [C,H,W] or [1,C,H,W]) or non-finite values "
                                     f"({self.datatype})")
            return None
        request = pb.ModelInferRequest(model_name=self.model, id=str(seq))
        for name, array in ((self.input_name, x), ("goal", g)):
            tensor = request.inputs.add()
            tensor.name = name
            tensor.datatype = self.datatype
            tensor.shape.extend(array.shape)
            request.raw_input_contents.append(array.tobytes())
        request.outputs.add().name = "action"
        return request

    def _count_sent(self, request: pb.ModelInferRequest) -> int:
        nbytes = request.ByteSize() + _GRPC_PREFIX
        self.stats.sent += 1
        self.stats.bytes_sent += nbytes
        self.stats.payload_bytes_sent += sum(len(b) for b in request.raw_input_contents)
        self.last_request_bytes = nbytes
        return nbytes

    def _awaiting(self, seq: int) -> bool:
        """Whether a reply to ``seq`` may still arrive (called under the lock)."""
        return (seq in self._in_flight or seq == self._lost
                or any(h.reply.seq == seq for h in self._held))

    def _on_done(self, seq: int, call) -> None:
        with self._lock:
            self._arrival.notify_all()  # a waiter rechecks whether its reply can still come
            entry = self._in_flight.pop(seq, None)
            if entry is None:
                return
            if call.cancelled():
                if entry.probe:
                    self.breaker.abandon_probe()
                return
            error = call.exception()
            if error is not None:
                self._record_rpc_error(error)
                return
            self._record_response(seq, call.result(), entry.sent_t, entry.nbytes)

    def _record_response(self, seq, response, sent_t, nbytes) -> None:
        recv_t = self._clock()
        action = _decode_action(response)
        if action is None:
            self._fail(f"bad reply from {self.address}: no finite 'action' [1,2] output")
            self._breaker_failure()
            return
        self.breaker.success()
        self.stats.replies += 1
        self._arrive(Reply(seq, action, sent_t, recv_t, nbytes))

    def _arrive(self, reply: Reply) -> None:
        """Queue a reply (after its emulated delay, if any) and wake a waiting agent."""
        if self.emulate is None:
            self._replies.append(reply)
        else:
            delay = self.emulate.delay(reply.bytes_sent)
            if delay is None:
                self.stats.emulated_lost += 1
                self._lost = reply.seq
                return
            ready = reply.recv_t + delay
            heapq.heappush(self._held, _Held(ready, replace(reply, recv_t=ready)))
        self._arrival.notify_all()

    def _release_held(self) -> None:
        now = self._clock()
        while self._held and self._held[0].ready_t <= now:
            self._replies.append(heapq.heappop(self._held).reply)

    def _record_rpc_error(self, error) -> None:
        code = error.code() if hasattr(error, "code") else grpc.StatusCode.UNKNOWN
        if code == grpc.StatusCode.DEADLINE_EXCEEDED:
            self.stats.timeouts += 1
        elif code == grpc.StatusCode.RESOURCE_EXHAUSTED:
            self.stats.rejected += 1
        else:
            self.stats.failed += 1
        details = error.details() if hasattr(error, "details") else str(error)
        self.stats.last_error = f"{code.name}: {details}"
        self._breaker_failure()

    def _breaker_failure(self) -> None:
        before = self.breaker.opens
        self.breaker.failure()
        self.stats.breaker_opens += self.breaker.opens - before

    def _fail(self, message: str) -> None:
        self.stats.failed += 1
        self.stats.last_error = message


def _decode_action(response) -> np.ndarray | None:
    for i, out in enumerate(response.outputs):
        if out.name != "action" or out.datatype not in _WIRE:
            continue
        if i >= len(response.raw_output_contents) or list(out.shape) != [1, 2]:
            return None
        blob = response.raw_output_contents[i]
        wire = _WIRE[out.datatype]
        if len(blob) != 2 * wire.itemsize:
            return None
        action = np.frombuffer(blob, dtype=wire).astype(np.float32)
        return action if np.isfinite(action).all() else None
    return None


def _await_poller_exit(channel: grpc.Channel, timeout_s: float = 1.0) -> None:
    """Wait (at most ``timeout_s``) for gRPC's connectivity poller to notice it has no
    subscriber left; it looks every 0.2 s. Closing the channel under a running poller makes it
    raise "Cannot monitor channel state: Channel closed!" in its thread, a traceback on the
    car's console at every shutdown (grpc.Channel's own close has the same race)."""
    state = getattr(channel, "_connectivity_state", None)  # grpc._channel internals
    end = time.monotonic() + timeout_s
    while state is not None and getattr(state, "polling", False) and time.monotonic() < end:
        time.sleep(0.01)
