"""``python -m sim demo``: the README's main command, the whole system on loopback.

Three kinds of process, as on a real deployment: the offboard cloud server (``offboard serve``),
the twin as an ArduPilot Rover on MAVLink or a VESC on CAN (``sim serve``, lockstep, with its
sensor link), and the car's own agent (``onboard drive --profile twin.toml``), run once per
router; ``--parallel N`` routers at once, each lane with a twin and a cloud server of its own.
The twin profiles are written into the run folder, so any run can be repeated by hand.
It prints a paper-style table (FPS measured on the wall clock: real processes ran; energy and the
cloud's delay in the lockstep twin's simulated time, so the same models give the same table on
any machine at any load) and writes
runs/<stamp>/ with each router's MCAP, summary and trajectories, a combined summary.json (each
router's entry has its lockstep ``barrier_timeouts``) and a PNG of the trajectories coloured by
local/cloud decisions. Ctrl-C stops everything cleanly.
"""

from __future__ import annotations

import argparse
import json
import signal
import socket
import subprocess
import sys
import threading
import time
from pathlib import Path

from onboard.argtypes import non_negative_int, positive_float, positive_int
from onboard.loop.routers import ROUTERS
from sim.conditions import CAR_PERIOD_S

DEMO_ROUTERS = ROUTERS
# Crowd, where the routers differ (at High the local head alone reaches nearly every goal); the
# LiDAR router is left to --routers so that the default runs within 10 minutes here
DEFAULT_ROUTERS = tuple(r for r in ROUTERS if r != "lidar")


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def free_udp_port() -> int:
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def wait_for_line(proc: subprocess.Popen, prefix: str, timeout_s: float = 90.0) -> str:
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        line = proc.stdout.readline()
        if not line:
            break
        if prefix in line:
            return line
    raise RuntimeError(f"a process did not start (waiting for {prefix!r}); exit code "
                       f"{proc.poll()}")


class Processes:
    """Child processes started for a run, stopped newest first (the agent before the twin).
    Lanes start and forget theirs from their own threads while Ctrl-C may stop them all."""

    def __init__(self) -> None:
        self.procs: list[subprocess.Popen] = []
        self._lock = threading.Lock()

    def start(self, cmd: list[str], capture: bool = True) -> subprocess.Popen:
        with self._lock:  # a stop_all under way must see it, or it outlives the run
            p = subprocess.Popen(cmd, stdout=subprocess.PIPE, text=True,
                                 start_new_session=True,
                                 stderr=subprocess.STDOUT if capture else None)
            self.procs.insert(0, p)
        return p

    @staticmethod
    def drain(p: subprocess.Popen) -> None:
        """Keep reading a child's output so that a full pipe never blocks it."""
        threading.Thread(target=lambda: [None for _ in p.stdout], daemon=True).start()

    def forget(self, p: subprocess.Popen) -> None:
        """A finished child is not stopped again (a Ctrl-C's stop_all may have taken it)."""
        with self._lock:
            if p in self.procs:
                self.procs.remove(p)

    def stop_all(self) -> None:
        with self._lock:
            procs, self.procs = self.procs, []
        for p in procs:
            if p.poll() is None:
                p.send_signal(signal.SIGTERM)
            try:
                p.wait(timeout=10)
            except subprocess.TimeoutExpired:
                p.kill()


def start_cloud(procs: Processes, models: str) -> str:
    port = free_port()
    server = procs.start([sys.executable, "-m", "offboard", "serve", "--models", models,
                          "--host", "127.0.0.1", "--port", str(port)])
    wait_for_line(server, '"serving"')
    procs.drain(server)
    return f"127.0.0.1:{port}"


def start_twin(procs: Processes, vehicle: str, routes: str, density: str,
               realtime: bool = False, barrier_s: float | None = None,
               appearance: str | None = None) -> tuple[str, str]:
    """``sim serve`` on free ports (``barrier_s``: its lockstep barrier, None the default;
    ``appearance``: a fixed look, ``sim.config.APPEARANCES``); returns (bus URL, sensor link
    address)."""
    if vehicle == "mavlink":
        device, address = "mavlink", "127.0.0.1:0"
    else:  # a CAN bus that crosses processes on loopback, on a port of its own
        device, address = "vesc", f"udp_multicast:239.74.163.2?port={free_udp_port()}"
    cmd = [sys.executable, "-m", "sim", "serve", "--vehicle", device, "--address", address,
           "--link", "127.0.0.1:0", "--routes", routes, "--density", density]
    twin = procs.start(cmd + (["--realtime"] if realtime else [])
                       + ([] if barrier_s is None else ["--barrier-s", str(barrier_s)])
                       + ([] if appearance is None else ["--appearance", appearance]))
    bus = wait_for_line(twin, "connect with ").rsplit("connect with ", 1)[1].strip()
    link = wait_for_line(twin, "twin-link: ").split()[1]
    procs.drain(twin)
    return bus, link


