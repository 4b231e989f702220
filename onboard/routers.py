"""Routers: per tick, act on the local action or ask the cloud (PAPER.md: the router policy).

All routers share one interface, so a learned router from a bundle (ONNX) and the rule-based
baselines are interchangeable in the loop, and a new router can be hot-swapped between ticks.
The router sees the local head's router features, the history of the last k (action, source)
pairs (H_t in the paper), and the LiDAR scan (for the proximity rule).
"""

from __future__ import annotations

from collections import deque
from dataclasses import dataclass
from pathlib import Path
from typing import Protocol

import numpy as np

from onboard.types import LaserScan


@dataclass(frozen=True)
class RouterInput:
    t: float
    features: np.ndarray  # (F,) float32 from the local head
    history: np.ndarray  # (k, 3) float32: steering (norm.), speed (norm.), 1 if from the cloud
    scan: LaserScan | None


class Router(Protocol):
    name: str

    def reset(self) -> None: ...

    def decide(self, x: RouterInput) -> bool:
        """True to use the cloud this tick."""
        ...


class History:
    """The last k (action, source) pairs, oldest first, zero-padded at the start of an episode."""

    def __init__(self, k: int = 4) -> None:
        if k < 0:
            raise ValueError(f"history length must be >= 0, got {k}")
        self.k = k
        self.reset()

    def reset(self) -> None:
        self._items: deque[tuple[float, float, float]] = deque(
            [(0.0, 0.0, 0.0)] * self.k, maxlen=self.k or None)

    def push(self, steering_norm: float, speed_norm: float, cloud: bool) -> None:
        if self.k:
            self._items.append((float(steering_norm), float(speed_norm), float(cloud)))

    def array(self) -> np.ndarray:
        return np.asarray(list(self._items), dtype=np.float32).reshape(self.k, 3)


class LocalRouter:
    name = "local"

    def reset(self) -> None:
        pass

    def decide(self, x: RouterInput) -> bool:
        return False


class CloudRouter:
    name = "cloud"

    def reset(self) -> None:
        pass

    def decide(self, x: RouterInput) -> bool:
        return True


class PeriodicRouter:
    """Cloud every ``period``-th tick (the first tick of an episode included)."""

    def __init__(self, period: int = 5) -> None:
        if period < 1:
            raise ValueError(f"periodic router period must be >= 1, got {period}")
        self.period = period
        self.name = f"periodic{period}"
        self.reset()

    def reset(self) -> None:
        self._n = 0

    def decide(self, x: RouterInput) -> bool:
        use = self._n % self.period == 0
        self._n += 1
        return use


class LidarProximityRouter:
    """Cloud while anything is nearer than ``threshold_m`` in the front sector: the rule of the
    real-car UniLCD port (notes/unilcd.md section 6), with the LiDAR instead of a range finder."""

    def __init__(self, threshold_m: float = 2.0, half_fov_rad: float = 1.0) -> None:
        self.threshold_m = threshold_m
        self.half_fov_rad = half_fov_rad
        self.name = f"lidar{threshold_m:g}m"

    def reset(self) -> None:
        pass

    def decide(self, x: RouterInput) -> bool:
        s = x.scan
        if s is None:
            return False
        angles = s.angle_min + np.arange(len(s.ranges)) * s.angle_increment
        front = (np.abs(angles) <= self.half_fov_rad) & (s.ranges > 0)
        return bool(front.any() and s.ranges[front].min() < self.threshold_m)


class OnnxRouter:
    """A learned router from a bundle (or any ONNX file with the same signature): input
    ``features`` = [router features, flattened history], output ``logits`` (local, cloud)."""

    def __init__(self, spec, providers=("cpu",), threads: int = 1) -> None:
        from onboard.inference import OnnxModel

        self.model = OnnxModel.load(spec, providers, threads)
        self.width = spec.input("features").shape[-1]
        self.name = f"onnx:{Path(spec.path).stem}"

    @classmethod
    def from_file(cls, path: str | Path, providers=("cpu",), threads: int = 1) -> OnnxRouter:
        """A router ONNX outside a bundle (the profile's ``router.onnx``); its signature is read
        from the file and must be ``features [-1, R] -> logits [-1, 2]``."""
        from onboard.bundle import router_spec_from_file

        return cls(router_spec_from_file(path), providers, threads)

    def reset(self) -> None:
        pass

    def decide(self, x: RouterInput) -> bool:
        feats = np.concatenate([x.features.ravel(), x.history.ravel()]).astype(np.float32)
        if feats.size != self.width:
            raise ValueError(f"router {self.name} expects {self.width} features, got "
                             f"{feats.size} (router features + 3 x history length)")
        logits = self.model.run({"features": feats[None]})["logits"][0]
        return bool(logits[1] > logits[0])


def make_router(kind: str, *, period: int = 5, lidar_threshold_m: float = 2.0, bundle=None,
                providers=("cpu",), threads: int = 1, onnx_file: str | Path | None = None
                ) -> Router:
    """Routers by name: local, cloud, periodic, lidar, onnx (``onnx_file``, else the bundle's
    router model)."""
    if kind == "local":
        return LocalRouter()
    if kind == "cloud":
        return CloudRouter()
    if kind == "periodic":
        return PeriodicRouter(period)
    if kind == "lidar":
        return LidarProximityRouter(lidar_threshold_m)
    if kind == "onnx":
        if onnx_file is not None:
            return OnnxRouter.from_file(onnx_file, providers, threads)
        if bundle is None:
            raise ValueError("the onnx router needs a model bundle with a router model")
        return OnnxRouter(bundle.model("router"), providers, threads)
    raise ValueError(f"unknown router {kind!r}; choose local, cloud, periodic, lidar or onnx")


ROUTERS = ("local", "cloud", "periodic", "lidar", "onnx")
