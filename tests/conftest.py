"""Fixtures shared by every test folder."""

from __future__ import annotations

from pathlib import Path

import pytest


@pytest.fixture(scope="session")
def exported_bundle(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """A tiny real bundle exported once per session; tests that damage a bundle copy it first."""
    from tests.bundle_factory import make_tiny_bundle

    return make_tiny_bundle(tmp_path_factory.mktemp("bundle"))


def pytest_collection_modifyitems(config: pytest.Config, items: list[pytest.Item]) -> None:
    """``baseinstall`` tests download the base install from the registry: only with
    ``-m baseinstall`` (``make test-base-install``)."""
    if "baseinstall" in (config.getoption("markexpr") or ""):
        return
    skip = pytest.mark.skip(reason="opt-in: make test-base-install (pytest -m baseinstall)")
    for item in items:
        if "baseinstall" in item.keywords:
            item.add_marker(skip)
