"""``python -m onboard reward-check``: how well the car's own reward matches the twin's truth.

Drives the twin (a twin profile, or ``--twin`` with its defaults) and computes, every tick, the
router's reward twice: from what the car senses (``onboard.learn.self_reward``: LiDAR contact, stuck,
odometry speed, its own pose against its route, its books) and from the twin's privileged state
(distance to the route, true speed, true collision). Both see the state after the tick's step.

- ``--episodes N`` normal episodes, the car's own agent driving (router and supervisor as the
  profile says): the per-step Pearson correlation of the two rewards.
- ``--collision-episodes C`` forced collisions: someone stands on the route ahead (the twin's
  ``pedestrian-ahead`` scenario) and a plain pursuit at ``--collision-speed`` drives into them
  (no supervisor, no policy: the check is of the reward, not of a driver).

Collisions are matched within one tick either way. ``--json`` prints ``{"corr",
"collision_recall", "collision_precision", "lag_ticks", "collisions", "episodes"}``; lag_ticks
is the largest delay of a detection after its collision (negative: detected early).
"""

from __future__ import annotations

import argparse
import json
import math
import sys

import numpy as np

from firmware_bridge.geometry import pure_pursuit

MATCH_TICKS = 1


def pursuit(goal: np.ndarray, wheelbase_m: float, steering_max: float) -> float:
    """Pure pursuit on the goal vector (the car frame): the arc through the goal point."""
    d2 = float(goal[0] ** 2 + goal[1] ** 2)
    if d2 < 1e-6:
        return 0.0
    return float(np.clip(pure_pursuit(goal, math.sqrt(d2), wheelbase_m), -steering_max,
                         steering_max))


class PursuitDriver:
    """The forced collisions' driver: pure pursuit on the goal at a fixed speed, straight to
    the vehicle (no agent, no supervisor), booked as local decisions."""

    def __init__(self, vehicle, ports, energy, wheelbase_m: float, steering_max: float,
                 speed_mps: float) -> None:
        from onboard.score.metrics import DecisionBook

        self.vehicle, self.ports, self.energy = vehicle, ports, energy
        self.wheelbase_m, self.steering_max, self.speed_mps = wheelbase_m, steering_max, speed_mps
        self.payload_bytes = 0
        self.book = DecisionBook(energy)
        self.energy_J = 0.0  # what the last tick cost

    def reset(self, seed: int) -> None:
        from onboard.score.metrics import DecisionBook

        self.book = DecisionBook(self.energy)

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
        self._flagged_at = -10

    def add(self, k: int, sensors, commanded, energy_J: float) -> None:
        from onboard.learn.reward import step_reward

        steer = commanded.steering_rad / self.steering_max
        mine, ev = self.sr.step(sensors.t, sensors.odom.pose, sensors.scan,
                                sensors.odom.speed_mps, commanded.speed_mps, steer, energy_J)
        hit = sensors.done and sensors.reason == "collision"
        truth = step_reward("paper", sensors.progress.deviation_m, sensors.truth.speed_mps,
                            energy_J, self.max_step_J, steer, commanded.speed_mps, hit)
        self.onboard.append(mine.reward)
        self.privileged.append(truth.reward)
        self.terms.append((mine, truth, ev))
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
    plan = [(r, s, None) for r, s in episode_plan(routes, args.episodes, args.seed)]
    plan += [(r, s, "pedestrian-ahead")
             for r, s in episode_plan(routes, args.collision_episodes, args.seed + 5000)]
    drive, push = LoopDriver(loop), PursuitDriver(loop.vehicle, ports, parts.energy,
                                                  profile.car.wheelbase_m, steer_max,
                                                  args.collision_speed)
    for i, (route, seed, scenario) in enumerate(plan):
        sr = SelfReward(Polyline(np.asarray(welcome.waypoints[route])), max_step_J,
                        profile.car)
        pair = RewardPair(sr, max_step_J, steer_max)
        driver = drive if scenario is None else push
        o = run_episode(ports, driver, route, seed, args.pedestrians, scenario,
                    on_step=lambda ep, d=driver, p=pair: p.add(ep.k, ep.sensors,
                                                               ep.decision.command, d.energy_J))
        pairs.append(pair)
        if not args.json:
            print(f"[reward-check] {i + 1}/{len(plan)} {route} {scenario or 'drive'}: "
                  f"{o.reason}", file=sys.stderr, flush=True)
    normal = pairs[:args.episodes]
    a = np.concatenate([p.onboard for p in normal]) if normal else np.zeros(0)
    b = np.concatenate([p.privileged for p in normal]) if normal else np.zeros(0)
    corr = float(np.corrcoef(a, b)[0, 1]) if len(a) > 2 and a.std() > 0 and b.std() > 0 \
        else float("nan")
    tp = good = n_true = n_det = 0
    lags: list[int] = []
    for p in pairs:
        t, g, lg = match(p.detected, p.truth)
        tp, good, n_true, n_det = tp + t, good + g, n_true + len(p.truth), n_det + len(p.detected)
        lags += lg
    run_check.pairs = pairs  # for a closer look (tests, debugging)
    return {"corr": round(corr, 4),
            "collision_recall": round(tp / n_true, 4) if n_true else None,
            "collision_precision": round(good / n_det, 4) if n_det else None,
            "lag_ticks": max(lags) if lags else None, "collisions": n_true,
            "episodes": len(pairs), "steps": int(len(a))}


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
        print(f"per-step correlation {result['corr']} over {result['steps']} steps; collisions "
              f"{result['collisions']}: recall {result['collision_recall']}, precision "
              f"{result['collision_precision']}, lag {result['lag_ticks']} ticks")
    return 0


def register(sub) -> None:
    from onboard.drive import add_twin_args
    from onboard.twin.protocol import DENSITIES

    p = sub.add_parser("reward-check", help="compare the car's own reward with the twin's truth",
                       description=__doc__.split("\n\n")[0])
    add_twin_args(p)
    p.add_argument("--episodes", type=int, default=6, help="normal episodes (agent driving)")
    p.add_argument("--collision-episodes", type=int, default=20,
                   help="forced-collision episodes (someone standing ahead, pursuit driving)")
    p.add_argument("--collision-speed", type=float, default=1.0, metavar="MPS")
    p.add_argument("--density", choices=list(DENSITIES), default=None,
                   help="pedestrians per episode by the paper's densities (default: the twin's)")
    p.add_argument("--pedestrians", type=int, default=None, help="an explicit count instead")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--no-supervisor", action="store_true",
                   help="normal episodes without the safety supervisor")
    p.add_argument("--json", action="store_true")
    p.set_defaults(func=cmd_check)
