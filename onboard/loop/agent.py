"""One UniLCD decision per control tick (docs/architecture.md, "One control tick", steps 2-5).

The agent is the part of the loop that does not touch hardware: local head -> router -> cloud
(deadline-aware, with local fallback, or the paper's blocking mode) -> safety supervisor. The
control loop (onboard/loop/control.py) feeds it the newest sensor values and sends its command to the
vehicle, on the car, on the twin through its buses, and in ``sim run``.

Modes, and how a delay d maps onto ticks in simulated time (the world is frozen during a tick's
own compute and waits; the command then holds for the whole period):
- ``deadline`` (the car's default): send the embedding and wait at most ``deadline_s`` for the
  reply within this tick. d <= deadline: the cloud action acts in this tick, as on the car;
  else the local action does (a "fallback") and the late reply is dropped.
- ``blocking`` (paper-faithful, realistic): the same wait within the tick; if the reply is not
  there yet, keep executing the previous command on the following ticks (source ``hold``; the
  world moves on) until it arrives, ceil(d / period) ticks later (or ``blocking_timeout_s``
  passes), then act on it.
- ``sync`` (the paper's CARLA: the world waits for the reply): wait up to
  ``blocking_timeout_s`` within the tick and act on the reply in this tick; the latency costs
  decision time (FPS) and idle energy, never position. Only simulated time (the twin) or a
  lockstep twin can make the world wait; a car cannot.

The agent also keeps what it has seen of the network (``NetworkStats``: smoothed round-trip
time and deadline-miss rate), an optional input of learned routers.
"""

from __future__ import annotations

import time
from dataclasses import dataclass, field

import numpy as np

from onboard.bundle import Bundle, preprocess
from onboard.cloud.link import CloudLink
from onboard.inference import OnnxModel
from onboard.loop.routers import History, Router, RouterInput, StallClock
from onboard.loop.safety import SafetySupervisor, Verdict
from onboard.profile.schema import DEFAULT_DEADLINE_MS
from onboard.score.metrics import NOMINAL_LOCAL_S, Decision
from onboard.types import NEUTRAL, Command, LaserScan

MODES = ("deadline", "blocking", "sync")


@dataclass(frozen=True)
class AgentConfig:
    mode: str = "deadline"  # "deadline" | "blocking" | "sync"
    deadline_s: float = DEFAULT_DEADLINE_MS / 1e3
    blocking_timeout_s: float = 2.0
    history: int = 4
    measure_time: bool = False  # decision and wait times from the wall clock, not the model
    # the cloud's waits as the link times them (its latency, or the deadline on a miss) even
    # when measure_time: the lockstep twin, whose world stands still while the car waits, books
    # energy in simulated time and keeps only FPS on the wall clock
    modelled_waits: bool = False

    def __post_init__(self) -> None:
        if self.mode not in MODES:
            raise ValueError(f"cloud mode must be one of {', '.join(MODES)}, got {self.mode!r}")
        if self.deadline_s <= 0 or self.blocking_timeout_s <= 0:
            raise ValueError("cloud deadline and blocking timeout must be > 0")


class NetworkStats:
    """Exponential averages of what the car saw: round-trip time of replies (s) and the rate
    of deadline misses (a late or lost reply counts 1, a reply in time 0)."""

    def __init__(self, alpha: float = 0.1) -> None:
        self.alpha = alpha
        self.reset()

    def reset(self) -> None:
        self.rtt_s = 0.0
        self.miss = 0.0

    def replied(self, rtt_s: float) -> None:
        a = self.alpha
        self.rtt_s += a * (rtt_s - self.rtt_s)
        self.miss += a * (0.0 - self.miss)

    def missed(self, waited_s: float) -> None:
        a = self.alpha
        self.rtt_s += a * (max(waited_s, self.rtt_s) - self.rtt_s)  # at least this long
        self.miss += a * (1.0 - self.miss)

    def vector(self) -> np.ndarray:
        return np.array([self.rtt_s, self.miss], np.float32)


@dataclass
class LocalOutputs:
    """The local head's outputs on one frame, computed once per tick (``Agent.observe``)."""

    t: float
    frame: np.ndarray
    x: np.ndarray  # the preprocessed frame
    goal: np.ndarray  # (1, 2)
    out: dict[str, np.ndarray]
    timings: dict[str, float]


