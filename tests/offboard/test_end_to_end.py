"""collect -> train-policies -> export -> verify-models -> drive the twin, tiny and fast."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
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


def test_dagger_collect_lets_the_learner_drive_and_keeps_expert_labels(
        tmp_path: Path, exported_bundle: Path) -> None:
    from offboard.dataset import load_episode

    plan = CollectPlan(episodes=2, densities=("low",), routes="train", seed=3,
                       driver=str(exported_bundle), beta=0.0)
    m = collect(plan, tmp_path / "dagger", progress=False, twin_config=SHORT)
    assert all(e["learner_frac"] == 1.0 for e in m["episodes"])  # beta 0: the learner always
    expert_only = collect(CollectPlan(episodes=2, densities=("low",), routes="train", seed=3),
                          tmp_path / "expert", progress=False, twin_config=SHORT)
    assert all(e["learner_frac"] == 0.0 for e in expert_only["episodes"])
    # the untrained tiny learner drives elsewhere than the expert from the same start
    a = load_episode(tmp_path / "dagger", m["episodes"][0])
    b = load_episode(tmp_path / "expert", expert_only["episodes"][0])
    n = min(len(a["poses"]), len(b["poses"]))
    assert not np.allclose(a["poses"][:n], b["poses"][:n], atol=1e-3)
    with pytest.raises(ValueError, match="--beta"):
        collect(CollectPlan(episodes=1, densities=("low",), routes="train",
                            driver=str(exported_bundle), beta=1.5), tmp_path / "x",
                progress=False, twin_config=SHORT)
    with pytest.raises(ValueError, match="--driver"):
        collect(CollectPlan(episodes=1, densities=("low",), routes="train",
                            driver=str(tmp_path / "nothing")), tmp_path / "y",
                progress=False, twin_config=SHORT)


@pytest.mark.slow
def test_collect_train_export_verify_drive(tmp_path: Path, tiny_cfg) -> None:
    import torch

    from offboard.checkpoints import load_checkpoint
    from sim.agent_policy import make_bundle_policy
    from sim.routes import load_routes
    from sim.runner import run_policy_episode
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

    # DAgger: the trained bundle drives, the expert labels; a warm start on the aggregate
    dagger = tmp_path / "dagger"
    collect(CollectPlan(episodes=1, densities=("high",), routes="train", driver=str(models),
                        beta=0.5), dagger, progress=False, twin_config=SHORT)
    warm = tmp_path / "models" / "warm"
    again = train_policies(TrainConfig(
        data=str(data), out=str(warm), epochs={"cloud": 0, "local": 0, "cloud_raw": 0},
        batch_size=16, val_frac=0.5, model=tiny_cfg, log_dir=str(tmp_path / "runs2"),
        progress=False, threads=1, extra_data=(str(dagger),), init=str(models)))
    extra = again["dataset"]["extra"]
    assert extra[0]["frames"] > 0
    assert again["dataset"]["frames"] == summary["dataset"]["frames"] + extra[0]["frames"]
    assert again["preprocessing"] == summary["preprocessing"]
    for name in ("cloud.pt", "cloud_raw.pt", "local.pt"):  # 0 epochs: exactly the init weights
        a = load_checkpoint(models / "checkpoints" / name)["state_dict"]
        b = load_checkpoint(warm / "checkpoints" / name)["state_dict"]
        assert all(torch.equal(a[k], b[k]) for k in a)
    with pytest.raises(ValueError, match="another model config"):
        train_policies(TrainConfig(data=str(data), out=str(tmp_path / "bad"),
                                   epochs={"cloud": 0, "local": 0, "cloud_raw": 0},
                                   init=str(models), progress=False))

    world = TwinWorld(SHORT)
    route = load_routes("eval")[0]
    try:
        for kind in ("local", "cloud", "cloud-raw"):
            rec = run_policy_episode(world, make_bundle_policy(kind, models), route, seed=1,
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
