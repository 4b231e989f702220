"""Pedestrians along the route: crossing it, walking along it, standing beside it.

Each pedestrian walks back and forth between two points A and B (crossers across the route,
walkers along it), pausing at the ends; standing ones have A == B. Motion is vectorised numpy on
kinematic state, so a tick costs the same few array operations for 5 or 70 people.

People walk around a car that has stopped, and never step into a car, moving or not: they wait
rather than walk into it (as people do), but they do not get out of the way of a car driving at
them. So every collision is the car driving into someone, which is what its forward camera can
see coming; with people walking blindly into a moving car's sides, most collisions at High came
from outside the camera's view, and neither a camera policy nor the expert restricted to that
view could avoid them (docs/models.md).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from sim.config import PedestrianConfig
from sim.geometry import Box2D, Polyline, box_circle_distance, box_push_out

CROSSING, ALONG, STANDING = 0, 1, 2
STOPPED_CAR_MPS = 0.3
AVOID_RADIUS_M = 1.1
PASS_M = 1.0  # how wide of a stopped car's centre people pass
YIELD_GAP_M = 0.2  # people stop rather than walk closer than this to the car's body


@dataclass
class Crowd:
    """State of all pedestrians; arrays of length n."""

    kind: np.ndarray  # int
    a: np.ndarray  # (n, 2) path start
    b: np.ndarray  # (n, 2) path end
    speed: np.ndarray
    wait: np.ndarray  # pause at each end, s
    u: np.ndarray  # progress along A->B in metres
    direction: np.ndarray  # +1 towards B, -1 towards A
    timer: np.ndarray  # remaining pause (or initial delay), s
    offset: np.ndarray  # (n, 2) side-step displacement from avoiding a stopped car
    radius: float
    avoid_stopped_car: bool = True  # PedestrianConfig.avoid_stopped_car
    # per person (None: everyone the crowd's rule): how close they walk up to the car before
    # they wait (YIELD_GAP_M), and the gap they keep from its body as it goes by (0: none).
    # A scenario's brushers walk on (yield 0) and keep a few centimetres (sim/scenarios.py).
    yield_gap: np.ndarray | None = None
    clearance: np.ndarray | None = None

    @property
    def n(self) -> int:
        return len(self.kind)

    @property
    def path_len(self) -> np.ndarray:
        return np.hypot(*(self.b - self.a).T)

    @property
    def unit(self) -> np.ndarray:
        d = self.b - self.a
        length = np.maximum(self.path_len, 1e-9)[:, None]
        return np.where(length > 1e-6, d / length, 0.0)

    def positions(self, unit: np.ndarray | None = None) -> np.ndarray:
        """Where everyone stands (``unit``: this crowd's ``unit``, when the caller has it)."""
        unit = self.unit if unit is None else unit
        return self.a + unit * self.u[:, None] + self.offset

    def headings(self, unit: np.ndarray | None = None) -> np.ndarray:
        u = (self.unit if unit is None else unit) * self.direction[:, None]
        return np.arctan2(u[:, 1], u[:, 0])

    def pose(self) -> tuple[np.ndarray, np.ndarray]:
        """``positions()`` and ``headings()`` with the path directions computed once."""
        unit = self.unit
        return self.positions(unit), self.headings(unit)

    def step(self, dt: float, car: Box2D, car_speed: float) -> None:
        """Advance everyone by ``dt``; ``car`` is the car's body footprint."""
        if self.n == 0:
            return
        car_xy = np.array([car.x, car.y])
        unit = self.unit  # a and b do not change within a step
        waiting = self.timer > 0
        self.timer = np.where(waiting, self.timer - dt, self.timer)
        moving = ~waiting & (self.kind != STANDING)
        advance = self.speed * dt * moving
        if self.avoid_stopped_car and abs(car_speed) < STOPPED_CAR_MPS:
            advance = self._avoid_stopped_car(dt, car_xy, advance, unit)
        advance = self._wait_for_car(car, advance, unit)
        self.u = self.u + self.direction * advance
        length = self.path_len
        at_end = moving & (((self.direction > 0) & (self.u >= length))
                           | ((self.direction < 0) & (self.u <= 0)))
        self.u = np.clip(self.u, 0.0, length)
        self.direction = np.where(at_end, -self.direction, self.direction)
        self.timer = np.where(at_end, self.wait, self.timer)
        far = np.hypot(*(self.positions(unit) - car_xy).T) > 2 * AVOID_RADIUS_M
        decay = np.where(far, np.exp(-dt / 3.0), 1.0)[:, None]
        self.offset = self.offset * decay
        if self.clearance is not None:
            self._keep_clear(car, unit)

    def _avoid_stopped_car(self, dt: float, car_xy: np.ndarray, advance: np.ndarray,
                           unit: np.ndarray) -> np.ndarray:
        """Walk around a stopped car: anyone whose line would pass within ``PASS_M`` of its
        centre side-steps away from that line while still walking on."""
        rel = car_xy - self.positions(unit)  # from each pedestrian to the car
        walk = unit * self.direction[:, None]
        ahead = np.einsum("ij,ij->i", walk, rel)
        miss = walk[:, 0] * rel[:, 1] - walk[:, 1] * rel[:, 0]  # signed distance of car to line
        near = (np.hypot(*rel.T) < AVOID_RADIUS_M + PASS_M) & (ahead > 0) & (np.abs(miss) < PASS_M)
        near &= advance > 0
        if near.any():
            away = -np.where(miss >= 0, 1.0, -1.0)  # step to the side the car is not on
            perp = np.stack([-walk[:, 1], walk[:, 0]], 1)
            self.offset = self.offset + (self.speed * dt * near * away)[:, None] * perp
        return advance

    def _wait_for_car(self, car: Box2D, advance: np.ndarray, unit: np.ndarray) -> np.ndarray:
        """Hold still anyone whose step would take them closer than ``YIELD_GAP_M`` to the
        car's body (a side-step around a stopped car still goes on)."""
        now = self.positions(unit)
        step = unit * (self.direction * advance)[:, None]
        gap_now, gap_next = box_circle_distance(  # one call for both: the same values
            car, np.concatenate([now, now + step]), self.radius).reshape(2, -1)
        limit = YIELD_GAP_M if self.yield_gap is None else self.yield_gap
        hold = (gap_next < limit) & (gap_next < gap_now)
        return np.where(hold, 0.0, advance)

    def _keep_clear(self, car: Box2D, unit: np.ndarray) -> None:
        """Those with a clearance step aside (their offset) to keep it from the car's body."""
        shift = box_push_out(car, self.positions(unit), self.radius, self.clearance)
        self.offset = self.offset + shift

    def extended(self, kind: np.ndarray, a: np.ndarray, b: np.ndarray, speed: np.ndarray,
                 timer: np.ndarray, yield_gap: np.ndarray, clearance: np.ndarray) -> Crowd:
        """This crowd with more people (a scenario's): they walk A -> B once and stay."""
        n, m = self.n, len(kind)
        own_yield = np.full(n, YIELD_GAP_M) if self.yield_gap is None else self.yield_gap
        own_clear = np.zeros(n) if self.clearance is None else self.clearance
        return Crowd(kind=np.r_[self.kind, kind], a=np.r_[self.a, a], b=np.r_[self.b, b],
                     speed=np.r_[self.speed, speed], wait=np.r_[self.wait, np.full(m, 1e9)],
                     u=np.r_[self.u, np.zeros(m)], direction=np.r_[self.direction, np.ones(m)],
                     timer=np.r_[self.timer, timer], offset=np.r_[self.offset, np.zeros((m, 2))],
                     radius=self.radius, avoid_stopped_car=self.avoid_stopped_car,
                     yield_gap=np.r_[own_yield, yield_gap],
                     clearance=np.r_[own_clear, clearance])


def spawn_crowd(line: Polyline, count: int, rng: np.random.Generator, cfg: PedestrianConfig
                ) -> Crowd:
    """Place ``count`` pedestrians along the route, deterministically from ``rng``."""
    kind = rng.choice(3, size=count, p=np.asarray(cfg.mix) / np.sum(cfg.mix))
    a = np.zeros((count, 2))
    b = np.zeros((count, 2))
    wait = np.zeros(count)
    timer = np.zeros(count)
    u = np.zeros(count)
    direction = np.ones(count)
    speed = rng.uniform(*cfg.speed_mps, size=count)
    lo, hi = 4.0, max(line.length - 1.5, 4.5)
    for i in range(count):
        s = rng.uniform(lo if kind[i] != STANDING else 2.0, hi)
        p, h = line.point_at(s), line.heading_at(s)
        t = np.array([np.cos(h), np.sin(h)])
        n = np.array([-t[1], t[0]])
        if kind[i] == CROSSING:
            ang = rng.uniform(-0.35, 0.35)
            cross = np.cos(ang) * n + np.sin(ang) * t
            a[i] = p + cross * rng.uniform(2.5, 4.5)
            b[i] = p - cross * rng.uniform(2.5, 4.5)
            wait[i] = rng.uniform(2.0, 8.0)
            timer[i] = rng.uniform(0.0, 20.0)
        elif kind[i] == ALONG:
            off = rng.choice([-1, 1]) * rng.uniform(0.4, 1.8)
            a[i] = p + n * off
            b[i] = a[i] + t * rng.uniform(3.0, 8.0)
            wait[i] = rng.uniform(0.5, 3.0)
            timer[i] = rng.uniform(0.0, 5.0)
        else:
            a[i] = b[i] = p + n * rng.choice([-1, 1]) * rng.uniform(0.9, 2.5)
        if kind[i] != STANDING and rng.random() < 0.5:  # start at the far end, walking back
            u[i] = np.hypot(*(b[i] - a[i]))
            direction[i] = -1.0
    return Crowd(kind=kind, a=a, b=b, speed=speed, wait=wait, u=u, direction=direction,
                 timer=timer, offset=np.zeros((count, 2)), radius=cfg.radius_m,
                 avoid_stopped_car=cfg.avoid_stopped_car)
