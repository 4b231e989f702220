"""``python -m sim plot``: top-down PNG of routes, obstacles, pedestrians' paths and trajectories.

Trajectories are coloured by the decision that produced each step: local (blue) or cloud (orange).
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

import numpy as np

from sim.pedestrians import ALONG, CROSSING, STANDING, spawn_crowd
from sim.routes import Route, load_routes

PED_COLOURS = {CROSSING: "tab:red", ALONG: "tab:purple", STANDING: "tab:brown"}


def draw_episode(ax, route: Route, seed: int, pedestrians: int, trajectory: np.ndarray | None,
                 title: str) -> None:
    import matplotlib.patches as mp

    from sim.config import PedestrianConfig
    from sim.world import episode_rng

    line = route.line
    ax.plot(*line.points.T, color="0.6", lw=6, alpha=0.35, solid_capstyle="round")
    ax.plot(*line.points.T, color="0.3", lw=0.8, ls="--")
    for o in route.obstacles:
        if o.is_round:
            ax.add_patch(mp.Circle((o.x, o.y), max(o.radius, 0.08), color="k"))
        else:
            ax.add_patch(mp.Polygon(o.box().corners(), closed=True, color="0.25"))
    crowd = spawn_crowd(line, pedestrians, episode_rng(seed), PedestrianConfig())
    for k in range(crowd.n):
        colour = PED_COLOURS[int(crowd.kind[k])]
        ax.plot([crowd.a[k, 0], crowd.b[k, 0]], [crowd.a[k, 1], crowd.b[k, 1]], color=colour,
                lw=0.8, alpha=0.6)
        ax.plot(*crowd.positions()[k], "o", color=colour, ms=2.5)
    if trajectory is not None and len(trajectory) > 1:
        xy, cloud = trajectory[:, 1:3], trajectory[1:, 3] > 0.5
        for flag, colour in ((False, "tab:blue"), (True, "tab:orange")):
            seg = np.where(cloud == flag)[0]
            if len(seg):
                ax.scatter(xy[seg + 1, 0], xy[seg + 1, 1], s=2, color=colour,
                           label="cloud" if flag else "local")
    ax.plot(*line.points[0], "g^", ms=7)
    ax.plot(*line.points[-1], "r*", ms=9)
    ax.set_aspect("equal")
    ax.set_title(title, fontsize=8)
    ax.tick_params(labelsize=6)


def plot(out: str | Path, routes: str, pedestrians: int, seed: int, run: str | None = None,
         only: str | None = None) -> Path:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    by_name = {r.name: r for r in load_routes(routes)}
    if run:
        doc = json.loads(Path(run).read_text())
        pedestrians = doc["pedestrians"]
        items = [(by_name[e["route"]], e["seed"], np.asarray(e["trajectory"]),
                  f"{e['route']} seed {e['seed']}: {e['reason']}") for e in doc["episodes"]]
    else:
        names = [only] if only else list(by_name)
        missing = [n for n in names if n not in by_name]
        if missing:
            raise ValueError(f"unknown route {missing[0]!r}; have {', '.join(by_name)}")
        items = [(by_name[n], seed + i, None, f"{n} seed {seed + i}") for i, n in enumerate(names)]
    cols = min(3, len(items))
    rows = int(np.ceil(len(items) / cols))
    fig, axes = plt.subplots(rows, cols, figsize=(4.2 * cols, 4.0 * rows), squeeze=False)
    for ax, (route, s, traj, title) in zip(axes.flat, items, strict=False):
        draw_episode(ax, route, s, pedestrians, traj, title)
    for ax in list(axes.flat)[len(items):]:
        ax.axis("off")
    handles, labels = axes.flat[0].get_legend_handles_labels()
    if handles:
        fig.legend(handles, labels, loc="upper right", markerscale=4)
    fig.suptitle(f"{pedestrians} pedestrians (red crossing, purple walking along, brown standing)",
                 fontsize=9)
    fig.tight_layout()
    out = Path(out)
    out.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(out, dpi=110)
    plt.close(fig)
    return out


def cmd_plot(args: argparse.Namespace) -> int:
    from sim.args import pedestrians_of

    print(plot(args.out, args.routes, pedestrians_of(args), args.seed, args.run, args.route))
    return 0


def register(sub) -> None:
    from sim.args import add_world_args

    p = sub.add_parser("plot", help="draw a top-down PNG of routes, pedestrians and trajectories")
    p.add_argument("--out", default="runs/twin.png", help="PNG file to write")
    p.add_argument("--run", default=None, metavar="FILE",
                   help="trajectories saved by `sim run --trajectories FILE`")
    p.add_argument("--route", default=None, help="only this route (by name)")
    add_world_args(p)
    p.set_defaults(func=cmd_plot)
