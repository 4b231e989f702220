"""The in-process twin as ports: what the car's loop reads, and episodes over ``TwinWorld``.

``WorldPorts`` is to ``TwinWorld`` what ``onboard.twin.ports.TwinPorts`` is to the twin link:
the control loop's ``Ports`` (``read``: the newest observation as a ``Snapshot``) and the
episode ports of ``onboard.loop.episodes`` (``reset``, ``request``, ``receive``: the twin's answer
as ``onboard.twin.protocol.Sensors``, built by ``world_sensors`` exactly as the link's server
builds them). So ``sim run``, ``sim eval``, ``offboard collect`` and ``RouterEnv`` run the one
episode loop that ``onboard drive`` runs over the link. ``PolicyDriver`` lets a twin policy that
is not the car's loop (the privileged expert) drive that loop.
"""

from __future__ import annotations

import time
from collections.abc import Iterable
from typing import TYPE_CHECKING, Protocol

from onboard.loop.control import DirectVehicle, Snapshot
from onboard.score.energy import EnergyModel
from onboard.score.metrics import Decision, DecisionBook
from onboard.twin.protocol import Progress, Sensors, Truth
from onboard.types import NEUTRAL, Command
from sim.routes import Route
from sim.types import Observation

if TYPE_CHECKING:  # type hints only: importing the ports needs no PyBullet
    from sim.world import StepResult, TwinWorld


class Policy(Protocol):
    """Anything that drives the twin in-process: the expert, bundle policies, agents."""

    name: str
    payload_bytes: int  # bytes a cloud step sends (0 for a policy that never uses the cloud)

    def reset(self, world: TwinWorld) -> None: ...

    def act(self, obs: Observation) -> Decision: ...


def world_sensors(world: TwinWorld, result: StepResult, barrier_timeouts: int = 0,
                  expert: Command | None = None) -> Sensors:
    """The twin's answer after a period, as the link carries it (``expert``: the privileged
    expert's command, for scripted teleop)."""
    o, pr = result.obs, world.progress
    s = o.truth
    return Sensors(k=world.k, t=o.t, done=result.done, reason=result.reason, goal=o.goal,
                   odom=o.odom, image=o.image, scan=o.scan,
                   truth=Truth(s.pose.x, s.pose.y, s.pose.yaw, s.speed_mps),
                   progress=Progress(world.route.name, world.line.length, pr.progress_m,
                                     pr.distance_m, pr.max_deviation_m, pr.collisions,
                                     pr.deviation_m, pr.clearance_m),
                   barrier_timeouts=barrier_timeouts, expert=expert)


class WorldPorts:
    """``TwinWorld`` as the loop's ports and as episode ports; ``obs`` is the newest
    observation (a policy nested in another's episode sets it itself: ``AgentPolicy.act``)."""

    def __init__(self, world: TwinWorld | None = None, routes: Iterable[Route] = ()) -> None:
        self.world = world
        self.routes = {r.name: r for r in routes}
        self.obs: Observation | None = None
        self.sensors: Sensors | None = None
        self._command: Command | None = None

    def attach(self, world: TwinWorld, routes: Iterable[Route]) -> None:
        """Drive ``world`` on ``routes`` from now on."""
        self.world = world
        self.routes.update((r.name, r) for r in routes)

    @property
    def now(self) -> float:
        return self.obs.t if self.obs is not None else 0.0

    def read(self, now: float) -> Snapshot:
        o = self.obs
        if o.image is None:
            raise ValueError("the agent needs camera frames (the twin was built with "
                             "render=False)")
        return Snapshot(o.image, o.scan, o.odom.speed_mps, o.odom.t, o.goal, pose=o.odom.pose)

    def reset(self, seed: int, route: str, pedestrians: int | None = None,
              scenario: str | None = None) -> Sensors:
        from sim.world import StepResult

        if scenario is not None:
            raise ValueError(f"scenario {scenario!r} needs the twin link (`sim serve --link`)")
        if route not in self.routes:
            raise ValueError(f"unknown route {route!r}; have {', '.join(self.routes)}")
        if pedestrians is None:
            raise ValueError("an in-process episode needs its pedestrian count")
        self.obs = self.world.reset(seed, self.routes[route], pedestrians)
        self.sensors = world_sensors(self.world, StepResult(self.obs, False, None, None))
        return self.sensors

    def request(self, command: Command) -> None:
        self._command = command

    def receive(self) -> Sensors:
        if self._command is None:
            raise RuntimeError("receive() without a request(): no command to step with")
        result = self.world.step(self._command)
        self._command = None
        self.obs = result.obs
        self.sensors = world_sensors(self.world, result)
        return self.sensors


class CommandSink(DirectVehicle):
    """The in-process loop's vehicle: keeps the command, which the episode steps the world
    with."""

    def __init__(self) -> None:
        self.last: Command = NEUTRAL

    def command(self, steering_rad: float, speed_mps: float) -> None:
        self.last = Command(steering_rad, speed_mps)


class PolicyDriver:
    """A twin policy (``Policy``: the expert, a noisy data-collection driver) as an
    episode's driver; its decisions are booked here, with the decision time modelled or (with
    ``measure_time``) from the wall clock."""

    def __init__(self, policy: Policy, ports: WorldPorts, energy: EnergyModel | None = None,
                 measure_time: bool = False) -> None:
        self.policy, self.ports = policy, ports
        self.energy = energy or EnergyModel()
        self.measure_time = measure_time
        self.payload_bytes = policy.payload_bytes or 0
        self.book = DecisionBook(self.energy)

    def reset(self, seed: int) -> None:
        self.book = DecisionBook(self.energy)
        self.policy.reset(self.ports.world)

    def act(self, k: int, now: float) -> Decision:
        t0 = time.perf_counter()
        decision = self.policy.act(self.ports.obs)
        self.book.add(decision, time.perf_counter() - t0 if self.measure_time else None)
        return decision
