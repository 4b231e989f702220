"""``python -m onboard reward-check``: how well the car's own reward matches the twin's truth.

Drives the twin (a twin profile, or ``--twin`` with its defaults) and computes, every tick, the
router's reward twice: from what the car senses (``onboard.learn.self_reward``: LiDAR contact, stuck,
odometry speed, its own pose against its route, its books) and from the twin's privileged state
(distance to the route, true speed, true collision). Both see the state after the tick's step.

- ``--episodes N`` normal episodes, the car's own agent driving (router and supervisor as the
  profile says): the per-step Pearson correlation of the two rewards (``corr``), and of their
  navigation terms alone (``corr_navigation``, ``onboard.learn.reward.navigation_reward``: the
  energy and action terms are the same numbers on both sides and would flatter ``corr``).
- Forced episodes (sim/scenarios.py), a plain pursuit driving at ``--collision-speed`` (drawn
  per episode from 0.5-1.5 m/s unless given; no supervisor, no policy: the check is of the
  reward, not of a driver), until the twin has counted ``--collisions`` collisions (someone
  standing on the route, ``pedestrian-ahead``, or crossing it at 30-150 degrees,
  ``pedestrian-crossing``) and ``--near-misses`` near misses (``near-miss``: someone brushing
  past within 0.2 m). A forced episode ends at its collision or once the car is past the
  scenario's zone (the twin's progress: a stopping rule of the check, not a reward input).

The truth is the twin's: a collision is its collision; a near miss is a run of ticks in which
someone was within ``NEAR_MISS_M`` of the car's body without touching it, not ending in a
collision. Detections (contact or stuck; one that goes on counts once) match a collision within
``MATCH_TICKS`` either way. Recall is over the collisions; precision is over every detection,
so one during a near miss (or anywhere without a collision) counts against it. ``--json``
prints ``{"corr", "corr_navigation", "collision_recall", "collision_precision", "lag_ticks",
"collisions", "near_misses", "near_miss_alarms", "episodes", "steps"}``; lag_ticks is the
largest delay of a detection after its collision (negative: detected early), near_miss_alarms
the near misses during which a detection began.
"""

from __future__ import annotations

import argparse
import itertools
import json
import math
import sys
import threading
from collections.abc import Callable, Iterator

import numpy as np

from firmware_bridge.geometry import pure_pursuit

MATCH_TICKS = 1
NEAR_MISS_M = 0.2  # someone this close to the car's body, not touching it: a near miss
COLLISION_SCENARIOS = ("pedestrian-ahead", "pedestrian-crossing")
COLLISION_SPEEDS_MPS = (0.5, 1.5)  # a forced episode's pursuit speed, unless --collision-speed
FORCED_SEED = 5000  # forced episode i has seed --seed + FORCED_SEED + i


def pursuit(goal: np.ndarray, wheelbase_m: float, steering_max: float) -> float:
    """Pure pursuit on the goal vector (the car frame): the arc through the goal point."""
    d2 = float(goal[0] ** 2 + goal[1] ** 2)
    if d2 < 1e-6:
        return 0.0
    return float(np.clip(pure_pursuit(goal, math.sqrt(d2), wheelbase_m), -steering_max,
                         steering_max))


class PursuitDriver:
    """The forced collisions' driver: pure pursuit on the goal at a fixed speed, straight to
    the vehicle (no agent, no supervisor), booked as local decisions; its speed is drawn per
    episode (``speed_of``)."""

    def __init__(self, vehicle, ports, energy, wheelbase_m: float, steering_max: float,
                 speed_of: Callable[[int], float]) -> None:
        from onboard.score.metrics import DecisionBook

        self.vehicle, self.ports, self.energy = vehicle, ports, energy
        self.wheelbase_m, self.steering_max = wheelbase_m, steering_max
        self.speed_of = speed_of  # an episode's seed -> its speed
        self.speed_mps = 0.0
        self.payload_bytes = 0
        self.book = DecisionBook(energy)
        self.energy_J = 0.0  # what the last tick cost

    def reset(self, seed: int) -> None:
        from onboard.score.metrics import DecisionBook

        self.book = DecisionBook(self.energy)
        self.speed_mps = self.speed_of(seed)

    def act(self, k: int, now: float):
        from onboard.score.metrics import Decision
        from onboard.types import Command

        steer = pursuit(self.ports.sensors.goal, self.wheelbase_m, self.steering_max)
        self.vehicle.command(steer, self.speed_mps)
        sp = self.vehicle.limited(steer, self.speed_mps)
        self.vehicle.wait_sent(0.1)
        d = Decision(Command(sp.steering_rad, sp.speed_mps))
        self.energy_J = self.book.add(d)
        return d


