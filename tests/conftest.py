"""Fixtures shared by every test folder."""

from __future__ import annotations

from pathlib import Path

import pytest


@pytest.fixture(scope="session")
def exported_bundle(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """A tiny real bundle exported once per session; tests that damage a bundle copy it first."""
    from tests.bundle_factory import make_tiny_bundle

    return make_tiny_bundle(tmp_path_factory.mktemp("bundle"))


@pytest.fixture(autouse=True)
def _private_state_dir(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    """The bridge's trip log (and anything else under UNILCD_STATE_DIR) goes to the test's own
    folder, in this process and in the processes it starts, never to the user's home."""
    monkeypatch.setenv("UNILCD_STATE_DIR", str(tmp_path / "state"))


#: marker -> the make target that runs it; these tests need a peer or the network, so they run
#: only when named in ``-m`` (pytest -m sitl, ...), never in the default suite
OPT_IN = {"baseinstall": "make test-base-install", "sitl": "make test-sitl",
          "triton": "make test-triton", "kserve": "make test-kserve",
          "roundtrip": "make test-roundtrip", "kills": "make test-kills"}


def pytest_collection_modifyitems(config: pytest.Config, items: list[pytest.Item]) -> None:
    """Opt-in tests (``OPT_IN``) are skipped, with the command that runs them, unless ``-m``
    names their marker."""
    asked = config.getoption("markexpr") or ""
    for marker, target in OPT_IN.items():
        if marker in asked:
            continue
        skip = pytest.mark.skip(reason=f"opt-in: {target} (pytest -m {marker})")
        for item in items:
            if marker in item.keywords:
                item.add_marker(skip)
