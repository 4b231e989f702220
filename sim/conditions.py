"""Named network conditions for evaluation and router training: latency, cloud mode, deadline.

| name | latency (simulated time) | mode | deadline |
|---|---|---|---|
| ``none`` | no delay: the policies' own quality | deadline | 50 ms |
| ``wifi`` | campus 802.11 round trips (Sui et al., MobiSys 2016: median 3 ms, 90th percentile 20 ms, 99th 250 ms) + 2 ms wired hop and cloud head | deadline | 50 ms (the car's period) |
| ``paper-sync`` | the paper's Gaussian, mean 0.5 s, variance 0.1 s^2 | sync: the world waits (the paper's CARLA) | - |
| ``paper-blocking`` | the same Gaussian | blocking: the world moves on while the car waits | - |

The WiFi trace (sim/data/wifi_rtt.txt) is ``wifi_rtt_ms()``: 1000 quantiles of a CDF that
interpolates log-linearly between Sui et al.'s published percentiles (0: 1 ms, 50 %: 3 ms,
90 %: 20 ms, 99 %: 250 ms; 99.9 %: 600 ms, extrapolated along the last decade), each plus 2 ms
(their wired part's 99th percentile is under 1 ms; the cloud head computes in ~0.8 ms,
BENCHMARKS.md). It is drawn from at random (``order=random``), so each seeded episode gets its
own sequence.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np

DATA = Path(__file__).resolve().parent / "data"
WIFI_TRACE = DATA / "wifi_rtt.txt"
WIFI_PERCENTILES = ((0.0, 1.0), (0.5, 3.0), (0.9, 20.0), (0.99, 250.0), (0.999, 600.0))
WIRED_AND_SERVER_MS = 2.0
CAR_PERIOD_S = 0.05
# `sim run`'s, `sim hil-bench`'s, bench_finetune's and AgentPolicy's own cloud deadline,
# deliberately tighter than a car profile's (onboard.profile.schema.DEFAULT_DEADLINE_MS): their
# recorded figures used it. The named conditions above use the car's period.
SIM_RUN_DEADLINE_MS = 30.0


@dataclass(frozen=True)
class Condition:
    name: str
    latency: str  # an onboard.cloud.netem profile
    mode: str  # the agent's cloud mode
    deadline_s: float
    about: str


def wifi_rtt_ms(n: int = 1000) -> np.ndarray:
    """n quantiles (mid-point probabilities) of the WiFi round-trip law, in ms."""
    p = (np.arange(n) + 0.5) / n
    probs, ms = zip(*WIFI_PERCENTILES, strict=True)
    top = np.minimum(p, probs[-1])
    rtt = np.exp(np.interp(top, probs, np.log(ms)))
    return np.round(rtt + WIRED_AND_SERVER_MS, 3)


def write_wifi_trace(path: Path = WIFI_TRACE) -> Path:
    lines = ["# WiFi round trips (ms) for the `wifi` condition: see sim/conditions.py",
             *(f"{v:g}" for v in wifi_rtt_ms())]
    path.write_text("\n".join(lines) + "\n")
    return path


CONDITIONS = {
    "none": Condition("none", "none", "deadline", CAR_PERIOD_S,
                      "no network delay: the policies' own quality"),
    "wifi": Condition("wifi", f"trace:{WIFI_TRACE},unit=ms,order=random", "deadline",
                      CAR_PERIOD_S, "802.11 round trips (Sui et al. 2016), deadline = the period"),
    "paper-sync": Condition("paper-sync", "gaussian:0.5,0.1", "sync", CAR_PERIOD_S,
                            "the paper's latency; the world waits for the reply"),
    "paper-blocking": Condition("paper-blocking", "gaussian:0.5,0.1", "blocking", CAR_PERIOD_S,
                                "the paper's latency; the world moves on while the car waits"),
}


def condition(name: str) -> Condition:
    if name not in CONDITIONS:
        raise ValueError(f"unknown condition {name!r}; choose one of {', '.join(CONDITIONS)}")
    return CONDITIONS[name]
