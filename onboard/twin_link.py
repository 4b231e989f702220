"""The twin's sensor link: camera, LiDAR, odometry and goal from ``sim serve`` to the agent.

On the car these come from a camera, a serial LiDAR and the vehicle's telemetry; against the twin
they come over this TCP link, next to the vehicle bus (MAVLink/CAN) that carries the commands.
The link also carries what only a simulator has: episode resets and, in lockstep mode, the
"advance one tick" that keeps twin and agent in the same simulated time (so a run through the
buses gives the same metrics as ``sim run``).

Wire format (no pickle, bounded): each message is a 4-byte big-endian length, a UTF-8 JSON header
of that length, then the binary blobs whose sizes the header lists in ``"blobs"``.

- agent -> twin: ``{"op": "reset", "seed", "route", "pedestrians"}``, ``{"op": "step",
  "commands": N}`` (lockstep: advance once the vehicle has received N commands),
  ``{"op": "latest"}`` (real time: the newest sensors), ``{"op": "bye"}``.
- twin -> agent: ``{"op": "sensors", "k", "t", "done", "reason", "goal", "odom_speed",
  "truth": {...}, "progress": {...}, "scan": {...}, "image": [h, w], "blobs": [image, ranges]}``
  or ``{"op": "error", "message"}``.
"""

from __future__ import annotations

import contextlib
import json
import socket
import struct
from dataclasses import dataclass
from typing import Any

import numpy as np

from onboard.types import Image, LaserScan

MAX_HEADER = 64 * 1024
MAX_BLOB = 8 * 1024 * 1024
_LEN = struct.Struct(">I")


class LinkError(OSError):
    """The twin link is down or sent something malformed."""


def send_message(sock: socket.socket, header: dict[str, Any], blobs: tuple[bytes, ...] = ()
                 ) -> None:
    header = dict(header, blobs=[len(b) for b in blobs])
    raw = json.dumps(header, separators=(",", ":")).encode()
    sock.sendall(b"".join([_LEN.pack(len(raw)), raw, *blobs]))


def _recv_exact(sock: socket.socket, n: int) -> bytes:
    buf = bytearray()
    while len(buf) < n:
        chunk = sock.recv(n - len(buf))
        if not chunk:
            raise LinkError("twin link closed by the other side")
        buf += chunk
    return bytes(buf)


def recv_message(sock: socket.socket) -> tuple[dict[str, Any], list[bytes]]:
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
    return header, [_recv_exact(sock, s) for s in sizes]


@dataclass(frozen=True)
class TwinSensors:
    k: int
    t: float
    done: bool
    reason: str | None
    goal: np.ndarray
    odom_speed_mps: float
    image: Image
    scan: LaserScan
    truth: dict[str, float]
    progress: dict[str, float]


def encode_sensors(k: int, t: float, done: bool, reason: str | None, goal, odom_speed: float,
                   rgb: np.ndarray, scan: LaserScan, truth: dict, progress: dict
                   ) -> tuple[dict, tuple[bytes, bytes]]:
    header = {"op": "sensors", "k": k, "t": t, "done": done, "reason": reason,
              "goal": [float(goal[0]), float(goal[1])], "odom_speed": odom_speed,
              "truth": truth, "progress": progress, "image": list(rgb.shape[:2]),
              "scan": {"angle_min": scan.angle_min, "angle_increment": scan.angle_increment,
                       "range_min": scan.range_min, "range_max": scan.range_max}}
    return header, (np.ascontiguousarray(rgb, np.uint8).tobytes(),
                    np.asarray(scan.ranges, "<f4").tobytes())


def decode_sensors(header: dict, blobs: list[bytes]) -> TwinSensors:
    try:
        h, w = header["image"]
        if len(blobs) != 2 or len(blobs[0]) != h * w * 3 or len(blobs[1]) % 4:
            raise ValueError("blob sizes do not match the header")
        t = float(header["t"])
        rgb = np.frombuffer(blobs[0], np.uint8).reshape(h, w, 3)
        s = header["scan"]
        scan = LaserScan(t, float(s["angle_min"]), float(s["angle_increment"]),
                         float(s["range_min"]), float(s["range_max"]),
                         np.frombuffer(blobs[1], "<f4").astype(np.float32))
        return TwinSensors(int(header["k"]), t, bool(header["done"]), header.get("reason"),
                           np.asarray(header["goal"], np.float32), float(header["odom_speed"]),
                           Image(t, rgb), scan, dict(header["truth"]), dict(header["progress"]))
    except (KeyError, TypeError, ValueError) as e:
        raise LinkError(f"malformed sensors message from the twin: {e}") from None


class TwinLinkClient:
    """The agent's side: one TCP connection to ``sim serve``'s sensor link."""

    def __init__(self, address: str, timeout_s: float = 10.0) -> None:
        host, _, port = address.rpartition(":")
        try:
            self.sock = socket.create_connection((host or "127.0.0.1", int(port)), timeout_s)
        except (OSError, ValueError) as e:
            raise LinkError(f"cannot reach the twin's sensor link at {address}: {e} (start it "
                            "with `python -m sim serve ...`)") from None
        self.sock.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)

    def _call(self, header: dict) -> TwinSensors:
        send_message(self.sock, header)
        reply, blobs = recv_message(self.sock)
        if reply.get("op") == "error":
            raise LinkError(f"twin: {reply.get('message')}")
        return decode_sensors(reply, blobs)

    def reset(self, seed: int, route: str, pedestrians: int) -> TwinSensors:
        return self._call({"op": "reset", "seed": seed, "route": route,
                           "pedestrians": pedestrians})

    def step(self, commands: int) -> TwinSensors:
        return self._call({"op": "step", "commands": commands})

    def latest(self) -> TwinSensors:
        return self._call({"op": "latest"})

    def close(self) -> None:
        with contextlib.suppress(OSError):
            send_message(self.sock, {"op": "bye"})
        self.sock.close()
