"""``python -m offboard train-selective-query``: the selective-query baseline (Kag et al., ICLR
2023), adapted to a driving regressor, trained on the same twin data the router sees.

A driving policy has no softmax confidence to threshold, so the classifier learns the proxy
label "the cloud's action differs from the local one by more than ``--margin``" (L1 of the
normalised actions) from the router features and the local action. Data: twin episodes driven
through the car's control loop by a router that asks the cloud at random (``--cloud-p``), so
that both local- and cloud-driven states are seen; every frame is labelled by running the cloud
head on it. The decision threshold on the predicted probability is then picked from the grid
``--thresholds`` (grown past an edge peak) by mean ENS over the densities on the validation
split, as ``offboard tune-baselines`` does (what the learned router's margin is picked by too),
and stored in the manifest entry with the classifier's figures.
"""

from __future__ import annotations

import argparse
import json
import time
from pathlib import Path

import numpy as np

MARGIN = 0.15


def collect(models: str, episodes: int, densities: tuple[str, ...], cloud_p: float, seed: int
            ) -> tuple[np.ndarray, np.ndarray]:
    """(inputs (N, F + 2), |a_cloud - a_local|_1 (N,)) from RouterEnv episodes."""
    from sim.router_env import RouterEnv, RouterEnvConfig

    env = RouterEnv(RouterEnvConfig(models=models, densities=densities), seed=seed)
    rng = np.random.default_rng(seed)
    xs, diffs = [], []
    try:
        for ep in range(episodes):
            env.reset(seed=seed + ep)
            done = False
            while not done:
                o = env.ports.obs
                ri = env.agent.observe(o.t, o.image.rgb, o.goal, o.scan)
                a_cloud = env.agent.cloud.answer(ri.embedding, ri.goal)
                xs.append(np.concatenate([ri.features, ri.local_action]))
                diffs.append(float(np.abs(a_cloud - ri.local_action).sum()))
                _, _, term, trunc, _ = env.step(int(rng.random() < cloud_p))
                done = term or trunc
    finally:
        env.close()
    return np.asarray(xs, np.float32), np.asarray(diffs, np.float32)


