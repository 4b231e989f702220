"""``offboard collect --randomize``: the wide looks are recorded with the set and kept on resume."""

from __future__ import annotations

from dataclasses import asdict, replace
from pathlib import Path

import pytest

pytest.importorskip("pybullet")

from offboard.collect import CollectPlan, collect, collect_twin  # noqa: E402
from offboard.dataset import DatasetError  # noqa: E402
from sim.config import RANDOMIZED, WEATHER  # noqa: E402


def short(cfg):
    return replace(cfg, max_steps=12)


def test_randomize_records_its_ranges_and_a_resume_must_match(tmp_path: Path) -> None:
    out = tmp_path / "data"
    plan = CollectPlan(episodes=1, densities=("low",), routes="train", seed=2)
    wide = short(collect_twin(randomize=True, profile_path=None))
    assert wide.appearance == RANDOMIZED
    m = collect(plan, out, progress=False, twin_config=wide)
    assert m["twin"]["appearance"]["exposure"] == list(RANDOMIZED.exposure)
    with pytest.raises(DatasetError, match="other appearance ranges"):
        collect(replace(plan, episodes=2), out, progress=False,
                twin_config=short(collect_twin(randomize=False, profile_path=None)))
    assert len(collect(replace(plan, episodes=2), out, progress=False,
                       twin_config=wide)["episodes"]) == 2


def test_the_default_stays_the_weather() -> None:
    cfg = collect_twin(randomize=False, profile_path=None)
    assert cfg.appearance == WEATHER and asdict(cfg.appearance) == asdict(WEATHER)


def test_cli_has_the_flags(capsys) -> None:
    from offboard.cli import main

    with pytest.raises(SystemExit):
        main(["collect", "--help"])
    text = capsys.readouterr().out
    assert "--randomize" in text and "--profile" in text
