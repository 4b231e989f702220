"""A decision margin written by tune-router reaches the router the agent builds from the bundle
and the one the evaluation suite loads."""

import json
import shutil

import pytest

import sim.eval_suite
from offboard.router_export import install_router
from offboard.tune_router import tune, write_margin
from onboard.bundle import load_bundle
from onboard.loop.routers import ObservationLayout, OnnxRouter, make_router


def _bundle_with_router(exported_bundle, tmp_path):
    from tests.onboard.test_onnx_router import export_router

    bundle = tmp_path / "bundle"
    shutil.copytree(exported_bundle, bundle)
    features = load_bundle(bundle).model("local_head").output("router_features").shape[-1]
    layout = ObservationLayout(features, 4)
    export_router(tmp_path / "router.onnx", layout.width, layout)
    install_router(bundle, tmp_path / "router.onnx", layout, {"training": {"algo": "test"}})
    return bundle


def _margin_on_disk(bundle):
    return json.loads((bundle / "router.json").read_text())["decision"]["cloud_logit_margin"]


def test_the_margin_reaches_the_bundles_router(exported_bundle, tmp_path):
    bundle = _bundle_with_router(exported_bundle, tmp_path)
    assert make_router("onnx", bundle=load_bundle(bundle)).cloud_margin == 0.0
    write_margin(bundle, "unilcd-history", {"cloud_logit_margin": 2.5, "picked_by": "test"})
    b = load_bundle(bundle)  # digests still valid: the manifest was rewritten
    assert make_router("onnx", bundle=b).cloud_margin == 2.5
    assert b.manifest["models"]["router"]["training"] == {"algo": "test"}  # the rest kept
    assert OnnxRouter.from_file(bundle / "router.onnx").cloud_margin == 2.5


def test_tune_keeps_the_best_mean_ens_and_an_interrupted_search_restores(exported_bundle,
                                                                          tmp_path, monkeypatch):
    bundle = _bundle_with_router(exported_bundle, tmp_path)
    ens = {0.0: {10: 40.0, 70: 30.0}, 1.0: {10: 44.0, 70: 33.0}, 2.0: {10: 50.0, 70: 20.0}}

    def fake_evaluate(methods, setting, pairs, workers, progress=True):
        assert methods == ["unilcd-history"] and setting.routes == "validation"
        m = _margin_on_disk(bundle)  # what the suite's workers would load
        return [{"method": methods[0], "ENS": ens[m][setting.pedestrians], "NS": 60.0,
                 "cloud_fraction": 0.1}]

    monkeypatch.setattr(sim.eval_suite, "evaluate", fake_evaluate)
    monkeypatch.setattr("sim.config.DENSITIES", {"a": 10, "b": 70})
    got = tune(bundle, "unilcd-history", [0.0, 1.0, 2.0], ["a", "b"], 1, 7, 1, False)
    assert got["cloud_logit_margin"] == 1.0  # 77 beats 70 and 70 (a sum over densities)
    assert got["candidates"]["2"]["a"]["ENS"] == 50.0
    assert make_router("onnx", bundle=load_bundle(bundle)).cloud_margin == 1.0

    def interrupted(*a, **k):
        if _margin_on_disk(bundle) == 2.0:
            raise KeyboardInterrupt
        return fake_evaluate(*a, **k)

    monkeypatch.setattr(sim.eval_suite, "evaluate", interrupted)
    with pytest.raises(KeyboardInterrupt):
        tune(bundle, "unilcd-history", [0.0, 2.0], ["a"], 1, 7, 1, False)
    assert _margin_on_disk(bundle) == 1.0  # the search's candidate did not stay
    assert make_router("onnx", bundle=load_bundle(bundle)).cloud_margin == 1.0
