"""The privileged expert that drives the twin for data collection (PAPER.md, Scenarios).

Pure pursuit along the route, with speed limited in tight curves, a slower pace near people and
a halt while a pedestrian stands in the car's swept corridor ahead. It reads ground truth (pose,
pedestrian positions) and so exists only in the twin.

The halt rule looks only at where people *are* (with a wide margin), not where their true
velocities will take them, and only at people inside the camera's field of view: a policy
imitating the expert sees one camera frame, and a rule it cannot see in that frame teaches it
nothing but a blurred average (docs/models.md). People never walk into the car
(sim/pedestrians.py), so what the camera cannot see cannot hit it.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from firmware_bridge.geometry import curvature, pure_pursuit
from onboard.loop.safety import swept_path
from onboard.score.metrics import NOMINAL_LOCAL_S, Decision
from sim.config import CameraConfig
from sim.geometry import to_frame
from sim.types import Command, Observation
from sim.world import TwinWorld


@dataclass
class ExpertParams:
    lookahead_m: float = 0.9
    lookahead_gain_s: float = 0.35
    lateral_accel_mps2: float = 2.0
    stop_distance_m: float = 1.8  # length of the corridor checked ahead of the front bumper
    corridor_margin_m: float = 0.45  # beyond body half-width + pedestrian radius
    caution_distance_m: float = 4.0
    caution_lateral_m: float = 1.2  # someone this close to the path ahead -> caution speed
    caution_speed_mps: float = 1.0
    clear_ticks: int = 1


class Expert:
    name = "expert"
    payload_bytes = 0

    def __init__(self, params: ExpertParams | None = None) -> None:
        self.params = params or ExpertParams()
        self.world: TwinWorld | None = None

    def reset(self, world: TwinWorld) -> None:
        self.world = world
        self._clear_for = self.params.clear_ticks

    @property
    def blocked(self) -> bool:
        """True while the expert is halted (or still waiting out its clear ticks) for a
        pedestrian: the paper's pedestrian flag for the data."""
        return self._clear_for < self.params.clear_ticks

    def act(self, obs: Observation) -> Decision:
        steer = self.steering(obs)
        speed = self.speed(obs, steer)
        return Decision(Command(steer, speed), decision_s=NOMINAL_LOCAL_S)

    def steering(self, obs: Observation) -> float:
        w, pr = self.world, self.params
        pose = obs.truth.pose
        ld = pr.lookahead_m + pr.lookahead_gain_s * max(obs.truth.speed_mps, 0.0)
        s = w.line.project(np.array([pose.x, pose.y]), w.tracker.s).s
        target = to_frame(w.line.point_at(s + ld)[None], pose.x, pose.y, pose.yaw)[0]
        lmax = w.cfg.car.max_steering_rad
        return float(np.clip(pure_pursuit(target, ld, w.cfg.car.wheelbase_m), -lmax, lmax))

    def speed(self, obs: Observation, steer: float) -> float:
        w, pr = self.world, self.params
        vmax = w.cfg.car.max_speed_mps
        kappa = abs(curvature(steer, w.cfg.car.wheelbase_m))
        v = min(vmax, np.sqrt(pr.lateral_accel_mps2 / kappa)) if kappa > 1e-6 else vmax
        blocked, near = self.pedestrian_threat(obs, steer)
        self._clear_for = 0 if blocked else self._clear_for + 1
        if self._clear_for < pr.clear_ticks:
            return 0.0
        return min(v, pr.caution_speed_mps) if near else v

    def pedestrian_threat(self, obs: Observation, steer: float) -> tuple[bool, bool]:
        """(someone is in the stopping corridor, someone is close to the path ahead)."""
        w, pr = self.world, self.params
        crowd = w.crowd
        if crowd is None or crowd.n == 0:
            return False, False
        pose = obs.truth.pose
        car = w.cfg.car
        local = to_frame(crowd.positions(), pose.x, pose.y, pose.yaw)
        local = local[in_view(local, w.cfg.camera)]
        if len(local) == 0:
            return False, False
        path = swept_path(steer, car.wheelbase_m, car.footprint_x[1] + pr.caution_distance_m)
        d = np.hypot(local[:, None, 0] - path[None, :, 0], local[:, None, 1] - path[None, :, 1])
        half = car.footprint_half_width_m + crowd.radius + pr.corridor_margin_m
        reach = path[:, 2] <= car.footprint_x[1] + pr.stop_distance_m
        blocked = bool((d[:, reach] < half).any())
        near = bool((d < pr.caution_lateral_m).any())
        return blocked, near


def in_view(points: np.ndarray, camera: CameraConfig) -> np.ndarray:
    """Which car-frame points lie inside the camera's horizontal field of view."""
    m = camera.mount
    rel = to_frame(points, m.x, m.y, m.yaw)
    half = np.arctan(np.tan(np.radians(camera.fov_deg) / 2) * camera.width / camera.height)
    return (rel[:, 0] > 0) & (np.abs(np.arctan2(rel[:, 1], rel[:, 0])) < half)

