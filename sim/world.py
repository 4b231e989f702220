"""The twin: a PyBullet world with the RC car, a route, obstacles, pedestrians and sensors.

``TwinWorld.reset(seed, route, pedestrians)`` builds one episode from scratch (the physics server is
reset, so an episode depends on its seed alone, bit for bit); ``step(command)`` advances one
control period (1/20 s by default) with physics substeps and returns the observation and whether
the episode ended (PAPER.md: collision, deviation > 3 m, goal reached, 1500 steps).

A tick is kept cheap without changing anything it produces (tests/sim/test_twin_speed_equivalence.py
holds digests recorded before these measures): PyBullet functions are bound once instead of going
through ``BulletClient.__getattr__``; pedestrians that did not move are not teleported again; the
camera does not draw the car's own meshes, which never reach its frame (sim/sensors.py); obstacles
out of the car's reach skip the separating-axis test. The LiDAR intersects the scene's solids in numpy
(``LidarConfig.caster = "analytic"``); PyBullet's ray casts (``"bullet"``), the twin's first
caster, cost ~15 us for each beam that first hits a pedestrian and are kept for cross-checks.
"""

from __future__ import annotations

import contextlib
import time
from dataclasses import dataclass

import numpy as np

from firmware_bridge.geometry import ackermann
from onboard.loop.route import RouteTracker
from sim.appearance import camera_rng
from sim.bullet import BulletClient, bind, p, pybullet_data, quiet_fds
from sim.config import TwinConfig
from sim.geometry import Box2D, box_circle_distance, boxes_overlap, wrap_angle
from sim.pedestrians import CROSSING, STANDING, YIELD_GAP_M, Crowd, spawn_crowd
from sim.routes import Route
from sim.sensors import Camera, Lidar, LidarScene
from sim.types import Command, Image, Observation, Odometry, Pose2D, VehicleState

REAR_WHEELS, FRONT_WHEELS, STEER_HINGES = (2, 3), (5, 7), (4, 6)
WHEEL_FORCE = 10.0
PARK_Z = -50.0


@dataclass(frozen=True)
class StepResult:
    obs: Observation
    done: bool
    reason: str | None  # "collision" | "deviation" | "goal" | "timeout" | None
    collided_with: str | None  # "pedestrian" | "obstacle" | None


@dataclass
class EpisodeProgress:
    """What the metrics need, accumulated by the world itself (privileged)."""

    progress_m: float = 0.0
    deviation_m: float = 0.0
    max_deviation_m: float = 0.0
    distance_m: float = 0.0
    collisions: int = 0
    steps: int = 0
    clearance_m: float = float("inf")  # now: the gap from the car's body to the nearest person