class RewardPair:
    """Both rewards of an episode, tick by tick, and the collision events of each."""

    def __init__(self, self_reward, max_step_J: float, steering_max: float) -> None:
        self.sr, self.max_step_J, self.steering_max = self_reward, max_step_J, steering_max
        self.onboard: list[float] = []
        self.privileged: list[float] = []
        self.detected: list[int] = []  # ticks where a detection began
        self.truth: list[int] = []
        self.terms: list = []  # (onboard terms, privileged terms, evidence) per tick
        self.onboard_nav: list[float] = []  # navigation_reward of each side, per tick
        self.privileged_nav: list[float] = []
        self.clearance: list[float] = []  # the twin's gap from the car's body to anyone
        self._flagged_at = -10

    def add(self, k: int, sensors, commanded, energy_J: float) -> None:
        from onboard.learn.reward import navigation_reward, step_reward

        steer = commanded.steering_rad / self.steering_max
        mine, ev = self.sr.step(sensors.t, sensors.odom.pose, sensors.scan,
                                sensors.odom.speed_mps, commanded.speed_mps, steer, energy_J)
        hit = sensors.done and sensors.reason == "collision"
        truth = step_reward("paper", sensors.progress.deviation_m, sensors.truth.speed_mps,
                            energy_J, self.max_step_J, steer, commanded.speed_mps, hit)
        self.onboard.append(mine.reward)
        self.privileged.append(truth.reward)
        self.terms.append((mine, truth, ev))
        self.onboard_nav.append(navigation_reward(mine))
        self.privileged_nav.append(navigation_reward(truth))
        self.clearance.append(sensors.progress.clearance_m)
        if ev["contact"] or ev["stuck"]:
            if self._flagged_at != k - 1:  # a new event (one that goes on is counted once)
                self.detected.append(k)
            self._flagged_at = k
        if hit:
            self.truth.append(k)


def match(detected: list[int], truth: list[int]) -> tuple[int, int, list[int]]:
    """(true positives among the collisions, detections that match one, their lags)."""
    lags, tp = [], 0
    for t in truth:
        near = [d - t for d in detected if abs(d - t) <= MATCH_TICKS]
        if near:
            tp += 1
            lags.append(min(near, key=abs))
    good = sum(any(abs(d - t) <= MATCH_TICKS for t in truth) for d in detected)
    return tp, good, lags


def near_miss_events(clearance: list[float], collisions: list[int]) -> list[tuple[int, int]]:
    """(first, last) tick of each run in which someone was within ``NEAR_MISS_M`` of the car's
    body without touching it, leaving out a run that ends in a collision (that approach is the
    collision's). ``clearance[i]`` is tick i + 1's, as ``RewardPair`` counts ticks."""
    runs, start = [], None
    for k, gap in enumerate(clearance, 1):
        close = 0 < gap < NEAR_MISS_M
        if close and start is None:
            start = k
        elif not close and start is not None:
            runs.append((start, k - 1))
            start = None
    if start is not None:
        runs.append((start, len(clearance)))
    return [(a, b) for a, b in runs
            if not any(a - MATCH_TICKS <= t <= b + MATCH_TICKS for t in collisions)]


def alarmed(events: list[tuple[int, int]], detected: list[int]) -> int:
    """How many of ``events`` (first, last tick) had a detection begin during them."""
    return sum(any(a - MATCH_TICKS <= d <= b + MATCH_TICKS for d in detected) for a, b in events)


