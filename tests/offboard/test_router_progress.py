"""router-progress's bookkeeping: which checkpoints it finds, the paired comparison it records
(matched by episode, never by position) and the reuse of a longer validation row."""

from __future__ import annotations

import pytest

from offboard.router_progress import checkpoints, compare, restrict


def _rows(values: dict[tuple[str, int], tuple[float, float]]) -> dict:
    return {"method": "unilcd-history", "per_episode": [
        {"route": r, "seed": s, "ENS": e, "SR": sr, "reason": "goal" if sr else "timeout",
         "cloud_fraction": 0.1} for (r, s), (e, sr) in values.items()]}


def test_checkpoints_are_the_saved_pairs_past_the_warm_start_in_step_order(tmp_path):
    c = tmp_path / "checkpoints"
    c.mkdir()
    for n in (0, 40000, 20000, 60000):
        (c / f"router_{n}_steps.zip").write_bytes(b"z")
        if n != 60000:  # no VecNormalize beside it: not a usable checkpoint
            (c / f"router_vecnormalize_{n}_steps.pkl").write_bytes(b"p")
    (c / "router_x_steps.zip").write_bytes(b"z")
    assert [s for s, _, _ in checkpoints(tmp_path)] == [20000, 40000]


def test_compare_pairs_by_episode_and_bounds_the_difference():
    before = _rows({("a", 1): (50.0, 0.0), ("b", 2): (60.0, 100.0), ("c", 3): (40.0, 0.0)})
    # the same episodes listed in another order: pairing must follow (route, seed)
    after = _rows({("c", 3): (46.0, 100.0), ("a", 1): (52.0, 0.0), ("b", 2): (64.0, 100.0)})
    v = compare(after, before)
    assert v["episodes"] == 3 and v["diff"] == pytest.approx(4.0)
    assert v["before"] == {"ENS": 50.0, "SR": pytest.approx(33.333, abs=1e-3)}
    assert v["after"]["SR"] == pytest.approx(66.667, abs=1e-3)
    lo, hi = v["diff_ci95"]
    assert 2.0 <= lo <= 4.0 <= hi <= 6.0  # every paired difference is 2, 4 or 6
    with pytest.raises(ValueError, match="different episodes"):
        compare(_rows({("a", 1): (1.0, 0.0), ("z", 9): (1.0, 0.0), ("c", 3): (1.0, 0.0)}), before)


def test_restrict_keeps_the_plans_episodes_and_refuses_a_row_missing_some():
    row = _rows({("a", 1): (1.0, 0.0), ("b", 2): (2.0, 0.0), ("c", 3): (3.0, 0.0)})
    kept = restrict(row, [("c", 3), ("a", 1)])
    assert sorted((e["route"], e["seed"]) for e in kept["per_episode"]) == [("a", 1), ("c", 3)]
    with pytest.raises(ValueError, match="holds 1 of the 2"):
        restrict(row, [("a", 1), ("q", 7)])


def test_install_ships_only_a_checkpoint_whose_interval_lies_above_zero(tmp_path):
    """The ship rule: a checkpoint not compared, or whose paired ENS interval reaches 0, is
    refused by name, and the bundle is left untouched."""
    from offboard.router_progress import ship

    models = tmp_path / "models"
    models.mkdir()
    (models / "router.json").write_text('{"training": {"algo": "imitation"}}')
    before = _rows({("a", 1): (50.0, 0.0), ("b", 2): (60.0, 0.0), ("c", 3): (40.0, 0.0)})
    mixed = _rows({("a", 1): (49.0, 0.0), ("b", 2): (64.0, 0.0), ("c", 3): (41.0, 0.0)})
    doc = {"split": "validation", "density": "crowd", "checkpoints": [
        {"steps": 100000, "checkpoint": str(tmp_path / "c.zip"),
         "vs_warm_start": compare(mixed, before)},
        {"steps": 80000, "checkpoint": str(tmp_path / "d.zip")}]}
    with pytest.raises(ValueError, match=r"not shipped: .*interval \[-1\.00, \+4\.00\]"):
        ship(doc, 100000, models, tmp_path)
    with pytest.raises(ValueError, match=r"no checkpoint at 80000 steps compared .*\[100000\]"):
        ship(doc, 80000, models, tmp_path)
    assert (models / "router.json").read_text() == '{"training": {"algo": "imitation"}}'
    assert sorted(p.name for p in models.iterdir()) == ["router.json"]