class TwinWorld:
    """One PyBullet physics server (DIRECT) for one car; make several for parallel envs."""

    def __init__(self, config: TwinConfig | None = None) -> None:
        self.cfg = config or TwinConfig()
        with quiet_fds():
            self._p = BulletClient(connection_mode=p.DIRECT)
        self._p.setAdditionalSearchPath(pybullet_data.getDataPath())
        self.camera = Camera(self._p, self.cfg.camera)
        self.lidar = Lidar(self._p, self.cfg.lidar)
        pc = self._p
        self._step_sim = bind(pc, "stepSimulation")
        self._motor = bind(pc, "setJointMotorControl2")
        self._base_pose = bind(pc, "getBasePositionAndOrientation")
        self._base_velocity = bind(pc, "getBaseVelocity")
        self._joint_states = bind(pc, "getJointStates")
        self._reset_pose = bind(pc, "resetBasePositionAndOrientation")
        self.route: Route | None = None
        self.crowd: Crowd | None = None
        self._scene: _SceneCache | None = None
        self.progress = EpisodeProgress()
        self.timings: dict[str, float] = {}  # seconds spent per stage in the last step

    # --- episode construction -----------------------------------------------------------------

    def reset(self, seed: int, route: Route, pedestrians: int, setup=None) -> Observation:
        """A new episode; ``setup(world)`` (a scenario's people, sim/scenarios.py) runs once
        the crowd stands, before the first observation."""
        if pedestrians < 0:
            raise ValueError(f"pedestrian count must be >= 0, got {pedestrians}")
        self.rng = episode_rng(seed)
        self.route, self.line = route, route.line
        pc = self._p
        pc.resetSimulation()
        self.hidden_car_links: list[int] = []
        pc.setGravity(0, 0, -9.81)
        pc.setPhysicsEngineParameter(fixedTimeStep=1.0 / self.cfg.physics_hz, numSubSteps=1,
                                     deterministicOverlappingPairs=1)
        self.plane = pc.loadURDF("plane.urdf", useFixedBase=True)
        self._build_car()
        self.obstacle_ids = [self._build_obstacle(o) for o in route.obstacles]
        self.crowd = spawn_crowd(self.line, pedestrians, self.rng, self.cfg.pedestrians)
        self.ped_ids = self._build_pedestrians(self.crowd.n)
        self._synced: tuple[np.ndarray, np.ndarray] | None = None
        self.camera.randomize(self.rng if self.cfg.randomize else None, self.cfg.appearance,
                              camera_rng(seed) if self.cfg.randomize else None)
        if self.cfg.randomize:
            self._randomize_appearance()
        self._obstacle_boxes = [o.box() for o in route.obstacles if not o.is_round]
        self._obstacle_reach = np.array([(b.x, b.y, np.hypot(b.hx, b.hy))
                                         for b in self._obstacle_boxes]).reshape(-1, 3)
        self._poles = np.array([(o.x, o.y, o.radius) for o in route.obstacles if o.is_round]
                               ).reshape(-1, 3)
        self.k = 0
        self.speed_cmd = 0.0
        self.steer_cmd = 0.0
        self.progress = EpisodeProgress()
        self.tracker = RouteTracker(self.line, self.cfg.goal_lookahead_m)
        self._odom_speed = self._odom_yaw_rate = 0.0
        if setup is not None:
            setup(self)
        self._sync_pedestrians()
        if self.cfg.render:
            self.hidden_car_links = self.camera.hide_unseen_links(self.car)
        state = self._vehicle_state()
        self._odom_pose = np.array([state.pose.x, state.pose.y, state.pose.yaw])
        self._last_xy = np.array([state.pose.x, state.pose.y])
        self._update_progress(state)
        return self._observe(state)

    def _build_car(self) -> None:
        x0, y0 = self.line.points[0]
        yaw0 = self.line.heading_at(0.0)
        orn = self._p.getQuaternionFromEuler([0, 0, yaw0])
        self.car = self._p.loadURDF("racecar/racecar.urdf", [x0, y0, 0.0], orn)
        for j in range(self._p.getNumJoints(self.car)):
            self._p.setJointMotorControl2(self.car, j, p.VELOCITY_CONTROL, targetVelocity=0,
                                          force=0)
        for w in REAR_WHEELS + FRONT_WHEELS:
            self._p.changeDynamics(self.car, w, lateralFriction=1.0)

    def _build_obstacle(self, o) -> int:
        pc = self._p
        if o.is_round:
            col = pc.createCollisionShape(p.GEOM_CYLINDER, radius=o.radius, height=o.height)
            vis = pc.createVisualShape(p.GEOM_CYLINDER, radius=o.radius, length=o.height,
                                       rgbaColor=[0.5, 0.5, 0.55, 1])
            orn = [0, 0, 0, 1]
        else:
            half = [o.length / 2, o.width / 2, o.height / 2]
            col = pc.createCollisionShape(p.GEOM_BOX, halfExtents=half)
            colour = [0.55, 0.35, 0.2, 1] if o.kind == "bench" else [0.7, 0.7, 0.65, 1]
            vis = pc.createVisualShape(p.GEOM_BOX, halfExtents=half, rgbaColor=colour)
            orn = pc.getQuaternionFromEuler([0, 0, o.yaw])
        return pc.createMultiBody(0, col, vis, [o.x, o.y, o.height / 2], orn)

    def _build_pedestrians(self, n: int) -> list[int]:
        if n == 0:
            return []
        cfg = self.cfg.pedestrians
        pc = self._p
        col = pc.createCollisionShape(p.GEOM_CYLINDER, radius=cfg.radius_m, height=cfg.height_m)
        vis = pc.createVisualShape(p.GEOM_BOX, halfExtents=[0.15, 0.2, cfg.height_m / 2],
                                   rgbaColor=[0.8, 0.2, 0.2, 1])
        ids = pc.createMultiBody(0, col, vis, batchPositions=[[0, 0, PARK_Z - i] for i in range(n)],
                                 useMaximalCoordinates=True)
        return list(ids) if isinstance(ids, (list, tuple)) else [ids]

    def add_pedestrians(self, a: np.ndarray, b: np.ndarray | None = None, speed: float = 0.0,
                        delay_s: float = 0.0, yield_gap_m: float = YIELD_GAP_M,
                        clearance_m: float = 0.0) -> list[int]:
        """Scenario hook: add people walking from a to b (standing if b is None) after reset,
        after ``delay_s``; ``yield_gap_m`` and ``clearance_m`` as ``Crowd``'s."""
        a = np.atleast_2d(np.asarray(a, dtype=np.float64))
        b = a.copy() if b is None else np.atleast_2d(np.asarray(b, dtype=np.float64))
        n = len(a)
        kind = np.full(n, STANDING if speed == 0 else CROSSING)
        first = self.crowd.n
        self.crowd = self.crowd.extended(kind, a, b, np.full(n, float(speed)),
                                         np.full(n, float(delay_s)), np.full(n, yield_gap_m),
                                         np.full(n, clearance_m))
        new = self._build_pedestrians(n)
        self.ped_ids = self.ped_ids + new
        self._sync_pedestrians()
        return list(range(first, first + n))

    def _randomize_appearance(self) -> None:
        """The paper's 'weather': floor tint, textured patches, clothing and wall colours, from
        ``cfg.appearance``'s ranges (the draws keep their order whatever the ranges)."""
        pc, rng, look = self._p, self.rng, self.cfg.appearance
        tint = np.r_[rng.uniform(*look.floor_tint), 1.0]
        pc.changeVisualShape(self.plane, -1, rgbaColor=tint.tolist())
        for _ in range(int(rng.integers(*look.floor_patches))):
            s = rng.uniform(0, self.line.length)
            c = self.line.point_at(s) + rng.normal(0, 2.5, 2)
            half = [rng.uniform(*look.patch_half_m), rng.uniform(*look.patch_half_m), 0.002]
            vis = pc.createVisualShape(p.GEOM_BOX, halfExtents=half, rgbaColor=np.r_[
                rng.uniform(*look.patch_colour, 3), 1].tolist())
            pc.createMultiBody(0, -1, vis, [c[0], c[1], 0.002],
                               pc.getQuaternionFromEuler([0, 0, rng.uniform(0, np.pi)]))
        for pid in self.ped_ids:
            pc.changeVisualShape(pid, -1, rgbaColor=np.r_[
                rng.uniform(*look.people_colour, 3), 1].tolist())
        for oid in self.obstacle_ids:
            shade = rng.uniform(*look.wall_shade)
            pc.changeVisualShape(oid, -1, rgbaColor=[shade, shade * rng.uniform(0.7, 1.0),
                                                     shade * rng.uniform(0.6, 1.0), 1])

    # --- stepping ------------------------------------------------------------------------------

    def step(self, command: Command) -> StepResult:
        if self.route is None:
            raise RuntimeError("call reset() before step()")
        cfg, car = self.cfg, self.cfg.car
        dt = cfg.dt
        steer_target = float(np.clip(command.steering_rad, -car.max_steering_rad,
                                     car.max_steering_rad))
        speed_target = float(np.clip(command.speed_mps, -car.max_reverse_mps, car.max_speed_mps))
        self.steer_cmd += float(np.clip(steer_target - self.steer_cmd,
                                        -car.steering_rate_rad_s * dt,
                                        car.steering_rate_rad_s * dt))
        rate = car.accel_mps2 if abs(speed_target) > abs(self.speed_cmd) else car.decel_mps2
        self.speed_cmd += float(np.clip(speed_target - self.speed_cmd, -rate * dt, rate * dt))
        t0 = time.perf_counter()
        self._apply_actuators()
        step_sim = self._step_sim
        for _ in range(cfg.substeps):
            step_sim()
        self.k += 1
        state = self._vehicle_state()
        t1 = time.perf_counter()
        box = self.car_box(state.pose)
        self.crowd.step(dt, box, state.speed_mps)
        self._sync_pedestrians()
        self.timings["physics"] = t1 - t0
        self.timings["pedestrians"] = time.perf_counter() - t1
        self._update_odometry(state)
        self._update_progress(state)
        hit = self._collision(box)
        reason = self._termination(hit, state)
        if hit:
            self.progress.collisions += 1
        return StepResult(self._observe(state), reason is not None, reason, hit)

    def _apply_actuators(self) -> None:
        car, motor = self.cfg.car, self._motor
        left, right = ackermann(self.steer_cmd, car.wheelbase_m, car.track_m)
        motor(self.car, STEER_HINGES[0], p.POSITION_CONTROL, targetPosition=left,
              force=WHEEL_FORCE)
        motor(self.car, STEER_HINGES[1], p.POSITION_CONTROL, targetPosition=right,
              force=WHEEL_FORCE)
        omega = self.speed_cmd / car.wheel_radius_m
        for w in REAR_WHEELS:
            motor(self.car, w, p.VELOCITY_CONTROL, targetVelocity=omega, force=WHEEL_FORCE)

    def _sync_pedestrians(self) -> None:
        """Teleport the pedestrian bodies to the crowd's positions; only those that moved or
        turned since the last sync (a reset to the same pose changes nothing in PyBullet)."""
        if not self.ped_ids:
            return
        pos, yaw = self.crowd.pose()
        last = self._synced
        if last is None or len(last[1]) != len(yaw):
            moved = np.arange(len(yaw))
        else:
            moved = np.flatnonzero((pos != last[0]).any(axis=1) | (yaw != last[1]))
        self._synced = (pos, yaw)
        if not len(moved):
            return
        z = self.cfg.pedestrians.height_m / 2
        half = yaw[moved] / 2
        sin, cos = np.sin(half).tolist(), np.cos(half).tolist()
        reset, ids = self._reset_pose, self.ped_ids
        for i, (x, y), s, c in zip(moved.tolist(), pos[moved].tolist(), sin, cos, strict=True):
            reset(ids[i], [x, y, z], [0, 0, s, c])

    def _vehicle_state(self) -> VehicleState:
        pos, orn = self._base_pose(self.car)
        lin, ang = self._base_velocity(self.car)
        self._car_pose = (pos, orn)
        yaw = p.getEulerFromQuaternion(orn)[2]
        speed = lin[0] * np.cos(yaw) + lin[1] * np.sin(yaw)
        self._yaw_rate = ang[2]
        return VehicleState(t=self.t, pose=Pose2D(self.t, pos[0], pos[1], yaw),
                            speed_mps=float(speed), steering_rad=self.steer_cmd)

    def _update_odometry(self, state: VehicleState) -> None:
        car = self.cfg.car
        left, right = self._joint_states(self.car, REAR_WHEELS)
        wheel = 0.5 * (left[1] + right[1])  # == np.mean of the two, bit for bit
        self._odom_speed = wheel * car.wheel_radius_m * (
            1 + self.rng.normal(0, car.odom_speed_noise))
        self._odom_yaw_rate = self._yaw_rate + self.rng.normal(0, car.odom_yaw_rate_noise)
        x, y, yaw = self._odom_pose
        yaw_mid = yaw + 0.5 * self._odom_yaw_rate * self.cfg.dt
        d = self._odom_speed * self.cfg.dt
        self._odom_pose = np.array([x + d * np.cos(yaw_mid), y + d * np.sin(yaw_mid),
                                    wrap_angle(yaw + self._odom_yaw_rate * self.cfg.dt)])

    def _update_progress(self, state: VehicleState) -> None:
        xy = np.array([state.pose.x, state.pose.y])
        proj = self.tracker.update(*xy)
        pr = self.progress
        pr.deviation_m = proj.distance
        pr.max_deviation_m = max(pr.max_deviation_m, proj.distance)
        if proj.distance <= self.cfg.deviation_limit_m:
            pr.progress_m = max(pr.progress_m, proj.s)
        pr.distance_m += float(np.hypot(*(xy - self._last_xy)))
        self._last_xy = xy
        pr.steps = self.k

    def car_box(self, pose: Pose2D) -> Box2D:
        car = self.cfg.car
        cx = 0.5 * (car.footprint_x[0] + car.footprint_x[1])
        hx = 0.5 * (car.footprint_x[1] - car.footprint_x[0])
        return Box2D(pose.x + cx * np.cos(pose.yaw), pose.y + cx * np.sin(pose.yaw), pose.yaw, hx,
                     car.footprint_half_width_m)

    def _collision(self, box: Box2D) -> str | None:
        people = self.crowd.positions() if self.crowd.n else np.zeros((0, 2))
        if len(people) or len(self._poles):  # pedestrians and poles in one call (same values)
            gaps = box_circle_distance(box, np.concatenate([people, self._poles[:, :2]]),
                                       np.r_[np.full(len(people), self.crowd.radius),
                                             self._poles[:, 2]])
            if len(people):
                self.progress.clearance_m = float(gaps[:len(people)].min())
                if self.progress.clearance_m <= 0:
                    return "pedestrian"
            if (gaps[len(people):] <= 0).any():
                return "obstacle"
        if len(self._obstacle_boxes):
            # boxes whose circumcircles are apart cannot overlap: skip their SAT test
            reach = self._obstacle_reach
            near = np.hypot(reach[:, 0] - box.x, reach[:, 1] - box.y) <= (
                reach[:, 2] + np.hypot(box.hx, box.hy) + 1e-6)
            if any(boxes_overlap(box, self._obstacle_boxes[i]) for i in np.flatnonzero(near)):
                return "obstacle"
        return None

    def _termination(self, hit: str | None, state: VehicleState) -> str | None:
        pr, cfg = self.progress, self.cfg
        if hit:
            return "collision"
        if pr.deviation_m > cfg.deviation_limit_m:
            return "deviation"
        end = self.line.points[-1]
        if (pr.progress_m >= self.line.length - cfg.goal_tolerance_m
                and np.hypot(state.pose.x - end[0], state.pose.y - end[1])
                <= cfg.goal_tolerance_m + 0.5):
            pr.progress_m = self.line.length
            return "goal"
        if self.k >= cfg.max_steps:
            return "timeout"
        return None

    # --- observations ------------------------------------------------------------------------

    @property
    def t(self) -> float:
        return self.k * self.cfg.dt

    def goal_vector(self, pose: Pose2D) -> np.ndarray:
        """The next route target (lookahead ahead of the progress point) in the car frame."""
        return self.tracker.goal(pose.x, pose.y, pose.yaw)

    def observe(self) -> Observation:
        """A fresh observation of the current state (after a scenario changed the scene; it
        draws sensor noise from the episode's stream like any observation)."""
        return self._observe(self._vehicle_state())

    def _observe(self, state: VehicleState) -> Observation:
        t = self.t
        pos, orn = self._car_pose  # read by _vehicle_state for this very state
        t0 = time.perf_counter()
        image = Image(t, self.camera.render(pos, orn)) if self.cfg.render else None
        t1 = time.perf_counter()
        if self.cfg.lidar_scans:
            scan = self.lidar.scan(t, pos, orn, self.rng, self._lidar_scene())
        else:
            scan = self.lidar.blank(t)
        self.timings["render"] = t1 - t0
        self.timings["lidar"] = time.perf_counter() - t1
        x, y, yaw = self._odom_pose
        odom = Odometry(t, float(self._odom_speed), float(self._odom_yaw_rate),
                        Pose2D(t, x, y, yaw))
        return Observation(t=t, image=image, scan=scan, odom=odom,
                           goal=self.goal_vector(state.pose), truth=state)

    def _lidar_scene(self) -> LidarScene | None:
        """The solids the analytic LiDAR caster, and the mixed pixels' sub-rays, intersect
        (None when neither is used)."""
        if self.lidar.caster != "analytic" and self.lidar.cfg.beam_width_rad <= 0:
            return None
        people = self.crowd.positions()
        scene = self._scene
        if scene is None or scene.route is not self.route or scene.n != len(people):
            cfg = self.cfg.pedestrians
            self._scene = scene = _SceneCache(self.route, len(people), LidarScene.build(
                people, cfg.radius_m, cfg.height_m, self.route.obstacles))
        scene.scene.discs[:len(people), :2] = people
        return scene.scene

    def close(self) -> None:
        with contextlib.suppress(p.error):
            self._p.disconnect()


@dataclass
class _SceneCache:
    """The analytic LiDAR's scene for one route and crowd size (rebuilt when either changes)."""

    route: Route
    n: int
    scene: LidarScene


def episode_rng(seed: int) -> np.random.Generator:
    """The one random stream of an episode; the crowd is drawn from it first."""
    return np.random.default_rng([int(seed), 7])
