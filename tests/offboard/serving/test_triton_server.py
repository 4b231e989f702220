"""The car on a real Triton (opt-in, `make test-triton`): a tritonserver on the repository that
`offboard export-triton` wrote, and the twin's lockstep loop driven through the car's unchanged
CloudClient. Skipped, saying why, when no tritonserver is installed."""

from __future__ import annotations

import json
import threading
import time
from argparse import Namespace

import numpy as np
import pytest

from offboard.serving.bench import default_models_dir
from offboard.serving.server import InferenceServer, ServerConfig
from offboard.serving.triton import TritonOptions, export_triton
from offboard.serving.tritonserver import TritonNotFound, TritonProcess, find_tritonserver
from onboard.cloud.client import CloudClient
from sim.demo import Processes, start_twin, write_twin_profile

pytestmark = [pytest.mark.triton, pytest.mark.timeout(600)]
MODELS = default_models_dir()
MIN_TICKS = 200


@pytest.fixture(scope="module")
def triton(tmp_path_factory):
    try:
        install = find_tritonserver()
    except TritonNotFound as e:
        pytest.skip(str(e))
    has_ort = install.backends is not None and (install.backends / "onnxruntime").is_dir()
    backend = "onnxruntime" if has_ort else "python"
    repo = tmp_path_factory.mktemp("triton") / "repo"
    export_triton(MODELS, repo, TritonOptions(backend=backend, max_batch=8))
    with TritonProcess(repo, install) as server:
        server.backend = backend
        yield server


def test_triton_answers_what_offboard_serve_answers(triton):
    """Same embeddings through the same CloudClient: Triton's actions are the bundled server's."""
    ours = InferenceServer.from_bundle(MODELS, ServerConfig(port=0, log_every_s=0))
    rng = np.random.default_rng(0)
    with ours, CloudClient(triton.grpc_address, default_deadline_s=2.0) as to_triton, \
            CloudClient(ours.address, default_deadline_s=2.0) as to_ours:
        for _ in range(20):
            x = rng.standard_normal((1, 24, 24)).astype(np.float32)
            goal = rng.uniform(-1, 1, 2).astype(np.float32)
            a, b = to_triton.infer(x, goal, 2.0), to_ours.infer(x, goal, 2.0)
            assert a is not None, to_triton.stats.last_error
            np.testing.assert_array_equal(a.action, b.action)


def test_the_twins_lockstep_loop_on_triton(triton, tmp_path):
    """>= 200 lockstep ticks of the twin, the cloud router sending every tick to Triton through
    the car's CloudClient: every tick answered by the cloud, 0 errors of any kind."""
    from onboard.assemble import assemble
    from onboard.drive import drive_episodes
    from onboard.profile import load_profile, with_overrides

    procs = Processes()
    try:
        bus, link = start_twin(procs, "mavlink", "eval", "low")
        # the deadline covers the python backend's occasional ~0.5 s stall (BENCHMARKS.md):
        # what is tested here is that every request is answered right, not Triton's latency
        path = write_twin_profile(tmp_path / "twin.toml", "mavlink", bus, link, str(MODELS),
                                  triton.grpc_address, deadline_ms=2000.0)
        profile = with_overrides(load_profile(path), {"router.kind": "cloud"})
        parts = assemble(profile)
        ports = parts.open_ports()
        try:
            parts.vehicle.connect()
            parts.vehicle.arm()
            loop = parts.loop(ports)
            client = loop.agent.cloud
            assert isinstance(client, CloudClient)
            t0 = time.monotonic()
            episodes = 0
            while loop.counts["ticks"] < MIN_TICKS:
                episodes += 1
                drive_episodes(loop, ports, None, Namespace(episodes=1, seed=episodes,
                                                            pedestrians=None),
                               threading.Event(), tmp_path / f"run{episodes}")
            wall_s = time.monotonic() - t0
        finally:
            parts.vehicle.close()
            ports.close()
    finally:
        procs.stop_all()
    stats = client.stats
    ticks = loop.counts
    cloud_ms = loop.profiler.summary().get("cloud", {})
    print(json.dumps({"triton_lockstep": {
        "backend": triton.backend, "episodes": episodes, "ticks": ticks["ticks"],
        "cloud_ticks": ticks["cloud"], "fallback": ticks["fallback"], "errors": ticks["errors"],
        "replies": stats.replies, "timeouts": stats.timeouts, "failed": stats.failed,
        "rejected": stats.rejected, "invalid": stats.invalid, "wall_s": round(wall_s, 1),
        "cloud_stage_ms": cloud_ms}}))
    assert ticks["ticks"] >= MIN_TICKS
    assert ticks["errors"] == ticks["stale"] == ticks["fallback"] == 0, (ticks, loop.last_error)
    assert ticks["cloud"] == ticks["ticks"]
    assert (stats.timeouts, stats.failed, stats.rejected, stats.invalid, stats.short_circuited
            ) == (0, 0, 0, 0, 0), stats.last_error
    assert stats.replies >= ticks["ticks"]
