"""The imitation-learning dataset: recorded expert runs on disk, and a torch Dataset over them.

On-disk format ``unilcd-dataset/1`` (docs/dataset.md is the user-facing description)::

    DIR/manifest.json              what was recorded, how, and with which versions
    DIR/episodes/ep_00000.npz      one compressed npz per episode (np.savez_compressed)

Arrays of an episode (N = control ticks recorded, one row per tick, in time order):

    images   uint8   (N, H, W, 3)  the camera frame the expert saw (RGB)
    goals    float32 (N, 2)        next route target in the car frame, metres (x forward, y left)
    actions  float32 (N, 2)        the expert's command, normalised: steering / steering_max_rad in
                                   [-1, 1], speed / speed_max_mps in [0, 1]
    ranges   float16 (N, B)        LiDAR ranges in metres, 0 = no valid return
    poses    float32 (N, 3)        true pose x, y, yaw in the world frame (metres, radians)
    speeds   float32 (N,)          true speed, m/s
    t        float64 (N,)          simulated time, seconds since reset
    blocked  bool    (N,)          the expert was halting for a pedestrian in its path

Writers put an episode under a temporary name and rename it, then rewrite manifest.json
atomically, so an interrupted collection leaves a valid dataset that ``collect`` resumes.
"""

from __future__ import annotations

import io
import json
import math
import os
import random
from collections.abc import Iterator, Sequence
from dataclasses import asdict, dataclass, fields
from pathlib import Path
from typing import Any

import numpy as np
import torch

from onboard.bundle import Preprocessing

FORMAT = "unilcd-dataset/1"
EPISODE_ARRAYS = {
    "images": np.uint8, "goals": np.float32, "actions": np.float32, "ranges": np.float16,
    "poses": np.float32, "speeds": np.float32, "t": np.float64, "blocked": np.bool_,
}


class DatasetError(ValueError):
    """A dataset folder that cannot be used; the message names the file and the fix."""


# -- files -----------------------------------------------------------------------------------------


def episode_file(index: int) -> str:
    return f"episodes/ep_{index:05d}.npz"


def write_episode(root: str | Path, index: int, arrays: dict[str, np.ndarray],
                  compresslevel: int | None = None) -> str:
    """Validate and write one episode; returns its file name relative to ``root``.

    ``compresslevel`` (zlib 1-9) trades size for speed, and members that do not compress are
    stored (``_savez``); None is ``np.savez_compressed``'s. Either way ``np.load`` reads it.
    """
    root = Path(root)
    n = len(arrays["images"])
    out = {}
    for name, dtype in EPISODE_ARRAYS.items():
        if name not in arrays:
            raise DatasetError(f"episode {index}: array {name!r} is missing")
        a = np.asarray(arrays[name]).astype(dtype, copy=False)
        if len(a) != n:
            raise DatasetError(f"episode {index}: {name} has {len(a)} rows, images has {n}")
        out[name] = a
    if out["images"].ndim != 4 or out["images"].shape[-1] != 3:
        raise DatasetError(f"episode {index}: images must be (N, H, W, 3), got "
                           f"{out['images'].shape}")
    rel = episode_file(index)
    path = root / rel
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(path.stem + ".tmp.npz")
    if compresslevel is None:
        np.savez_compressed(tmp, **out)
    else:
        _savez(tmp, out, compresslevel)
    os.replace(tmp, path)
    return rel


def _savez(path: Path, arrays: dict[str, np.ndarray], compresslevel: int) -> None:
    """``np.savez_compressed`` at a chosen zlib level (the same zip of .npy members). A member
    whose first MiB does not shrink by 10 % is stored as it is: deflating data that does not
    compress (noisy camera frames) costs more time than it saves space."""
    import zipfile
    import zlib

    with zipfile.ZipFile(path, "w", compression=zipfile.ZIP_DEFLATED,
                         compresslevel=compresslevel) as zf:
        for name, a in arrays.items():
            a = np.ascontiguousarray(a)
            sample = a.reshape(-1).view(np.uint8)[: 1 << 20].tobytes()
            shrinks = bool(sample) and len(zlib.compress(sample, compresslevel)) < 0.9 * len(sample)
            buffer = io.BytesIO()
            np.lib.format.write_array(buffer, a, allow_pickle=False)
            zf.writestr(f"{name}.npy", buffer.getbuffer(),
                        compress_type=zipfile.ZIP_DEFLATED if shrinks else zipfile.ZIP_STORED,
                        compresslevel=compresslevel)