def pearson(a: np.ndarray, b: np.ndarray) -> float:
    """Pearson's r, NaN where it is undefined (too few steps, a constant side)."""
    if len(a) <= 2 or a.std() == 0 or b.std() == 0:
        return float("nan")
    return float(np.corrcoef(a, b)[0, 1])


def rounded(x: float) -> float | None:
    """4 decimals; None for NaN (JSON has no NaN: a check without normal episodes)."""
    return None if math.isnan(x) else round(x, 4)


def score(pairs: list[RewardPair], normal: int) -> dict:
    """The figures of a check: correlations over the first ``normal`` pairs (the agent's
    episodes), collision recall and precision and near misses over all of them."""
    def joined(name: str) -> np.ndarray:
        rows = [getattr(p, name) for p in pairs[:normal]]
        return np.concatenate(rows) if rows else np.zeros(0)

    tp = good = n_true = n_det = near = alarms = 0
    lags: list[int] = []
    for p in pairs:
        t, g, lg = match(p.detected, p.truth)
        tp, good, n_true, n_det = tp + t, good + g, n_true + len(p.truth), n_det + len(p.detected)
        lags += lg
        events = near_miss_events(p.clearance, p.truth)
        near, alarms = near + len(events), alarms + alarmed(events, p.detected)
    return {"corr": rounded(pearson(joined("onboard"), joined("privileged"))),
            "corr_navigation": rounded(pearson(joined("onboard_nav"), joined("privileged_nav"))),
            "collision_recall": round(tp / n_true, 4) if n_true else None,
            "collision_precision": round(good / n_det, 4) if n_det else None,
            "lag_ticks": max(lags) if lags else None, "collisions": n_true,
            "near_misses": near, "near_miss_alarms": alarms, "episodes": len(pairs),
            "steps": int(len(joined("onboard")))}


