"""Routers: per tick, act on the local action or ask the cloud (PAPER.md: the router policy).

All routers share one interface, so a learned router from a bundle (ONNX) and the rule-based
baselines are interchangeable in the loop, and a new router can be hot-swapped between ticks.
The router sees the local head's router features, the current local action, the history of the
last k (action, source) pairs (H_t in the paper: the paper appends the current local action to
H_t before deciding), how long the local head has been saying stop (``StallClock``), what the
car has seen of the network (round-trip time and deadline misses, smoothed), and the LiDAR scan
(for the proximity rule).

A learned router's input is one flat float32 vector laid out by ``ObservationLayout``: the same
function builds it for training in the twin (sim/router_env.py) and on the car (``OnnxRouter``),
so a router sees on the car exactly what it was trained on.
"""

from __future__ import annotations

import math
import re
from collections import deque
from dataclasses import dataclass, field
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
    local_action: np.ndarray = field(default_factory=lambda: np.zeros(2, np.float32))
    network: np.ndarray = field(default_factory=lambda: np.zeros(2, np.float32))  # rtt s, miss
    embedding: np.ndarray | None = None  # the local head's embedding (what the cloud gets)
    goal: np.ndarray | None = None  # (1, 2), the goal input of both heads
    stall: np.ndarray = field(default_factory=lambda: np.zeros(2, np.float32))  # StallClock.vector


@dataclass(frozen=True)
class ObservationLayout:
    """What a learned router's input vector holds, in order: the local head's router features,
    the current local action (if ``local_action``), the flattened history (k x 3), (if
    ``stall``) the ``StallClock``'s two values, and (if ``network``) the smoothed round-trip
    time (s) and deadline-miss rate."""

    features: int
    history: int = 4
    local_action: bool = True
    network: bool = False
    stall: bool = False

    @property
    def width(self) -> int:
        return (self.features + 2 * self.local_action + 3 * self.history + 2 * self.stall
                + 2 * self.network)

    def vector(self, x: RouterInput) -> np.ndarray:
        parts = [x.features.ravel()]
        if self.local_action:
            parts.append(np.asarray(x.local_action, np.float32).ravel())
        parts.append(x.history.ravel())
        if self.stall:
            parts.append(np.asarray(x.stall, np.float32).ravel())
        if self.network:
            parts.append(np.asarray(x.network, np.float32).ravel())
        v = np.concatenate(parts).astype(np.float32)
        if v.size != self.width:
            raise ValueError(f"router input has {v.size} values, the layout {self} wants "
                             f"{self.width} (router features {x.features.size}, history "
                             f"{x.history.shape[0]})")
        return v

    def unpack(self, v: np.ndarray) -> RouterInput:
        """The router input a vector was built from (no scan, embedding or time): what a rule
        router needs to decide on a learned router's observation (the warm start's teacher)."""
        v = np.asarray(v, np.float32).ravel()
        if v.size != self.width:
            raise ValueError(f"a router vector of {v.size} values, the layout {self} wants "
                             f"{self.width}")
        f, a = self.features, 2 * self.local_action
        h_end = f + a + 3 * self.history
        h = v[f + a:h_end].reshape(self.history, 3)
        stall = v[h_end:h_end + 2] if self.stall else np.zeros(2, np.float32)
        net = v[h_end + 2 * self.stall:] if self.network else np.zeros(2, np.float32)
        local = v[f:f + 2] if self.local_action else np.zeros(2, np.float32)
        return RouterInput(0.0, v[:f], h, None, local, net, stall=stall)

    def to_json(self) -> dict:
        return {"features": self.features, "history": self.history,
                "local_action": self.local_action, "network": self.network,
                "stall": self.stall, "width": self.width}

    @classmethod
    def from_json(cls, doc: dict) -> ObservationLayout:
        try:  # "stall" came later: a layout without it has no stall clock
            layout = cls(int(doc["features"]), int(doc["history"]), bool(doc["local_action"]),
                         bool(doc["network"]), bool(doc.get("stall", False)))
        except (KeyError, TypeError, ValueError) as e:
            raise ValueError(f"router observation layout {doc!r} is malformed: {e}") from None
        if "width" in doc and int(doc["width"]) != layout.width:
            raise ValueError(f"router observation layout {doc!r}: width does not add up")
        return layout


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


