"""Count the project files and functions one car tick passes through (docs/architecture.md).

One ``ControlLoop.tick`` as on a car: ``CarPorts`` over the real camera and X2 LiDAR classes
(their newest-value boxes filled, as their driver threads would), the bridge's ``SafeVehicle``
over the CAN backend to the twin's mock VESC on a virtual bus, the shipped bundle's local head,
the safety supervisor, and either the local router or the cloud router with the car's gRPC
``CloudClient`` against an in-process cloud server. The tick's own thread is profiled; the
bridge's sender thread, the VESC and the gRPC threads are not counted.

    python tools/count_tick.py [--json] [--functions]
"""

from __future__ import annotations

import argparse
import json
import sys
import threading
import uuid
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
MODELS = ROOT / "models" / "default"


def sensors(now: float):
    """The real driver classes, their boxes filled without opening a device."""
    from onboard.sensors.camera import Camera
    from onboard.sensors.latest import Latest
    from onboard.sensors.lidar_x2 import X2Lidar
    from onboard.types import Image, LaserScan

    camera, lidar = Camera.__new__(Camera), X2Lidar.__new__(X2Lidar)
    camera._latest, lidar._latest = Latest(), Latest()
    camera._latest.put(Image(now, np.full((96, 96, 3), 128, np.uint8)))
    lidar._latest.put(LaserScan(now, -np.pi, 2 * np.pi / 360, 0.1, 8.0,
                                np.full(360, 8.0, np.float32)))
    return camera, lidar


class Tracer:
    """Project functions called on this thread while it is on."""

    def __init__(self) -> None:
        self.calls: set[tuple[str, str]] = set()

    def __call__(self, frame, event, arg) -> None:
        if event != "call":
            return
        path = Path(frame.f_code.co_filename)
        if path.is_relative_to(ROOT) and "tools" not in path.parts and \
                "site-packages" not in path.parts:  # a venv inside the checkout is not ours
            self.calls.add((path.relative_to(ROOT).as_posix(), frame.f_code.co_qualname))


def count(router: str) -> dict:
    from firmware_bridge.connect import open_vehicle
    from onboard.bundle import load_bundle
    from onboard.cloud.client import CloudClient
    from onboard.loop.agent import Agent, AgentConfig
    from onboard.loop.control import CarPorts, ControlLoop
    from onboard.loop.route import Polyline, RouteTracker
    from onboard.loop.routers import CloudRouter, LocalRouter
    from onboard.loop.safety import SafetySupervisor
    from sim.devices.vesc import MockVesc
    from sim.serve import KinematicTwin, Server

    url = f"can:virtual:{uuid.uuid4().hex}"
    device, stop = MockVesc(url), threading.Event()
    twin = threading.Thread(target=Server(KinematicTwin(0.01), device, io_rate_hz=200).run,
                            args=(stop,), daemon=True)
    twin.start()
    vehicle = open_vehicle("can", url)
    vehicle.connect()
    vehicle.arm()
    server = cloud = None
    if router == "cloud":
        from offboard.serving.server import InferenceServer, ServerConfig

        server = InferenceServer.from_bundle(MODELS, ServerConfig(port=0, log_every_s=0)).start()
        cloud = CloudClient(f"127.0.0.1:{server.port}")
        cloud.wait_ready(30)
    agent = Agent(load_bundle(MODELS), CloudRouter() if router == "cloud" else LocalRouter(),
                  cloud, SafetySupervisor(), AgentConfig(deadline_s=5.0))
    import time

    while vehicle.telemetry().speed_t is None:  # the VESC's first status frame
        time.sleep(0.01)
    now = time.monotonic()
    tracker = RouteTracker(Polyline(np.array([[0.0, 0.0], [20.0, 0.0]])))
    loop = ControlLoop(agent, CarPorts(*sensors(now), vehicle, tracker), vehicle)
    loop.tick(0, now)  # warm: first-call imports and allocations are not a tick
    camera, lidar = sensors(time.monotonic())
    loop.ports.camera, loop.ports.lidar = camera, lidar
    tracer = Tracer()
    sys.setprofile(tracer)
    out = loop.tick(1, time.monotonic())
    sys.setprofile(None)
    assert out is not None and out.source == router, (router, loop.sources, loop.last_error)
    for closing in (vehicle, cloud):
        if closing is not None:
            closing.close()
    if server is not None:
        server.stop(grace=0)
    stop.set()
    twin.join(2)
    device.close()
    files = sorted({f for f, _ in tracer.calls})
    return {"router": router, "files": len(files), "functions": len(tracer.calls),
            "file_list": files, "function_list": sorted(f"{f}:{q}" for f, q in tracer.calls)}


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--json", action="store_true", help="one JSON object")
    ap.add_argument("--functions", action="store_true", help="list the functions too")
    args = ap.parse_args(argv)
    result = {r: count(r) for r in ("local", "cloud")}
    if args.json:
        print(json.dumps(result))
        return 0
    for r in result.values():
        print(f"{r['router']} tick: {r['files']} files, {r['functions']} functions")
        for f in r["function_list"] if args.functions else r["file_list"]:
            print(f"  {f}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
