"""``python -m onboard demo``: the README's main command, the whole system on loopback.

Three processes, as on a real deployment: the offboard cloud server (``offboard serve``), the twin
as an ArduPilot Rover on MAVLink (``sim serve``, lockstep, with its sensor link), and the onboard
agent (``onboard drive --twin``), run once per router. It prints a paper-style table and writes
runs/<stamp>/ with each router's MCAP and summary, a combined summary.json, and a PNG of the
trajectories coloured by local/cloud decisions. Ctrl-C stops everything cleanly.
"""

from __future__ import annotations

import argparse
import json
import signal
import socket
import subprocess
import sys
import time
from pathlib import Path

DEMO_ROUTERS = ("local", "cloud", "periodic", "lidar")


def free_port() -> int:
    with socket.socket() as s:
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
    raise RuntimeError(f"a demo process did not start (waiting for {prefix!r}); exit code "
                       f"{proc.poll()}")


def run_demo(args: argparse.Namespace) -> int:
    from onboard.bundle import load_bundle

    load_bundle(args.models)  # fail early, with the bundle's own message
    out = Path(args.out or Path("runs") / time.strftime("%Y%m%d-%H%M%S"))
    out.mkdir(parents=True, exist_ok=True)
    py = sys.executable
    port = free_port()
    procs: list[subprocess.Popen] = []

    def start(cmd: list[str]) -> subprocess.Popen:
        p = subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True,
                             start_new_session=True)
        procs.append(p)
        return p

    interrupted = False

    def on_signal(*_):
        nonlocal interrupted
        interrupted = True
        raise KeyboardInterrupt

    previous = {s: signal.signal(s, on_signal) for s in (signal.SIGINT, signal.SIGTERM)}
    results: dict[str, dict] = {}
    try:
        server = start([py, "-m", "offboard", "serve", "--models", args.models, "--host",
                        "127.0.0.1", "--port", str(port)])
        wait_for_line(server, '"serving"')
        twin = start([py, "-m", "sim", "serve", "--vehicle", "mavlink", "--address",
                      "127.0.0.1:0", "--link", "127.0.0.1:0", "--routes", args.routes,
                      "--density", args.density])
        bus = wait_for_line(twin, "connect with ").rsplit("connect with ", 1)[1].strip()
        link = wait_for_line(twin, "twin-link: ").split()[1]
        print(f"demo: cloud server 127.0.0.1:{port}, twin rover {bus}, sensor link {link}",
              flush=True)
        for router in args.routers:
            t0 = time.monotonic()
            agent = subprocess.Popen(
                [py, "-m", "onboard", "drive", "--twin", "--twin-address", link,
                 "--vehicle-url", bus, "--models", args.models, "--router", router,
                 "--cloud", f"127.0.0.1:{port}", "--routes", args.routes, "--density",
                 args.density, "--episodes", str(args.episodes), "--seed", str(args.seed),
                 "--out", str(out / router), "--json"],
                stdout=subprocess.PIPE, text=True, start_new_session=True)
            procs.insert(0, agent)  # stopped first on Ctrl-C, so it closes its recording
            stdout, _ = agent.communicate()
            procs.remove(agent)
            if agent.returncode != 0:
                print(f"demo: the agent failed with router {router} (exit {agent.returncode})",
                      file=sys.stderr)
                return agent.returncode
            results[router] = json.loads(stdout.strip().splitlines()[-1])
            print(f"demo: router {router} done in {time.monotonic() - t0:.0f} s", flush=True)
    except KeyboardInterrupt:
        print("demo: interrupted, shutting down", file=sys.stderr)
    finally:
        for p in procs:  # the agent first (it stops the car and closes its MCAP), then the rest
            if p.poll() is None:
                p.send_signal(signal.SIGTERM)
            try:
                p.wait(timeout=10)
            except subprocess.TimeoutExpired:
                p.kill()
        for s, h in previous.items():
            signal.signal(s, h)
    if not results:
        return 130 if interrupted else 1
    write_results(out, results, args)
    return 130 if interrupted else 0


def write_results(out: Path, results: dict[str, dict], args: argparse.Namespace) -> None:
    from sim.cli import format_table

    (out / "summary.json").write_text(json.dumps(
        {"routers": {r: v["summary"] for r, v in results.items()},
         "config": {"models": args.models, "routes": args.routes, "density": args.density,
                    "episodes": args.episodes, "seed": args.seed}}, indent=1))
    print(format_table({f"UniLCD agent, {r} router": v["summary"] for r, v in results.items()}))
    combine_plots(out, list(results))
    print(f"wrote {out}/ (summary.json, trajectories.png, <router>/run.mcap)")


def combine_plots(out: Path, routers: list[str]) -> None:
    """One PNG: the first episodes of each router side by side (each also has its own)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.image as mpimg
    import matplotlib.pyplot as plt

    images = [(r, out / r / "trajectories.png") for r in routers
              if (out / r / "trajectories.png").exists()]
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
    p = sub.add_parser("demo", help="server + twin + agent on loopback, every router, one table")
    p.add_argument("--models", default="models/default", help="model bundle (default %(default)s)")
    p.add_argument("--routers", default=",".join(DEMO_ROUTERS),
                   type=lambda s: [r for r in s.split(",") if r],
                   help="comma-separated routers to run, one after another (default %(default)s)")
    p.add_argument("--routes", default="eval", help="route set (train, eval) or a route JSON file")
    p.add_argument("--density", default="high", choices=["low", "medium", "high", "crowd"],
                   help="pedestrian density (default %(default)s)")
    p.add_argument("--episodes", type=int, default=6, help="episodes per router (default 6)")
    p.add_argument("--seed", type=int, default=0, help="seed of the first episode")
    p.add_argument("--out", default=None,
                   help="output folder (default runs/<date-time>/): summary, plot, recordings")
    p.set_defaults(func=run_demo)
