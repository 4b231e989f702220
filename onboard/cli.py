"""``python -m onboard COMMAND`` (also the ``unilcd-onboard`` console script).

Each command module registers its subcommands with ``register(subparsers)`` and sets ``func``
(``args -> int``) on its parsers. Only the module of the command being run is imported.
Problems a user can fix (bad profile, missing models, unreachable server, absent device) are
raised as ``ValueError``/``OSError`` subclasses and printed as one line, exit status 2.
"""

from __future__ import annotations

import argparse
import importlib
import sys
from collections.abc import Sequence

COMMAND_MODULES = {
    "init": "onboard.profile",
    "drive": "onboard.drive",
    "bench": "onboard.bench",
    "demo": "onboard.demo",
}


def build_parser(command: str | None = None) -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="python -m onboard",
        description="The UniLCD agent that runs on the car (or against the twin): sensors, "
                    "local head, router, cloud client, safety supervisor, vehicle link.")
    sub = parser.add_subparsers(dest="command", metavar="COMMAND", required=True)
    names = [COMMAND_MODULES[command]] if command in COMMAND_MODULES else list(
        dict.fromkeys(COMMAND_MODULES.values()))
    for name in names:
        try:
            module = importlib.import_module(name)
        except ModuleNotFoundError as e:
            if e.name != name:
                raise
            continue  # a command still being written
        module.register(sub)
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
    except (ValueError, OSError) as e:
        print(f"error: {e}", file=sys.stderr)
        return 2
