"""``python -m onboard drive``: the UniLCD loop on a car, or against the twin through its buses.

Against the twin (``--twin``), the agent talks to ``sim serve`` exactly as to a car: commands go
over MAVLink or CAN through firmware_bridge, the cloud over gRPC; only the sensors (and episode
resets) come over the twin's sensor link. In lockstep (the default) twin and agent share one
simulated clock: each tick the agent sends its command, then asks the twin to advance.
"""

from __future__ import annotations

import argparse
import json
import signal
import subprocess
import sys
import threading
import time
from dataclasses import dataclass
from pathlib import Path

from onboard.agent import Agent, AgentConfig, TickOutput

STAMP_FORMAT = "%Y%m%d-%H%M%S"


class DriveError(ValueError):
    """A setup problem a user can fix (printed as one line)."""


@dataclass
class EpisodeOutcome:
    route: str
    seed: int
    reason: str
    steps: int
    stats: object  # sim.metrics.EpisodeStats
    trajectory: list  # (t, x, y, cloud)


def build_agent(models: str, router: str, cloud_address: str | None, *, supervisor: bool,
                mode: str = "deadline", deadline_s: float = 0.03, token_file: str | None = None,
                period: int = 5, lidar_threshold_m: float = 2.0, providers=("cpu",),
                threads: int = 1, fp16: bool = True, history: int = 4,
                supervisor_config=None) -> Agent:
    from onboard.bundle import load_bundle
    from onboard.routers import make_router
    from onboard.safety import SafetySupervisor

    bundle = load_bundle(models)
    cloud = None
    if router != "local":
        if not cloud_address:
            raise DriveError(f"router {router!r} needs a cloud server: pass --cloud HOST:PORT "
                             "(start one with `python -m offboard serve --models DIR`)")
        cloud = grpc_cloud(cloud_address, token_file, fp16)
        if not cloud.client.wait_ready(timeout_s=2.0):
            print(f"warning: cloud server {cloud_address} is not answering; driving on the local "
                  "policy until it does (start it with `python -m offboard serve`)",
                  file=sys.stderr, flush=True)
    return Agent(bundle, make_router(router, period=period, lidar_threshold_m=lidar_threshold_m,
                                     bundle=bundle, providers=providers, threads=threads),
                 cloud, SafetySupervisor(supervisor_config) if supervisor else None,
                 AgentConfig(mode=mode, deadline_s=deadline_s, history=history), providers,
                 threads)


def agent_from_profile(prof) -> Agent:
    """The agent a car profile describes (models, router, cloud, safety)."""
    from onboard.safety import SupervisorConfig

    sc = prof.safety
    return build_agent(
        str(prof.models.bundle), prof.router.kind, prof.cloud.address, supervisor=sc.enabled,
        mode="blocking" if prof.cloud.mode == "blocking" else "deadline",
        deadline_s=prof.cloud.deadline_s,
        token_file=str(prof.cloud.token_file) if prof.cloud.token_file else None,
        period=prof.router.period, lidar_threshold_m=prof.router.lidar_threshold_m,
        providers=prof.models.providers, threads=prof.models.threads,
        fp16=prof.cloud.payload == "fp16", history=prof.router.history,
        supervisor_config=SupervisorConfig(
            enabled=sc.enabled, ttc_brake_s=sc.ttc_brake_s, ttc_slow_s=sc.ttc_slow_s,
            min_clearance_m=sc.min_clearance_m, corridor_half_width_m=sc.corridor_half_width_m,
            slow_speed_mps=sc.slow_speed_mps))


def grpc_cloud(address: str, token_file: str | None, fp16: bool = True):
    from onboard.cloud_client import CloudClient
    from onboard.cloud_link import GrpcCloud

    client = CloudClient(address, token_file=token_file, fp16=fp16)
    return GrpcCloud(client, "embedding", 24 * 24 * (2 if fp16 else 4) + 8)