STALL_SPEED = 0.3  # the local head "says stop" below this normalised speed


class StallClock:
    """How the local head's stops have gone, as two router inputs: the length of the current
    stall (consecutive ticks whose local speed was below ``STALL_SPEED``, over ``cap`` ticks,
    clipped at 1) and the stop rate (an exponential average of that indicator over about
    ``window`` ticks). A stall that outlasts the ones the local head clears by itself is a
    deadlock worth a cloud probe, and a high stop rate says the scene is a crowd where waiting
    does not pay; k = 4 history entries cannot tell either (docs/router.md). Both count ticks
    before the current one: the current local action is an input of its own."""

    def __init__(self, cap: int = 100, window: float = 200.0, stop_below: float = STALL_SPEED
                 ) -> None:
        if cap < 1 or window < 1:
            raise ValueError(f"stall clock cap and window must be >= 1, got {cap}, {window}")
        self.cap, self.window, self.stop_below = cap, window, stop_below
        self.reset()

    def reset(self) -> None:
        self.ticks = 0
        self.rate = 0.0

    def push(self, local_speed_norm: float) -> None:
        stop = float(local_speed_norm) < self.stop_below
        self.ticks = self.ticks + 1 if stop else 0
        self.rate += (float(stop) - self.rate) / self.window

    def vector(self) -> np.ndarray:
        return np.array([min(self.ticks, self.cap) / self.cap, self.rate], np.float32)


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
        front = (np.abs(angles) <= self.half_fov_rad) & s.valid()
        return bool(front.any() and s.ranges[front].min() < self.threshold_m)


class StallProbeRouter:
    """A hand rule: while the local head says stop (normalised speed below ``STALL_SPEED``),
    probe the cloud once every k + 1 ticks, and keep asking while the cloud says go. It buys the
    cloud only where the local head stalls (its ENS is about 1.4x local-only's at Crowd,
    docs/router.md); ``train-router --warm-start stall-probe`` imitates it.

    With a ``patience`` (ticks) it first lets the local head try to clear a stall by itself,
    from the ``StallClock`` input: the stall must have lasted ``patience`` ticks, or
    ``busy_patience`` ticks once the stop rate reaches ``busy_rate`` (a crowd, where stalls
    rarely clear). At High most stalls are a pedestrian crossing, which waiting clears for
    free; ``patient-probe`` is this rule with the figures picked on training routes."""

    def __init__(self, patience: int = 0, busy_patience: int = 0, busy_rate: float = 1.0,
                 clock_cap: int = 100) -> None:
        if min(patience, busy_patience) < 0 or patience > clock_cap or busy_patience > clock_cap:
            raise ValueError(f"stall-probe patience must be in [0, {clock_cap}] ticks, got "
                             f"{patience}, {busy_patience}")
        self.patience, self.busy_patience, self.busy_rate = patience, busy_patience, busy_rate
        self.clock_cap = clock_cap
        self.name = "stall-probe" if patience == busy_patience == 0 else \
            f"stall-probe-p{patience}-b{busy_patience}@{busy_rate:g}"

    def reset(self) -> None:
        pass

    def waited(self, x: RouterInput) -> bool:
        """The local head says stop and the stall has lasted the patience for this scene."""
        if x.local_action[1] >= STALL_SPEED:
            return False
        ticks = round(float(x.stall[0]) * self.clock_cap) + 1  # this tick included
        wait = self.busy_patience if float(x.stall[1]) >= self.busy_rate else self.patience
        return ticks >= wait

    def decide(self, x: RouterInput) -> bool:
        if not self.waited(x):
            return False
        h = x.history  # (k, 3): steering, speed, from-cloud; oldest first
        if not len(h):
            return True
        if h[-1, 2] > 0.5 and h[-1, 1] >= STALL_SPEED:  # the cloud said go: keep asking
            return True
        return bool(h[:, 2].max() < 0.5)  # probe when the last k were local


