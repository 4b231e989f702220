"""The CrossQ router's actor outside training: its spaces, an eval-mode snapshot, its ONNX
export with the parity check, and the in-memory session the car's router runs. Apart from the
learner so that the snapshot worker (``onboard.learn.worker``) can use it without the learner.
"""

from __future__ import annotations

import io

import numpy as np

PARITY_TOL = 1e-5


def spaces(width: int):
    import gymnasium as gym

    obs = gym.spaces.Box(-np.inf, np.inf, (width,), np.float32)
    act = gym.spaces.Box(-1.0, 1.0, (1,), np.float32)
    return obs, act


class _SpacesEnv:
    """The observation and action spaces CrossQ needs, without an environment to step."""

    def __new__(cls, width: int):
        import gymnasium as gym

        class SpacesOnly(gym.Env):
            def __init__(self):
                self.observation_space, self.action_space = spaces(width)

            def reset(self, *, seed=None, options=None):
                return np.zeros(width, np.float32), {}

            def step(self, action):  # pragma: no cover - never stepped
                raise RuntimeError("the learner is fed transitions, it does not step")

        return SpacesOnly()


def actor_module(model):
    """An eval-mode snapshot of the actor returning (mu, log_std): safe to export and to run
    beside training (it shares no tensors with the live actor)."""
    import torch

    snap = model.policy.make_actor()
    snap.load_state_dict(model.actor.state_dict())
    snap.eval()

    class MuLogStd(torch.nn.Module):
        def __init__(self, actor) -> None:
            super().__init__()
            self.actor = actor

        def forward(self, features):
            mu, log_std, _ = self.actor.get_action_dist_params(features)
            return mu, log_std

    return MuLogStd(snap).eval()


def export_actor(model, width: int, check: np.ndarray | None = None) -> tuple[bytes, float]:
    """The actor as ONNX bytes, and max |torch - onnxruntime| of (mu, log_std) on ``check``."""
    import onnxruntime as ort
    import torch

    module = actor_module(model)
    buf = io.BytesIO()
    torch.onnx.export(module, (torch.zeros(1, width),), buf, input_names=["features"],
                      output_names=["mu", "log_std"], dynamic_axes={
                          "features": {0: "batch"}, "mu": {0: "batch"}, "log_std": {0: "batch"}},
                      opset_version=17, dynamo=False)
    data = buf.getvalue()
    x = check if check is not None else np.zeros((4, width), np.float32)
    with torch.no_grad():
        want = [t.numpy() for t in module(torch.as_tensor(x, dtype=torch.float32))]
    sess = ort.InferenceSession(data, providers=["CPUExecutionProvider"])
    got = sess.run(["mu", "log_std"], {"features": x.astype(np.float32)})
    return data, float(max(np.abs(g - w).max() for g, w in zip(got, want, strict=True)))


def nonfinite_outputs(session, batch: np.ndarray) -> str | None:
    """NaN or Inf in the exported actor's (mu, log_std) on a replay batch, or None."""
    out = session.run({"features": batch.astype(np.float32)})
    bad = [k for k, v in out.items() if not np.isfinite(v).all()]
    return f"non-finite outputs ({', '.join(bad)})" if bad else None


class SessionModel:
    """An in-memory ONNX actor with ``OnnxModel``'s ``run`` (what ``GaussianRouter`` calls)."""

    def __init__(self, data: bytes) -> None:
        import onnxruntime as ort

        opts = ort.SessionOptions()
        opts.intra_op_num_threads = 1
        self.session = ort.InferenceSession(data, opts, providers=["CPUExecutionProvider"])
        self.data = data

    def run(self, feeds: dict[str, np.ndarray]) -> dict[str, np.ndarray]:
        mu, log_std = self.session.run(["mu", "log_std"], feeds)
        return {"mu": mu, "log_std": log_std}
