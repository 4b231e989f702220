"""Routes (waypoint lists <= 40 m) and the static obstacles beside them.

Route sets ship as JSON in sim/data/ (``train``: 12 routes, ``validation``: 6 and ``eval``: 6
held-out routes) and are reproduced by ``python -m sim routes --regenerate``. A route file of your
own can be passed anywhere a set name is accepted. Format ``unilcd-routes/1``::

    {"format": "unilcd-routes/1", "routes": [{"name": "s_curve", "waypoints": [[x, y], ...],
      "obstacles": [{"kind": "pole", "x": 1, "y": 2, "radius": 0.08, "height": 2.0},
                    {"kind": "bench"|"wall", "x", "y", "yaw", "length", "width", "height"}]}]}

The evaluation protocol's three splits (``SPLITS``) are route sets with seed bases, disjoint by
route (tests/sim/test_splits.py): ``train`` (what models and routers learn on: training draws its
episode seeds freely on these routes, so no seed of them can be held out), ``validation`` (every
choice: margins, thresholds, periods, checkpoints, recipes) and ``evaluation`` (the final
tables only; its routes and seeds are those the tables always used, so earlier rows compare).
The validation routes are new shapes made by the same generator with their own seed, added
after the other two sets, which regenerate byte for byte as before.
"""

from __future__ import annotations

import json
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from sim.geometry import Box2D, Polyline, box_circle_distance

FORMAT = "unilcd-routes/1"
DATA = Path(__file__).parent / "data"
ROUTE_SETS = ("train", "validation", "eval")
MAX_ROUTE_M = 40.0
SPACING_M = 0.25
CLEARANCE_M = 1.1  # free corridor half-width kept around every route


class RouteError(ValueError):
    """A route file that cannot be used."""


@dataclass(frozen=True)
class Obstacle:
    kind: str  # "pole" | "bench" | "wall"
    x: float
    y: float
    yaw: float = 0.0
    length: float = 0.0
    width: float = 0.0
    height: float = 1.0
    radius: float = 0.0

    @property
    def is_round(self) -> bool:
        return self.kind == "pole"

    def box(self) -> Box2D:
        return Box2D(self.x, self.y, self.yaw, self.length / 2, self.width / 2)

    def to_json(self) -> dict:
        keys = ("kind", "x", "y", "radius", "height") if self.is_round else (
            "kind", "x", "y", "yaw", "length", "width", "height")
        return {k: (round(v, 4) if isinstance(v, float) else v)
                for k, v in ((k, getattr(self, k)) for k in keys)}


@dataclass(frozen=True)
class Route:
    name: str
    waypoints: np.ndarray  # (N, 2) float64
    obstacles: tuple[Obstacle, ...]

    @property
    def line(self) -> Polyline:
        return Polyline(self.waypoints)

    @property
    def length(self) -> float:
        return self.line.length


def load_routes(which: str | Path) -> list[Route]:
    """A set name (``train``/``eval``) or a path to a route JSON file."""
    path = DATA / f"routes_{which}.json" if str(which) in ROUTE_SETS else Path(which)
    if not path.is_file():
        raise RouteError(f"route file {path} not found (use --routes "
                         f"{', '.join(ROUTE_SETS)} or a path to a unilcd-routes/1 JSON file)")
    try:
        doc = json.loads(path.read_text())
    except (json.JSONDecodeError, UnicodeDecodeError) as e:
        raise RouteError(f"route file {path} is not valid JSON: {e}") from None
    if not isinstance(doc, dict) or doc.get("format") != FORMAT:
        raise RouteError(f"route file {path}: 'format' must be {FORMAT!r}")
    routes = [_route_from_json(r, f"{path} routes[{i}]") for i, r in enumerate(doc.get("routes", []))]
    if not routes:
        raise RouteError(f"route file {path} holds no routes")
    return routes


def _route_from_json(r: dict, where: str) -> Route:
    try:
        wps = np.asarray(r["waypoints"], dtype=np.float64)
        obstacles = tuple(Obstacle(**o) for o in r.get("obstacles", []))
        route = Route(str(r["name"]), wps, obstacles)
        length = route.length
    except (KeyError, TypeError, ValueError) as e:
        raise RouteError(f"{where}: {e}") from None
    if length > MAX_ROUTE_M + 1e-6:
        raise RouteError(f"{where}: route '{route.name}' is {length:.1f} m long, max {MAX_ROUTE_M}")
    return route


