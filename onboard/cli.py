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
from collections.abc import Callable, Sequence

COMMAND_MODULES = {
    "init": "onboard.profile.init",
    "drive": "onboard.drive",
    "reward-check": "onboard.learn.reward_check",
    "finetune": "onboard.learn.finetune",
}


def lazy_parser(prog: str, description: str, modules: dict[str, str], command: str | None
                ) -> argparse.ArgumentParser:
    """A parser whose subcommands come from ``modules`` (name -> module with ``register``);
    with ``command``, only that command's module is imported (``--help`` imports them all)."""
    parser = argparse.ArgumentParser(prog=prog, description=description)
    sub = parser.add_subparsers(dest="command", metavar="COMMAND", required=True)
    names = [modules[command]] if command in modules else list(dict.fromkeys(modules.values()))
    for name in names:
        importlib.import_module(name).register(sub)
    return parser


def run_command(build: Callable[[str | None], argparse.ArgumentParser],
                argv: Sequence[str] | None, user_errors: tuple[type[BaseException], ...]) -> int:
    """Parse, run ``args.func``, and turn a user's mistake into one ``error:`` line (exit 2)."""
    argv = list(sys.argv[1:] if argv is None else argv)
    command = next((a for a in argv if not a.startswith("-")), None)
    args = build(command).parse_args(argv)
    try:
        return int(args.func(args) or 0)
    except KeyboardInterrupt:
        print("interrupted", file=sys.stderr)
        return 130
    except user_errors as e:
        print(f"error: {e}", file=sys.stderr)
        return 2


def build_parser(command: str | None = None) -> argparse.ArgumentParser:
    return lazy_parser(
        "python -m onboard",
        "The UniLCD agent that runs on the car (or against the twin): sensors, local head, "
        "router, cloud client, safety supervisor, vehicle link.", COMMAND_MODULES, command)


def main(argv: Sequence[str] | None = None) -> int:
    return run_command(build_parser, argv, (ValueError, OSError))
