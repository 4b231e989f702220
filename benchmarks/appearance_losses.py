"""How much NS each head loses on an unseen look (issue 26): from `sim run --json` files named
SET-HEAD-LOOK.json, the loss NS(weather) - NS(look) over the same episodes, with a bootstrap 95 %
interval. `python benchmarks/appearance_losses.py [DIR]` (default docs/results/appearance)."""

import json
import sys
from pathlib import Path

import numpy as np

LOOKS = ("dusk", "overexposed")


def ns(folder: str, set_: str, head: str, look: str) -> np.ndarray:
    episodes = json.loads(Path(f"{folder}/{set_}-{head}-{look}.json").read_text())["episodes"]
    return np.array([e["NS"] for e in episodes])


def interval(x: np.ndarray, rng: np.random.Generator) -> tuple[float, float]:
    means = x[rng.integers(0, len(x), (10000, len(x)))].mean(1)
    return tuple(np.percentile(means, [2.5, 97.5]))


def main(folder: str) -> None:
    rng = np.random.default_rng(0)
    print("| head | look | NS plain | NS randomized | loss plain [95 %] | loss randomized [95 %] |")
    print("|---|---|---|---|---|---|")
    for head in ("local", "cloud"):
        for look in LOOKS:
            cells, losses = [head, look], []
            for s in ("plain", "randomized"):
                seen, unseen = ns(folder, s, head, "weather"), ns(folder, s, head, look)
                cells.append(f"{unseen.mean():.2f} (weather {seen.mean():.2f})")
                lo, hi = interval(seen - unseen, rng)
                losses.append(f"{(seen - unseen).mean():+.2f} [{lo:+.2f}, {hi:+.2f}]")
            print("| " + " | ".join(cells + losses) + " |")


if __name__ == "__main__":
    main(sys.argv[1] if len(sys.argv) > 1 else "docs/results/appearance")