def save_routes(routes: list[Route], path: Path) -> None:
    doc = {"format": FORMAT, "routes": [
        {"name": r.name, "waypoints": np.round(r.waypoints, 4).tolist(),
         "obstacles": [o.to_json() for o in r.obstacles]} for r in routes]}
    path.write_text(json.dumps(doc, indent=1) + "\n")


# --- generation of the shipped sets -------------------------------------------------------------

# Each shape is a list of (length m, curvature 1/m) pieces of constant curvature.
TRAIN_SHAPES: dict[str, list[tuple[float, float]]] = {
    "straight": [(32, 0)],
    "arc_left": [(4, 0), (26, 1 / 14)],
    "arc_right": [(4, 0), (28, -1 / 16)],
    "s_curve": [(5, 0), (11, 1 / 7), (11, -1 / 7), (5, 0)],
    "l_left": [(13, 0), (4.7, 1 / 3), (14, 0)],
    "l_right": [(12, 0), (6.3, -1 / 4), (13, 0)],
    "double_turn": [(8, 0), (4.7, 1 / 3), (8, 0), (4.7, -1 / 3), (8, 0)],
    "zigzag": [(4, 0), (6, 1 / 8), (6, -1 / 8), (6, 1 / 8), (6, -1 / 8), (4, 0)],
    "long_gentle": [(38, 1 / 40)],
    "chicane": [(10, 0), (3, 1 / 4), (3, -1 / 4), (3, -1 / 4), (3, 1 / 4), (10, 0)],
    "hook": [(10, 0), (14, 1 / 5), (8, 0)],
    "right_left_right": [(6, 0), (7, -1 / 6), (7, 1 / 6), (7, -1 / 6), (6, 0)],
}
EVAL_SHAPES: dict[str, list[tuple[float, float]]] = {
    "eval_straight_long": [(36, 0)],
    "eval_s_wide": [(6, 0), (12, 1 / 9), (12, -1 / 9), (6, 0)],
    "eval_l_left_tight": [(14, 0), (3.9, 1 / 2.5), (15, 0)],
    "eval_arc_right": [(6, 0), (24, -1 / 12), (4, 0)],
    "eval_double_turn": [(9, 0), (6.3, -1 / 4), (7, 0), (6.3, 1 / 4), (7, 0)],
    "eval_wiggle": [(5, 0), (5, 1 / 6), (5, -1 / 6), (5, -1 / 6), (5, 1 / 6), (8, 0)],
}

VALIDATION_SHAPES: dict[str, list[tuple[float, float]]] = {
    "val_straight": [(34, 0)],
    "val_s_tight": [(5, 0), (10, 1 / 6), (10, -1 / 6), (7, 0)],
    "val_l_right": [(13, 0), (4.7, -1 / 3), (15, 0)],
    "val_arc_left": [(5, 0), (25, 1 / 13), (5, 0)],
    "val_double_turn": [(8, 0), (5.5, 1 / 3.5), (8, 0), (5.5, -1 / 3.5), (8, 0)],
    "val_wiggle": [(6, 0), (5, -1 / 7), (5, 1 / 7), (5, 1 / 7), (5, -1 / 7), (8, 0)],
}
GENERATOR_SEEDS = {"train": 1, "eval": 2, "validation": 3}
SHAPES = {"train": TRAIN_SHAPES, "eval": EVAL_SHAPES, "validation": VALIDATION_SHAPES}


@dataclass(frozen=True)
class Split:
    """A split of the evaluation protocol: a route set and the seed bases its plans use
    (episode i of base s has seed ``SEED_STRIDE * s + i``)."""

    name: str
    routes: str
    seeds: tuple[int, ...]


SEED_STRIDE = 1000  # seed bases are this far apart: at most this many episodes per base
SPLITS = {"train": Split("train", "train", (7,)),
          "validation": Split("validation", "validation", (2, 3)),
          "evaluation": Split("evaluation", "eval", (0, 1))}


