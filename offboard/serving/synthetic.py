"""A small, valid model bundle with random weights: for tests, benchmarks and a first `serve`.

The models have the real tensor names and shapes of the bundle contract (onboard/bundle.py), so
everything that moves tensors (the server, the client, Triton) is exercised for real; only the
weights are meaningless. Needs torch (for the ONNX export), imported lazily.

Cloud head presets (input: embedding [-1, 1, 24, 24] fp32 and goal [-1, 2]):
- ``small``: three 3x3 convs (16, 32, 64 channels) and a 2-layer MLP, ~40 k parameters: what tests
  use, ~0.05 ms per row on one CPU core.
- ``regnet``: shaped after the paper's split of a RegNetY-002-like cloud CNN (stages of 24, 56,
  152, 368 channels on the 24x24 embedding, goal MLP 2->184->368, head 736->512->256->2), ~1.2 M
  parameters: a cloud head of realistic cost, ~0.5 ms per row on one CPU core.
"""

from __future__ import annotations

import json
import warnings
from pathlib import Path
from typing import Any

from firmware_bridge.geometry import DEFAULT_LIMITS
from onboard.bundle import FORMAT, sha256_file

CLOUD_HEADS = {
    "small": {"widths": (16, 32, 64), "goal": (32,), "mlp": (64,)},
    "regnet": {"widths": (24, 56, 152, 368), "goal": (184,), "mlp": (512, 256)},
}


def make_synthetic_bundle(root: str | Path, *, cloud_head: str = "small",
                          image_size: tuple[int, int] = (96, 96),
                          embedding_shape: tuple[int, int, int] = (1, 24, 24),
                          include_raw: bool = True, seed: int = 0) -> Path:
    """Write local_head, cloud_head (and cloud_raw) ONNX files plus manifest.json into ``root``."""
    import torch  # lazy: the server itself does not need torch
    from torch import nn

    if cloud_head not in CLOUD_HEADS:
        raise ValueError(f"unknown cloud head preset {cloud_head!r}; choose from "
                         f"{sorted(CLOUD_HEADS)}")
    h, w = image_size
    c, eh, ew = embedding_shape
    if h % eh or w % ew or h // eh != w // ew:
        raise ValueError(f"image size {image_size} must be an integer multiple of the embedding "
                         f"size {(eh, ew)}")
    pool = h // eh
    preset = CLOUD_HEADS[cloud_head]
    torch.manual_seed(seed)

    def mlp(sizes: tuple[int, ...], act: type[nn.Module] = nn.ReLU) -> list[nn.Module]:
        layers: list[nn.Module] = []
        for a, b in zip(sizes[:-1], sizes[1:], strict=True):
            layers += [nn.Linear(a, b), act()]
        return layers

    class Encoder(nn.Module):
        """image -> embedding, the shared frozen stage."""

        def __init__(self) -> None:
            super().__init__()
            self.net = nn.Sequential(nn.AvgPool2d(pool), nn.Conv2d(3, c, 3, padding=1), nn.Tanh())

        def forward(self, image):
            return self.net(image)

    class CloudHead(nn.Module):
        def __init__(self) -> None:
            super().__init__()
            convs: list[nn.Module] = []
            ch = c
            for i, width in enumerate(preset["widths"]):
                convs += [nn.Conv2d(ch, width, 3, stride=1 if i == 0 else 2, padding=1), nn.ReLU()]
                ch = width
            self.convs = nn.Sequential(*convs)
            self.goal = nn.Sequential(*mlp((2, *preset["goal"], ch)))
            self.head = nn.Sequential(*mlp((2 * ch, *preset["mlp"])), nn.Linear(preset["mlp"][-1], 2))

        def forward(self, embedding, goal):
            feat = self.convs(embedding).mean(dim=(2, 3))
            out = self.head(torch.cat([feat, self.goal(goal)], dim=1))
            return _squash(out)

    class CloudRaw(nn.Module):
        def __init__(self) -> None:
            super().__init__()
            self.encoder = Encoder()
            self.head = CloudHead()

        def forward(self, image, goal):
            return self.head(self.encoder(image), goal)

    router_dim = eh + 2

    class LocalHead(nn.Module):
        def __init__(self) -> None:
            super().__init__()
            self.encoder = Encoder()
            self.policy = nn.Linear(router_dim, 2)

        def forward(self, image, goal):
            emb = self.encoder(image)
            features = torch.cat([emb.mean(dim=(1, 3)), goal], dim=1)
            return emb, features, _squash(self.policy(features))

    def _squash(x):
        # steering in [-1, 1], speed in [0, 1], as the bundle contract says
        return torch.cat([torch.tanh(x[:, :1]), torch.sigmoid(x[:, 1:])], dim=1)

    root = Path(root)
    root.mkdir(parents=True, exist_ok=True)
    image = torch.zeros(1, 3, h, w)
    goal = torch.zeros(1, 2)
    embedding = torch.zeros(1, c, eh, ew)
    models: dict[str, Any] = {}

    def export(kind: str, module: nn.Module, args: tuple, inputs: list, outputs: list) -> None:
        path = root / f"{kind}.onnx"
        names_in = [t["name"] for t in inputs]
        names_out = [t["name"] for t in outputs]
        module.eval()
        with torch.no_grad(), warnings.catch_warnings():
            # the bundle contract asks for the TorchScript exporter (dynamo=False) on purpose
            warnings.simplefilter("ignore", DeprecationWarning)
            torch.onnx.export(module, args, str(path), input_names=names_in,
                              output_names=names_out, dynamo=False, opset_version=17,
                              dynamic_axes={n: {0: "batch"} for n in names_in + names_out})
        models[kind] = {"file": path.name, "sha256": sha256_file(path),
                        "inputs": inputs, "outputs": outputs}

    def t(name: str, *shape: int) -> dict[str, Any]:
        return {"name": name, "shape": [-1, *shape], "dtype": "float32"}

    export("local_head", LocalHead(), (image, goal), [t("image", 3, h, w), t("goal", 2)],
           [t("embedding", c, eh, ew), t("router_features", router_dim), t("action", 2)])
    export("cloud_head", CloudHead(), (embedding, goal), [t("embedding", c, eh, ew), t("goal", 2)],
           [t("action", 2)])
    if include_raw:
        export("cloud_raw", CloudRaw(), (image, goal), [t("image", 3, h, w), t("goal", 2)],
               [t("action", 2)])
    manifest = {
        "format": FORMAT,
        "name": f"synthetic-{cloud_head}",
        "preprocessing": {"image_size": [h, w], "layout": "NCHW", "channels": "RGB",
                          "scale": 1.0 / 255.0, "mean": [0.0, 0.0, 0.0], "std": [1.0, 1.0, 1.0]},
        "action": DEFAULT_LIMITS.action_scale(),
        "models": models,
        "training": {"note": "synthetic bundle with random weights (offboard.serving.synthetic)",
                     "seed": seed, "cloud_head": cloud_head},
    }
    (root / "manifest.json").write_text(json.dumps(manifest, indent=2) + "\n")
    return root
