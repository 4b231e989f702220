"""collect -> train-policies -> export -> verify-models -> drive the twin, tiny and fast."""

from __future__ import annotations

import json
from pathlib import Path

import pytest

pytest.importorskip("pybullet")

from offboard.collect import CollectPlan, collect  # noqa: E402
from offboard.dataset import DatasetError, DrivingDataset, read_manifest  # noqa: E402
from offboard.export import export_bundle  # noqa: E402
from offboard.train import TrainConfig, train_policies  # noqa: E402
from offboard.verify import verify_models  # noqa: E402
from sim.config import TwinConfig  # noqa: E402

SHORT = TwinConfig(max_steps=24)


def test_collect_is_resumable(tmp_path: Path) -> None:
    out = tmp_path / "data"
    plan = CollectPlan(episodes=2, densities=("low", "high"), routes="train", seed=5)
    m = collect(plan, out, progress=False, twin_config=SHORT)
    assert [e["index"] for e in m["episodes"]] == [0, 1]
    assert [e["density"] for e in m["episodes"]] == ["low", "high"]
    assert m["frames"] == sum(e["steps"] for e in m["episodes"]) > 0
    stamp = (out / "episodes" / "ep_00000.npz").stat().st_mtime_ns
    m = collect(CollectPlan(**{**plan.__dict__, "episodes": 3}), out, progress=False,
                twin_config=SHORT)
    assert [e["index"] for e in m["episodes"]] == [0, 1, 2]
    assert (out / "episodes" / "ep_00000.npz").stat().st_mtime_ns == stamp  # not re-recorded
    with pytest.raises(DatasetError, match="seed"):
        collect(CollectPlan(**{**plan.__dict__, "seed": 6}), out, progress=False,
                twin_config=SHORT)
    ds = DrivingDataset(out)
    assert ds.images.shape[1:] == (96, 96, 3)
    assert (ds.actions[:, 0].abs() <= 1).all() and (ds.actions[:, 1] >= 0).all()
    manifest = read_manifest(out)
    assert manifest["action"]["steering_max_rad"] == SHORT.car.max_steering_rad
    assert manifest["image_size"] == [96, 96]


@pytest.mark.slow
def test_collect_train_export_verify_drive(tmp_path: Path, tiny_cfg) -> None:
    from sim.agent_policy import make_bundle_policy
    from sim.routes import load_routes
    from sim.runner import run_episode
    from sim.world import TwinWorld

    data, models = tmp_path / "data", tmp_path / "models" / "tiny"
    collect(CollectPlan(episodes=3, densities=("low", "high"), routes="train",
                        steer_noise_rad=0.05), data, progress=False, twin_config=SHORT)
    summary = train_policies(TrainConfig(
        data=str(data), out=str(models), epochs={"cloud": 1, "local": 1, "cloud_raw": 1},
        batch_size=16, val_frac=0.5, model=tiny_cfg, log_dir=str(tmp_path / "runs"),
        progress=False, threads=1))
    assert set(summary["phases"]) == {"cloud", "local", "cloud_raw"}
    assert summary["dataset"]["val_episodes"]
    assert list((tmp_path / "runs" / "cloud").glob("events.out.tfevents.*"))
    export_bundle(models, models)
    report, problems = verify_models(models, frames=8)
    assert problems == [] and report["ok"] and report["parity_max_abs"] <= 1e-4
    train_json = json.loads((models / "train.json").read_text())
    assert train_json["phases"]["local"]["done"]

    world = TwinWorld(SHORT)
    route = load_routes("eval")[0]
    try:
        for kind in ("local", "cloud", "cloud-raw"):
            rec = run_episode(world, make_bundle_policy(kind, models), route, seed=1,
                              pedestrians=5)
            assert rec.steps > 0
            if kind == "local":
                assert rec.stats.n_cloud == 0 and rec.stats.n_local > 0
            else:
                assert rec.stats.n_local == 0 and rec.stats.n_cloud > 0
    finally:
        world.close()


def _obs(t: float, rng):
    import numpy as np

    from sim.types import Image, LaserScan, Observation, Odometry, Pose2D, VehicleState

    pose = Pose2D(t, 0.0, 0.0, 0.0)
    return Observation(
        t=t, image=Image(t, rng.integers(0, 256, (96, 96, 3), dtype=np.uint8)),
        scan=LaserScan(t, 0.0, 0.1, 0.1, 8.0, np.zeros(4, np.float32)),
        odom=Odometry(t, 0.0, 0.0, pose), goal=np.array([2.0, rng.uniform(-1, 1)], np.float32),
        truth=VehicleState(t, pose, 0.0, 0.0))


def test_bundle_policies_drive_the_trained_models(exported_bundle: Path) -> None:
    """What the twin drives is what was trained: cloud = the torch CloudPolicy through the fp16
    embedding, cloud-raw = CloudRawPolicy, local = LocalPolicy; only the cloud ones send bytes."""
    import numpy as np
    import torch

    from offboard.checkpoints import load_models
    from onboard.bundle import load_bundle, preprocess
    from sim.agent_policy import make_bundle_policy

    models = load_models(exported_bundle / "checkpoints")
    pre = load_bundle(exported_bundle).preprocessing
    rng = np.random.default_rng(0)
    obs = [_obs(0.0, rng)]
    x = torch.from_numpy(preprocess(obs[0].image.rgb, pre))
    g = torch.from_numpy(obs[0].goal.reshape(1, 2))
    from onboard.inference import OnnxModel

    bundle = load_bundle(exported_bundle)
    onnx_emb = OnnxModel.load(bundle.model("local_head")).run(
        {"image": x.numpy(), "goal": g.numpy()})["embedding"]
    with torch.no_grad():  # the wire: the car's embedding as fp16
        emb = torch.from_numpy(onnx_emb.astype(np.float16).astype(np.float32))
        want = {"local": models.local(x, g)[2][0].numpy(),
                "cloud": models.cloud.head(emb, g)[0].numpy(),
                "cloud-raw": models.cloud_raw(x, g)[0].numpy()}
    n_emb = int(np.prod(models.cfg.embedding_shape))
    for kind, expect in want.items():
        policy = make_bundle_policy(kind, exported_bundle, latency="none")
        got = sent = policy.act(obs[0])  # no latency: a blocking reply acts on this tick
        assert got.cloud == (kind != "local")
        assert got.source == ("local" if kind == "local" else "cloud")
        b = policy.agent.bundle
        cmd = np.array([got.command.steering_rad / b.steering_max_rad,
                        got.command.speed_mps / b.speed_max_mps])
        np.testing.assert_allclose(cmd, np.clip(expect, [-1, 0], [1, 1]), atol=2e-3,
                                   err_msg=kind)
        assert sent.bytes_sent == {"local": 0, "cloud": 2 * n_emb + 8,
                                   "cloud-raw": 3 * 96 * 96 + 8}[kind]
        assert policy.payload_bytes == sent.bytes_sent
