"""``python -m offboard verify-models DIR``: is this bundle what training produced, and sound?

Checks, all of which must pass for ``ok``:

- the bundle loads (onboard.bundle.load_bundle: manifest, files, sha256, shape consistency);
- ``onnx.checker.check_model`` passes on every ONNX file;
- parity: the torch models rebuilt from ``DIR/checkpoints`` and the ONNX files run by
  onnxruntime (1 thread, CPU) agree within 1e-4 on every output, on random frames and on real frames
  (from ``--data DIR``, else from the training dataset recorded in the manifest when it is still on
  disk); the cloud head is fed the torch embedding of the same frames;
- parameter limits (local <= 1 M, cloud >= 5x local) and the embedding <= 1.2 KB as fp16.

``--json`` prints exactly ``{"ok", "parity_max_abs", "params": {"local", "cloud"},
"embedding_bytes_fp16", "files"}``; ``files`` maps each ONNX file to its sha256, size, and checker
result. Problems are listed on stderr. Exit status 0 when ok, 1 otherwise.
"""

from __future__ import annotations

import argparse
import json
import math
import sys
from pathlib import Path
from typing import Any

import numpy as np
import torch

from offboard.checkpoints import CheckpointError, TrainedModels, load_models
from offboard.export import params_of
from offboard.models import ParamCounts, check_param_limits
from onboard.bundle import Bundle, BundleError, load_bundle, preprocess, sha256_file
from onboard.inference import OnnxModel

PARITY_TOL = 1e-4
EMBEDDING_MAX_BYTES = 1200


