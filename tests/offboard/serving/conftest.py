"""Fixtures for the serving tests: a synthetic bundle, its loaded models, started servers."""

from __future__ import annotations

from collections.abc import Callable, Iterator

import pytest

from offboard.serving.server import InferenceServer, ServedModel, load_models
from offboard.serving.synthetic import make_synthetic_bundle
from tests.offboard.serving.helpers import start_server


@pytest.fixture(scope="session")
def bundle_dir(tmp_path_factory):
    return make_synthetic_bundle(tmp_path_factory.mktemp("bundle"))


@pytest.fixture(scope="session")
def models(bundle_dir) -> dict[str, ServedModel]:
    return load_models(bundle_dir)


@pytest.fixture
def serve(models) -> Iterator[Callable[..., InferenceServer]]:
    """serve(slow_s=0, **ServerConfig fields) -> a started server on a free port, stopped after."""
    started: list[InferenceServer] = []

    def start(slow_s: float = 0.0, **config) -> InferenceServer:
        server = start_server(models, slow_s, **config)
        started.append(server)
        return server

    yield start
    for s in started:
        s.stop(grace=0)


OPT_IN_MARKERS = ("triton", "kserve")  # need a peer installed beside the project's venv


def pytest_collection_modifyitems(config, items):
    """Opt-in markers run only when ``-m`` names them (`make test-triton`, `make test-kserve`)."""
    wanted = config.getoption("markexpr") or ""
    for item in items:
        for marker in OPT_IN_MARKERS:
            if marker in item.keywords and marker not in wanted:
                item.add_marker(pytest.mark.skip(reason=f"opt-in: run with -m {marker} "
                                                        f"(make test-{marker})"))