def spawn_twin(vehicle: str, routes: str, density: str, extra: list[str]) -> tuple[
        subprocess.Popen, str, str]:
    """Start ``sim serve`` in lockstep on free ports; returns (process, link address, bus URL)."""
    if vehicle == "mavlink":
        device, address = "mavlink", "127.0.0.1:0"
    else:  # a VESC on a CAN bus that crosses processes on loopback, on a port of its own
        device, address = "vesc", f"udp_multicast:239.74.163.2?port={_free_udp_port()}"
    cmd = [sys.executable, "-m", "sim", "serve", "--vehicle", device, "--address", address,
           "--link", "127.0.0.1:0", "--routes", routes, "--density", density, *extra]
    proc = subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
    link = bus = None
    deadline = time.monotonic() + 60
    while time.monotonic() < deadline and (link is None or bus is None):
        line = proc.stdout.readline()
        if not line:
            break
        if line.startswith("twin-link: "):
            link = line.split()[1]
        elif "connect with " in line:
            bus = line.rsplit("connect with ", 1)[1].strip()
    if link is None or bus is None:
        proc.kill()
        raise DriveError("could not start the twin (`python -m sim serve`); run it by hand to "
                         "see why")
    threading.Thread(target=lambda: [None for _ in proc.stdout], daemon=True).start()
    return proc, link, bus


def _free_udp_port() -> int:
    import socket

    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def drive_twin_episodes(agent: Agent, vehicle, link, plan, pedestrians: int, recorder=None,
                        progress=None, stop: threading.Event | None = None
                        ) -> list[EpisodeOutcome]:
    """Lockstep episodes through the buses; the books are kept as ``sim.runner`` keeps them."""
    from sim.runner import Decision, DecisionBook

    outcomes = []
    for route, seed in plan:
        sensors = link.reset(seed, route, pedestrians)
        agent.reset(seed)
        book = DecisionBook()
        traj = [(sensors.t, sensors.truth["x"], sensors.truth["y"], 0.0)]
        while not (stop and stop.is_set()):
            out = agent.tick(sensors.t, sensors.image.rgb, sensors.goal, sensors.scan,
                             sensors.odom_speed_mps)
            energy_before = book.energy_J
            book.add(Decision(out.command, out.cloud_request, out.bytes_sent, out.decision_s,
                              out.new_decision, out.source))
            cmd = out.command
            vehicle.command(cmd.steering_rad, cmd.speed_mps)
            if recorder is not None:
                record_tick(recorder, sensors, out, book.energy_J - energy_before)
            sensors = link.step([cmd.steering_rad, cmd.speed_mps])
            traj.append((sensors.t, sensors.truth["x"], sensors.truth["y"],
                         float(out.source in ("cloud", "hold"))))
            if sensors.done:
                break
        pr = sensors.progress
        payload = agent.cloud.bytes_per_request if agent.cloud else 0
        stats = book.stats(route_length_m=pr["route_length_m"], progress_m=pr["progress_m"],
                           distance_m=pr["distance_m"], collisions=pr["collisions"],
                           max_deviation_m=pr["max_deviation_m"],
                           success=sensors.reason == "goal", payload_bytes=payload)
        outcomes.append(EpisodeOutcome(route, seed, sensors.reason or "stopped", sensors.k,
                                       stats, traj))
        if progress is not None:
            progress(outcomes[-1])
        if stop and stop.is_set():
            break
    return outcomes