# picked by ENS on training routes (seed bases 7 and 8, High and Crowd; docs/router.md)
PATIENT_PROBE = {"patience": 60, "busy_patience": 0, "busy_rate": 0.7}


def patient_probe() -> StallProbeRouter:
    """The stall probe that waits out the stalls the local head clears by itself (the
    shipped router's teacher)."""
    r = StallProbeRouter(**PATIENT_PROBE)
    r.name = "patient-probe"
    return r


class OnnxRouter:
    """A learned router: input ``features`` [-1, width] laid out by ``layout``, output
    ``logits`` (local, cloud); cloud when the cloud logit exceeds the local one by more than
    ``cloud_margin`` (0: the policy's own argmax; a margin picked by ENS on training routes is
    stored with the router as ``decision.cloud_logit_margin``, see docs/router.md)."""

    def __init__(self, spec, layout: ObservationLayout, providers=("cpu",), threads: int = 1,
                 cloud_margin: float = 0.0) -> None:
        from onboard.inference import OnnxModel

        if not math.isfinite(cloud_margin):
            raise ValueError(f"router cloud margin must be finite, got {cloud_margin}")
        self.cloud_margin = float(cloud_margin)
        self.model = OnnxModel.load(spec, providers, threads)
        self.width = spec.input("features").shape[-1]
        if self.width != layout.width:
            raise ValueError(f"router {spec.path} takes {self.width} inputs but its layout "
                             f"{layout.to_json()} makes {layout.width}")
        self.layout = layout
        self.name = f"onnx:{Path(spec.path).stem}"

    @classmethod
    def from_file(cls, path: str | Path, providers=("cpu",), threads: int = 1) -> OnnxRouter:
        """A router ONNX outside a bundle (the profile's ``router.onnx``): its signature is read
        from the file, its input layout from ``<file>.json`` beside it (written by the
        exporter)."""
        from onboard.bundle import BundleError, router_spec_from_file

        spec = router_spec_from_file(path)
        meta = read_sidecar(path)
        try:
            layout = ObservationLayout.from_json(meta["observation"])
            margin = decision_margin(meta)
        except (KeyError, ValueError, TypeError) as e:
            raise BundleError(f"{sidecar_path(path)}: {e}") from None
        return cls(spec, layout, providers, threads, margin)

    def reset(self) -> None:
        pass

    def logits(self, x: RouterInput) -> np.ndarray:
        return self.model.run({"features": self.layout.vector(x)[None]})["logits"][0]

    def decide(self, x: RouterInput) -> bool:
        logits = self.logits(x)
        return bool(logits[1] - logits[0] > self.cloud_margin)


def sidecar_path(onnx_path: str | Path) -> Path:
    """Where a router ONNX's sidecar lives: ``<file>.json`` beside it."""
    return Path(onnx_path).with_suffix(".json")


def read_sidecar(onnx_path: str | Path) -> dict:
    """The router's sidecar (its input layout, kind, decision margin, training record), the
    one reader: a missing or unreadable file is a BundleError naming it."""
    import json

    from onboard.bundle import BundleError

    side = sidecar_path(onnx_path)
    try:
        doc = json.loads(side.read_text())
    except FileNotFoundError:
        raise BundleError(f"router file {onnx_path} has no {side.name} beside it (its input "
                          "layout, written by `offboard train-router`)") from None
    except (OSError, ValueError) as e:
        raise BundleError(f"{side}: the router's sidecar is unreadable: {e}") from None
    if not isinstance(doc, dict):
        raise BundleError(f"{side}: the router's sidecar is not a JSON object")
    return doc


def decision_margin(meta: dict) -> float:
    """A learned router's ``decision.cloud_logit_margin`` (0 when absent)."""
    value = float((meta.get("decision") or {}).get("cloud_logit_margin", 0.0))
    if not math.isfinite(value):
        raise ValueError(f"decision.cloud_logit_margin must be finite, got {value}")
    return value


