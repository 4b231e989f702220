"""The model bundle: a folder of ONNX files plus manifest.json, validated before anything runs.

The bundle is the contract between training (offboard), the car (onboard) and the cloud server.
It lives in ``onboard`` because the car must load it without importing training code.

manifest.json (format ``unilcd-bundle/1``)::

    {"format": "unilcd-bundle/1", "name": "default",
     "preprocessing": {"image_size": [96, 96], "layout": "NCHW", "channels": "RGB",
                       "scale": 0.00392156862745098, "mean": [...3], "std": [...3]},
     "action": {"steering_max_rad": 0.45, "speed_max_mps": 1.5},
     "models": {"local_head": {"file": "local_head.onnx", "sha256": "...",
                               "inputs": [{"name": "image", "shape": [-1, 3, 96, 96],
                                           "dtype": "float32"}, ...],
                               "outputs": [...]},
                "cloud_head": {...}, "cloud_raw": {...}, "router": {...}},
     "training": {...}, "evaluation": {...}}

A dimension of -1 is dynamic (the batch). Tensor names per model (the wire and runtime contract):
- local_head: image [-1,3,H,W], goal [-1,2] -> embedding [-1,C,h,w], router_features [-1,F],
  action [-1,2]
- cloud_head: embedding [-1,C,h,w], goal [-1,2] -> action [-1,2]
- cloud_raw: image [-1,3,H,W], goal [-1,2] -> action [-1,2]
- router (optional): features [-1,R] -> logits [-1,2]
Actions are normalised: steering in [-1, 1] (x steering_max_rad), speed in [0, 1] (x speed_max_mps).
"""

from __future__ import annotations

import hashlib
import json
import os
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from firmware_bridge.geometry import DEFAULT_LIMITS

FORMAT = "unilcd-bundle/1"
MODEL_KINDS = ("local_head", "cloud_head", "cloud_raw", "router", "selective_query",
               "router_crossq")
DTYPES = ("float32", "float16", "int64")


class BundleError(ValueError):
    """A bundle that cannot be used; the message names the file and the fix."""


@dataclass(frozen=True)
class TensorSpec:
    name: str
    shape: tuple[int, ...]
    dtype: str

    def to_json(self) -> dict[str, Any]:
        return {"name": self.name, "shape": list(self.shape), "dtype": self.dtype}


@dataclass(frozen=True)
class ModelSpec:
    kind: str
    path: Path
    sha256: str
    inputs: tuple[TensorSpec, ...]
    outputs: tuple[TensorSpec, ...]

    def input(self, name: str) -> TensorSpec:
        return _by_name(self.inputs, name, f"{self.kind} input")

    def output(self, name: str) -> TensorSpec:
        return _by_name(self.outputs, name, f"{self.kind} output")


@dataclass(frozen=True)
class Preprocessing:
    image_size: tuple[int, int] = (96, 96)
    scale: float = 1.0 / 255.0
    mean: tuple[float, float, float] = (0.0, 0.0, 0.0)
    std: tuple[float, float, float] = (1.0, 1.0, 1.0)
    layout: str = "NCHW"
    channels: str = "RGB"

    def to_json(self) -> dict[str, Any]:
        return {"image_size": list(self.image_size), "layout": self.layout,
                "channels": self.channels, "scale": self.scale, "mean": list(self.mean),
                "std": list(self.std)}


def preprocess(rgb: np.ndarray, pre: Preprocessing) -> np.ndarray:
    """uint8 RGB frame(s) (H, W, 3) or (N, H, W, 3) -> float32 (N, 3, H, W), the models' input.

    The one way frames become model input: the car, the twin, training and verification all call
    this (training applies the same arithmetic to augmented batches: offboard.dataset.normalize).
    ``x = (rgb * scale - mean) / std`` per channel. A frame of another size is resized (area
    interpolation) to ``pre.image_size`` = (height, width).
    """
    rgb = np.asarray(rgb)
    if rgb.ndim == 3:
        rgb = rgb[None]
    if rgb.ndim != 4 or rgb.shape[-1] != 3:
        raise ValueError(f"expected an RGB image (H, W, 3) or batch (N, H, W, 3), got {rgb.shape}")
    h, w = pre.image_size
    if rgb.shape[1:3] != (h, w):
        import cv2  # only off the fast path: the twin renders at the bundle's size

        rgb = np.stack([cv2.resize(f, (w, h), interpolation=cv2.INTER_AREA) for f in rgb])
    mean = np.asarray(pre.mean, np.float32).reshape(1, 3, 1, 1)
    inv_std = 1.0 / np.asarray(pre.std, np.float32).reshape(1, 3, 1, 1)
    x = rgb.transpose(0, 3, 1, 2).astype(np.float32) * np.float32(pre.scale)
    return np.ascontiguousarray((x - mean) * inv_std, dtype=np.float32)