def record_tick(recorder, sensors, out: TickOutput, energy_J: float) -> None:
    t = sensors.t
    recorder.image(t, sensors.image.rgb)
    recorder.scan(t, sensors.scan)
    recorder.scalars("/agent/decision", t, {
        "source": out.source, "cloud_request": out.cloud_request, "bytes_sent": out.bytes_sent,
        "steering_rad": out.command.steering_rad, "speed_mps": out.command.speed_mps,
        "policy_speed_mps": out.policy_command.speed_mps,
        "local_steering": float(out.local_action[0]), "local_speed": float(out.local_action[1]),
        "decision_s": out.decision_s, "energy_J": energy_J})
    recorder.scalars("/agent/timing_ms", t, {k: v * 1e3 for k, v in out.timings.items()})
    if out.verdict is not None and out.verdict.intervened:
        recorder.scalars("/safety/intervention", t, {
            "reason": out.verdict.reason, "free_m": min(out.verdict.free_m, 1e3),
            "from_speed_mps": out.policy_command.speed_mps, "to_speed_mps": out.command.speed_mps})


def summarize_outcomes(outcomes: list[EpisodeOutcome]) -> dict:
    from sim.metrics import episode_metrics, summarize

    summary = summarize([o.stats for o in outcomes])
    episodes = []
    for o in outcomes:
        m = episode_metrics(o.stats)
        episodes.append({"route": o.route, "seed": o.seed, "reason": o.reason, "steps": o.steps,
                         **{k: round(v, 6) for k, v in vars(m).items()}})
    return {"summary": {k: round(v, 6) if isinstance(v, float) else v
                        for k, v in summary.items()}, "episodes": episodes}


def run_twin(args: argparse.Namespace) -> int:
    from firmware_bridge.config import BridgeConfig, Limits
    from firmware_bridge.connect import open_vehicle
    from onboard.twin_link import TwinLinkClient
    from sim.config import pedestrian_count
    from sim.routes import load_routes
    from sim.runner import episode_plan

    if args.profile:  # the profile alone picks the bus, the router, the models, the cloud
        from onboard.profile import load_profile

        prof = load_profile(args.profile)
        args.vehicle, args.router = prof.vehicle.backend, prof.router.kind
        agent = agent_from_profile(prof)
    else:
        agent = build_agent(args.models, args.router, args.cloud,
                            supervisor=not args.no_supervisor, mode=args.cloud_mode,
                            deadline_s=args.deadline_ms / 1000, token_file=args.token_file,
                            period=args.period)
    proc = None
    link_address, bus = args.twin_address, args.vehicle_url
    if link_address is None:
        proc, link_address, spawned_bus = spawn_twin(args.vehicle, args.routes, args.density,
                                                     ["--seed", str(args.seed)])
        bus = bus or spawned_bus
    if bus is None:
        raise DriveError("--twin-address needs --vehicle-url (the bus the twin serves on)")
    # the twin models the servo and the motor; the bridge's own slew limits would only lag it
    cfg = BridgeConfig(limits=Limits(steering_slew_rad_s=100.0, accel_mps2=100.0,
                                     decel_mps2=100.0)).with_url(args.vehicle, bus)
    vehicle = open_vehicle(config=cfg)
    stop = threading.Event()
    previous = {s: signal.signal(s, lambda *_: stop.set()) for s in (signal.SIGINT,
                                                                      signal.SIGTERM)}
    recorder = None
    try:
        link = TwinLinkClient(link_address)
        vehicle.connect()
        vehicle.arm()
        out_dir = Path(args.out or Path("runs") / time.strftime(STAMP_FORMAT))
        out_dir.mkdir(parents=True, exist_ok=True)
        recorder = open_recorder(out_dir / "run.mcap")
        routes = [r.name for r in load_routes(args.routes)]
        n_peds = pedestrian_count(None if args.pedestrians is not None else args.density,
                                  args.pedestrians)
        plan = list(episode_plan(routes, args.episodes, args.seed))
        report = progress_printer(args.router, len(plan))
        outcomes = drive_twin_episodes(agent, vehicle, link, plan, n_peds, recorder, report, stop)
        link.close()
    finally:
        if recorder is not None:
            recorder.close()
        vehicle.close()
        if proc is not None:
            proc.terminate()
            proc.wait(timeout=10)
        for s, h in previous.items():
            signal.signal(s, h)
    result = summarize_outcomes(outcomes)
    result["config"] = {"router": args.router, "vehicle": args.vehicle, "routes": args.routes,
                        "pedestrians": n_peds, "seed": args.seed, "episodes": len(outcomes)}
    (out_dir / "summary.json").write_text(json.dumps(result, indent=1))
    save_plot(out_dir, outcomes, args.routes, n_peds)
    if args.json:
        print(json.dumps(result))
    else:
        from sim.cli import format_table

        print(format_table({f"agent {args.router}": result["summary"]}))
        print(f"wrote {out_dir}/summary.json, run.mcap, trajectories.png")
    return 0


