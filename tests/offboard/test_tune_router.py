"""A decision margin written by tune-router reaches the router the agent builds from the bundle
and the one the evaluation suite loads."""

import shutil

from offboard.router_export import install_router
from offboard.tune_router import write_margin
from onboard.bundle import load_bundle
from onboard.routers import ObservationLayout, OnnxRouter, make_router


def test_the_margin_reaches_the_bundles_router(exported_bundle, tmp_path):
    from tests.onboard.test_onnx_router import export_router

    bundle = tmp_path / "bundle"
    shutil.copytree(exported_bundle, bundle)
    features = load_bundle(bundle).model("local_head").output("router_features").shape[-1]
    layout = ObservationLayout(features, 4)
    export_router(tmp_path / "router.onnx", layout.width, layout)
    install_router(bundle, tmp_path / "router.onnx", layout, {"training": {"algo": "test"}})
    assert make_router("onnx", bundle=load_bundle(bundle)).cloud_margin == 0.0
    write_margin(bundle, "unilcd-history", {"cloud_logit_margin": 2.5, "picked_by": "test"})
    b = load_bundle(bundle)  # digests still valid: the manifest was rewritten
    assert make_router("onnx", bundle=b).cloud_margin == 2.5
    assert b.manifest["models"]["router"]["training"] == {"algo": "test"}  # the rest kept
    assert OnnxRouter.from_file(bundle / "router.onnx").cloud_margin == 2.5
