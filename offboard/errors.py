"""The user's-mistake error every offboard command raises (printed by offboard/cli.py as one
``error:`` line, exit 2); here, so that a command module never imports the CLI that loads it."""

from __future__ import annotations


class CommandError(Exception):
    """A problem the user can fix; printed as ``error: <message>``."""
