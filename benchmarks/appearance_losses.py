"""How much NS each head loses on an unseen look (issue 26): from `sim run --json` files named
SET-HEAD-LOOK.json, the loss NS(weather) - NS(look) over the same episodes, with the project's paired
bootstrap (sim.stats), and the issue's target: the randomized heads lose at most half what the plain
ones lose. `python benchmarks/appearance_losses.py [DIR]` (default docs/results/appearance)."""

import json
import sys
from pathlib import Path

from sim.stats import paired_bootstrap, paired_values

LOOKS = ("dusk", "overexposed")


def episodes(folder: str, set_: str, head: str, look: str) -> list[dict]:
    return json.loads(Path(f"{folder}/{set_}-{head}-{look}.json").read_text())["episodes"]


def main(folder: str) -> None:
    print("| head | look | NS plain | NS randomized | loss plain [95 %] | loss randomized [95 %] "
          "| randomized <= half of plain |")
    print("|---|---|---|---|---|---|---|")
    for head in ("local", "cloud"):
        for look in LOOKS:
            cells, losses, means = [head, look], [], []
            for s in ("plain", "randomized"):
                seen, unseen = paired_values(episodes(folder, s, head, "weather"),
                                             episodes(folder, s, head, look), "NS")
                c = paired_bootstrap(seen, unseen)
                cells.append(f"{c.mean_b:.2f} (weather {c.mean_a:.2f})")
                lo, hi = c.diff_ci95
                losses.append(f"{c.diff:+.2f} [{lo:+.2f}, {hi:+.2f}]")
                means.append(c.diff)
            plain, randomized = means
            verdict = "yes" if randomized <= 0.5 * plain else "no"
            print("| " + " | ".join(cells + losses + [verdict]) + " |")


if __name__ == "__main__":
    main(sys.argv[1] if len(sys.argv) > 1 else "docs/results/appearance")