class Hysteresis:
    """A continuous router action a in [-1, 1] as a decision: cloud once a > band, local once
    a < -band, and in between whatever was decided last, so a policy hovering around 0 does not
    chatter between local and cloud every tick."""

    def __init__(self, band: float = 0.1) -> None:
        if not 0.0 <= band < 1.0:
            raise ValueError(f"hysteresis band must be in [0, 1), got {band}")
        self.band = band
        self.cloud = False

    def reset(self) -> None:
        self.cloud = False

    def __call__(self, a: float) -> bool:
        if a > self.band:
            self.cloud = True
        elif a < -self.band:
            self.cloud = False
        return self.cloud


class GaussianRouter:
    """A CrossQ actor as a router: its ONNX gives (mu, log_std) of a tanh-squashed Gaussian over
    a in [-1, 1]; exploring, a = tanh(mu + std * noise) is drawn here on the car (the learner
    never runs in the loop), else a = tanh(mu); ``Hysteresis`` turns a into the decision. The
    session can be swapped between ticks (``swap``: one reference assignment, atomic)."""

    def __init__(self, model, layout: ObservationLayout, band: float = 0.1,
                 explore: bool = False, seed: int = 0, name: str = "crossq") -> None:
        self.model, self.layout = model, layout
        self.hysteresis = Hysteresis(band)
        self.explore = explore
        self.rng = np.random.default_rng(seed)
        self.name = name
        self.last_action = 0.0  # what the learner is told this tick's action was
        self.last_log_std = 0.0
        self.last_observation: np.ndarray | None = None  # the vector it decided on
        self.decisions = 0  # decide() calls: a tick without one made no decision
        self.version = 0

    @classmethod
    def from_file(cls, path: str | Path, providers=("cpu",), threads: int = 1, **kw
                  ) -> GaussianRouter:

        from onboard.bundle import BundleError, gaussian_spec_from_file
        from onboard.inference import OnnxModel

        spec = gaussian_spec_from_file(path)
        doc = read_sidecar(path)
        try:
            layout = ObservationLayout.from_json(doc["observation"])
        except (KeyError, ValueError) as e:
            raise BundleError(f"{sidecar_path(path)}: the router's layout is missing or "
                              f"malformed: {e}") from None
        kw.setdefault("band", float(doc.get("band", 0.1)))
        return cls(OnnxModel.load(spec, providers, threads), layout,
                   name=f"crossq:{Path(path).stem}", **kw)

    def swap(self, model) -> None:
        self.model = model
        self.version += 1

    def reset(self) -> None:
        self.hysteresis.reset()

    def dist(self, x: RouterInput) -> tuple[float, float]:
        return self._dist(self.layout.vector(x))

    def _dist(self, v: np.ndarray) -> tuple[float, float]:
        out = self.model.run({"features": v[None]})
        return float(out["mu"][0, 0]), float(out["log_std"][0, 0])

    def decide(self, x: RouterInput) -> bool:
        v = self.layout.vector(x)
        self.last_observation = v
        self.decisions += 1
        mu, log_std = self._dist(v)
        self.last_log_std = log_std
        u = mu + np.exp(log_std) * self.rng.standard_normal() if self.explore else mu
        self.last_action = float(np.tanh(u))
        return self.hysteresis(self.last_action)


class ExternalRouter:
    """Decides what it is told: a training environment or a fine-tuning learner sets
    ``choice`` before each tick."""

    name = "external"

    def __init__(self) -> None:
        self.choice = False

    def reset(self) -> None:
        self.choice = False

    def decide(self, x: RouterInput) -> bool:
        return bool(self.choice)


