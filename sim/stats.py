"""The statistics the evaluation reports: intervals of a mean and paired comparisons.

- ``t_quantile``: Student's t quantile for any degrees of freedom (no table, no 1.96 fallback:
  at 30 degrees of freedom the 97.5 % point is 2.042, and 1.96 would give intervals 4 % too
  narrow), from the regularized incomplete beta function, inverted by bisection. scipy is not a
  dependency of the project, so the function is here, checked against published values.
- ``mean_ci95``: the half-width of the 95 % interval of a mean over episodes.
- ``paired_bootstrap``: two methods run on the same episodes; the difference and the ratio of
  their means, each with a 95 % percentile-bootstrap interval from resampling *episodes*
  (the pair of a's and b's figures on one episode stays together, so the shared difficulty of an
  episode cancels: the point of running every method on the same episodes).
"""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from statistics import NormalDist

import numpy as np

RESAMPLES = 10_000  # bootstrap resamples of every paired comparison
LEVEL = 0.95
BOOTSTRAP_SEED = 0  # one seed: the same rows give the same intervals on every run


def _beta_continued_fraction(a: float, b: float, x: float) -> float:
    """The continued fraction of I_x(a, b) (modified Lentz), valid for x < (a+1)/(a+b+2)."""
    tiny, eps = 1e-300, 1e-15
    qab, qap, qam = a + b, a + 1.0, a - 1.0
    c, d = 1.0, 1.0 - qab * x / qap
    d = 1.0 / (d if abs(d) > tiny else tiny)
    h = d
    for m in range(1, 100_000):
        m2 = 2 * m
        for num in (m * (b - m) * x / ((qam + m2) * (a + m2)),
                    -(a + m) * (qab + m) * x / ((a + m2) * (qap + m2))):
            d = 1.0 + num * d
            d = 1.0 / (d if abs(d) > tiny else tiny)
            c = 1.0 + num / c
            c = c if abs(c) > tiny else tiny
            h *= d * c
        if abs(d * c - 1.0) < eps:
            return h
    raise ArithmeticError(f"incomplete beta did not converge (a={a}, b={b}, x={x})")


def regularized_beta(x: float, a: float, b: float) -> float:
    """I_x(a, b), the regularized incomplete beta function, for 0 <= x <= 1 and a, b > 0."""
    if not 0.0 <= x <= 1.0:
        raise ValueError(f"x must be in [0, 1], got {x}")
    if x in (0.0, 1.0):
        return x
    log_front = (math.lgamma(a + b) - math.lgamma(a) - math.lgamma(b)
                 + a * math.log(x) + b * math.log1p(-x))
    if x < (a + 1.0) / (a + b + 2.0):
        return math.exp(log_front) * _beta_continued_fraction(a, b, x) / a
    return 1.0 - math.exp(log_front) * _beta_continued_fraction(b, a, 1.0 - x) / b


def t_cdf(t: float, df: float) -> float:
    """P(T <= t) for Student's t with ``df`` degrees of freedom (df = inf: the normal)."""
    if df <= 0:
        raise ValueError(f"degrees of freedom must be > 0, got {df}")
    if math.isinf(df):
        return NormalDist().cdf(t)
    tail = 0.5 * regularized_beta(df / (df + t * t), df / 2.0, 0.5)  # P(T > |t|)
    return 1.0 - tail if t >= 0 else tail


def t_quantile(p: float, df: float) -> float:
    """The t with P(T <= t) = p, by bisection on ``t_cdf`` to machine precision."""
    if not 0.0 < p < 1.0:
        raise ValueError(f"p must be in (0, 1), got {p}")
    if math.isinf(df):
        return NormalDist().inv_cdf(p)
    if p < 0.5:
        return -t_quantile(1.0 - p, df)
    lo, hi = 0.0, 1.0
    while t_cdf(hi, df) < p:
        lo, hi = hi, 2.0 * hi
    for _ in range(200):
        mid = 0.5 * (lo + hi)
        if mid in (lo, hi):
            break
        lo, hi = (mid, hi) if t_cdf(mid, df) < p else (lo, mid)
    return 0.5 * (lo + hi)


