"""Every command of every package answers ``--help`` (exit 0, a usage line, a description),
and so does every script in benchmarks/ and tools/. The commands
are read off each package's own parser, so a command added later is covered without touching
this file."""

from __future__ import annotations

import argparse
import contextlib
import importlib
import inspect
import io
import runpy
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[2]
CLIS = {"firmware_bridge": "firmware_bridge.cli", "onboard": "onboard.cli", "sim": "sim.cli",
        "offboard": "offboard.cli", "calib": "calib.cli"}
TABLES = {"onboard": "COMMAND_MODULES", "sim": "COMMAND_MODULES", "offboard": "COMMAND_MODULES",
          "calib": "COMMANDS"}  # the lazy parsers' command tables
SCRIPTS = sorted(p.relative_to(ROOT).as_posix() for p in [*(ROOT / "benchmarks").glob("bench_*.py"),
                                                           *(ROOT / "tools").glob("*.py")])


def subcommands(parser: argparse.ArgumentParser) -> dict[str, argparse.ArgumentParser]:
    return {name: p for a in parser._actions if isinstance(a, argparse._SubParsersAction)
            for name, p in a.choices.items()}


def help_of(run, argv: list[str]) -> str:
    """What ``--help`` prints; fails unless it exits 0."""
    out = io.StringIO()
    with contextlib.redirect_stdout(out), pytest.raises(SystemExit) as e:
        run(argv)
    assert e.value.code in (0, None), f"{argv}: exit {e.value.code}"
    return out.getvalue()


@pytest.mark.parametrize("package", sorted(CLIS))
def test_every_command_of_every_package_has_help(package):
    cli = importlib.import_module(CLIS[package])
    parser = cli.build_parser()
    commands = subcommands(parser)
    if package in TABLES:
        assert set(commands) == set(getattr(cli, TABLES[package])), "parser and table differ"
    assert commands, f"{package}: no commands"
    assert "usage:" in help_of(parser.parse_args, ["--help"])
    for name, sub in commands.items():
        lazy = inspect.signature(cli.build_parser).parameters  # lazy: imports one command only
        own = cli.build_parser(name) if lazy else parser
        text = help_of(own.parse_args, [name, "--help"])
        assert f"usage: {sub.prog}" in text, name
        assert sub.description or any(a.help for a in sub._actions[1:]), f"{name}: no help"


@pytest.mark.parametrize("script", SCRIPTS)
def test_every_benchmark_and_tool_has_help(script, monkeypatch):
    def run(argv):
        monkeypatch.setattr(sys, "argv", [script, *argv])
        runpy.run_path(str(ROOT / script), run_name="__main__")
    assert "usage:" in help_of(run, ["--help"])
