"""The latency profile grammar (see ``onboard.cloud.netem``), trace files, and ``LatencyProfile``."""

from __future__ import annotations

import math
import re
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from onboard.cloud.netem.distributions import Constant, Gaussian, Pareto, Trace, Uniform

PAPER_MEAN_S = 0.5
PAPER_VARIANCE_S2 = 0.1


class LatencySpecError(ValueError):
    """A latency profile string that cannot be used; the message shows the accepted syntax."""


@dataclass
class LatencyProfile:
    base: Any  # a Distribution
    loss: float = 0.0
    bandwidth: float | None = None  # bytes per second; None: unlimited
    spec: str = ""

    def sample(self, rng: np.random.Generator, payload_bytes: int = 0) -> float | None:
        """Round-trip delay in seconds for a request of ``payload_bytes``, or None if lost."""
        if self.loss > 0 and rng.random() < self.loss:
            return None
        delay = self.base.draw(rng)
        if delay is None:
            return None
        if self.bandwidth:
            delay += payload_bytes / self.bandwidth
        return delay

    def mean(self, payload_bytes: int = 0) -> float:
        """Expected delay of a reply that is not lost."""
        return self.base.mean() + (payload_bytes / self.bandwidth if self.bandwidth else 0.0)

    def __str__(self) -> str:
        return self.spec


SYNTAX = ("latency profile syntax: none | const:S | uniform:LOW,HIGH | gaussian:MEAN,VARIANCE | "
          "gaussian:mean=S,std=S | pareto[:SHAPE,SCALE] | pareto:mean=S,shape=A | "
          "trace:FILE[,order=random]; "
          "options: ,loss=P ,bw=BYTES_PER_S (e.g. gaussian:0.5,0.1,loss=0.01,bw=2M)")
_KEYS = {
    "none": set(), "const": {"value"}, "uniform": {"low", "high"},
    "gaussian": {"mean", "var", "std", "min"}, "pareto": {"shape", "scale", "mean", "var"},
    "trace": {"unit", "order"},
}
_POSITIONAL = {"none": (), "const": ("value",), "uniform": ("low", "high"),
               "gaussian": ("mean", "var"), "pareto": ("shape", "scale"), "trace": ()}
_ALIASES = {"constant": "const", "normal": "gaussian", "fixed": "const"}
_RATE = re.compile(r"^([0-9.eE+-]+)\s*(k|m|g)?(bit|bps|b/s|b)?$", re.IGNORECASE)


def parse_latency(spec: str | LatencyProfile, *, base_dir: str | Path | None = None
                  ) -> LatencyProfile:
    """Parse a profile string (see the module docstring); raises LatencySpecError."""
    if isinstance(spec, LatencyProfile):
        return spec
    if not isinstance(spec, str) or not spec.strip():
        raise LatencySpecError(f"empty latency profile; {SYNTAX}")
    text = spec.strip()
    kind, rest = re.match(r"([^:,]*)[:,]?(.*)", text, re.DOTALL).groups()  # "KIND:" or "KIND,"
    kind = _ALIASES.get(kind.strip().lower(), kind.strip().lower())
    if kind not in _KEYS:
        raise LatencySpecError(f"unknown latency profile kind {kind!r} in {spec!r}; {SYNTAX}")
    parts = [p.strip() for p in rest.split(",")] if rest.strip() else []
    if kind == "trace":
        if not parts or "=" in parts[0]:
            raise LatencySpecError(f"{spec!r}: trace needs a file, as trace:FILE")
        path, parts = parts[0], parts[1:]
    positional: list[str] = []
    options: dict[str, str] = {}
    for p in parts:
        if "=" in p:
            key, _, value = p.partition("=")
            key = key.strip().lower()
            key = {"bandwidth": "bw", "variance": "var", "minimum": "min"}.get(key, key)
            if key not in _KEYS[kind] | {"loss", "bw"}:
                raise LatencySpecError(f"{spec!r}: unknown option {key!r} for {kind}; allowed: "
                                       f"{sorted(_KEYS[kind] | {'loss', 'bw'})}")
            if key in options:
                raise LatencySpecError(f"{spec!r}: option {key!r} given twice")
            options[key] = value.strip()
        elif options:
            raise LatencySpecError(f"{spec!r}: positional value {p!r} after key=value options")
        else:
            positional.append(p)
    try:
        if kind == "trace":
            unit = options.pop("unit", "s")
            order = options.pop("order", "replay")
            if order not in ("replay", "random"):
                raise LatencySpecError(f"{spec!r}: trace order must be 'replay' or 'random', "
                                       f"got {order!r}")
            base = load_trace(path, unit=unit, base_dir=base_dir)
            base.random = order == "random"
        else:
            base = _BUILDERS[kind](spec, _values(spec, kind, positional, options))
        loss = _number(options.pop("loss", "0"), "loss", spec)
        bandwidth = _rate(options.pop("bw"), spec) if "bw" in options else None
    except LatencySpecError:
        raise
    except (ValueError, OSError) as e:
        raise LatencySpecError(f"{spec!r}: {e}") from None
    if not 0 <= loss < 1:
        raise LatencySpecError(f"{spec!r}: loss must be a probability in [0, 1), got {loss}")
    return LatencyProfile(base, loss, bandwidth, text)


