"""A trained router as the ONNX the car runs: ``features [-1, W] -> logits [-1, 2]``.

The graph holds everything between the car's observation vector and the decision: the
observation normalisation learned during training (VecNormalize's running mean and variance,
clipped as in training), the policy's MLP and its action logits. The car decides cloud when
``logits[1] > logits[0]``, which is the trained policy's deterministic (argmax) action.
``router.json`` beside the file holds its input layout (``onboard.loop.routers.ObservationLayout``),
so the file also works alone as a profile's ``router.onnx``.
"""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

import numpy as np
import torch
from torch import nn

from onboard.bundle import TensorSpec, rewrite_manifest
from onboard.loop.routers import ObservationLayout

PARITY_TOL = 1e-5
ROUTER_MODEL, ROUTER_NORM = "router_model.zip", "router_vecnormalize.pkl"  # in checkpoints/


def load_trained(folder: str | Path):
    """(SB3 model, VecNormalize or None) of a router saved as ROUTER_MODEL / ROUTER_NORM."""
    import pickle

    from stable_baselines3 import PPO

    folder = Path(folder)
    model = PPO.load(str(folder / ROUTER_MODEL), device="cpu")
    norm = folder / ROUTER_NORM
    vecnorm = pickle.loads(norm.read_bytes()) if norm.is_file() else None
    return model, vecnorm


class RouterLogits(nn.Module):
    """Normalise like VecNormalize, then the actor's MLP and action head of an SB3 policy."""

    def __init__(self, policy, mean: np.ndarray, var: np.ndarray, clip: float, eps: float
                 ) -> None:
        super().__init__()
        self.policy = policy
        self.register_buffer("mean", torch.as_tensor(mean, dtype=torch.float32))
        self.register_buffer("scale", torch.as_tensor(1.0 / np.sqrt(var + eps),
                                                      dtype=torch.float32))
        self.clip = float(clip)

    def forward(self, features: torch.Tensor) -> torch.Tensor:
        x = torch.clamp((features - self.mean) * self.scale, -self.clip, self.clip)
        # the actor's extractor alone (a Box observation needs no other preprocessing): SB3's
        # extract_features returns both branches' features when they are not shared
        latent = self.policy.mlp_extractor.forward_actor(self.policy.pi_features_extractor(x))
        return self.policy.action_net(latent)


def actor_width(model) -> int:
    """The inputs the exported router reads: the actor's (an asymmetric critic's privileged
    values are left out: offboard/asymmetric_policy.py)."""
    return int(getattr(model.policy, "actor_width", model.observation_space.shape[0]))


def router_module(model, vecnorm) -> RouterLogits:
    """The exportable module of a PPO model and its VecNormalize (or None: no normalisation)."""
    width = actor_width(model)
    if vecnorm is not None and vecnorm.norm_obs:
        rms = vecnorm.obs_rms
        mean, var = rms.mean[:width], rms.var[:width]
        clip, eps = vecnorm.clip_obs, vecnorm.epsilon
    else:
        mean, var, clip, eps = np.zeros(width), np.ones(width), np.inf, 0.0
    return RouterLogits(model.policy, mean, var, clip, eps).eval()


def export_router(model, vecnorm, layout: ObservationLayout, out: str | Path,
                  meta: dict[str, Any] | None = None) -> Path:
    """Write ``out`` (router.onnx) and ``router.json`` beside it; returns the ONNX path."""
    out = Path(out)
    out.parent.mkdir(parents=True, exist_ok=True)
    module = router_module(model, vecnorm)
    example = torch.zeros(1, layout.width)
    torch.onnx.export(module, (example,), str(out), input_names=["features"],
                      output_names=["logits"], dynamic_axes={"features": {0: "batch"},
                                                             "logits": {0: "batch"}},
                      opset_version=17, dynamo=False)
    side = {"observation": layout.to_json(), **(meta or {})}
    out.with_suffix(".json").write_text(json.dumps(side, indent=1))
    return out


