"""Synthetic car drives recorded with the car's own recorder (onboard.telemetry.Recorder).

A bicycle-model car driven by commands issued at 20 Hz; each command reaches the wheels
``lag_s`` after it is recorded (steering at once, speed through a first-order response), so the
recording holds a known command lag. Each tick records what ``onboard drive`` records
(onboard.loop.control.record_tick): the camera frame, the scan, the pose and the command, all stamped
with the tick's time; optionally the route goal (``/route``) and the vehicle's state
(``/vehicle``: armed, estop).
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from onboard.telemetry import Recorder
from onboard.types import LaserScan, Pose2D

TICK_S = 0.05
SIM_DT_S = 0.005
WHEELBASE_M = 0.325  # CarGeometry's default, the profile's [car] unless changed
CAPTURE = (160, 120)


@dataclass
class DriveSpec:
    seconds: float = 60.0
    lag_s: float = 0.1
    speed_tau_s: float = 0.2
    seed: int = 0
    t0: float = 1000.0
    stop: tuple[float, float] | None = (20.0, 24.0)  # commanded standstill (s from start)
    estop: tuple[float, float] | None = None
    disarmed: tuple[float, float] | None = None
    goals: bool = True  # record /route goals
    camera: bool = True
    pose: bool = True
    commands: bool = True
    image_size: tuple[int, int] = CAPTURE
    truth: dict = field(default_factory=dict)  # filled: executed command per tick


def command_plan(spec: DriveSpec, rng: np.random.Generator) -> np.ndarray:
    """(ticks, 2) steering_rad, speed_mps: smooth steering, speed levels held 1-3 s."""
    n = int(round(spec.seconds / TICK_S))
    t = np.arange(n) * TICK_S
    steer = np.zeros(n)
    for _ in range(4):
        f, ph = rng.uniform(0.1, 0.6), rng.uniform(0, 2 * math.pi)
        steer += rng.uniform(0.05, 0.12) * np.sin(2 * math.pi * f * t + ph)
    speed = np.zeros(n)
    k = 0
    while k < n:
        hold = int(rng.uniform(1.0, 3.0) / TICK_S)
        speed[k:k + hold] = rng.uniform(0.3, 1.3)
        k += hold
    if spec.stop is not None:
        speed[(t >= spec.stop[0]) & (t < spec.stop[1])] = 0.0
    return np.column_stack([np.clip(steer, -0.4, 0.4), speed])


def frame(x: float, y: float, yaw: float, size: tuple[int, int]) -> np.ndarray:
    """An RGB frame that changes with the pose (stripes that move as the car turns and goes)."""
    w, h = size
    u = np.arange(w)[None, :] + 40.0 * yaw
    v = np.arange(h)[:, None] + 10.0 * (x + y)
    img = np.empty((h, w, 3), np.uint8)
    img[..., 0] = (127 + 100 * np.sin(u / 9.0)).astype(np.uint8)
    img[..., 1] = (127 + 100 * np.sin(v / 7.0)).astype(np.uint8)[:, :1].repeat(w, 1)
    img[..., 2] = ((u + v) % 255).astype(np.uint8)
    return img


def record_drive(path: Path, spec: DriveSpec) -> DriveSpec:
    """Simulate and record one drive; ``spec.truth`` gets the executed commands per tick."""
    rng = np.random.default_rng(spec.seed)
    plan = command_plan(spec, rng)
    lag_ticks = spec.lag_s / TICK_S
    x = y = yaw = v = 0.0
    executed = []
    per_tick = int(round(TICK_S / SIM_DT_S))
    alpha = 1.0 - math.exp(-SIM_DT_S / spec.speed_tau_s) if spec.speed_tau_s > 0 else 1.0
    with Recorder(path, queue_size=1 << 20, jpeg_quality=90) as rec:
        for k in range(len(plan)):
            t = spec.t0 + k * TICK_S
            rel = k * TICK_S
            # what the wheels get during this tick: the command recorded lag_s earlier
            if spec.pose:
                rec.pose(t, Pose2D(t, x, y, yaw))
            if spec.camera:
                rec.image(t, frame(x, y, yaw, spec.image_size))
            rec.scan(t, LaserScan(t, -math.pi, 2 * math.pi / 36, 0.1, 8.0,
                                  np.full(36, 3.0, np.float32)))
            if spec.commands:
                rec.scalars("/actions", t, {"steering_rad": float(plan[k, 0]),
                                            "speed_mps": float(plan[k, 1]), "source": "test"})
            if spec.goals:
                rec.scalars("/route", t, {"goal_x": 2.0, "goal_y": float(plan[k, 0])})
            for name, span in (("estop", spec.estop), ("disarmed", spec.disarmed)):
                edges = None if span is None else [int(round(e / TICK_S)) for e in span]
                if edges is not None and k in edges:
                    on = k == edges[0]
                    rec.scalars("/vehicle", t, {"armed": not (on and name == "disarmed"),
                                                "estop": on and name == "estop"})
            for s in range(per_tick):
                ts = rel + s * SIM_DT_S
                j = math.floor((ts - spec.lag_s) / TICK_S + 1e-9)
                steer, target = (plan[j] if j >= 0 else (0.0, 0.0))
                v += alpha * (target - v)
                yaw += v * math.tan(steer) / WHEELBASE_M * SIM_DT_S
                x += v * math.cos(yaw) * SIM_DT_S
                y += v * math.sin(yaw) * SIM_DT_S
            j = math.floor((rel - spec.lag_s) / TICK_S + 1e-9)
            executed.append(plan[j] if j >= 0 else (np.nan, np.nan))
    spec.truth = {"t": spec.t0 + np.arange(len(plan)) * TICK_S, "executed": np.array(executed),
                  "plan": plan, "lag_ticks": lag_ticks}
    return spec
