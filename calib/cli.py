"""``python -m calib COMMAND`` (console script ``unilcd-calib``): measure a car into its profile.

Commands, in the order a new car goes through them (docs/calibration.md):
``camera`` (intrinsics, distortion), ``actuators`` (steering, speed map, acceleration limits),
``network`` (round trips to the cloud, its latency profile), ``energy`` (joules per decision).
Each reads the car profile, changes only its own section, keeps the rest of the file (comments
included) and leaves a timestamped backup beside it. Problems a user can fix print one line,
``error: ...``, and exit with status 2; the profile is then left untouched.
"""

from __future__ import annotations

import argparse
import importlib
import sys
from collections.abc import Sequence

from calib.args import OneLineParser

COMMANDS = {
    "camera": "calib.camera",
    "actuators": "calib.actuators",
    "network": "calib.network",
    "energy": "calib.energy",
}


def build_parser(command: str | None = None) -> argparse.ArgumentParser:
    """The parser; with ``command``, only that command's module is imported."""
    from calib.common import summary

    parser = OneLineParser(prog="python -m calib", description=summary(__doc__))
    sub = parser.add_subparsers(dest="command", metavar="COMMAND", required=True,
                                parser_class=OneLineParser)
    names = [command] if command in COMMANDS else list(COMMANDS)
    for name in names:
        importlib.import_module(COMMANDS[name]).register(sub)
    return parser


def _user_errors() -> tuple[type[BaseException], ...]:
    from firmware_bridge.errors import BridgeError

    return (ValueError, OSError, BridgeError)


def main(argv: Sequence[str] | None = None) -> int:
    argv = list(sys.argv[1:] if argv is None else argv)
    command = next((a for a in argv if not a.startswith("-")), None)
    try:
        args = build_parser(command).parse_args(argv)
    except SystemExit as e:  # --help, or a bad argument (already printed as one line)
        return int(e.code or 0)
    try:
        return int(args.func(args) or 0)
    except KeyboardInterrupt:
        print("interrupted", file=sys.stderr)
        return 130
    except _user_errors() as e:
        message = " ".join(str(e).split()) or type(e).__name__
        print(f"error: {message}", file=sys.stderr)
        return 2


if __name__ == "__main__":
    sys.exit(main())