@dataclass(frozen=True)
class Bundle:
    root: Path
    name: str
    preprocessing: Preprocessing
    steering_max_rad: float
    speed_max_mps: float
    models: dict[str, ModelSpec]
    manifest: dict[str, Any] = field(repr=False)

    def model(self, kind: str) -> ModelSpec:
        if kind not in self.models:
            have = ", ".join(sorted(self.models)) or "none"
            raise BundleError(f"bundle {self.root} has no '{kind}' model (it has: {have})")
        return self.models[kind]

    @property
    def embedding_shape(self) -> tuple[int, ...]:
        return self.model("local_head").output("embedding").shape[1:]


def router_spec_from_file(path: str | Path) -> ModelSpec:
    """The spec of a router ONNX outside a bundle, read from the file's own signature; a file
    that is missing, not ONNX, or not ``features [-1, R] -> logits [-1, 2]`` is a BundleError."""
    import onnx

    path = Path(path)
    if not path.is_file():
        raise BundleError(f"router file {path} does not exist (router.onnx in the profile)")
    try:
        graph = onnx.load(str(path), load_external_data=False).graph
    except Exception as e:  # onnx raises DecodeError and friends
        raise BundleError(f"router file {path} is not an ONNX model: {e}") from None

    def specs(values) -> dict[str, TensorSpec]:
        out = {}
        for v in values:
            dims = tuple(d.dim_value if d.HasField("dim_value") else -1
                         for d in v.type.tensor_type.shape.dim)
            out[v.name] = TensorSpec(v.name, dims, "float32")
        return out

    ins, outs = specs(graph.input), specs(graph.output)
    feats, logits = ins.get("features"), outs.get("logits")
    if feats is None or logits is None or len(feats.shape) != 2 or feats.shape[1] <= 0 \
            or logits.shape[-1:] != (2,):
        raise BundleError(f"router file {path} must map 'features' [-1, R] to 'logits' [-1, 2]; "
                          f"it has inputs {[(t.name, t.shape) for t in ins.values()]} and "
                          f"outputs {[(t.name, t.shape) for t in outs.values()]}")
    return ModelSpec("router", path, sha256_file(path), (TensorSpec("features", (-1,
                     feats.shape[1]), "float32"),), (TensorSpec("logits", (-1, 2), "float32"),))


def gaussian_spec_from_file(path: str | Path) -> ModelSpec:
    """The spec of a CrossQ actor ONNX: ``features [-1, W] -> mu [-1, 1], log_std [-1, 1]``."""
    import onnx

    path = Path(path)
    if not path.is_file():
        raise BundleError(f"router file {path} does not exist")
    try:
        graph = onnx.load(str(path), load_external_data=False).graph
    except Exception as e:  # onnx raises DecodeError and friends
        raise BundleError(f"router file {path} is not an ONNX model: {e}") from None
    ins = {v.name: v for v in graph.input}
    outs = {v.name for v in graph.output}
    if "features" not in ins or not {"mu", "log_std"} <= outs:
        raise BundleError(f"router file {path} must map 'features' to 'mu' and 'log_std' "
                          f"(a CrossQ actor); it has {sorted(ins)} -> {sorted(outs)}")
    dims = ins["features"].type.tensor_type.shape.dim
    width = dims[1].dim_value if len(dims) == 2 else 0
    return ModelSpec("router", path, sha256_file(path),
                     (TensorSpec("features", (-1, width), "float32"),),
                     (TensorSpec("mu", (-1, 1), "float32"), TensorSpec("log_std", (-1, 1),
                                                                       "float32")))


def sha256_file(path: Path) -> str:
    h = hashlib.sha256()
    with open(path, "rb") as f:
        for chunk in iter(lambda: f.read(1 << 20), b""):
            h.update(chunk)
    return h.hexdigest()


