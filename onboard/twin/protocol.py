"""The twin link's protocol: typed messages and their one encoder/decoder, used by both ends.

On a car, camera, LiDAR and odometry come from their drivers; against the twin they come over
this TCP link from ``sim serve --link``, beside the real bus (MAVLink or CAN) that carries the
commands. The link also carries what only a simulator has: episode resets, the privileged state
the metrics need (``Truth``, ``Progress``: never used to drive), and in lockstep the step that
keeps twin and agent in one simulated clock.

Wire format (no pickle, bounded): a 4-byte big-endian length, a UTF-8 JSON header of that
length, then the binary blobs whose sizes the header lists in ``"blobs"``.

Conversation (agent -> twin, twin's reply):
- ``Hello`` -> ``Welcome`` (protocol, lockstep or not, period, route names, pedestrians);
- ``Reset(seed, route, pedestrians, scenario)`` -> ``Sensors`` (a new episode; the scenario
  ``pedestrian-ahead`` stands someone on the route a few metres ahead, ``pedestrian-crossing``
  sends someone across it to meet the car, ``near-miss`` has someone brush past it: for the
  reward's collision tests, sim/scenarios.py);
- ``Step(command)`` -> ``Sensors``: lockstep only. The twin first waits (up to its barrier time,
  on the wall clock) until its vehicle device outputs ``command``, i.e. until the command the
  agent sent on the bus has arrived, then advances one period. A step whose command never
  arrived still advances and is counted in ``Sensors.barrier_timeouts``;
- ``Latest`` -> ``Sensors``: real time, the newest sensors;
- ``Bye``: no reply. Anything the twin cannot do -> ``Error(message)``.
"""

from __future__ import annotations

import json
import socket
import struct
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from onboard.types import Command, Image, LaserScan, Odometry, Pose2D

PROTOCOL = "unilcd-twin-link/2"
MAX_HEADER = 64 * 1024
MAX_BLOB = 8 * 1024 * 1024
_LEN = struct.Struct(">I")


class LinkError(OSError):
    """The twin link is down, or a message on it is malformed (the text names the field)."""


@dataclass(frozen=True)
class Hello:
    protocol: str = PROTOCOL


@dataclass(frozen=True)
class Welcome:
    protocol: str
    lockstep: bool
    period_s: float
    routes: tuple[str, ...]  # route names the twin can reset to
    route_set: str  # what they came from (a set name or a route file), for plots
    pedestrians: int  # the count a Reset without one gets
    waypoints: dict[str, tuple[tuple[float, float], ...]] = field(default_factory=dict)
    # each route's waypoints: the car's mission (a real car has its route file), not privileged


SCENARIOS = ("pedestrian-ahead", "pedestrian-crossing", "near-miss")  # sim/scenarios.py
SCENARIO_ZONE_M = 10.0  # every scenario's person stands within this much route of the start
DENSITIES = {"low": 5, "medium": 15, "high": 30, "crowd": 70}  # the paper's pedestrian counts


@dataclass(frozen=True)
class Reset:
    seed: int
    route: str
    pedestrians: int | None = None  # None: the twin's own default
    scenario: str | None = None  # one of SCENARIOS (sim/scenarios.py)


@dataclass(frozen=True)
class Step:
    command: Command  # what the agent just put on the bus, as the bridge lets it through


@dataclass(frozen=True)
class Latest:
    pass


@dataclass(frozen=True)
class Bye:
    pass


@dataclass(frozen=True)
class Error:
    message: str


@dataclass(frozen=True)
class Truth:
    """The car's true pose and speed: for metrics and plots, never for driving."""

    x: float
    y: float
    yaw: float
    speed_mps: float


@dataclass(frozen=True)
class Progress:
    """What the paper's metrics need of an episode, as the twin measured it (privileged)."""

    route: str
    route_length_m: float
    progress_m: float
    distance_m: float
    max_deviation_m: float
    collisions: int
    deviation_m: float = 0.0  # now: the distance from the route (the reward's d_geo)
    clearance_m: float = float("inf")  # now: the car's body to the nearest person (near misses)


