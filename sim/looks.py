"""``python -m sim.looks --out looks.png``: one frame of the same episode under the weather, each
named look and a few randomized draws (``sim.appearance``'s ranges), side by side. Apart from
``sim.appearance`` because it builds worlds, which import the appearance."""

from __future__ import annotations

import cv2
import numpy as np


def looks_grid(out: str, seed: int = 3, size: int = 192) -> None:
    """One frame of the same episode under the weather, each named look, and a few randomized
    draws, side by side: what the ranges do, to be checked by eye."""
    from sim.config import APPEARANCES, RANDOMIZED, WEATHER, TwinConfig
    from sim.routes import load_routes
    from sim.world import TwinWorld

    route = load_routes("eval")[0]
    looks = [("weather", WEATHER, seed), *[(n, a, seed) for n, a in APPEARANCES.items()],
             *[(f"randomized {s}", RANDOMIZED, s) for s in (seed, seed + 1, seed + 2)]]
    tiles = []
    for name, ranges, s in looks:
        world = TwinWorld(TwinConfig(appearance=ranges).with_resolution(size, size))
        try:
            rgb = world.reset(s, route, 30).image.rgb
        finally:
            world.close()
        tile = cv2.cvtColor(rgb, cv2.COLOR_RGB2BGR)
        for colour, width in (((0, 0, 0), 3), ((255, 255, 255), 1)):  # readable on any sky
            cv2.putText(tile, name, (4, 16), cv2.FONT_HERSHEY_SIMPLEX, 0.45, colour, width)
        tiles.append(tile)
    tiles += [np.zeros_like(tiles[0])] * (-len(tiles) % 4)
    rows = [np.hstack(tiles[i:i + 4]) for i in range(0, len(tiles), 4)]
    cv2.imwrite(out, np.vstack(rows))


if __name__ == "__main__":
    import argparse

    ap = argparse.ArgumentParser(description="Save a grid of the twin's looks (one episode's "
                                             "first frame under each): python -m sim.looks")
    ap.add_argument("--out", default="looks.png")
    ap.add_argument("--seed", type=int, default=3)
    args = ap.parse_args()
    looks_grid(args.out, args.seed)
    print(args.out)
