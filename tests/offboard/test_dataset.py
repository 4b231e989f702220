"""The on-disk dataset, its torch Dataset, augmentation and the preprocessing identity."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
import torch

from offboard.dataset import (
    AugmentConfig,
    DatasetError,
    DrivingDataset,
    augment,
    channel_stats,
    load_episode,
    normalize,
    read_manifest,
    split_episodes,
    write_episode,
)
from onboard.bundle import Preprocessing, preprocess


def test_episode_roundtrip_and_dtypes(tmp_path: Path, episode_maker) -> None:
    ep = episode_maker(np.random.default_rng(0), 5)
    rel = write_episode(tmp_path, 3, ep)
    assert rel == "episodes/ep_00003.npz"
    back = load_episode(tmp_path, rel)
    assert back["images"].dtype == np.uint8 and back["images"].shape == (5, 96, 96, 3)
    assert back["ranges"].dtype == np.float16
    assert back["blocked"].dtype == np.bool_
    np.testing.assert_array_equal(back["images"], ep["images"])
    np.testing.assert_allclose(back["goals"], ep["goals"])
    assert not list(tmp_path.glob("episodes/*.tmp*"))


def test_an_episode_at_a_chosen_level_stores_what_does_not_compress(tmp_path: Path,
                                                                     episode_maker) -> None:
    """Random frames are stored, the smooth arrays deflated; np.load reads it back the same."""
    import zipfile

    ep = episode_maker(np.random.default_rng(0), 40)
    ep["poses"] = np.zeros((40, 3))  # compresses to nothing
    rel = write_episode(tmp_path, 0, ep, compresslevel=1)
    kinds = {i.filename: i.compress_type for i in zipfile.ZipFile(tmp_path / rel).infolist()}
    assert kinds["images.npy"] == zipfile.ZIP_STORED
    assert kinds["poses.npy"] == zipfile.ZIP_DEFLATED
    back = load_episode(tmp_path, rel)
    for k, v in ep.items():
        np.testing.assert_array_equal(back[k], np.asarray(v).astype(back[k].dtype))


def test_episode_write_errors(tmp_path: Path, episode_maker) -> None:
    ep = episode_maker(np.random.default_rng(0), 5)
    with pytest.raises(DatasetError, match="'actions' is missing"):
        write_episode(tmp_path, 0, {k: v for k, v in ep.items() if k != "actions"})
    with pytest.raises(DatasetError, match="rows"):
        write_episode(tmp_path, 0, {**ep, "goals": ep["goals"][:3]})


def test_manifest_errors(tmp_path: Path, dataset_dir: Path) -> None:
    with pytest.raises(DatasetError, match="missing"):
        read_manifest(tmp_path / "nowhere")
    bad = tmp_path / "bad"
    bad.mkdir()
    (bad / "manifest.json").write_text("{not json")
    with pytest.raises(DatasetError, match="not valid JSON"):
        read_manifest(bad)
    (bad / "manifest.json").write_text(json.dumps({"format": "other"}))
    with pytest.raises(DatasetError, match="format"):
        read_manifest(bad)
    (dataset_dir / "episodes" / "ep_00001.npz").write_bytes(b"garbage")
    with pytest.raises(DatasetError, match="unreadable"):
        DrivingDataset(dataset_dir)


def test_split_by_episode_is_stratified_and_deterministic() -> None:
    eps = [{"index": i, "density": d} for i, d in
           enumerate(["low"] * 10 + ["high"] * 10 + ["crowd"] * 3)]
    train, val = split_episodes(eps, 0.2, seed=1)
    assert sorted(train + val) == list(range(23)) and not set(train) & set(val)
    dens = {e["index"]: e["density"] for e in eps}
    assert {dens[i] for i in val} == {"low", "high", "crowd"}
    assert (train, val) == split_episodes(eps, 0.2, seed=1)
    assert split_episodes(eps, 0.0) == (list(range(23)), [])


def test_normalize_matches_the_bundle_preprocess(pre: Preprocessing) -> None:
    rgb = np.random.default_rng(0).integers(0, 256, (4, 96, 96, 3), dtype=np.uint8)
    want = preprocess(rgb, pre)
    x = torch.from_numpy(rgb).permute(0, 3, 1, 2).float() * float(np.float32(pre.scale))
    got = normalize(x, pre).numpy()
    np.testing.assert_allclose(got, want, atol=1e-6, rtol=0)
    assert want.dtype == np.float32 and want.shape == (4, 3, 96, 96)
    single = preprocess(rgb[0], pre)
    np.testing.assert_array_equal(single, want[:1])


def test_preprocess_resizes_and_rejects_bad_frames() -> None:
    big = np.zeros((192, 192, 3), np.uint8)
    assert preprocess(big, Preprocessing()).shape == (1, 3, 96, 96)
    with pytest.raises(ValueError, match="RGB"):
        preprocess(np.zeros((96, 96), np.uint8), Preprocessing())


def test_dataset_items_and_batches(dataset_dir: Path, pre: Preprocessing) -> None:
    ds = DrivingDataset(dataset_dir, [0, 2, 4], preprocessing=pre)
    assert len(ds) == 36 and ds.episodes == [0, 2, 4]
    item = ds[5]
    assert item["image"].shape == (3, 96, 96) and item["goal"].shape == (2,)
    assert item["action"].shape == (2,) and item["blocked"].dtype == torch.bool
    seen = torch.cat([b["action"] for b in ds.batches(8, shuffle=False)])
    torch.testing.assert_close(seen, ds.actions)
    assert ds.num_batches(8) == 5 and ds.num_batches(8, drop_last=True) == 4
    with pytest.raises(DatasetError, match="not in the manifest"):
        DrivingDataset(dataset_dir, [0, 99])


def test_augmentation_is_seeded_bounded_and_optional(dataset_dir: Path, pre: Preprocessing
                                                     ) -> None:
    ds = DrivingDataset(dataset_dir, preprocessing=pre, augmentation=AugmentConfig())
    idx = np.arange(8)
    a = ds.batch(idx, torch.Generator().manual_seed(3))
    b = ds.batch(idx, torch.Generator().manual_seed(3))
    clean = ds.batch(idx, augment_=False)
    torch.testing.assert_close(a["image"], b["image"])
    assert not torch.equal(a["image"], clean["image"])
    plain = DrivingDataset(dataset_dir, preprocessing=pre)  # default: no augmentation
    torch.testing.assert_close(plain.batch(idx)["image"], clean["image"])
    x = torch.rand(4, 3, 96, 96)
    y, _, _ = augment(x, torch.zeros(4, 2), torch.zeros(4, 2), AugmentConfig(brightness=0.9))
    assert y.min() >= 0 and y.max() <= 1


def test_flip_mirrors_image_steering_and_goal() -> None:
    x = torch.rand(2, 3, 8, 8)
    goals = torch.tensor([[1.0, 0.5], [2.0, -0.3]])
    actions = torch.tensor([[0.4, 0.7], [-0.2, 0.1]])
    cfg = AugmentConfig(**{**AugmentConfig.none().to_json(), "flip": 1.0})
    y, g, a = augment(x, goals, actions, cfg)
    torch.testing.assert_close(y, x.flip(3))
    torch.testing.assert_close(g, goals * torch.tensor([1.0, -1.0]))
    torch.testing.assert_close(a, actions * torch.tensor([-1.0, 1.0]))
    assert not AugmentConfig.none().enabled


def test_channel_stats() -> None:
    imgs = np.zeros((10, 4, 4, 3), np.uint8)
    imgs[..., 0] = 255
    mean, std = channel_stats(imgs)
    assert mean == (1.0, 0.0, 0.0) and min(std) >= 1e-3