def open_recorder(path: Path):
    try:
        from onboard.telemetry import Recorder
    except ImportError:
        return None
    return Recorder(path)


def save_plot(out_dir: Path, outcomes: list[EpisodeOutcome], routes: str, pedestrians: int
              ) -> None:
    import numpy as np

    from sim.plot import plot, save_trajectories

    class _Rec:  # what save_trajectories reads
        def __init__(self, o):
            self.route, self.seed, self.reason = o.route, o.seed, o.reason
            self.trajectory = np.asarray(o.trajectory)

    traj = out_dir / "trajectories.json"
    save_trajectories(traj, [_Rec(o) for o in outcomes], routes, pedestrians)
    plot(out_dir / "trajectories.png", routes, pedestrians, 0, run=str(traj))


def progress_printer(name: str, total: int):
    def report(o: EpisodeOutcome) -> None:
        from sim.metrics import episode_metrics

        m = episode_metrics(o.stats)
        print(f"[{name}] episode {o.seed} {o.route}: {o.reason}, RC {m.RC:.1f}, NS {m.NS:.1f}, "
              f"cloud {m.cloud_fraction:.0%}", file=sys.stderr, flush=True)
    return report


def cmd_drive(args: argparse.Namespace) -> int:
    if args.twin:
        return run_twin(args)
    if not args.profile:
        raise DriveError("give --profile FILE (a car) or --twin (the simulator)")
    from onboard.car import run_car

    return run_car(args)


def register(sub) -> None:
    p = sub.add_parser("drive", help="run the UniLCD loop on a car (--profile) or the twin (--twin)")
    p.add_argument("--profile", default=None, help="car profile TOML (`python -m onboard init`)")
    p.add_argument("--twin", action="store_true", help="drive the PyBullet twin through its buses")
    p.add_argument("--twin-address", default=None,
                   help="sensor link of a running `sim serve` (default: spawn one)")
    p.add_argument("--vehicle", choices=("mavlink", "can"), default="mavlink")
    p.add_argument("--vehicle-url", default=None, help="bus URL of the twin's vehicle")
    p.add_argument("--models", default="models/default")
    p.add_argument("--router", default="lidar",
                   choices=["local", "cloud", "periodic", "lidar", "onnx"])
    p.add_argument("--period", type=int, default=5)
    p.add_argument("--cloud", default=None, metavar="HOST:PORT",
                   help="offboard server (`python -m offboard serve`)")
    p.add_argument("--token-file", default=None)
    p.add_argument("--cloud-mode", choices=("deadline", "blocking"), default="deadline")
    p.add_argument("--deadline-ms", type=float, default=30.0)
    p.add_argument("--no-supervisor", action="store_true")
    p.add_argument("--routes", default="eval")
    p.add_argument("--density", default="high", choices=["low", "medium", "high", "crowd"])
    p.add_argument("--pedestrians", type=int, default=None)
    p.add_argument("--episodes", type=int, default=6)
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--out", default=None, help="run folder (default runs/<stamp>)")
    p.add_argument("--seconds", type=float, default=None,
                   help="on a car: stop after this long (default: until Ctrl-C / SIGTERM)")
    p.add_argument("--json", action="store_true")
    p.set_defaults(func=cmd_drive)