def forced_plan(routes: list[str], args, tally) -> Iterator[tuple[str, int, str]]:
    """Forced episodes (route, seed, scenario) until ``tally()`` (the twin's collisions and
    near misses so far) reaches ``--collisions`` and ``--near-misses``, alternating the
    collision scenarios, at most ``--max-forced`` of them."""
    for i in range(args.max_forced):
        collisions, near = tally()
        wanted = ([COLLISION_SCENARIOS[(i // 2) % 2]] if collisions < args.collisions else []) + (
            ["near-miss"] if near < args.near_misses else [])
        if not wanted:
            return
        yield routes[i % len(routes)], args.seed + FORCED_SEED + i, wanted[i % len(wanted)]


def forced_speed(args, seed: int) -> float:
    """A forced episode's pursuit speed: ``--collision-speed``, or drawn from its seed."""
    if args.collision_speed is not None:
        return float(args.collision_speed)
    return float(np.random.default_rng([seed, 98]).uniform(*COLLISION_SPEEDS_MPS))


def forced_over(scenario: str | None, sensors) -> bool:
    """A forced episode is over once the car is past every scenario's person."""
    from onboard.twin.protocol import SCENARIO_ZONE_M

    return scenario is not None and sensors.progress.progress_m > SCENARIO_ZONE_M


def run_check(parts, ports, args) -> dict:
    from onboard.learn.reward import energy_cap_J
    from onboard.learn.self_reward import SelfReward
    from onboard.loop.episodes import LoopDriver, episode_plan, run_episode
    from onboard.loop.route import Polyline

    profile, agent = parts.profile, parts.agent
    welcome = ports.link.welcome
    steer_max = agent.bundle.steering_max_rad
    cloud_bytes = agent.cloud.bytes_per_request if agent.cloud else 1160
    max_step_J = energy_cap_J(parts.energy, cloud_bytes, welcome.period_s)
    loop = parts.loop(ports)
    pairs: list[RewardPair] = []
    routes = list(welcome.routes)
    normal = [(r, s, None) for r, s in episode_plan(routes, args.episodes, args.seed)]

    def tally() -> tuple[int, int]:
        return (sum(len(p.truth) for p in pairs),
                sum(len(near_miss_events(p.clearance, p.truth)) for p in pairs))

    plan = itertools.chain(normal, forced_plan(routes, args, tally))
    drive = LoopDriver(loop)
    push = PursuitDriver(loop.vehicle, ports, parts.energy, profile.car.wheelbase_m, steer_max,
                         lambda seed: forced_speed(args, seed))
    for i, (route, seed, scenario) in enumerate(plan):
        sr = SelfReward(Polyline(np.asarray(welcome.waypoints[route])), max_step_J,
                        profile.car)
        pair = RewardPair(sr, max_step_J, steer_max)
        driver = drive if scenario is None else push
        over = threading.Event()  # a forced episode ends once its event has happened

        def on_step(ep, d=driver, p=pair, scenario=scenario, over=over) -> None:
            p.add(ep.k, ep.sensors, ep.decision.command, d.energy_J)
            if forced_over(scenario, ep.sensors):
                over.set()

        o = run_episode(ports, driver, route, seed, args.pedestrians, scenario,
                        on_step=on_step, stop=over)
        pairs.append(pair)
        collisions, near = tally()
        print(f"[reward-check] {i + 1} {route} {scenario or 'drive'}: {o.reason}; "
              f"collisions {collisions}/{args.collisions}, near misses "
              f"{near}/{args.near_misses}", file=sys.stderr, flush=True)
    run_check.pairs = pairs  # for a closer look (tests, debugging)
    result = score(pairs, args.episodes)
    if result["collisions"] < args.collisions or result["near_misses"] < args.near_misses:
        print(f"[reward-check] warning: at most {args.max_forced} forced episodes gave "
              f"{result['collisions']} collisions and {result['near_misses']} near misses, "
              f"fewer than asked", file=sys.stderr)
    return result


def cmd_check(args: argparse.Namespace) -> int:
    from onboard.assemble import assemble
    from onboard.drive import twin_run_profile
    from onboard.twin.protocol import DENSITIES

    if args.pedestrians is None and args.density is not None:
        args.pedestrians = DENSITIES[args.density]
    profile = twin_run_profile(args, {"safety.enabled": False} if args.no_supervisor else {})
    if not profile.is_twin or not profile.twin.lockstep:
        raise ValueError("reward-check needs the twin in lockstep (its truth is the reference): "
                         "give --twin or a lockstep twin profile")
    parts = assemble(profile)
    ports = parts.open_ports()
    try:
        parts.vehicle.connect()
        parts.vehicle.arm()
        result = run_check(parts, ports, args)
    finally:
        parts.vehicle.close()
        ports.close()
    if args.json:
        print(json.dumps(result))
    else:
        print(f"per-step correlation {result['corr']} (navigation terms "
              f"{result['corr_navigation']}) over {result['steps']} steps; collisions "
              f"{result['collisions']}, near misses {result['near_misses']}: recall "
              f"{result['collision_recall']}, precision {result['collision_precision']}, lag "
              f"{result['lag_ticks']} ticks, near misses alarmed {result['near_miss_alarms']}")
    return 0


def register(sub) -> None:
    from onboard.drive import add_twin_args
    from onboard.twin.protocol import DENSITIES

    p = sub.add_parser("reward-check", help="compare the car's own reward with the twin's truth",
                       description=__doc__.split("\n\n")[0])
    add_twin_args(p)
    p.add_argument("--episodes", type=int, default=6, help="normal episodes (agent driving)")
    p.add_argument("--collisions", type=int, default=50,
                   help="forced episodes until the twin has counted this many collisions")
    p.add_argument("--near-misses", type=int, default=50,
                   help="... and this many near misses (someone within 0.2 m, no contact)")
    p.add_argument("--max-forced", type=int, default=300,
                   help="at most this many forced episodes")
    p.add_argument("--collision-speed", type=float, default=None, metavar="MPS",
                   help="the forced episodes' pursuit speed (default: drawn from 0.5-1.5 m/s)")
    p.add_argument("--density", choices=list(DENSITIES), default=None,
                   help="pedestrians per episode by the paper's densities (default: the twin's)")
    p.add_argument("--pedestrians", type=int, default=None, help="an explicit count instead")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--no-supervisor", action="store_true",
                   help="normal episodes without the safety supervisor")
    p.add_argument("--json", action="store_true")
    p.set_defaults(func=cmd_check)