def _values(spec: str, kind: str, positional: list[str], options: dict[str, str]) -> dict:
    """Name the positional values and move the kind's own key=value options in with them."""
    names = _POSITIONAL[kind]
    if len(positional) > len(names):
        raise LatencySpecError(f"{spec!r}: too many values; {kind} takes at most {list(names)}")
    out = dict(zip(names, positional, strict=False))
    for key in _KEYS[kind] & set(options):
        if key in out:
            raise LatencySpecError(f"{spec!r}: {key} given both by position and as {key}=")
        out[key] = options.pop(key)
    return out


def _build_none(spec, v):
    return Constant(0.0)


def _build_const(spec, v):
    if "value" not in v:
        raise LatencySpecError(f"{spec!r}: const needs a delay, as const:0.05 or const:50ms")
    value = _seconds(v["value"], "delay", spec)
    return Constant(_nonneg(value, "delay", spec))


def _build_uniform(spec, v):
    if set(v) != {"low", "high"}:
        raise LatencySpecError(f"{spec!r}: uniform needs two bounds, as uniform:0,0.2")
    low, high = _seconds(v["low"], "low", spec), _seconds(v["high"], "high", spec)
    if not 0 <= low <= high:
        raise LatencySpecError(f"{spec!r}: need 0 <= low <= high")
    return Uniform(low, high)


def _build_gaussian(spec, v):
    mean = _seconds(v.get("mean", str(PAPER_MEAN_S)), "mean", spec)
    if "std" in v and "var" in v:
        raise LatencySpecError(f"{spec!r}: give either a variance or std=, not both")
    if "std" in v:
        std = _seconds(v["std"], "std", spec)
    else:
        std = math.sqrt(_nonneg(_number(v.get("var", str(PAPER_VARIANCE_S2)), "variance", spec),
                                "variance", spec))
    minimum = _seconds(v.get("min", "0"), "min", spec)
    _nonneg(std, "std", spec)
    _nonneg(minimum, "min", spec)
    if mean < minimum:
        raise LatencySpecError(f"{spec!r}: mean {mean} s is below the minimum delay {minimum} s")
    return Gaussian(mean, std, minimum)