def load_episode(root: str | Path, entry: dict[str, Any] | str) -> dict[str, np.ndarray]:
    path = Path(root) / (entry if isinstance(entry, str) else entry["file"])
    if not path.is_file():
        raise DatasetError(f"episode file {path} is missing (re-run collect to record it)")
    try:
        with np.load(path) as z:
            data = {k: z[k] for k in z.files}
    except Exception as e:  # zipfile / pickle / value errors from a damaged file
        raise DatasetError(f"episode file {path} is unreadable ({e}); delete it and re-run "
                           "collect") from None
    missing = set(EPISODE_ARRAYS) - set(data)
    if missing:
        raise DatasetError(f"episode file {path} lacks arrays {sorted(missing)}")
    return data


def new_manifest(**fields_: Any) -> dict[str, Any]:
    return {"format": FORMAT, "episodes": [], **fields_}


def read_manifest(root: str | Path) -> dict[str, Any]:
    path = Path(root) / "manifest.json"
    if not path.is_file():
        raise DatasetError(f"{path} is missing: not a dataset folder (record one with "
                           "`python -m offboard collect --out DIR`)")
    try:
        manifest = json.loads(path.read_text())
    except (json.JSONDecodeError, UnicodeDecodeError) as e:
        raise DatasetError(f"{path} is not valid JSON: {e}") from None
    if not isinstance(manifest, dict) or manifest.get("format") != FORMAT:
        raise DatasetError(f"{path}: format is not {FORMAT!r}")
    if not isinstance(manifest.get("episodes"), list):
        raise DatasetError(f"{path}: 'episodes' must be a list")
    return manifest


def write_manifest(root: str | Path, manifest: dict[str, Any]) -> None:
    root = Path(root)
    root.mkdir(parents=True, exist_ok=True)
    manifest["episodes"] = sorted(manifest["episodes"], key=lambda e: e["index"])
    manifest["frames"] = int(sum(e.get("steps", 0) for e in manifest["episodes"]))
    tmp = root / "manifest.json.tmp"
    tmp.write_text(json.dumps(manifest, indent=2) + "\n")
    os.replace(tmp, root / "manifest.json")


def split_episodes(episodes: Sequence[dict[str, Any]], val_frac: float, seed: int = 0
                   ) -> tuple[list[int], list[int]]:
    """Episode indices (train, val), stratified by density so each density is in both.

    Episodes that carry their own ``split`` ("train"/"val": a car drive converted by
    ``offboard dataset --from-mcap``, split by drive, never by frame) keep it.
    """
    if not 0 <= val_frac < 1:
        raise ValueError(f"val_frac must be in [0, 1), got {val_frac}")
    if episodes and all(e.get("split") in ("train", "val") for e in episodes):
        return (sorted(int(e["index"]) for e in episodes if e["split"] == "train"),
                sorted(int(e["index"]) for e in episodes if e["split"] == "val"))
    rng = random.Random(seed)
    by_density: dict[str, list[int]] = {}
    for e in episodes:
        by_density.setdefault(str(e.get("density", "")), []).append(int(e["index"]))
    train, val = [], []
    for key in sorted(by_density):
        idx = sorted(by_density[key])
        rng.shuffle(idx)
        k = round(val_frac * len(idx))
        if val_frac > 0 and k == 0 and len(idx) >= 2:
            k = 1
        val += idx[:k]
        train += idx[k:]
    return sorted(train), sorted(val)


# -- augmentation and normalisation ----------------------------------------------------------------


@dataclass(frozen=True)
class AugmentConfig:
    """Training-time image augmentation; all zero = none. Applied to batches on [0, 1] floats."""

    brightness: float = 0.25  # multiply by U(1-b, 1+b)
    contrast: float = 0.25  # blend with the frame mean, factor U(1-c, 1+c)
    saturation: float = 0.25  # blend with the grey image, factor U(1-s, 1+s)
    channel_gain: float = 0.05  # per-channel multiply by U(1-g, 1+g) (white balance)
    noise_std: float = 0.01  # additive Gaussian pixel noise
    shift_px: int = 3  # random translation up to +-shift_px in x and y (edge pixels repeat)
    flip: float = 0.0  # probability of a left-right mirror (steering and goal y negated)

    @classmethod
    def none(cls) -> AugmentConfig:
        return cls(0.0, 0.0, 0.0, 0.0, 0.0, 0, 0.0)

    @property
    def enabled(self) -> bool:
        return any(getattr(self, f.name) for f in fields(self))

    def to_json(self) -> dict[str, Any]:
        return asdict(self)

    @classmethod
    def from_json(cls, d: dict[str, Any]) -> AugmentConfig:
        return cls(**d)