def mean_ci95(values: Sequence[float]) -> float:
    """Half-width of the 95 % interval of the mean (Student t, n - 1 degrees of freedom);
    nan below two values."""
    n = len(values)
    if n < 2:
        return float("nan")
    half = 0.5 * (1.0 + LEVEL)
    return float(t_quantile(half, n - 1) * np.std(values, ddof=1) / math.sqrt(n))


@dataclass(frozen=True)
class PairedComparison:
    """a against b over the same n episodes: difference and ratio of the means, 95 % intervals.
    The ratio (and its interval) is None where b's mean is not positive; an upper bound is None
    where resamples with b's mean 0 make it unbounded."""

    n: int
    mean_a: float
    mean_b: float
    diff: float
    diff_ci95: tuple[float, float]
    ratio: float | None
    ratio_ci95: tuple[float | None, float | None] | None
    resamples: int

    def to_json(self) -> dict:
        def r6(v: float | None) -> float | None:
            return None if v is None else round(float(v), 6)

        return {"n": self.n, "mean_a": r6(self.mean_a), "mean_b": r6(self.mean_b),
                "diff": r6(self.diff), "diff_ci95": [r6(v) for v in self.diff_ci95],
                "ratio": r6(self.ratio),
                "ratio_ci95": None if self.ratio_ci95 is None else
                [r6(v) for v in self.ratio_ci95], "resamples": self.resamples}


def paired_bootstrap(a: Sequence[float], b: Sequence[float], resamples: int = RESAMPLES,
                     seed: int = BOOTSTRAP_SEED) -> PairedComparison:
    """mean(a) - mean(b) and mean(a) / mean(b), a[i] and b[i] measured on episode i, with
    percentile intervals from ``resamples`` resamples of the episodes."""
    x, y = np.asarray(a, dtype=np.float64), np.asarray(b, dtype=np.float64)
    if x.shape != y.shape or x.ndim != 1:
        raise ValueError(f"paired samples need the same episodes: {x.shape} vs {y.shape}")
    n = len(x)
    if n < 2:
        raise ValueError(f"a paired comparison needs at least 2 episodes, got {n}")
    if resamples < 1000:
        raise ValueError(f"at least 1000 resamples, got {resamples}")
    idx = np.random.default_rng(seed).integers(0, n, size=(resamples, n))
    ma, mb = x[idx].mean(axis=1), y[idx].mean(axis=1)
    q = (0.5 * (1 - LEVEL), 0.5 * (1 + LEVEL))
    lo, hi = np.quantile(ma - mb, q)
    ratio, ratio_ci = None, None
    if y.mean() > 0:
        ratio = float(x.mean() / y.mean())
        with np.errstate(divide="ignore", invalid="ignore"):
            r = np.where(mb > 0, ma / np.where(mb > 0, mb, 1.0), np.inf)
            rlo, rhi = np.quantile(r, q)  # a bound among the infinite ones is unbounded
        ratio_ci = (float(rlo) if np.isfinite(rlo) else None,
                    float(rhi) if np.isfinite(rhi) else None)
    return PairedComparison(n, float(x.mean()), float(y.mean()), float(x.mean() - y.mean()),
                            (float(lo), float(hi)), ratio, ratio_ci, resamples)


def paired_values(a: Sequence[Mapping], b: Sequence[Mapping], metric: str
                  ) -> tuple[list[float], list[float]]:
    """``metric`` of two methods' per-episode rows, matched by (route, seed); the two must hold
    exactly the same episodes (else the comparison would not be paired)."""
    ka = {(e["route"], e["seed"]): float(e[metric]) for e in a}
    kb = {(e["route"], e["seed"]): float(e[metric]) for e in b}
    if len(ka) != len(a) or len(kb) != len(b):
        raise ValueError("an episode (route, seed) appears twice in one method's rows")
    if ka.keys() != kb.keys():
        only = sorted(ka.keys() ^ kb.keys())[:3]
        raise ValueError(f"the two methods ran different episodes (e.g. {only}): not paired")
    keys = sorted(ka)
    return [ka[k] for k in keys], [kb[k] for k in keys]