class RandomRouter:
    """Cloud with probability ``p`` per tick (the baseline at a learned router's cloud rate)."""

    def __init__(self, p: float, seed: int = 0) -> None:
        if not 0.0 <= p <= 1.0:
            raise ValueError(f"random router probability must be in [0, 1], got {p}")
        self.p, self.seed = p, seed
        self.name = f"random{p:.2f}"
        self._episode = 0
        self.reset()

    def reset(self) -> None:
        self.rng = np.random.default_rng([self.seed, self._episode])
        self._episode += 1

    def decide(self, x: RouterInput) -> bool:
        return bool(self.rng.random() < self.p)


class SelectiveQueryRouter:
    """Selective query (Kag et al., ICLR 2023, for a regressor): a classifier trained to predict
    when the cloud's action differs from the local one by more than a margin; cloud when its
    probability exceeds ``threshold``. Input: the router features and the local action."""

    def __init__(self, spec, threshold: float = 0.5, providers=("cpu",), threads: int = 1
                 ) -> None:
        from onboard.inference import OnnxModel

        self.model = OnnxModel.load(spec, providers, threads)
        self.threshold = threshold
        self.name = f"selective-query{threshold:g}"

    def reset(self) -> None:
        pass

    def probability(self, x: RouterInput) -> float:
        v = np.concatenate([x.features.ravel(), np.asarray(x.local_action).ravel()])
        logit = float(self.model.run({"features": v.astype(np.float32)[None]})["logits"][0, 0])
        return 1.0 / (1.0 + np.exp(-logit))

    def decide(self, x: RouterInput) -> bool:
        return self.probability(x) > self.threshold


ROUTERS = ("local", "cloud", "periodic", "lidar", "onnx")  # a profile's kinds, the CLIs' choices
LEARNED = {"unilcd": "routers/unilcd.onnx", "unilcd-history": "router.onnx",
           "unilcd-additive": "routers/unilcd-additive.onnx",
           "unilcd-network": "routers/unilcd-network.onnx"}  # learned routers in a bundle
TUNED = {"periodic-tuned": "periodic", "lidar-tuned": "lidar"}  # name -> manifest baselines key
ORACLE_MARGIN = 0.15  # |a_cloud - a_local|_1 in normalised action units
_PERIODIC = re.compile(r"^periodic(\d+)$")
_LIDAR = re.compile(r"^lidar(\d+(?:\.\d+)?)m$")


class OracleRouter:
    """Cloud exactly when the cloud's action differs from the local one by more than
    ``margin`` (it asks the cloud head first: privileged, a ceiling for any router)."""

    def __init__(self, cloud, margin: float = ORACLE_MARGIN) -> None:
        self.cloud, self.margin = cloud, margin  # the agent's EmulatedCloud
        self.name = f"oracle{margin:g}"

    def reset(self) -> None:
        pass

    def decide(self, x) -> bool:
        a_cloud = self.cloud.answer(x.embedding, x.goal)  # as the cloud would get it
        return float(np.abs(a_cloud - x.local_action).sum()) > self.margin


def resolve_tuned(name: str, bundle) -> str:
    """The router a tuned baseline's name runs (``periodic-tuned`` -> ``periodic7`` when the
    bundle's tuning picked 7); any other name as it is."""
    if name not in TUNED:
        return name
    tuned = bundle.manifest.get("baselines", {}).get(TUNED[name]) if bundle else None
    if tuned is None:
        raise ValueError(f"method {name}: the bundle has no tuned {TUNED[name]} baseline "
                         "(`python -m offboard tune-baselines`)")
    return tuned["method"]