def split_of(name: str) -> Split:
    """The split called ``name``, or one clear error listing them."""
    if name not in SPLITS:
        raise ValueError(f"unknown split {name!r}; choose from {', '.join(SPLITS)}")
    return SPLITS[name]


def shape_waypoints(pieces: list[tuple[float, float]], spacing: float = SPACING_M) -> np.ndarray:
    """Integrate constant-curvature pieces from the origin heading +x."""
    x = y = yaw = 0.0
    pts = [(x, y)]
    for length, kappa in pieces:
        n = max(int(round(length / spacing)), 1)
        ds = length / n
        for _ in range(n):
            yaw_mid = yaw + 0.5 * kappa * ds
            x, y = x + ds * np.cos(yaw_mid), y + ds * np.sin(yaw_mid)
            yaw += kappa * ds
            pts.append((x, y))
    return np.asarray(pts)


def place_obstacles(line: Polyline, rng: np.random.Generator) -> tuple[Obstacle, ...]:
    """Poles, benches and wall pieces beside the route, never inside its free corridor."""
    out: list[Obstacle] = []
    s = 3.0 + rng.uniform(0, 2)
    while s < line.length - 2:
        side = rng.choice([-1.0, 1.0])
        kind = rng.choice(["pole", "pole", "bench", "wall"])
        p, h = line.point_at(s), line.heading_at(s)
        normal = np.array([-np.sin(h), np.cos(h)]) * side
        if kind == "pole":
            off = rng.uniform(1.5, 2.6)
            c = p + normal * off
            ob = Obstacle("pole", float(c[0]), float(c[1]), radius=float(rng.uniform(0.05, 0.1)),
                          height=float(rng.uniform(1.5, 2.5)))
        elif kind == "bench":
            off = rng.uniform(1.7, 2.6)
            c = p + normal * off
            ob = Obstacle("bench", float(c[0]), float(c[1]), yaw=float(h), length=1.2, width=0.4,
                          height=0.45)
        else:
            off = rng.uniform(2.8, 3.4)
            c = p + normal * off
            ob = Obstacle("wall", float(c[0]), float(c[1]), yaw=float(h),
                          length=float(rng.uniform(2, 4)), width=0.15, height=1.0)
        if _clear_of_route(ob, line):
            out.append(ob)
        s += rng.uniform(3.0, 6.0)
    return tuple(out)


def _clear_of_route(ob: Obstacle, line: Polyline) -> bool:
    if ob.is_round:
        return line.min_distance(np.array([ob.x, ob.y])) - ob.radius >= CLEARANCE_M
    gaps = box_circle_distance(ob.box(), line.points, 0.0)
    return bool(gaps.min() >= CLEARANCE_M)


def generate(shapes: dict[str, list[tuple[float, float]]], seed: int) -> list[Route]:
    routes = []
    for i, (name, pieces) in enumerate(shapes.items()):
        wps = shape_waypoints(pieces)
        line = Polyline(wps)
        assert line.length <= MAX_ROUTE_M, (name, line.length)
        routes.append(Route(name, wps, place_obstacles(line, np.random.default_rng([seed, i]))))
    return routes


def regenerate() -> list[Path]:
    """Write the shipped route sets (deterministic)."""
    DATA.mkdir(exist_ok=True)
    paths = []
    for which, shapes in SHAPES.items():
        path = DATA / f"routes_{which}.json"
        save_routes(generate(shapes, GENERATOR_SEEDS[which]), path)
        paths.append(path)
    return paths


def register(sub) -> None:
    """``python -m sim routes [--regenerate]``."""
    p = sub.add_parser("routes", help="list the route sets (or regenerate them)")
    p.add_argument("--regenerate", action="store_true",
                   help="rebuild sim/data/*.json from the generator (same seeds, same routes)")
    p.set_defaults(func=_cmd_routes)


def _cmd_routes(args) -> int:
    if args.regenerate:
        for path in regenerate():
            print(f"wrote {path}")
    for which in ROUTE_SETS:
        for r in load_routes(which):
            print(f"{which:<10} {r.name:<22} {r.length:5.1f} m  {len(r.obstacles)} obstacles")
    return 0
