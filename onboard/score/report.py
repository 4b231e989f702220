"""Paper-style tables (PAPER.md, Table 2 columns), one row per method.

Every table says how its FPS was obtained: measured on the wall clock where real processes ran
(the car, the twin through its buses), or modelled where the twin ran in simulated time. A car
driving the lockstep twin mixes the two: FPS on the wall clock, energy in simulated time.
"""

from __future__ import annotations

COLUMNS = (("ENS", "{:7.2f}"), ("NS", "{:7.2f}"), ("SR", "{:7.2f}"), ("RC", "{:7.2f}"),
           ("infractions_per_m", "{:8.3f}"), ("energy_J_per_m", "{:7.2f}"), ("fps", "{:7.1f}"),
           ("cloud_fraction", "{:7.1%}"))
HEADERS = ("ENS", "NS", "SR", "RC", "infr/m", "J/m", "FPS", "cloud")
TIMING = {"wall clock": "FPS measured on the wall clock (decision time of real processes)",
          "modelled": "FPS modelled in simulated time (10 ms per local decision + the emulated "
                      "network delay)",
          "lockstep": "FPS measured on the wall clock (decision time of real processes); energy "
                      "and the cloud's delay in the lockstep twin's simulated time"}


def format_table(rows: dict[str, dict], timing: str) -> str:
    """One line per method; ``timing`` is a key of TIMING (it is printed)."""
    if timing not in TIMING:
        raise ValueError(f"timing must be one of {list(TIMING)}, got {timing!r}")
    width = max(len(k) for k in rows) + 2
    head = "method".ljust(width) + " ".join(h.rjust(8 if h == "infr/m" else 7) for h in HEADERS)
    lines = [head, "-" * len(head)]
    for name, s in rows.items():
        lines.append(name.ljust(width) + " ".join(f.format(s[k]) for k, f in COLUMNS))
    lines.append(TIMING[timing])
    return "\n".join(lines)