def write_twin_profile(path: Path, vehicle: str, bus: str, link: str, models: str,
                       cloud: str, lockstep: bool = True, supervisor: bool = True,
                       deadline_ms: float = CAR_PERIOD_S * 1e3, latency: str = "none") -> Path:
    """A twin car profile pointing at the processes just started (the cloud deadline is the
    car's period, as in the evaluation's conditions; ``latency`` is emulated on the car's real
    link, wall clock)."""
    from onboard.profile import profile_from_dict, render_profile_toml, twin_profile_data

    data = twin_profile_data("mavlink" if vehicle == "mavlink" else "can", bus, link, lockstep)
    data["models"] = {"bundle": str(Path(models).resolve())}
    data["cloud"] = {"address": cloud, "deadline_ms": deadline_ms, "latency": latency}
    data["safety"] = {"enabled": supervisor}
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text(render_profile_toml(profile_from_dict(data), relative_to=path.parent))
    return path


def start_lane(procs: Processes, args: argparse.Namespace, out: Path, i: int) -> Path:
    """A cloud server and a twin of their own, and the profile that points at them: routers
    driven at once share nothing, so batching or a busy twin cannot make runs differ."""
    cloud = start_cloud(procs, args.models)
    bus, link = start_twin(procs, args.vehicle, args.routes, args.density,
                           barrier_s=args.barrier_s)
    profile = write_twin_profile(out / ("twin.toml" if i == 0 else f"twin-{i + 1}.toml"),
                                 args.vehicle, bus, link, args.models, cloud,
                                 supervisor=not args.no_supervisor)
    print(f"demo: cloud server {cloud}, twin {bus}, sensor link {link}, profile {profile}",
          flush=True)
    return profile


def drive_router(procs: Processes, profile: Path, router: str, args: argparse.Namespace,
                 out: Path) -> tuple[int, dict | None, float]:
    """``onboard drive`` with one router on a lane's twin: (exit code, its JSON, seconds)."""
    t0 = time.monotonic()
    agent = procs.start(
        [sys.executable, "-m", "onboard", "drive", "--profile", str(profile), "--router",
         router, "--episodes", str(args.episodes), "--seed", str(args.seed), "--out",
         str(out / router), "--json"], capture=False)
    stdout, _ = agent.communicate()
    procs.forget(agent)
    if agent.returncode != 0:
        return agent.returncode, None, time.monotonic() - t0
    return 0, json.loads(stdout.strip().splitlines()[-1]), time.monotonic() - t0


def run_demo(args: argparse.Namespace) -> int:
    from onboard.bundle import load_bundle

    unknown = [r for r in args.routers if r not in DEMO_ROUTERS]
    if unknown:
        raise ValueError(f"--routers: unknown {', '.join(unknown)}; choose from "
                         f"{', '.join(DEMO_ROUTERS)}")
    bundle = load_bundle(args.models)  # fail early, with the bundle's own message
    if "onnx" in args.routers and "router" not in bundle.models:
        print(f"demo: {args.models} has no learned router (`make router`): leaving out onnx",
              file=sys.stderr)
        args.routers = [r for r in args.routers if r != "onnx"]
    out = Path(args.out or Path("runs") / time.strftime("%Y%m%d-%H%M%S"))
    procs = Processes()
    interrupted = False

    def on_signal(*_):
        nonlocal interrupted
        interrupted = True
        raise KeyboardInterrupt

    previous = {s: signal.signal(s, on_signal) for s in (signal.SIGINT, signal.SIGTERM)}
    results: dict[str, dict] = {}
    failed: list[int] = []
    try:
        profiles = [start_lane(procs, args, out, i)
                    for i in range(min(args.parallel, len(args.routers)))]
        todo = list(args.routers)
        lock = threading.Lock()

        def lane(profile: Path) -> None:
            while True:
                with lock:
                    if not todo or failed:
                        return
                    router = todo.pop(0)
                code, result, seconds = drive_router(procs, profile, router, args, out)
                with lock:
                    if code != 0:
                        print(f"demo: the agent failed with router {router} (exit {code})",
                              file=sys.stderr)
                        failed.append(code)
                        return
                    results[router] = result
                print(f"demo: router {router} done in {seconds:.0f} s", flush=True)

        threads = [threading.Thread(target=lane, args=(p,), daemon=True) for p in profiles]
        for t in threads:
            t.start()
        for t in threads:
            while t.is_alive():  # a timed join: Ctrl-C reaches this thread
                t.join(0.2)
        if failed:
            return failed[0]
        results = {r: results[r] for r in args.routers}  # the table in the order asked
    except KeyboardInterrupt:
        print("demo: interrupted, shutting down", file=sys.stderr)
    finally:
        procs.stop_all()
        for s, h in previous.items():
            signal.signal(s, h)
    if not results:
        return 130 if interrupted else 1
    write_results(out, results, args)
    return 130 if interrupted else 0