def write_manifest(root: str | Path, *, name: str, preprocessing: Preprocessing,
                   steering_max_rad: float, speed_max_mps: float,
                   models: dict[str, tuple], extra: dict[str, Any] | None = None) -> Bundle:
    """Write root/manifest.json for model files already in ``root``, then load and validate it.

    ``models`` maps a kind to (file name, inputs, outputs[, meta]); sha256 digests are computed
    here; ``meta`` (a dict: a router's observation layout, training figures) joins the entry.
    ``extra`` adds top-level sections (``training``, ``evaluation``, ...). Written atomically.
    """
    root = Path(root)
    entries = {}
    for kind, (file, inputs, outputs, *meta) in models.items():
        path = root / file
        if not path.is_file():
            raise BundleError(f"cannot write the manifest: {path} is missing")
        entries[kind] = {**(meta[0] if meta else {}), "file": file, "sha256": sha256_file(path),
                         "inputs": [t.to_json() for t in inputs],
                         "outputs": [t.to_json() for t in outputs]}
    manifest: dict[str, Any] = {
        "format": FORMAT, "name": name, "preprocessing": preprocessing.to_json(),
        "action": {"steering_max_rad": steering_max_rad, "speed_max_mps": speed_max_mps},
        "models": entries}
    for key, value in (extra or {}).items():
        if key in manifest:
            raise ValueError(f"extra manifest section {key!r} would replace a required one")
        manifest[key] = value
    tmp = root / "manifest.json.tmp"
    tmp.write_text(json.dumps(manifest, indent=2) + "\n")
    os.replace(tmp, root / "manifest.json")
    return load_bundle(root)


def rewrite_manifest(root: str | Path, *, models: dict[str, tuple] | None = None,
                     sections: dict[str, Any] | None = None,
                     model_meta: dict[str, dict[str, Any]] | None = None) -> Bundle:
    """Rewrite a bundle's manifest with some model entries (kind -> (file, inputs, outputs,
    meta)) and top-level sections replaced, and keys of existing entries' meta set
    (``model_meta``: kind -> {key: value}), everything else kept; digests are recomputed and the
    bundle is validated again."""
    bundle = load_bundle(root, check_hashes=False)
    m = bundle.manifest

    def specs(entry: dict, key: str) -> list[TensorSpec]:
        return [TensorSpec(t["name"], tuple(t["shape"]), t["dtype"]) for t in entry[key]]

    meta_updates = model_meta or {}
    missing = set(meta_updates) - set(m["models"])
    if missing:
        raise BundleError(f"bundle {root}: no {', '.join(sorted(missing))} entry to update")
    kept = {kind: (e["file"], specs(e, "inputs"), specs(e, "outputs"),
                   {**{k: v for k, v in e.items() if k not in ("file", "sha256", "inputs",
                                                               "outputs")},
                    **meta_updates.get(kind, {})})
            for kind, e in m["models"].items()}
    extra = {k: v for k, v in m.items()
             if k not in ("format", "name", "preprocessing", "action", "models")}
    return write_manifest(root, name=bundle.name, preprocessing=bundle.preprocessing,
                          steering_max_rad=bundle.steering_max_rad,
                          speed_max_mps=bundle.speed_max_mps, models={**kept, **(models or {})},
                          extra={**extra, **(sections or {})})