def _build_pareto(spec, v):
    shape = _number(v["shape"], "shape", spec) if "shape" in v else None
    scale = _seconds(v["scale"], "scale", spec) if "scale" in v else None
    mean = _seconds(v["mean"], "mean", spec) if "mean" in v else None
    var = _number(v["var"], "variance", spec) if "var" in v else None
    given = sum(x is not None for x in (shape, scale, mean, var))
    if given == 0:
        mean, var = PAPER_MEAN_S, PAPER_VARIANCE_S2
    if given > 2 or (given == 1 and shape is None):
        raise LatencySpecError(f"{spec!r}: give two of shape, scale, mean, var (or a shape only, "
                               "or nothing for the paper-matched default)")
    if shape is not None and shape <= 1:
        raise LatencySpecError(f"{spec!r}: shape must be > 1 for a finite mean, got {shape}")
    if mean is not None and var is not None:
        if mean <= 0 or var <= 0:
            raise LatencySpecError(f"{spec!r}: mean and variance must be > 0")
        return Pareto.from_mean_variance(mean, var)
    if shape is None:
        raise LatencySpecError(f"{spec!r}: give shape with scale or mean")
    if scale is None:
        if var is not None:
            raise LatencySpecError(f"{spec!r}: give shape with scale or mean, not variance")
        mean = PAPER_MEAN_S if mean is None else mean
        scale = mean * (shape - 1) / shape
    if scale <= 0:
        raise LatencySpecError(f"{spec!r}: scale (the minimum delay) must be > 0")
    return Pareto(shape, scale)


_BUILDERS: dict[str, Callable[..., Any]] = {
    "none": _build_none, "const": _build_const, "uniform": _build_uniform,
    "gaussian": _build_gaussian, "pareto": _build_pareto,
}


def load_trace(path: str | Path, *, unit: str = "s", base_dir: str | Path | None = None) -> Trace:
    """Read a trace file (see the module docstring); raises LatencySpecError naming the line."""
    if unit not in ("s", "ms"):
        raise LatencySpecError(f"trace unit must be 's' or 'ms', got {unit!r}")
    p = Path(path)
    if base_dir is not None and not p.is_absolute():
        p = Path(base_dir) / p
    try:
        lines = p.read_text().splitlines()
    except (OSError, UnicodeDecodeError) as e:
        raise LatencySpecError(f"cannot read latency trace {p}: "
                               f"{getattr(e, 'strerror', None) or e}") from None
    samples: list[float | None] = []
    for n, line in enumerate(lines, 1):
        text = line.split("#", 1)[0].strip()
        if not text:
            continue
        if text.lower() in ("lost", "loss", "timeout", "-"):
            samples.append(None)
            continue
        try:
            value = _seconds(text, "sample", str(p), default_unit=unit)
        except LatencySpecError:
            raise LatencySpecError(f"{p}:{n}: {line.strip()!r} is not a time (seconds, or with "
                                   "an ms/s suffix, or 'lost')") from None
        if value < 0:
            raise LatencySpecError(f"{p}:{n}: negative round-trip time {value}")
        samples.append(value)
    if not samples:
        raise LatencySpecError(f"latency trace {p} holds no samples (one RTT per line)")
    return Trace(tuple(samples), str(p))


def _number(text: str, what: str, spec: str) -> float:
    try:
        value = float(text)
    except ValueError:
        raise LatencySpecError(f"{spec!r}: {what} {text!r} is not a number") from None
    if not math.isfinite(value):
        raise LatencySpecError(f"{spec!r}: {what} must be finite")
    return value


def _seconds(text: str, what: str, spec: str, default_unit: str = "s") -> float:
    t = text.strip().lower()
    scale = 1e-3 if default_unit == "ms" else 1.0
    if t.endswith("ms"):
        t, scale = t[:-2], 1e-3
    elif t.endswith("s"):
        t, scale = t[:-1], 1.0
    return _number(t, what, spec) * scale


def _nonneg(value: float, what: str, spec: str) -> float:
    if value < 0:
        raise LatencySpecError(f"{spec!r}: {what} must be >= 0, got {value}")
    return value


def _rate(text: str, spec: str) -> float:
    m = _RATE.match(text.strip())
    if not m:
        raise LatencySpecError(f"{spec!r}: bandwidth {text!r}: use bytes/s like 250000, 250k, "
                               "2M, or bits like 20Mbit")
    value = _number(m.group(1), "bandwidth", spec)
    value *= {None: 1, "k": 1e3, "m": 1e6, "g": 1e9}[(m.group(2) or "").lower() or None]
    if (m.group(3) or "").lower() in ("bit", "bps"):
        value /= 8
    if value <= 0:
        raise LatencySpecError(f"{spec!r}: bandwidth must be > 0")
    return value
