"""``python -m offboard COMMAND`` (also the ``unilcd-offboard`` console script).

Each command module registers its own subcommands with ``register(subparsers)`` and sets
``func`` (``args -> int`` exit code) on its parsers; to add a command, add its name and module to
COMMAND_MODULES. Only the module of the command being run is imported (the training modules pull
in torch; ``serve`` should not wait for that); ``--help`` at the top imports them all.

A command raises CommandError (or BundleError, ValueError, OSError) for problems a user can fix:
main prints them as one line and exits with status 2, never with a traceback.
"""

from __future__ import annotations

import argparse
import importlib
import sys
from collections.abc import Sequence

COMMAND_MODULES = {
    "serve": "offboard.serving.cli",
    "bench": "offboard.serving.cli",
    "metrics": "offboard.serving.cli",
    "collect": "offboard.collect",
    "train-policies": "offboard.train",
    "export": "offboard.export",
    "verify-models": "offboard.verify",
    "evaluate-models": "offboard.evaluate",
}


class CommandError(Exception):
    """A problem the user can fix; printed as ``error: <message>``."""


def build_parser(command: str | None = None) -> argparse.ArgumentParser:
    """The parser; with ``command``, only that command's module is imported and registered."""
    parser = argparse.ArgumentParser(
        prog="python -m offboard",
        description="unilcd-rc offboard tools: the cloud inference server, data collection, "
                    "training and export of model bundles.")
    subparsers = parser.add_subparsers(dest="command", metavar="COMMAND", required=True)
    if command in COMMAND_MODULES:
        modules = [COMMAND_MODULES[command]]
    else:
        modules = list(dict.fromkeys(COMMAND_MODULES.values()))
    for name in modules:
        importlib.import_module(name).register(subparsers)
    return parser


def main(argv: Sequence[str] | None = None) -> int:
    argv = list(sys.argv[1:] if argv is None else argv)
    command = next((a for a in argv if not a.startswith("-")), None)
    args = build_parser(command).parse_args(argv)
    try:
        return int(args.func(args) or 0)
    except KeyboardInterrupt:
        print("interrupted", file=sys.stderr)
        return 130
    except (CommandError, ValueError, OSError) as e:  # BundleError is a ValueError
        print(f"error: {e}", file=sys.stderr)
        return 2


if __name__ == "__main__":
    raise SystemExit(main())