def random_frames(n: int, size: tuple[int, int], seed: int = 0) -> tuple[np.ndarray, np.ndarray]:
    """uint8 frames (noise and smooth gradients) and plausible goals (a few metres ahead)."""
    rng = np.random.default_rng(seed)
    h, w = size
    noise = rng.integers(0, 256, (n, h, w, 3), dtype=np.uint8)
    yy, xx = np.mgrid[0:h, 0:w]
    smooth = np.stack([(xx * 255 // w), (yy * 255 // h), ((xx + yy) * 127 // (h + w))], -1)
    frames = noise.copy()
    frames[: n // 2] = smooth.astype(np.uint8)[None]
    goals = np.stack([rng.uniform(-0.5, 3.0, n), rng.uniform(-2.0, 2.0, n)], 1)
    return frames, goals.astype(np.float32)


def real_frames(data: Path, n: int, seed: int = 0) -> tuple[np.ndarray, np.ndarray] | None:
    from offboard.dataset import load_episode, read_manifest

    manifest = read_manifest(data)
    if not manifest["episodes"]:
        return None
    rng = np.random.default_rng(seed)
    images, goals = [], []
    for entry in rng.permutation(manifest["episodes"])[: max(1, min(4, n))]:
        ep = load_episode(data, entry)
        k = rng.choice(len(ep["images"]), size=min(len(ep["images"]), max(1, n // 4)),
                       replace=False)
        images.append(ep["images"][k])
        goals.append(ep["goals"][k])
    return np.concatenate(images)[:n], np.concatenate(goals)[:n].astype(np.float32)


def parity(bundle: Bundle, models: TrainedModels, frames: np.ndarray, goals: np.ndarray
           ) -> float:
    """max |torch - onnxruntime| over every output of every model on these frames."""
    x = preprocess(frames, bundle.preprocessing)
    image, goal = torch.from_numpy(x), torch.from_numpy(goals)
    worst = 0.0
    with torch.no_grad():
        assert models.local is not None
        emb, feats, act = (t.numpy() for t in models.local(image, goal))
        want: dict[str, dict[str, np.ndarray]] = {
            "local_head": {"embedding": emb, "router_features": feats, "action": act}}
        feeds = {"local_head": {"image": x, "goal": goals}}
        if "cloud_head" in bundle.models and models.cloud is not None:
            want["cloud_head"] = {"action": models.cloud.head(torch.from_numpy(emb), goal).numpy()}
            feeds["cloud_head"] = {"embedding": emb, "goal": goals}
        if "cloud_raw" in bundle.models and models.cloud_raw is not None:
            want["cloud_raw"] = {"action": models.cloud_raw(image, goal).numpy()}
            feeds["cloud_raw"] = {"image": x, "goal": goals}
    for kind, expected in want.items():
        got = OnnxModel.load(bundle.model(kind), ("cpu",), threads=1).run(feeds[kind])
        for name, value in expected.items():
            worst = max(worst, float(np.max(np.abs(got[name] - value))))
    return worst


def verify_models(root: str | Path, data: str | Path | None = None, frames: int = 32,
                  seed: int = 0) -> tuple[dict[str, Any], list[str]]:
    """Returns (the JSON report, the problems found)."""
    import onnx

    root = Path(root)
    problems: list[str] = []
    report: dict[str, Any] = {"ok": False, "parity_max_abs": None,
                              "params": {"local": None, "cloud": None},
                              "embedding_bytes_fp16": None, "files": {}}
    try:
        bundle = load_bundle(root, check_hashes=False)
    except BundleError as e:
        return report, [str(e)]
    for spec in bundle.models.values():
        entry: dict[str, Any] = {"sha256": sha256_file(spec.path),
                                 "bytes": spec.path.stat().st_size}
        entry["sha256_ok"] = entry["sha256"] == spec.sha256
        if not entry["sha256_ok"]:
            problems.append(f"{spec.path}: sha256 does not match manifest.json")
        try:
            onnx.checker.check_model(str(spec.path))
            entry["checker"] = "ok"
        except Exception as e:  # onnx raises ValidationError and protobuf errors
            entry["checker"] = f"failed: {e}"
            problems.append(f"{spec.path}: onnx.checker failed: {e}")
        report["files"][spec.path.name] = entry
    report["embedding_bytes_fp16"] = 2 * math.prod(bundle.embedding_shape)
    if report["embedding_bytes_fp16"] > EMBEDDING_MAX_BYTES:
        problems.append(f"embedding is {report['embedding_bytes_fp16']} bytes as fp16 "
                        f"(> {EMBEDDING_MAX_BYTES})")
    if problems:  # parity against files that are not what the manifest says means nothing
        return report, problems
    try:
        models = load_models(root / "checkpoints")
    except CheckpointError as e:
        return report, [*problems, f"{e} (verify needs the checkpoints/ the bundle was "
                                   "exported from)"]
    counts: ParamCounts = params_of(models)
    report["params"] = {"local": counts.local, "cloud": counts.cloud}
    problems += check_param_limits(counts)
    if tuple(models.cfg.embedding_shape) != tuple(bundle.embedding_shape):
        problems.append(f"checkpoints make embedding {list(models.cfg.embedding_shape)}, the "
                        f"bundle declares {list(bundle.embedding_shape)}: re-export")
        return report, problems

    sets = [random_frames(frames, bundle.preprocessing.image_size, seed)]
    data_dir = Path(data) if data else _training_data(bundle)
    if data_dir is not None:
        try:
            real = real_frames(data_dir, frames, seed)
        except (ValueError, OSError) as e:
            real = None
            if data:  # asked for explicitly: a problem; otherwise the data is optional
                problems.append(f"real frames from {data_dir}: {e}")
        if real is not None:
            sets.append(real)
    worst = 0.0
    try:
        with torch.inference_mode():
            for imgs, goals in sets:
                worst = max(worst, parity(bundle, models, imgs, goals))
    except (BundleError, RuntimeError, ValueError) as e:
        problems.append(f"parity run failed: {e}")
        return report, problems
    report["parity_max_abs"] = worst
    if not worst <= PARITY_TOL:
        problems.append(f"torch vs onnxruntime differ by {worst:.3g} (> {PARITY_TOL:g})")
    if "router" in bundle.models:
        report["router"] = verify_router(bundle, problems, seed)
    if bundle.manifest.get("routers"):
        report["routers"] = verify_extra_routers(bundle, problems, seed)
    report["ok"] = not problems
    return report, problems


def verify_router(bundle: Bundle, problems: list[str], seed: int) -> dict[str, Any]:
    """The agent's onnx router loads from the bundle, and its logits match the trained policy
    (checkpoints/router_model.zip with its VecNormalize) within 1e-5."""
    from offboard.router_export import PARITY_TOL as ROUTER_TOL
    from offboard.router_export import load_trained, parity
    from onboard.loop.routers import make_router

    out: dict[str, Any] = {"loads": False, "parity_max_abs": None, "layout": None}
    try:
        router = make_router("onnx", bundle=bundle)
        out["loads"], out["layout"] = True, router.layout.to_json()
    except (BundleError, ValueError) as e:
        problems.append(f"the agent's onnx router does not load: {e}")
        return out
    try:
        model, vecnorm = load_trained(bundle.root / "checkpoints")
    except (OSError, ValueError) as e:
        problems.append(f"router parity needs checkpoints/router_model.zip: {e}")
        return out
    rng = np.random.default_rng(seed)
    width = router.layout.width
    if vecnorm is not None:
        rms = vecnorm.obs_rms
        obs = rng.normal(rms.mean[:width], np.sqrt(rms.var[:width]), (256, width))
    else:
        obs = rng.normal(0.0, 1.0, (256, width))
    out["parity_max_abs"] = parity(model, vecnorm, router.model.spec.path, obs)
    if not out["parity_max_abs"] <= ROUTER_TOL:
        problems.append(f"router.onnx vs the trained policy differ by "
                        f"{out['parity_max_abs']:.3g} (> {ROUTER_TOL:g})")
    return out


def verify_extra_routers(bundle: Bundle, problems: list[str], seed: int) -> dict[str, Any]:
    """The evaluation suite's extra routers (manifest ``routers``: routers/NAME.onnx): each file
    is the one recorded (sha256), loads as an ``onnx`` router with its layout and gives finite
    logits for both actions. (Their trained policies stay in their run folders: no parity.)"""
    from onboard.bundle import sha256_file
    from onboard.loop.routers import OnnxRouter

    out: dict[str, Any] = {}
    rng = np.random.default_rng(seed)
    for name, entry in bundle.manifest["routers"].items():
        path = bundle.root / str(entry.get("file", ""))
        row: dict[str, Any] = {"loads": False, "sha256_ok": False}
        out[name] = row
        if not path.is_file():
            problems.append(f"router {name}: {path} is missing")
            continue
        row["sha256_ok"] = sha256_file(path) == entry.get("sha256")
        if not row["sha256_ok"]:
            problems.append(f"router {name}: {path.name} does not match its manifest sha256")
        try:
            router = OnnxRouter.from_file(path)
            logits = router.model.run({"features": rng.normal(
                size=(16, router.layout.width)).astype(np.float32)})["logits"]
        except Exception as e:  # any load or run failure is the finding
            problems.append(f"router {name}: does not load or run: {e}")
            continue
        row["loads"], row["layout"] = True, router.layout.to_json()
        if logits.shape != (16, 2) or not np.isfinite(logits).all():
            problems.append(f"router {name}: logits of shape {logits.shape}, finite "
                            f"{bool(np.isfinite(logits).all())} (want (N, 2), finite)")
    return out


def _training_data(bundle: Bundle) -> Path | None:
    path = (bundle.manifest.get("training") or {}).get("dataset", {}) or {}
    p = Path(path["path"]) if path.get("path") else None
    return p if p is not None and (p / "manifest.json").is_file() else None


def register(subparsers: argparse._SubParsersAction) -> None:
    p = subparsers.add_parser("verify-models", help="check a model bundle (checker, sha256, "
                              "torch vs onnxruntime parity, limits)", description=__doc__,
                              formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("dir", help="bundle folder, e.g. models/default")
    p.add_argument("--data", default=None, help="dataset folder for real-frame parity")
    p.add_argument("--frames", type=int, default=32, help="frames per parity set (default 32)")
    p.add_argument("--json", action="store_true", help="print the report as JSON")
    p.set_defaults(func=_main)


def _main(args: argparse.Namespace) -> int:
    report, problems = verify_models(args.dir, args.data, args.frames)
    for msg in problems:
        print(f"verify-models: {msg}", file=sys.stderr)
    if args.json:
        print(json.dumps(report))
    else:
        print(f"{'OK' if report['ok'] else 'FAILED'}: parity {report['parity_max_abs']}, params "
              f"{report['params']}, embedding {report['embedding_bytes_fp16']} B fp16")
        for name, f in report["files"].items():
            print(f"  {name}: {f['bytes']} B, checker {f['checker']}, sha256 "
                  f"{'ok' if f['sha256_ok'] else 'MISMATCH'}")
    return 0 if report["ok"] else 1