def load_bundle(root: str | Path, *, check_hashes: bool = True) -> Bundle:
    """Read and validate a bundle; raises BundleError with a message a user can act on."""
    root = Path(root)
    manifest_path = root / "manifest.json"
    if not root.is_dir():
        raise BundleError(f"model bundle folder {root} does not exist (train one with "
                          "`python -m offboard train-policies` or use models/default)")
    if not manifest_path.is_file():
        raise BundleError(f"{manifest_path} is missing: not a model bundle "
                          "(export one with `python -m offboard export`)")
    try:
        manifest = json.loads(manifest_path.read_text())
    except (json.JSONDecodeError, UnicodeDecodeError) as e:
        raise BundleError(f"{manifest_path} is not valid JSON: {e}") from None
    if not isinstance(manifest, dict) or manifest.get("format") != FORMAT:
        got = manifest.get("format") if isinstance(manifest, dict) else type(manifest).__name__
        raise BundleError(f"{manifest_path}: format is {got!r}, expected {FORMAT!r}")
    models = {kind: _model_spec(root, kind, entry, check_hashes)
              for kind, entry in _require(manifest, "models", dict, manifest_path).items()}
    unknown = set(models) - set(MODEL_KINDS)
    if unknown:
        raise BundleError(f"{manifest_path}: unknown model kind(s) {sorted(unknown)}; "
                          f"known: {list(MODEL_KINDS)}")
    if "local_head" not in models:
        raise BundleError(f"{manifest_path}: the bundle must contain a local_head model")
    pre = manifest.get("preprocessing", {})
    action = _require(manifest, "action", dict, manifest_path)
    bundle = Bundle(
        root=root,
        name=str(manifest.get("name", root.name)),
        preprocessing=Preprocessing(
            image_size=tuple(pre.get("image_size", (96, 96))),
            scale=float(pre.get("scale", 1.0 / 255.0)),
            mean=tuple(pre.get("mean", (0.0, 0.0, 0.0))),
            std=tuple(pre.get("std", (1.0, 1.0, 1.0))),
            layout=str(pre.get("layout", "NCHW")),
            channels=str(pre.get("channels", "RGB")),
        ),
        steering_max_rad=float(action.get("steering_max_rad", DEFAULT_LIMITS.steering_max_rad)),
        speed_max_mps=float(action.get("speed_max_mps", DEFAULT_LIMITS.speed_max_mps)),
        models=models,
        manifest=manifest,
    )
    _check_consistency(bundle, manifest_path)
    return bundle


def _check_consistency(bundle: Bundle, manifest_path: Path) -> None:
    """The pieces must fit together: the cloud head eats what the local head emits."""
    h, w = bundle.preprocessing.image_size
    for kind in ("local_head", "cloud_raw"):
        if kind in bundle.models:
            shape = bundle.models[kind].input("image").shape
            if tuple(shape[2:]) != (h, w):
                raise BundleError(f"{manifest_path}: {kind} image input {list(shape)} does not "
                                  f"match preprocessing.image_size {[h, w]}")
    if "cloud_head" in bundle.models:
        emitted = bundle.models["local_head"].output("embedding").shape[1:]
        eaten = bundle.models["cloud_head"].input("embedding").shape[1:]
        if tuple(emitted) != tuple(eaten):
            raise BundleError(f"{manifest_path}: local_head emits embedding {list(emitted)} but "
                              f"cloud_head expects {list(eaten)}: they come from different "
                              "trainings; re-export the bundle")


def _model_spec(root: Path, kind: str, entry: Any, check_hashes: bool) -> ModelSpec:
    where = f"{root / 'manifest.json'} models.{kind}"
    if not isinstance(entry, dict):
        raise BundleError(f"{where} must be an object")
    path = root / _require(entry, "file", str, where)
    if not path.is_file():
        raise BundleError(f"{where}: file {path} is missing")
    digest = _require(entry, "sha256", str, where)
    if check_hashes and sha256_file(path) != digest:
        raise BundleError(f"{path} is corrupt or was replaced: its sha256 does not match "
                          "manifest.json (re-export the bundle)")
    return ModelSpec(kind=kind, path=path, sha256=digest,
                     inputs=_tensors(entry, "inputs", where),
                     outputs=_tensors(entry, "outputs", where))


def _tensors(entry: dict, key: str, where: str) -> tuple[TensorSpec, ...]:
    specs = []
    for i, t in enumerate(_require(entry, key, list, where)):
        here = f"{where}.{key}[{i}]"
        if not isinstance(t, dict):
            raise BundleError(f"{here} must be an object")
        dtype = _require(t, "dtype", str, here)
        if dtype not in DTYPES:
            raise BundleError(f"{here}: dtype {dtype!r} is not one of {DTYPES}")
        shape = _require(t, "shape", list, here)
        if not all(isinstance(d, int) and (d > 0 or d == -1) for d in shape):
            raise BundleError(f"{here}: shape {shape} must hold positive ints or -1")
        specs.append(TensorSpec(_require(t, "name", str, here), tuple(shape), dtype))
    return tuple(specs)


def _require(obj: dict, key: str, kind: type, where: Any) -> Any:
    if key not in obj:
        raise BundleError(f"{where}: '{key}' is missing")
    if not isinstance(obj[key], kind):
        raise BundleError(f"{where}: '{key}' must be a {kind.__name__}")
    return obj[key]


def _by_name(specs: tuple[TensorSpec, ...], name: str, what: str) -> TensorSpec:
    for s in specs:
        if s.name == name:
            return s
    raise BundleError(f"{what} '{name}' not in bundle (have: {[s.name for s in specs]})")