def normalize(x01: torch.Tensor, pre: Preprocessing) -> torch.Tensor:
    """(x - mean) / std on [N, 3, H, W] floats that are already ``rgb * scale``.

    The same float32 arithmetic as onboard.bundle.preprocess (tests hold them equal).
    """
    mean = torch.tensor(pre.mean, dtype=torch.float32).view(1, 3, 1, 1)
    inv_std = 1.0 / torch.tensor(pre.std, dtype=torch.float32).view(1, 3, 1, 1)
    return (x01 - mean) * inv_std


def augment(x01: torch.Tensor, goals: torch.Tensor, actions: torch.Tensor, cfg: AugmentConfig,
            gen: torch.Generator | None = None
            ) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """Augment a batch: x01 float [N, 3, H, W] in [0, 1]; returns new tensors."""
    n = x01.shape[0]

    def u(amount: float, *shape: int) -> torch.Tensor:
        return 1.0 + amount * (2.0 * torch.rand(n, *shape, generator=gen) - 1.0)

    x = x01
    if cfg.brightness:
        x = x * u(cfg.brightness, 1, 1, 1)
    if cfg.contrast:
        m = x.mean(dim=(1, 2, 3), keepdim=True)
        x = m + (x - m) * u(cfg.contrast, 1, 1, 1)
    if cfg.saturation:
        grey = (0.299 * x[:, 0:1] + 0.587 * x[:, 1:2] + 0.114 * x[:, 2:3])
        x = grey + (x - grey) * u(cfg.saturation, 1, 1, 1)
    if cfg.channel_gain:
        x = x * u(cfg.channel_gain, 3, 1, 1)
    if cfg.noise_std:
        x = x + cfg.noise_std * torch.randn(x.shape, generator=gen)
    if cfg.shift_px:
        s = cfg.shift_px
        h, w = x.shape[2:]
        padded = torch.nn.functional.pad(x, (s, s, s, s), mode="replicate")
        off = torch.randint(0, 2 * s + 1, (n, 2), generator=gen).tolist()
        x = torch.stack([padded[i, :, dy:dy + h, dx:dx + w] for i, (dy, dx) in enumerate(off)])
    if cfg.flip:
        mirror = torch.rand(n, generator=gen) < cfg.flip
        if mirror.any():
            x = torch.where(mirror.view(n, 1, 1, 1), x.flip(3), x)
            sign = torch.where(mirror, -1.0, 1.0)
            goals = torch.stack([goals[:, 0], goals[:, 1] * sign], dim=1)
            actions = torch.stack([actions[:, 0] * sign, actions[:, 1]], dim=1)
    return x.clamp(0.0, 1.0), goals, actions


def channel_stats(images: np.ndarray, scale: float = 1.0 / 255.0, max_frames: int = 2000,
                  seed: int = 0) -> tuple[tuple[float, ...], tuple[float, ...]]:
    """Per-channel mean and std of ``images * scale`` (N, H, W, 3) over a sample of frames."""
    rng = np.random.default_rng(seed)
    idx = rng.choice(len(images), size=min(max_frames, len(images)), replace=False)
    x = images[np.sort(idx)].astype(np.float32) * scale
    mean = x.mean(axis=(0, 1, 2))
    std = np.maximum(x.std(axis=(0, 1, 2)), 1e-3)
    return tuple(round(float(v), 6) for v in mean), tuple(round(float(v), 6) for v in std)


# -- the torch dataset -----------------------------------------------------------------------------


