"""Command-line arguments the twin's commands share: the scenario (density, routes, seed) and
the twin's settings, and their parsing into a ``TwinConfig``."""

from __future__ import annotations

import argparse
from dataclasses import replace

from onboard.argtypes import non_negative_int
from sim.config import APPEARANCES, DENSITIES, TwinConfig, appearance_named
from sim.routes import ROUTE_SETS


def parse_resolution(text: str) -> tuple[int, int]:
    try:
        w, h = (int(v) for v in text.lower().split("x"))
    except ValueError:
        raise argparse.ArgumentTypeError(f"resolution must look like 96x96, got {text!r}") from None
    return w, h


def add_density_args(p: argparse.ArgumentParser) -> None:
    """How many pedestrians: --density or --pedestrians (``pedestrians_of``)."""
    p.add_argument("--density", choices=list(DENSITIES), default="high",
                   help="pedestrians along the route: low 5, medium 15, high 30, crowd 70")
    p.add_argument("--pedestrians", type=non_negative_int, default=None,
                   help="an explicit pedestrian count (overrides --density)")


def add_world_args(p: argparse.ArgumentParser) -> None:
    """The scenario flags shared by run, bench, plot, serve, demo."""
    add_density_args(p)
    p.add_argument("--routes", default="eval",
                   help=f"route set ({', '.join(ROUTE_SETS)}) or a route JSON file")
    p.add_argument("--seed", type=int, default=0, help="seed of the first episode")
    p.add_argument("--camera", type=parse_resolution, default=(96, 96), metavar="WxH",
                   help="camera resolution, up to 480x480 (default 96x96)")
    p.add_argument("--max-speed", type=float, default=1.5, help="car max speed, m/s")


def add_appearance_arg(p: argparse.ArgumentParser) -> None:
    """``--appearance NAME``: a fixed look for evaluation (``sim.config.APPEARANCES``)."""
    p.add_argument("--appearance", default=None, metavar="NAME",
                   help="evaluate under a fixed unseen look: " + ", ".join(APPEARANCES)
                        + " (default: the twin's usual per-episode weather)")


def world_config(args: argparse.Namespace) -> TwinConfig:
    cfg = TwinConfig().with_resolution(*args.camera)
    cfg = replace(cfg, car=replace(cfg.car, max_speed_mps=args.max_speed))
    name = getattr(args, "appearance", None)
    return replace(cfg, randomize=True, appearance=appearance_named(name)) if name else cfg


def pedestrians_of(args: argparse.Namespace) -> int:
    """--pedestrians if given, else the count of --density."""
    from sim.config import pedestrian_count

    return pedestrian_count(None if args.pedestrians is not None else args.density,
                            args.pedestrians)
