"""The control loop's lateness while the CrossQ learner trains beside it, on the wall clock.

    .venv/bin/python benchmarks/bench_loop_lateness.py [--ticks 6000] [--rate 20]
        [--models models/default] [--checkpoint-s 30] [--swap-every 500] [--no-learner]

One process, as on the car: a 20 Hz ``RateLoop`` whose tick runs the bundle's local head on a
fresh camera frame and the CrossQ router's actor (its ONNX session, swapped in by the learner),
and hands the learner one transition; the learner (``onboard.learn.learner``: gradient steps
in the loop's slack, export + parity + checkpoint writes in its spawned worker) starts from the
bundle's ``checkpoints/router_crossq.zip``, learns, swaps every ``--swap-every`` updates and
checkpoints every ``--checkpoint-s`` s. Prints progress to stderr and one JSON line: lateness
against the schedule (p50, p99, max ms), overruns by cause, updates, swaps, checkpoints, and
the load average beside them (the figures depend on what else the cores run). Target (issue
25): p99 <= 5 ms, max <= 20 ms, 0 overruns put down to the learner.
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))


class Tick:
    """The car's tick without its sensors: local head on a frame, the router's actor, one
    transition for the learner."""

    def __init__(self, bundle, router, learner, phases, rng) -> None:
        from onboard.inference import OnnxModel

        self.local = OnnxModel.load(bundle.model("local_head"))
        self.router, self.learner, self.phases, self.rng = router, learner, phases, rng
        self.width = router.layout.width
        self.prev: tuple[np.ndarray, float] | None = None
        self.frame = np.zeros((1, 3, 96, 96), np.float32)

    def __call__(self, k: int, now: float) -> bool:
        self.frame[:] = self.rng.random((1, 3, 96, 96), np.float32)
        out = self.local.run({"image": self.frame, "goal": np.array([[2.0, 0.1]], np.float32)})
        f = out["router_features"][0]
        x = np.zeros(self.width, np.float32)
        x[:len(f)] = f
        x[len(f):len(f) + 2] = out["action"][0]
        mu = self.router.model.run({"features": x[None]})["mu"][0, 0]
        a = float(np.tanh(mu + 0.3 * self.rng.normal()))
        if self.prev is not None:
            obs, act = self.prev
            self.learner.offer(obs, act, float(-abs(act - 0.2)), x, False, False)
        self.prev = (x, a)
        return True


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--models", default=str(ROOT / "models" / "default"))
    ap.add_argument("--ticks", type=int, default=6000)
    ap.add_argument("--rate", type=float, default=20.0)
    ap.add_argument("--checkpoint-s", type=float, default=30.0)
    ap.add_argument("--swap-every", type=int, default=500)
    ap.add_argument("--no-learner", action="store_true",
                    help="the same loop without the learner: what the machine's load alone "
                         "costs the schedule (a baseline for the figures above)")
    ap.add_argument("--out", default=None)
    args = ap.parse_args()
    import torch

    from onboard.bundle import load_bundle
    from onboard.learn.actor import SessionModel, export_actor
    from onboard.learn.learner import Learner, LearnerConfig, load_crossq
    from onboard.loop.routers import ObservationLayout
    from onboard.loop.schedule import LoopSlack, RateLoop, TickPhases

    sys.setswitchinterval(0.001)  # as `onboard finetune`
    torch.set_num_threads(1)
    bundle = load_bundle(args.models)
    features = bundle.model("local_head").output("router_features").shape[-1]
    layout = ObservationLayout(features, 4, True, False)
    model = load_crossq(Path(args.models) / "checkpoints" / "router_crossq.zip", layout.width)
    out = Path(args.out or tempfile.mkdtemp(prefix="bench-lateness-"))

    class Router:  # the session the learner's swaps replace
        def __init__(self) -> None:
            self.layout, self.swaps = layout, 0
            self.model = SessionModel(export_actor(model, layout.width)[0])

    router = Router()

    def on_swap(snap, fault) -> None:  # the learner thread; the loop reads it by reference
        if fault is None:
            router.model, router.swaps = snap.model, router.swaps + 1

    slack, phases = LoopSlack(), TickPhases()
    cfg = LearnerConfig(checkpoint_s=args.checkpoint_s, swap_every=args.swap_every)
    learner = Learner(model, layout.width, out / "learner", on_swap, cfg, slack=slack)
    tick = Tick(bundle, router, learner, phases, np.random.default_rng(0))
    sched = RateLoop(args.rate, slack=slack, phases=phases)
    if args.no_learner:
        learner.offer = lambda *a: None
    else:
        learner.start()
    t0 = time.monotonic()

    def step(k: int, now: float) -> bool:
        tick(k, now)
        if (k + 1) % 600 == 0:
            lat = sched.lateness_ms()
            print(f"tick {k + 1}/{args.ticks}: lateness p99 {lat['p99']:.2f} ms, max "
                  f"{lat['max']:.2f} ms; {learner.stats.updates} updates, "
                  f"{learner.stats.swaps} snapshots, {learner.stats.checkpoints} checkpoints",
                  file=sys.stderr, flush=True)
        return k + 1 < args.ticks

    try:
        sched.run(step)
    finally:
        if learner.is_alive():
            learner.stop()
    st = learner.stats
    rep = sched.report()
    print(json.dumps({
        "ticks": sched.stats.ticks, "rate_hz": args.rate, "learner": not args.no_learner,
        "wall_s": round(time.monotonic() - t0, 1), "lateness_ms": rep["lateness_ms"],
        "jitter_ms": rep["jitter_ms"], "overruns": rep["overruns"],
        "overruns_by_cause": rep["overruns_by_cause"],
        "learner_overruns_by_piece": rep["learner_overruns_by_piece"], "updates": st.updates,
        "snapshots": st.swaps, "swapped_in": router.swaps, "checkpoints": st.checkpoints,
        "slack_timeouts": st.slack_timeouts, "learner_error": st.error,
        "loadavg": [round(v, 2) for v in os.getloadavg()], "cpus": os.cpu_count()}))


if __name__ == "__main__":
    main()