class DrivingDataset(torch.utils.data.Dataset):
    """Frames of the chosen episodes, held in memory as uint8.

    ``ds[i]`` gives one preprocessed sample (dict of tensors: image [3,H,W], goal [2], action [2],
    blocked []); ``ds.batches(...)`` is the fast path training uses: whole batches, augmented
    together. Both go through the same augment() and normalize().
    """

    def __init__(self, root: str | Path, episodes: Sequence[int] | None = None,
                 preprocessing: Preprocessing | None = None,
                 augmentation: AugmentConfig | None = None) -> None:
        self.root = Path(root)
        self.manifest = read_manifest(self.root)
        entries = {int(e["index"]): e for e in self.manifest["episodes"]}
        chosen = sorted(entries) if episodes is None else list(episodes)
        missing = [i for i in chosen if i not in entries]
        if missing:
            raise DatasetError(f"{self.root}: episodes {missing} are not in the manifest")
        parts: dict[str, list[np.ndarray]] = {k: [] for k in
                                              ("images", "goals", "actions", "blocked")}
        for i in chosen:
            data = load_episode(self.root, entries[i])
            for k in parts:
                parts[k].append(data[k])
        if not chosen or sum(len(a) for a in parts["images"]) == 0:
            raise DatasetError(f"{self.root}: no frames in episodes {chosen}")
        self.images = np.concatenate(parts["images"])
        self.goals = torch.from_numpy(np.concatenate(parts["goals"]).astype(np.float32))
        self.actions = torch.from_numpy(np.concatenate(parts["actions"]).astype(np.float32))
        self.blocked = torch.from_numpy(np.concatenate(parts["blocked"]))
        self.weights = torch.ones(len(self.images))  # per frame: its source's loss weight
        self.episodes = chosen
        h, w = self.images.shape[1:3]
        self.preprocessing = preprocessing or Preprocessing(image_size=(h, w))
        if tuple(self.preprocessing.image_size) != (h, w):
            raise DatasetError(f"{self.root}: frames are {h}x{w} but preprocessing expects "
                               f"{list(self.preprocessing.image_size)}")
        self.augmentation = augmentation or AugmentConfig.none()

    def extend(self, other: DrivingDataset, weight: float = 1.0) -> None:
        """Append another folder's frames (DAgger aggregation, car + twin co-training); same frame
        size and action scale. ``weight`` multiplies each of its frames' loss (``l1_loss``)."""
        if not (math.isfinite(weight) and weight >= 0):
            raise DatasetError(f"{other.root}: a source weight must be >= 0, got {weight}")
        if other.images.shape[1:] != self.images.shape[1:]:
            raise DatasetError(f"{other.root}: frames are {list(other.images.shape[1:3])}, not "
                               f"{list(self.images.shape[1:3])} like {self.root}")
        if other.manifest.get("action") != self.manifest.get("action"):
            raise DatasetError(f"{other.root}: action scale {other.manifest.get('action')} differs "
                               f"from {self.root}'s {self.manifest.get('action')}")
        self.images = np.concatenate([self.images, other.images])
        self.goals = torch.cat([self.goals, other.goals])
        self.actions = torch.cat([self.actions, other.actions])
        self.blocked = torch.cat([self.blocked, other.blocked])
        self.weights = torch.cat([self.weights, other.weights * float(weight)])

    def scale_weights(self, weight: float) -> None:
        """This dataset's own frames (those so far) weigh ``weight`` (``--data-weight``)."""
        if not (math.isfinite(weight) and weight >= 0):
            raise DatasetError(f"{self.root}: a source weight must be >= 0, got {weight}")
        self.weights = self.weights * float(weight)

    @property
    def weighted(self) -> bool:
        """Whether any frame weighs other than 1 (the loss is then the weighted mean)."""
        return bool((self.weights != 1.0).any())

    def __len__(self) -> int:
        return len(self.images)

    def __getitem__(self, i: int) -> dict[str, torch.Tensor]:
        b = self.batch(np.array([i]))
        return {k: v[0] for k, v in b.items()}

    def batch(self, idx: np.ndarray, gen: torch.Generator | None = None,
              augment_: bool = True) -> dict[str, torch.Tensor]:
        """Frames ``idx`` as model input: image [N,3,H,W] float32, goal, action, blocked."""
        idx_t = torch.from_numpy(np.asarray(idx, dtype=np.int64))
        x = torch.from_numpy(self.images[idx]).permute(0, 3, 1, 2).float()
        x = x * float(np.float32(self.preprocessing.scale))
        goals, actions = self.goals[idx_t], self.actions[idx_t]
        if augment_ and self.augmentation.enabled:
            x, goals, actions = augment(x, goals, actions, self.augmentation, gen)
        return {"image": normalize(x, self.preprocessing), "goal": goals, "action": actions,
                "blocked": self.blocked[idx_t], "weight": self.weights[idx_t]}

    def batches(self, batch_size: int, shuffle: bool = True, gen: torch.Generator | None = None,
                augment_: bool = True, drop_last: bool = False
                ) -> Iterator[dict[str, torch.Tensor]]:
        n = len(self)
        order = (torch.randperm(n, generator=gen).numpy() if shuffle else np.arange(n))
        stop = n - n % batch_size if drop_last else n
        for start in range(0, stop, batch_size):
            idx = np.sort(order[start:start + batch_size])  # sorted: faster uint8 gathers
            yield self.batch(idx, gen, augment_)

    def num_batches(self, batch_size: int, drop_last: bool = False) -> int:
        return len(self) // batch_size if drop_last else math.ceil(len(self) / batch_size)