def write_results(out: Path, results: dict[str, dict], args: argparse.Namespace) -> None:
    from onboard.score.report import format_table

    (out / "summary.json").write_text(json.dumps(
        {"routers": {r: v["summary"] for r, v in results.items()},
         "config": {"models": args.models, "routes": args.routes, "density": args.density,
                    "episodes": args.episodes, "seed": args.seed, "vehicle": args.vehicle,
                    "supervisor": not args.no_supervisor}},
        indent=1))
    print(format_table({f"UniLCD agent, {r} router": v["summary"] for r, v in results.items()},
                       "lockstep"))
    timeouts = {r: v["summary"]["barrier_timeouts"] for r, v in results.items()}
    print(f"lockstep barrier timeouts: {timeouts}")
    plot_routers(out, list(results))
    print(f"wrote {out}/ (summary.json, trajectories.png, <router>/run.mcap)")


def plot_routers(out: Path, routers: list[str]) -> None:
    """Each router's trajectories as a PNG, and one PNG with all of them."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.image as mpimg
    import matplotlib.pyplot as plt

    from sim.plot import plot

    images = []
    for r in routers:
        traj = out / r / "trajectories.json"
        if traj.exists():
            doc = json.loads(traj.read_text())
            images.append((r, plot(out / r / "trajectories.png", doc["routes"],
                                   doc["pedestrians"], 0, run=str(traj))))
    if not images:
        return
    fig, axes = plt.subplots(len(images), 1, figsize=(12, 4.2 * len(images)), squeeze=False)
    for ax, (router, path) in zip(axes[:, 0], images, strict=True):
        ax.imshow(mpimg.imread(path))
        ax.set_title(f"router: {router}", fontsize=10)
        ax.axis("off")
    fig.tight_layout()
    fig.savefig(out / "trajectories.png", dpi=100)
    plt.close(fig)


def register(sub) -> None:
    from sim.config import DENSITIES

    p = sub.add_parser("demo", help="cloud server + twin + the car's agent on loopback, every "
                                    "router, one table")
    p.add_argument("--models", default="models/default", help="model bundle (default %(default)s)")
    p.add_argument("--routers", default=",".join(DEFAULT_ROUTERS),
                   type=lambda s: [r for r in s.split(",") if r],
                   help="comma-separated routers to run (default %(default)s)")
    p.add_argument("--parallel", type=positive_int, default=2, metavar="N",
                   help="routers driven at once, each on its own twin and cloud server "
                        "(default 2, one per core here; the table does not depend on it: the "
                        "twin is lockstep and the cloud timed in its simulated time)")
    p.add_argument("--vehicle", choices=("mavlink", "can"), default="mavlink",
                   help="the bus: an ArduPilot Rover on MAVLink or a VESC on CAN")
    p.add_argument("--routes", default="eval", help="route set (train, eval) or a route JSON file")
    p.add_argument("--density", default="crowd", choices=list(DENSITIES),
                   help="pedestrian density (default %(default)s)")
    p.add_argument("--episodes", type=non_negative_int, default=6,
                   help="episodes per router (default 6)")
    p.add_argument("--seed", type=int, default=0, help="seed of the first episode")
    p.add_argument("--barrier-s", type=positive_float, default=None, metavar="S",
                   help="the twins' lockstep barrier (sim serve --barrier-s): a longer one keeps "
                        "a starved agent's ticks in lockstep on a loaded machine")
    p.add_argument("--no-supervisor", action="store_true",
                   help="drive without the LiDAR safety supervisor (the paper's setting)")
    p.add_argument("--out", default=None,
                   help="output folder (default runs/<date-time>/): summary, plot, recordings")
    p.set_defaults(func=run_demo)
