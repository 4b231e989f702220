"""The delay families a latency profile draws from: constant, uniform, truncated Gaussian,
Pareto and a replayed trace. Each draws one round-trip delay in seconds (None: a lost reply)."""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Protocol

import numpy as np


class Distribution(Protocol):
    def draw(self, rng: np.random.Generator) -> float | None: ...
    def mean(self) -> float: ...


@dataclass(frozen=True)
class Constant:
    value: float

    def draw(self, rng: np.random.Generator) -> float:
        return self.value

    def mean(self) -> float:
        return self.value


@dataclass(frozen=True)
class Uniform:
    low: float
    high: float

    def draw(self, rng: np.random.Generator) -> float:
        return float(rng.uniform(self.low, self.high))

    def mean(self) -> float:
        return (self.low + self.high) / 2


@dataclass(frozen=True)
class Gaussian:
    """Normal(mean, std) truncated below at ``minimum`` by redrawing."""

    mu: float
    std: float
    minimum: float = 0.0

    def draw(self, rng: np.random.Generator) -> float:
        while True:
            x = float(rng.normal(self.mu, self.std))
            if x >= self.minimum:
                return x

    def mean(self) -> float:
        """Mean of the truncated distribution."""
        if self.std == 0:
            return max(self.mu, self.minimum)
        a = (self.minimum - self.mu) / self.std
        pdf = math.exp(-a * a / 2) / math.sqrt(2 * math.pi)
        tail = 0.5 * math.erfc(a / math.sqrt(2))  # P(Z >= a)
        return self.mu + self.std * pdf / tail


@dataclass(frozen=True)
class Pareto:
    """Pareto type I: x >= scale, P(X > x) = (scale / x) ** shape."""

    shape: float
    scale: float

    def draw(self, rng: np.random.Generator) -> float:
        return float(self.scale * (1.0 + rng.pareto(self.shape)))  # numpy's pareto is Lomax

    def mean(self) -> float:
        return self.shape * self.scale / (self.shape - 1)

    def variance(self) -> float:
        if self.shape <= 2:
            return math.inf
        return self.scale ** 2 * self.shape / ((self.shape - 1) ** 2 * (self.shape - 2))

    @classmethod
    def from_mean_variance(cls, mean: float, variance: float) -> Pareto:
        shape = 1.0 + math.sqrt(1.0 + mean * mean / variance)
        return cls(shape, mean * (shape - 1) / shape)


@dataclass
class Trace:
    """Measured samples (None = a lost reply): replayed in order, wrapping around (the rng is
    not used), or with ``random`` drawn uniformly with the rng (an empirical distribution: a
    seeded emulator then gives every episode its own sequence)."""

    samples: tuple[float | None, ...]
    source: str = ""
    cursor: int = 0
    random: bool = False

    def draw(self, rng: np.random.Generator) -> float | None:
        if self.random:
            return self.samples[int(rng.integers(len(self.samples)))]
        x = self.samples[self.cursor]
        self.cursor = (self.cursor + 1) % len(self.samples)
        return x

    def mean(self) -> float:
        kept = [s for s in self.samples if s is not None]
        return sum(kept) / len(kept) if kept else math.inf

    def reset(self) -> None:
        self.cursor = 0