@dataclass(frozen=True)
class Sensors:
    k: int  # control tick of the episode
    t: float  # simulated seconds since the reset (the stamp of every value below)
    done: bool
    reason: str | None  # "collision" | "deviation" | "goal" | "timeout" | None
    goal: np.ndarray  # (2,) float32: the route target in the car frame
    odom: Odometry
    image: Image
    scan: LaserScan
    truth: Truth
    progress: Progress
    barrier_timeouts: int = 0  # lockstep steps that advanced without the agent's command
    expert: Command | None = None  # the twin's privileged expert's command for these sensors:
    # what `onboard drive --teleop scripted` issues (a stand-in for a person), never the agent's


Message = Hello | Welcome | Reset | Step | Latest | Bye | Error | Sensors


# -- encoding --------------------------------------------------------------------------------

def encode(msg: Message) -> tuple[dict[str, Any], tuple[bytes, ...]]:
    """A message as (JSON header, blobs)."""
    if isinstance(msg, Sensors):
        return _encode_sensors(msg)
    if isinstance(msg, Step):
        return {"op": "step", "command": [msg.command.steering_rad, msg.command.speed_mps]}, ()
    if isinstance(msg, Welcome):
        return {"op": "welcome", "protocol": msg.protocol, "lockstep": msg.lockstep,
                "period_s": msg.period_s, "routes": list(msg.routes),
                "route_set": msg.route_set, "pedestrians": msg.pedestrians,
                "waypoints": {k: [list(p) for p in v] for k, v in msg.waypoints.items()}}, ()
    if isinstance(msg, Reset):
        return {"op": "reset", "seed": msg.seed, "route": msg.route,
                "pedestrians": msg.pedestrians, "scenario": msg.scenario}, ()
    if isinstance(msg, Hello):
        return {"op": "hello", "protocol": msg.protocol}, ()
    if isinstance(msg, Error):
        return {"op": "error", "message": msg.message}, ()
    if isinstance(msg, Latest):
        return {"op": "latest"}, ()
    if isinstance(msg, Bye):
        return {"op": "bye"}, ()
    raise TypeError(f"not a twin-link message: {msg!r}")


def _encode_sensors(s: Sensors) -> tuple[dict[str, Any], tuple[bytes, ...]]:
    o, sc, tr, pr = s.odom, s.scan, s.truth, s.progress
    header = {"op": "sensors", "k": s.k, "t": s.t, "done": s.done, "reason": s.reason,
              "goal": [float(s.goal[0]), float(s.goal[1])],
              "odom": [o.speed_mps, o.yaw_rate, o.pose.x, o.pose.y, o.pose.yaw],
              "truth": [tr.x, tr.y, tr.yaw, tr.speed_mps],
              "progress": {"route": pr.route, "route_length_m": pr.route_length_m,
                           "progress_m": pr.progress_m, "distance_m": pr.distance_m,
                           "max_deviation_m": pr.max_deviation_m, "collisions": pr.collisions,
                           "deviation_m": pr.deviation_m,
                           "clearance_m": _finite_or_none(pr.clearance_m)},
              "image": list(s.image.rgb.shape[:2]),
              "scan": [sc.angle_min, sc.angle_increment, sc.range_min, sc.range_max],
              "barrier_timeouts": s.barrier_timeouts}
    if s.expert is not None:
        header["expert"] = [float(s.expert.steering_rad), float(s.expert.speed_mps)]
    return header, (np.ascontiguousarray(s.image.rgb, np.uint8).tobytes(),
                    np.asarray(sc.ranges, "<f4").tobytes())


def _finite_or_none(x: float) -> float | None:
    """JSON has no infinity: None stands for it."""
    return float(x) if np.isfinite(x) else None


# -- decoding --------------------------------------------------------------------------------

