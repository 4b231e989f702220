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
