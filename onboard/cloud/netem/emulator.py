"""A latency profile with its own seeded Generator: one delay per request."""

from __future__ import annotations

import numpy as np

from onboard.cloud.netem.spec import LatencyProfile, parse_latency


class NetworkEmulator:
    """A profile plus its own seeded Generator: ``delay(payload_bytes) -> seconds | None``."""

    def __init__(self, profile: LatencyProfile | str, seed: int | None = 0) -> None:
        self.profile = parse_latency(profile) if isinstance(profile, str) else profile
        self.rng = np.random.default_rng(seed)

    def delay(self, payload_bytes: int = 0) -> float | None:
        return self.profile.sample(self.rng, payload_bytes)
