"""``python -m offboard COMMAND`` (also the ``unilcd-offboard`` console script).

Each command module registers its own subcommands with ``register(subparsers)`` and sets
``func`` (``args -> int`` exit code) on its parsers; to add a command, add its name and module to
COMMAND_MODULES. Only the module of the command being run is imported (the training modules pull
in torch; ``serve`` should not wait for that); ``--help`` at the top imports them all.

A command raises CommandError (offboard/errors.py; or BundleError, ValueError, OSError) for
problems a user can fix: main prints them as one line and exits with status 2, never with a
traceback.
"""

from __future__ import annotations

import argparse
from collections.abc import Sequence

from offboard.errors import CommandError
from onboard.cli import lazy_parser, run_command

COMMAND_MODULES = {
    "serve": "offboard.serving.cli",
    "bench": "offboard.serving.cli",
    "metrics": "offboard.serving.cli",
    "export-triton": "offboard.serving.export_cli",
    "export-kserve": "offboard.serving.export_cli",
    "collect": "offboard.collect",
    "dataset": "offboard.mcap_dataset",
    "train-policies": "offboard.train",
    "export": "offboard.export",
    "verify-models": "offboard.verify",
    "evaluate-models": "offboard.evaluate",
    "train-router": "offboard.train_router",
    "train-selective-query": "offboard.train_selective",
    "tune-router": "offboard.tune_router",
    "router-progress": "offboard.router_progress",
    "tune-baselines": "offboard.tune_baselines",
    "teleop-roundtrip": "offboard.teleop_roundtrip",
}


def build_parser(command: str | None = None) -> argparse.ArgumentParser:
    """The parser; with ``command``, only that command's module is imported and registered."""
    return lazy_parser(
        "python -m offboard",
        "unilcd-rc offboard tools: the cloud inference server, data collection, training and "
        "export of model bundles.", COMMAND_MODULES, command)


def main(argv: Sequence[str] | None = None) -> int:
    return run_command(build_parser, argv, (CommandError, ValueError, OSError))


if __name__ == "__main__":
    raise SystemExit(main())