def fit(x: np.ndarray, y: np.ndarray, epochs: int, seed: int):
    """A small MLP classifier (F+2 -> 32 -> 32 -> 1) with input standardisation inside."""
    import torch
    from torch import nn

    torch.manual_seed(seed)
    mean, std = x.mean(0), x.std(0) + 1e-6

    class Classifier(nn.Module):
        def __init__(self) -> None:
            super().__init__()
            self.register_buffer("mean", torch.as_tensor(mean))
            self.register_buffer("inv_std", torch.as_tensor(1.0 / std))
            self.net = nn.Sequential(nn.Linear(x.shape[1], 32), nn.ReLU(), nn.Linear(32, 32),
                                     nn.ReLU(), nn.Linear(32, 1))

        def forward(self, features):
            return self.net((features - self.mean) * self.inv_std)

    model = Classifier()
    rng = np.random.default_rng(seed)
    idx = rng.permutation(len(x))
    n_val = max(len(x) // 5, 1)
    val, tr = idx[:n_val], idx[n_val:]
    xt, yt = torch.as_tensor(x), torch.as_tensor(y[:, None])
    pos = float(y[tr].mean())
    loss_fn = nn.BCEWithLogitsLoss(pos_weight=torch.tensor((1 - pos) / max(pos, 1e-3)))
    opt = torch.optim.AdamW(model.parameters(), lr=1e-3, weight_decay=1e-4)
    for _ in range(epochs):
        model.train()
        for b in np.array_split(rng.permutation(tr), max(len(tr) // 256, 1)):
            opt.zero_grad()
            loss_fn(model(xt[b]), yt[b]).backward()
            opt.step()
    model.eval()
    with torch.no_grad():
        p = torch.sigmoid(model(xt[val])).numpy()[:, 0]
    yv = y[val] > 0.5
    acc = float(((p > 0.5) == yv).mean())
    auc = _auc(p, yv)
    return model, {"val_accuracy": round(acc, 4), "val_auc": round(auc, 4),
                   "positive_rate": round(pos, 4), "samples": int(len(x))}


def _auc(score: np.ndarray, label: np.ndarray) -> float:
    """Area under the ROC curve (rank statistic)."""
    if label.all() or not label.any():
        return float("nan")
    ranks = np.argsort(np.argsort(score)) + 1
    n_pos, n_neg = label.sum(), (~label).sum()
    return float((ranks[label].sum() - n_pos * (n_pos + 1) / 2) / (n_pos * n_neg))


def export(model, width: int, path: Path) -> Path:
    import torch

    torch.onnx.export(model, (torch.zeros(1, width),), str(path), input_names=["features"],
                      output_names=["logits"], dynamic_axes={"features": {0: "batch"},
                                                             "logits": {0: "batch"}},
                      opset_version=17, dynamo=False)
    return path


def pick_threshold(models: str, thresholds: list[float], densities: list[str], episodes: int,
                   workers: int) -> tuple[float, dict]:
    """The threshold with the best mean ENS on the validation split (tune-baselines' search:
    the grid grown until its peak is inside), and every candidate's figures."""
    from offboard.tune_baselines import MAX_EXTENSIONS, family, tune_family
    from offboard.tune_router import DEFAULT_SEED

    pick = tune_family(Path(models).resolve(), family("selective-query", thresholds), densities,
                       episodes, DEFAULT_SEED, workers, MAX_EXTENSIONS, progress=False)
    return pick["value"], pick["candidates"]


def update_entry(models: str, width: int | None = None, **meta) -> None:
    """Write (or update) the bundle's ``selective_query`` entry with ``meta``."""
    from onboard.bundle import TensorSpec, load_bundle, rewrite_manifest

    entry = load_bundle(models, check_hashes=False).manifest["models"].get("selective_query", {})
    width = width or entry["inputs"][0]["shape"][1]
    kept = {k: v for k, v in entry.items() if k not in ("file", "sha256", "inputs", "outputs")}
    rewrite_manifest(models, models={"selective_query": (
        "selective_query.onnx", [TensorSpec("features", (-1, width), "float32")],
        [TensorSpec("logits", (-1, 1), "float32")], {**kept, **meta})})


def cmd_train(args: argparse.Namespace) -> int:
    t0 = time.monotonic()
    x, diff = collect(args.models, args.episodes, tuple(args.density), args.cloud_p, args.seed)
    y = (diff > args.margin).astype(np.float32)
    model, figures = fit(x, y, args.epochs, args.seed)
    export(model, x.shape[1], Path(args.models) / "selective_query.onnx")
    update_entry(args.models, x.shape[1], margin=args.margin, threshold=0.5, figures=figures,
                 training={"episodes": args.episodes, "densities": args.density,
                           "cloud_p": args.cloud_p, "seed": args.seed, "epochs": args.epochs})
    best, scores = pick_threshold(args.models, args.thresholds, list(args.density),
                                  args.tune_episodes, args.workers)
    out = {**figures, "threshold": best, "threshold_scores": scores,
           "seconds": round(time.monotonic() - t0, 1)}
    update_entry(args.models, threshold=best, figures=out)
    print(json.dumps(out) if args.json else
          f"selective query: {figures['samples']} frames, val AUC {figures['val_auc']}, "
          f"threshold {best} (ENS by threshold {scores}); {out['seconds']} s")
    return 0


def register(sub) -> None:
    from offboard.tune_router import DEFAULT_EPISODES

    p = sub.add_parser("train-selective-query", help="train the selective-query baseline into "
                                                     "a bundle", description=__doc__.split(
                                                         "\n\n")[0])
    p.add_argument("--models", default="models/default", help="the bundle (written into)")
    p.add_argument("--episodes", type=int, default=24, help="twin episodes of data")
    p.add_argument("--density", default=["high", "crowd"],
                   type=lambda s: [d for d in s.split(",") if d])
    p.add_argument("--cloud-p", type=float, default=0.3, help="behaviour: cloud probability")
    p.add_argument("--margin", type=float, default=MARGIN,
                   help="label: the actions differ by more than this (L1, normalised)")
    p.add_argument("--epochs", type=int, default=30)
    p.add_argument("--thresholds", default=[0.3, 0.5, 0.7],
                   type=lambda s: [float(v) for v in s.split(",")],
                   help="first threshold grid (grown past an edge peak; default %(default)s)")
    p.add_argument("--tune-episodes", type=int, default=DEFAULT_EPISODES,
                   help="validation episodes per density and threshold (default %(default)s, "
                        "tune-router's)")
    p.add_argument("--workers", type=int, default=2)
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--json", action="store_true")
    p.set_defaults(func=cmd_train)