def decode(header: dict[str, Any], blobs: list[bytes]) -> Message:
    """The message a header and its blobs carry; LinkError naming what is wrong."""
    op = header.get("op") if isinstance(header, dict) else None
    try:
        if op == "sensors":
            return _decode_sensors(header, blobs)
        if op == "step":
            steer, speed = (float(v) for v in header["command"])
            if not (np.isfinite(steer) and np.isfinite(speed)):
                raise ValueError("command must be finite")
            return Step(Command(steer, speed))
        if op == "welcome":
            return Welcome(str(header["protocol"]), bool(header["lockstep"]),
                           float(header["period_s"]), tuple(str(r) for r in header["routes"]),
                           str(header["route_set"]), int(header["pedestrians"]),
                           {str(k): tuple((float(x), float(y)) for x, y in v)
                            for k, v in header.get("waypoints", {}).items()})
        if op == "reset":
            peds, scenario = header.get("pedestrians"), header.get("scenario")
            if scenario is not None and scenario not in SCENARIOS:
                raise ValueError(f"unknown scenario {scenario!r}; known: {', '.join(SCENARIOS)}")
            return Reset(int(header["seed"]), str(header["route"]),
                         None if peds is None else int(peds), scenario)
        if op == "hello":
            return Hello(str(header.get("protocol", "")))
        if op == "error":
            return Error(str(header["message"]))
        if op == "latest":
            return Latest()
        if op == "bye":
            return Bye()
    except (KeyError, TypeError, ValueError) as e:
        raise LinkError(f"malformed {op!r} message on the twin link: {type(e).__name__}: {e}"
                        ) from None
    raise LinkError(f"unknown twin-link op {op!r}")


def _decode_sensors(h: dict[str, Any], blobs: list[bytes]) -> Sensors:
    rows, cols = (int(v) for v in h["image"])
    if len(blobs) != 2 or len(blobs[0]) != rows * cols * 3 or len(blobs[1]) % 4:
        raise ValueError("blob sizes do not match the header")
    t = float(h["t"])
    speed, yaw_rate, ox, oy, oyaw = (float(v) for v in h["odom"])
    angle_min, inc, rmin, rmax = (float(v) for v in h["scan"])
    pr = h["progress"]
    return Sensors(
        k=int(h["k"]), t=t, done=bool(h["done"]),
        reason=None if h["reason"] is None else str(h["reason"]),
        goal=np.asarray(h["goal"], np.float32).reshape(2),
        odom=Odometry(t, speed, yaw_rate, Pose2D(t, ox, oy, oyaw)),
        image=Image(t, np.frombuffer(blobs[0], np.uint8).reshape(rows, cols, 3)),
        scan=LaserScan(t, angle_min, inc, rmin, rmax,
                       np.frombuffer(blobs[1], "<f4").astype(np.float32)),
        truth=Truth(*(float(v) for v in h["truth"])),
        progress=Progress(str(pr["route"]), float(pr["route_length_m"]),
                          float(pr["progress_m"]), float(pr["distance_m"]),
                          float(pr["max_deviation_m"]), int(pr["collisions"]),
                          float(pr.get("deviation_m", 0.0)),
                          float("inf") if pr.get("clearance_m") is None
                          else float(pr["clearance_m"])),
        barrier_timeouts=int(h.get("barrier_timeouts", 0)),
        expert=None if h.get("expert") is None else Command(*(float(v) for v in h["expert"])))


# -- the socket ------------------------------------------------------------------------------

def send(sock: socket.socket, msg: Message) -> None:
    header, blobs = encode(msg)
    header = dict(header, blobs=[len(b) for b in blobs])
    raw = json.dumps(header, separators=(",", ":")).encode()
    sock.sendall(b"".join([_LEN.pack(len(raw)), raw, *blobs]))


def recv(sock: socket.socket) -> Message:
    (n,) = _LEN.unpack(_recv_exact(sock, 4))
    if n > MAX_HEADER:
        raise LinkError(f"twin link header of {n} bytes exceeds {MAX_HEADER}")
    try:
        header = json.loads(_recv_exact(sock, n))
    except (UnicodeDecodeError, json.JSONDecodeError) as e:
        raise LinkError(f"twin link header is not JSON: {e}") from None
    sizes = header.get("blobs", []) if isinstance(header, dict) else None
    if not isinstance(sizes, list) or not all(isinstance(s, int) and 0 <= s <= MAX_BLOB
                                              for s in sizes):
        raise LinkError("twin link header has an invalid 'blobs' list")
    return decode(header, [_recv_exact(sock, s) for s in sizes])


def _recv_exact(sock: socket.socket, n: int) -> bytes:
    buf = bytearray()
    while len(buf) < n:
        chunk = sock.recv(n - len(buf))
        if not chunk:
            raise LinkError("twin link closed by the other side")
        buf += chunk
    return bytes(buf)
