"""One car profile -> everything the control loop needs, with every section applied.

``assemble(profile)`` is the one place a profile becomes running parts, so no section can be
validated and then ignored: each is read by exactly one function below (tests prove each takes
effect). What a section cannot do is refused when the profile loads (``onboard.profile.schema``).

| section | becomes |
|---|---|
| vehicle, car | the bridge (``SafeVehicle``: limits, watchdog, backend; wheelbase for MAVLink) |
| car | the supervisor's footprint and LiDAR pose, dead reckoning, the recorder's LiDAR frame |
| camera, lidar, odometry, control | the car's ports (drivers, staleness, the route) |
| twin | the twin's ports (its link; lockstep or real time) |
| cloud | the gRPC client: address, token, TLS, deadline, mode, payload, emulated latency |
| energy | the loop's books (J per step, idle power while waiting) |
| models, router | the local head and the router (a rule, the bundle's ONNX, or ``router.onnx``) |
| safety | the supervisor |
| telemetry | the MCAP recorder |
"""

from __future__ import annotations

import sys
from dataclasses import dataclass
from pathlib import Path

from onboard.bundle import Bundle, load_bundle
from onboard.loop.agent import Agent, AgentConfig
from onboard.loop.control import CarPorts, ControlLoop, Staleness
from onboard.loop.routers import make_router
from onboard.loop.safety import SafetySupervisor, SupervisorConfig
from onboard.profile import Profile
from onboard.score.energy import EnergyModel


@dataclass
class Assembly:
    """The parts of one car, built but not started (nothing is connected yet)."""

    profile: Profile
    agent: Agent
    vehicle: object  # firmware_bridge.safety.SafeVehicle
    staleness: Staleness
    energy: EnergyModel

    @property
    def rate_hz(self) -> float:
        return self.profile.control.rate_hz

    def open_ports(self):
        """The car's drivers (camera, LiDAR, route), or the twin's link."""
        p = self.profile
        if p.is_twin:
            from onboard.twin.ports import TwinLink, TwinPorts

            return TwinPorts(TwinLink(p.twin.link))
        return car_ports(p, self.vehicle)

    def open_recorder(self, path: str | Path):
        from onboard.telemetry import Recorder

        return Recorder.from_profile(path, self.profile)

    def loop(self, ports, recorder=None) -> ControlLoop:
        return ControlLoop(self.agent, ports, self.vehicle, self.staleness, recorder, self.energy)


def assemble(profile: Profile) -> Assembly:
    """Build the car a profile describes. Raises ValueError/OSError subclasses a user can fix."""
    from firmware_bridge.connect import open_vehicle

    vehicle = open_vehicle(config=profile.vehicle.bridge_config(), geometry=profile.car)
    c, o = profile.camera, profile.odometry
    staleness = Staleness(c.stale_after_s, profile.lidar.stale_after_s, o.stale_after_s)
    return Assembly(profile, agent_from_profile(profile), vehicle, staleness,
                    profile.energy.model())


def agent_from_profile(profile: Profile) -> Agent:
    """Local head, router, cloud client and supervisor, as [models], [router], [cloud] and
    [safety] say. Decision times are measured on the wall clock: real processes run. The cloud's
    waits are too, except on the lockstep twin, where they are simulated time (LockstepCloud)."""
    m, r, cl = profile.models, profile.router, profile.cloud
    bundle = load_bundle(m.bundle)
    router = make_router(r.kind, period=r.period, lidar_threshold_m=r.lidar_threshold_m,
                         bundle=bundle, providers=m.providers, threads=m.threads,
                         onnx_file=r.onnx)
    cloud = cloud_from_profile(profile, bundle) if r.kind != "local" else None
    config = AgentConfig(mode=cl.mode, deadline_s=cl.deadline_s, history=r.history,
                         measure_time=True, modelled_waits=lockstep_twin(profile))
    return Agent(bundle, router, cloud, supervisor_from_profile(profile), config, m.providers,
                 m.threads)


def lockstep_twin(profile: Profile) -> bool:
    """The car drives the twin one period per tick: its world stands still between ticks."""
    return profile.is_twin and profile.twin.lockstep


def cloud_from_profile(profile: Profile, bundle: Bundle, seed: int = 0):
    """The v2 gRPC client of [cloud]; one warning if the server is not answering yet. On the
    lockstep twin the client's replies are timed in simulated time (``LockstepCloud``), with
    [cloud] latency emulated there; otherwise the latency is emulated on the wall clock."""
    import math

    from onboard.cloud.client import CloudClient
    from onboard.cloud.link import GOAL_BYTES, LockstepCloud
    from onboard.cloud.netem import NetworkEmulator

    cl = profile.cloud
    lockstep = lockstep_twin(profile)
    emulate = None if cl.latency == "none" or lockstep else NetworkEmulator(cl.latency, seed)
    itemsize = 2 if cl.payload == "fp16" else 4
    client = CloudClient(cl.address, fp16=cl.payload == "fp16", token_file=cl.token_file,
                         tls=cl.tls, tls_ca=cl.tls_ca, default_deadline_s=cl.deadline_s,
                         emulate=emulate,
                         payload_bytes_hint=math.prod(bundle.embedding_shape) * itemsize
                         + GOAL_BYTES)
    if not client.wait_ready(timeout_s=2.0):
        print(f"warning: cloud server {cl.address} is not answering; driving on the local "
              "policy until it does (start it with `python -m offboard serve`)",
              file=sys.stderr, flush=True)
    return LockstepCloud(client, cl.latency, seed) if lockstep else client


def supervisor_from_profile(profile: Profile) -> SafetySupervisor | None:
    s = profile.safety
    if not s.enabled:
        return None
    return SafetySupervisor(SupervisorConfig(
        enabled=True, ttc_brake_s=s.ttc_brake_s, ttc_slow_s=s.ttc_slow_s,
        min_clearance_m=s.min_clearance_m, corridor_half_width_m=s.corridor_half_width_m,
        slow_speed_mps=s.slow_speed_mps), profile.car)


def car_ports(profile: Profile, vehicle) -> CarPorts:
    """A real car's camera, X2 LiDAR and route (the devices are opened here)."""
    from onboard.loop.route import RouteTracker, load_route_line
    from onboard.sensors.camera import open_camera
    from onboard.sensors.lidar_x2 import open_lidar

    if profile.control.route is None:
        raise ValueError(f"{profile.path or 'the profile'}: control.route is unset: a car "
                         "needs a route file to follow (unilcd-routes/1 JSON)")
    tracker = RouteTracker(load_route_line(profile.control.route))
    camera = open_camera(profile.camera)
    try:
        lidar = open_lidar(profile.lidar)
    except Exception:
        camera.close()
        raise
    return CarPorts(camera, lidar, vehicle, tracker, profile.car,
                    frozen_after_s=profile.camera.stale_after_s)