def test_a_folded_fine_tune_runs_the_warm_starts_decisions_at_the_margin_less_the_fold(tmp_path):
    """``--fold-margin``: the margin subtracted from the cloud logit, and router-progress
    exporting the checkpoint at the bundle's margin less that fold, make the same decisions as
    the bundle's router on every input."""
    import shutil
    from pathlib import Path

    import numpy as np
    import onnxruntime as ort
    from stable_baselines3 import PPO

    from offboard.router_progress import put_router
    from offboard.train_router import fold_into_policy
    from onboard.loop.routers import decision_margin, read_sidecar

    src = Path("models/default")
    bundle = tmp_path / "bundle"
    shutil.copytree(src, bundle, ignore=shutil.ignore_patterns("checkpoints"))
    margin = decision_margin(read_sidecar(src / "router.onnx"))
    assert margin > 0  # else this test proves nothing
    model = PPO.load(str(src / "checkpoints/router_model.zip"), device="cpu")
    fold_into_policy(model.policy, margin)
    folded = tmp_path / "folded.zip"
    model.save(str(folded))
    put_router(bundle, folded, src / "checkpoints/router_vecnormalize.pkl", tmp_path / "w",
               {"checkpoint": "folded"}, margin)
    side = read_sidecar(bundle / "router.onnx")
    assert decision_margin(side) == 0.0 and side["decision"]["folded_into_policy"] == margin

    width = ort.InferenceSession(str(src / "router.onnx")).get_inputs()[0].shape[-1]
    x = np.random.default_rng(0).normal(0, 3, (4000, width)).astype(np.float32)

    def cloud(onnx: Path, m: float) -> np.ndarray:
        logits = ort.InferenceSession(str(onnx)).run(["logits"], {"features": x})[0]
        return logits[:, 1] - logits[:, 0] > m

    before, after = cloud(src / "router.onnx", margin), cloud(bundle / "router.onnx", 0.0)
    assert 0.01 < before.mean() < 0.99  # both decisions occur
    assert (before == after).mean() > 0.999  # float rounding at the boundary aside


def test_install_records_how_the_shipped_router_was_trained(tmp_path):
    """A checkpoint whose interval lies above 0 is installed with the record the issue names:
    algo ppo, its PPO steps, the warm start, the reward and the validation comparison."""
    import json
    import shutil
    from pathlib import Path

    from offboard.router_progress import ship
    from onboard.loop.routers import read_sidecar

    src = Path("models/default")
    models = tmp_path / "models"
    shutil.copytree(src, models, ignore=shutil.ignore_patterns("checkpoints"))
    run = tmp_path / "run"
    (run / "checkpoints").mkdir(parents=True)
    zip_path = run / "checkpoints/router_100000_steps.zip"
    shutil.copyfile(src / "checkpoints/router_model.zip", zip_path)
    shutil.copyfile(src / "checkpoints/router_vecnormalize.pkl",
                    run / "checkpoints/router_vecnormalize_100000_steps.pkl")
    (run / "train.json").write_text(json.dumps({"algo": "ppo", "env": {"reward": "paper"}}))
    before = _rows({("a", 1): (50.0, 0.0), ("b", 2): (60.0, 0.0), ("c", 3): (40.0, 0.0)})
    better = _rows({("a", 1): (52.0, 0.0), ("b", 2): (64.0, 100.0), ("c", 3): (41.0, 0.0)})
    doc = {"split": "validation", "density": "crowd", "checkpoints": [
        {"steps": 100000, "checkpoint": str(zip_path), "vs_warm_start": compare(better, before)}]}
    ship(doc, 100000, models, run)
    t = read_sidecar(models / "router.onnx")["training"]
    assert t["algo"] == "ppo" and t["ppo_steps"] == 100000 and t["reward"] == "paper"
    assert t["warm_start"]["training"]["algo"] == "imitation"
    v = t["validation"]
    assert v["split"] == "validation" and v["before"]["ENS"] == 50.0
    assert v["after"]["SR"] > v["before"]["SR"] and v["diff_ci95"][0] > 0
    manifest = json.loads((models / "manifest.json").read_text())
    assert manifest["models"]["router"]["training"]["ppo_steps"] == 100000