def make_router(kind: str, *, period: int = 5, lidar_threshold_m: float = 2.0, bundle=None,
                providers=("cpu",), threads: int = 1, onnx_file: str | Path | None = None,
                random_p: float = 0.0, cloud=None) -> Router:
    """Every router by name, so the car, the twin and the evaluation build them alike.

    A profile's kinds (``ROUTERS``): local, cloud, periodic (``period``), lidar
    (``lidar_threshold_m``), onnx (``onnx_file``, else the bundle's router model). The
    evaluation's names: ``periodicN``, ``lidarXm``, ``*-tuned`` (the bundle's tuned baseline),
    ``cloud-raw`` (a cloud router; the raw payload is the agent's business), ``random``
    (``random_p``), ``selective-query[@T]``, ``oracle`` (asks ``cloud``), ``stall-probe``,
    ``patient-probe`` and the bundle's learned routers (``LEARNED``)."""
    kind = resolve_tuned(kind, bundle)
    simple = {"local": LocalRouter, "cloud": CloudRouter, "cloud-raw": CloudRouter,
              "stall-probe": StallProbeRouter, "patient-probe": patient_probe}
    if kind in simple:
        return simple[kind]()
    if kind == "periodic":
        return PeriodicRouter(period)
    if m := _PERIODIC.match(kind):
        return PeriodicRouter(int(m.group(1)))
    if kind == "lidar":
        return LidarProximityRouter(lidar_threshold_m)
    if m := _LIDAR.match(kind):
        return LidarProximityRouter(float(m.group(1)))
    if kind == "random":
        return RandomRouter(random_p)
    if kind == "oracle":
        if cloud is None:
            raise ValueError("the oracle router needs the cloud it asks")
        return OracleRouter(cloud)
    if kind == "selective-query" or kind.startswith("selective-query@"):
        return _selective_query(kind, _need(bundle, kind), providers, threads)
    if kind in LEARNED:
        return OnnxRouter.from_file(_need(bundle, kind).root / LEARNED[kind], providers, threads)
    if kind == "onnx":
        return _onnx(onnx_file, bundle, providers, threads)
    raise ValueError(f"unknown router {kind!r}; choose local, cloud, periodic, lidar or onnx, "
                     "or an evaluation method: periodicN, lidarXm, periodic-tuned, lidar-tuned, "
                     "cloud-raw, random, selective-query[@T], oracle, stall-probe, "
                     f"patient-probe, {', '.join(LEARNED)}")


def _need(bundle, kind: str):
    if bundle is None:
        raise ValueError(f"the {kind} router needs a model bundle")
    return bundle


def _selective_query(kind: str, bundle, providers, threads: int) -> SelectiveQueryRouter:
    entry = bundle.manifest["models"]["selective_query"]
    _, at, value = kind.partition("@")
    return SelectiveQueryRouter(bundle.model("selective_query"),
                                float(value) if at else entry.get("threshold", 0.5),
                                providers, threads)


def _onnx(onnx_file, bundle, providers, threads: int) -> Router:
    if onnx_file is not None:
        if _is_gaussian(onnx_file):
            return GaussianRouter.from_file(onnx_file, providers, threads)
        return OnnxRouter.from_file(onnx_file, providers, threads)
    if bundle is None:
        raise ValueError("the onnx router needs a model bundle with a router model")
    return OnnxRouter(bundle.model("router"), bundle_router_layout(bundle), providers,
                      threads, bundle_router_margin(bundle))


def _is_gaussian(path: str | Path) -> bool:
    """A CrossQ actor (outputs mu, log_std), by its sidecar's ``kind``."""
    from onboard.bundle import BundleError

    try:
        return read_sidecar(path).get("kind") == "crossq"
    except BundleError:
        return False


def bundle_router_layout(bundle) -> ObservationLayout:
    """The input layout of a bundle's router, from its manifest entry."""
    from onboard.bundle import BundleError

    entry = bundle.manifest.get("models", {}).get("router", {})
    try:
        return ObservationLayout.from_json(entry["observation"])
    except KeyError:
        raise BundleError(f"bundle {bundle.root}: the router entry has no 'observation' "
                          "layout (re-export it with `offboard train-router`)") from None
    except ValueError as e:
        raise BundleError(f"bundle {bundle.root}: {e}") from None


def bundle_router_margin(bundle) -> float:
    """The decision margin of a bundle's router, from its manifest entry (0 when absent)."""
    from onboard.bundle import BundleError

    try:
        return decision_margin(bundle.manifest.get("models", {}).get("router", {}))
    except (ValueError, TypeError) as e:
        raise BundleError(f"bundle {bundle.root}: the router entry: {e}") from None