@dataclass(frozen=True)
class TickOutput:
    command: Command  # after the supervisor: what goes to the vehicle
    policy_command: Command  # before the supervisor
    source: str  # "local" | "cloud" | "fallback" (cloud was late) | "hold" (waiting, blocking)
    new_decision: bool  # False while holding for a blocking cloud reply
    cloud_request: bool  # a request was sent this tick (it costs energy and bytes)
    bytes_sent: int
    decision_s: float  # time this tick adds to the decision-time total (for FPS)
    verdict: Verdict | None
    local_action: np.ndarray
    timings: dict[str, float] = field(default_factory=dict)  # wall seconds per stage
    wait_s: float = 0.0  # time spent waiting for the cloud in this tick

    def decision(self) -> Decision:
        """This tick as the books count it."""
        return Decision(self.command, self.cloud_request, self.bytes_sent, self.decision_s,
                        self.new_decision, self.source, self.wait_s)


@dataclass
class AgentCounters:
    ticks: int = 0
    local: int = 0
    cloud: int = 0
    fallbacks: int = 0
    holds: int = 0
    interventions: int = 0


class Agent:
    def __init__(self, bundle: Bundle, router: Router, cloud: CloudLink | None = None,
                 supervisor: SafetySupervisor | None = None, config: AgentConfig | None = None,
                 providers=("cpu",), threads: int = 1, local: OnnxModel | None = None) -> None:
        self.bundle = bundle
        self.router = router
        self.cloud = cloud
        self.supervisor = supervisor
        self.cfg = config or AgentConfig()
        self.local = local or OnnxModel.load(bundle.model("local_head"), providers, threads)
        self.history = History(self.cfg.history)
        self.stall = StallClock()
        self.network = NetworkStats()
        self.counters = AgentCounters()
        self._check_router(router)
        self.reset()

    def reset(self, seed: int | None = None) -> None:
        self.router.reset()
        self.history.reset()
        self.stall.reset()
        if self.cloud is not None:
            self.cloud.reset(seed)
        self._waiting: tuple[int, float, np.ndarray] | None = None  # (seq, sent_t, local action)
        self._previous = NEUTRAL
        self._local: LocalOutputs | None = None
        self.network.reset()
        self.counters = AgentCounters()

    def swap_router(self, router: Router) -> None:
        """Hot-swap between ticks (e.g. a fine-tuned router); its history carries over."""
        self._check_router(router)
        router.reset()
        self.router = router

    def _check_router(self, router: Router) -> None:
        """A learned router must see what it was trained on: the same history length and the
        router features of this bundle's local head."""
        layout = getattr(router, "layout", None)
        if layout is None:
            return
        if layout.history != self.cfg.history:
            raise ValueError(f"router {router.name} was trained on a history of "
                             f"{layout.history} actions, the agent keeps {self.cfg.history} "
                             f"(set router.history = {layout.history})")
        features = self.bundle.model("local_head").output("router_features").shape[-1]
        if layout.features != features:
            raise ValueError(f"router {router.name} takes {layout.features} router features, "
                             f"this bundle's local head makes {features}: it was trained with "
                             "another bundle")

    def observe(self, t: float, rgb: np.ndarray, goal: np.ndarray, scan: LaserScan | None
                ) -> RouterInput:
        """What the router sees this tick. Runs the local head on the frame (once: ``tick``
        on the same frame reuses it), so a learner can read the observation before it
        decides."""
        loc = self._local_outputs(t, rgb, goal)
        return RouterInput(t, loc.out["router_features"][0], self.history.array(), scan,
                           loc.out["action"][0], self.network.vector(), loc.out["embedding"],
                           loc.goal, self.stall.vector())

    def _local_outputs(self, t: float, rgb: np.ndarray, goal: np.ndarray) -> LocalOutputs:
        c = self._local
        if c is not None and c.t == t and c.frame is rgb:
            return c
        t0 = time.perf_counter()
        x = preprocess(rgb, self.bundle.preprocessing)
        g = np.asarray(goal, np.float32).reshape(1, 2)
        t1 = time.perf_counter()
        out = self.local.run({"image": x, "goal": g})
        t2 = time.perf_counter()
        self._local = LocalOutputs(t, rgb, x, g, out, {"preprocess": t1 - t0, "local": t2 - t1})
        return self._local

    def to_command(self, action: np.ndarray) -> Command:
        b = self.bundle
        return Command(float(np.clip(action[0], -1, 1)) * b.steering_max_rad,
                       float(np.clip(action[1], 0, 1)) * b.speed_max_mps)

    def tick(self, t: float, rgb: np.ndarray, goal: np.ndarray, scan: LaserScan | None,
             speed_mps: float) -> TickOutput:
        self.counters.ticks += 1
        timings: dict[str, float] = {}
        if self._waiting is not None:
            held = self._poll_blocking(t, scan, speed_mps, timings)
            if held is not None:
                return held
        ri = self.observe(t, rgb, goal, scan)
        loc = self._local
        t2 = time.perf_counter()
        a_local = ri.local_action
        use_cloud = self.cloud is not None and self.router.decide(ri)
        t3 = time.perf_counter()
        timings.update(loc.timings, router=t3 - t2)
        local_s = sum(loc.timings.values()) + t3 - t2 if self.cfg.measure_time else \
            NOMINAL_LOCAL_S
        if not use_cloud:
            return self._finish(a_local, "local", a_local, scan, speed_mps, timings, local_s,
                                request=False)
        payload = loc.out["embedding"] if self.cloud.payload == "embedding" else loc.x
        seq = self.cloud.request(t, payload, loc.goal, self.cfg.deadline_s)
        wait_for = self.cfg.blocking_timeout_s if self.cfg.mode == "sync" else \
            self.cfg.deadline_s
        action = self.cloud.reply(seq, 0.0, wait_for)
        timings["cloud"] = time.perf_counter() - t3
        measured = timings["cloud"] if self.cfg.measure_time else None
        booked = None if self.cfg.modelled_waits else measured
        if action is None and self.cfg.mode == "blocking":  # the wait is booked on arrival
            self._waiting = (seq, t, a_local)
            return self._hold(scan, speed_mps, timings, local_s, 0.0, request=True)
        if action is None:
            self.counters.fallbacks += 1
            wait = wait_for if booked is None else booked
            self.network.missed(wait)
            return self._finish(a_local, "fallback", a_local, scan, speed_mps, timings,
                                local_s + (wait if measured is None else measured),
                                request=True, wait_s=wait)
        rtt = self.cloud.latency(seq) or 0.0
        self.network.replied(rtt)
        wait = rtt if booked is None else booked
        return self._finish(action, "cloud", a_local, scan, speed_mps, timings,
                            local_s + (wait if measured is None else measured),
                            request=True, wait_s=wait)

    def _poll_blocking(self, t, scan, speed_mps, timings) -> TickOutput | None:
        seq, sent_t, a_local = self._waiting
        t0 = time.perf_counter()
        action = self.cloud.reply(seq, t - sent_t, 0.0)
        timings["cloud"] = time.perf_counter() - t0
        if action is not None:
            self._waiting = None
            rtt = self.cloud.latency(seq) or (t - sent_t)
            self.network.replied(rtt)
            return self._finish(action, "cloud", a_local, scan, speed_mps, timings, rtt,
                                request=False, new=False, wait_s=rtt)
        if t - sent_t >= self.cfg.blocking_timeout_s:
            self._waiting = None
            self.counters.fallbacks += 1
            self.network.missed(t - sent_t)
            return None  # give up on it: decide afresh this tick
        return self._hold(scan, speed_mps, timings, 0.0, 0.0, request=False)

    def _hold(self, scan, speed_mps, timings, decision_s, wait_s, request) -> TickOutput:
        """Keep executing the previous command while the blocking reply is on its way; the
        supervisor still watches. The whole wait is booked when the reply arrives."""
        self.counters.holds += 1
        prev = self._previous
        verdict = self._supervise(prev, scan, speed_mps, timings)
        cmd = Command(verdict.steering_rad, verdict.speed_mps) if verdict else prev
        return TickOutput(cmd, prev, "hold", request, request,
                          self.cloud.bytes_per_request if request else 0, decision_s, verdict,
                          np.zeros(2, np.float32), timings, wait_s)

    def _finish(self, action, source, a_local, scan, speed_mps, timings, decision_s, request,
                new: bool = True, wait_s: float = 0.0) -> TickOutput:
        cmd = self.to_command(action)
        self._previous = cmd
        from_cloud = source == "cloud"
        self.history.push(float(action[0]), float(action[1]), from_cloud)
        self.stall.push(float(a_local[1]))
        if from_cloud:
            self.counters.cloud += 1
        elif new:
            self.counters.local += 1
        verdict = self._supervise(cmd, scan, speed_mps, timings)
        final = Command(verdict.steering_rad, verdict.speed_mps) if verdict else cmd
        return TickOutput(final, cmd, source, new, request,
                          self.cloud.bytes_per_request if request else 0, decision_s, verdict,
                          a_local, timings, wait_s)

    def _supervise(self, cmd: Command, scan, speed_mps, timings) -> Verdict | None:
        if self.supervisor is None:
            return None
        t0 = time.perf_counter()
        v = self.supervisor.check(cmd.steering_rad, cmd.speed_mps, scan, speed_mps)
        timings["safety"] = time.perf_counter() - t0
        self.counters.interventions += v.intervened
        return v
