"""Policies that drive the twin from a model bundle: local-only, cloud-only, cloud on the raw image.

``make_policy(kind, bundle_dir)`` returns a ``sim.runner.Policy``:

- ``local``: the local head (image, goal -> action) every tick; nothing is sent.
- ``cloud``: the local head makes the embedding, which goes to the cloud head (as fp16, the wire's
  default dtype, + the goal as fp32); the cloud head's action drives. Every tick is a cloud tick.
- ``cloud-raw``: the raw camera frame (uint8 RGB) goes to the cloud-raw model.

Frames are preprocessed by ``onboard.bundle.preprocess``, exactly as in training and on the car.
Models run in-process with onnxruntime (CPU, 1 thread by default).

Cloud latency (``latency=``, e.g. ``"gaussian:0.5,0.1"``; ``None``/``"none"``: replies are
instant) is emulated in simulated time without blocking: every tick sends a request whose reply
arrives after a sampled delay; the car executes the newest reply that has arrived (the world keeps
moving meanwhile) and holds its previous command until then (it stands still until the first
reply). The local head runs every tick regardless, as on the car.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from pathlib import Path

import numpy as np

from onboard.bundle import load_bundle, preprocess
from onboard.inference import OnnxModel
from sim.runner import NOMINAL_LOCAL_S, Decision
from sim.types import Command, Observation

KINDS = ("local", "cloud", "cloud-raw")
GOAL_BYTES = 2 * 4  # float32 (2,)

Sampler = Callable[[np.random.Generator], float]


def parse_latency(spec: str | None) -> Sampler | None:
    """``none`` | ``fixed:S`` | ``gaussian:MEAN,VAR`` (clipped at 0; PAPER.md: 0.5, 0.1) |
    ``pareto:SCALE,SHAPE`` (x_m, alpha) | ``trace:FILE`` (whitespace- or comma-separated delays in
    seconds, drawn with replacement). Returns a sampler of one delay in seconds, or None."""
    if spec is None or spec.strip().lower() in ("", "none", "0"):
        return None
    kind, _, rest = spec.partition(":")
    kind = kind.strip().lower()
    try:
        if kind == "trace":
            values = np.array([float(v) for v in Path(rest).read_text().replace(",", " ").split()])
            if not len(values) or (values < 0).any():
                raise ValueError("a trace needs one or more delays >= 0")
            return lambda rng: float(rng.choice(values))
        args = [float(v) for v in rest.split(",")] if rest else []
        if kind == "fixed" and len(args) == 1 and args[0] >= 0:
            return lambda rng: args[0]
        if kind == "gaussian" and len(args) == 2 and args[1] >= 0:
            mean, std = args[0], math.sqrt(args[1])
            return lambda rng: max(0.0, float(rng.normal(mean, std)))
        if kind == "pareto" and len(args) == 2 and args[0] > 0 and args[1] > 0:
            scale, shape = args
            return lambda rng: float(scale * (1.0 + rng.pareto(shape)))
    except (OSError, ValueError) as e:
        raise ValueError(f"latency {spec!r}: {e}") from None
    raise ValueError(f"latency {spec!r}: expected none, fixed:S, gaussian:MEAN,VAR, "
                     "pareto:SCALE,SHAPE or trace:FILE")


class BundlePolicy:
    """Drives the twin with one of a bundle's policies (see module docstring)."""

    def __init__(self, kind: str, bundle_dir: str | Path, providers: tuple[str, ...] = ("cpu",),
                 threads: int = 1, embedding_dtype: str = "float16",
                 latency: str | None = None, seed: int = 0) -> None:
        if kind not in KINDS:
            raise ValueError(f"unknown policy {kind!r}; choose one of {', '.join(KINDS)}")
        if embedding_dtype not in ("float16", "float32"):
            raise ValueError("embedding_dtype must be float16 or float32")
        self.kind = kind
        self.bundle = load_bundle(bundle_dir)
        self.name = f"{kind}:{self.bundle.name}"
        self.embedding_dtype = np.dtype(embedding_dtype)
        self.local = (OnnxModel.load(self.bundle.model("local_head"), providers, threads)
                      if kind in ("local", "cloud") else None)
        self.cloud = None
        if kind == "cloud":
            self.cloud = OnnxModel.load(self.bundle.model("cloud_head"), providers, threads)
        elif kind == "cloud-raw":
            self.cloud = OnnxModel.load(self.bundle.model("cloud_raw"), providers, threads)
        h, w = self.bundle.preprocessing.image_size
        emb = math.prod(self.bundle.embedding_shape) * self.embedding_dtype.itemsize
        self.payload_bytes = {"local": 0, "cloud": emb + GOAL_BYTES,
                              "cloud-raw": h * w * 3 + GOAL_BYTES}[kind]
        self.last: dict[str, np.ndarray] = {}
        self.latency = parse_latency(latency) if kind != "local" else None
        self.seed = seed
        self._episodes = 0
        self.reset(None)

    def reset(self, world: object) -> None:
        """Per episode: forget in-flight requests; the delay stream is seeded by (seed, episode)."""
        self.last = {}
        self._rng = np.random.default_rng([self.seed, self._episodes, 13])
        self._episodes += 1
        self._in_flight: list[tuple[float, float, Command]] = []  # (sent, arrives, command)
        self._held = Command(0.0, 0.0)
        self._held_sent = -math.inf

    def act(self, obs: Observation) -> Decision:
        if obs.image is None:
            raise ValueError("bundle policies need camera frames (the twin has render=False)")
        x = preprocess(obs.image.rgb, self.bundle.preprocessing)
        goal = np.asarray(obs.goal, np.float32).reshape(1, 2)
        if self.kind == "cloud-raw":
            out = self.cloud.run({"image": x, "goal": goal})
            action = out["action"][0]
        else:
            local = self.local.run({"image": x, "goal": goal})
            action = local["action"][0]
            if self.kind == "cloud":
                emb = local["embedding"].astype(self.embedding_dtype).astype(np.float32)
                action = self.cloud.run({"embedding": emb, "goal": goal})["action"][0]
            self.last = local
        command = self.command(action)
        if self.latency is not None:
            command = self._delayed(obs.t, command)
        return Decision(command, cloud=self.kind != "local",
                        bytes_sent=self.payload_bytes, decision_s=NOMINAL_LOCAL_S)

    def _delayed(self, t: float, command: Command) -> Command:
        """Send ``command``'s request now; return the newest reply that has arrived by ``t``."""
        self._in_flight.append((t, t + self.latency(self._rng), command))
        waiting = []
        for sent, arrives, cmd in self._in_flight:
            if arrives <= t + 1e-9:
                if sent > self._held_sent:
                    self._held, self._held_sent = cmd, sent
            else:
                waiting.append((sent, arrives, cmd))
        self._in_flight = waiting
        return self._held

    def command(self, action: np.ndarray) -> Command:
        """Normalised action -> Command in rad and m/s (bundle limits)."""
        steer = float(np.clip(action[0], -1.0, 1.0)) * self.bundle.steering_max_rad
        speed = float(np.clip(action[1], 0.0, 1.0)) * self.bundle.speed_max_mps
        return Command(steer, speed)


def make_policy(kind: str, bundle_dir: str | Path, **kw) -> BundlePolicy:
    return BundlePolicy(kind, bundle_dir, **kw)


def make_bundle_policy(kind: str, bundle_dir: str | Path, latency: str | None = None,
                       seed: int = 0, **kw) -> BundlePolicy:
    """What ``python -m sim run --policy {local,cloud,cloud-raw} --models DIR`` uses."""
    return BundlePolicy(kind, bundle_dir, latency=latency, seed=seed, **kw)