def parity(model, vecnorm, onnx_path: str | Path, features: np.ndarray) -> float:
    """max |torch - onnxruntime| of the logits on ``features`` (N, W; wider rows, as an
    asymmetric critic's environment gives, are cut to the actor's W)."""
    import onnxruntime as ort

    features = np.asarray(features)[:, :actor_width(model)]
    module = router_module(model, vecnorm)
    with torch.no_grad():
        want = module(torch.as_tensor(features, dtype=torch.float32)).numpy()
    sess = ort.InferenceSession(str(onnx_path), providers=["CPUExecutionProvider"])
    got = sess.run(["logits"], {"features": features.astype(np.float32)})[0]
    return float(np.abs(got - want).max())


def install_router(bundle_dir: str | Path, onnx_path: str | Path, layout: ObservationLayout,
                   meta: dict[str, Any], name: str = "router") -> None:
    """Copy the router into a bundle and record it in the manifest (its layout, training
    configuration and figures); the bundle is validated again. A ``name`` other than
    ``router`` installs an extra router as routers/NAME.onnx (listed in the manifest's
    ``routers`` section with its digest), for the evaluation suite's ablations."""
    import shutil

    bundle_dir = Path(bundle_dir)
    if name != "router":
        install_extra_router(bundle_dir, Path(onnx_path), name, meta)
        return
    target = bundle_dir / "router.onnx"
    if Path(onnx_path).resolve() != target.resolve():
        shutil.copyfile(onnx_path, target)
        shutil.copyfile(Path(onnx_path).with_suffix(".json"), target.with_suffix(".json"))
    run = Path(onnx_path).parent  # the trained policy, for verify-models' parity check
    (bundle_dir / "checkpoints").mkdir(exist_ok=True)
    for name in (ROUTER_MODEL, ROUTER_NORM):
        if (run / name).is_file():
            shutil.copyfile(run / name, bundle_dir / "checkpoints" / name)
    spec = ("router.onnx", [TensorSpec("features", (-1, layout.width), "float32")],
            [TensorSpec("logits", (-1, 2), "float32")],
            {"observation": layout.to_json(), **meta})
    rewrite_manifest(bundle_dir, models={"router": spec})


def install_crossq(bundle_dir: str | Path, run: str | Path, layout: ObservationLayout,
                   meta: dict[str, Any]) -> None:
    """The CrossQ actor (router_crossq.onnx + .json) and its full model (critic included, what
    fine-tuning continues from: checkpoints/router_crossq.zip) into a bundle."""
    import shutil

    bundle_dir, run = Path(bundle_dir), Path(run)
    for name in ("router_crossq.onnx", "router_crossq.json"):
        shutil.copyfile(run / name, bundle_dir / name)
    (bundle_dir / "checkpoints").mkdir(exist_ok=True)
    shutil.copyfile(run / "router_crossq.zip", bundle_dir / "checkpoints" / "router_crossq.zip")
    spec = ("router_crossq.onnx", [TensorSpec("features", (-1, layout.width), "float32")],
            [TensorSpec("mu", (-1, 1), "float32"), TensorSpec("log_std", (-1, 1), "float32")],
            {"observation": layout.to_json(), **meta})
    rewrite_manifest(bundle_dir, models={"router_crossq": spec})


def install_extra_router(bundle_dir: Path, onnx_path: Path, name: str, meta: dict) -> None:
    import shutil

    from onboard.bundle import load_bundle, sha256_file

    folder = bundle_dir / "routers"
    folder.mkdir(exist_ok=True)
    shutil.copyfile(onnx_path, folder / f"{name}.onnx")
    shutil.copyfile(onnx_path.with_suffix(".json"), folder / f"{name}.json")
    routers = dict(load_bundle(bundle_dir, check_hashes=False).manifest.get("routers", {}))
    routers[name] = {"file": f"routers/{name}.onnx",
                     "sha256": sha256_file(folder / f"{name}.onnx"), **meta}
    rewrite_manifest(bundle_dir, sections={"routers": routers})
