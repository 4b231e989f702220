"""What the fleet exports (offboard/serving/triton.py, kserve.py) share; stdlib only, so that
kserve.py also runs in a kserve SDK environment without the project's dependencies."""

from __future__ import annotations


class ExportError(ValueError):
    """An export that cannot be done as asked; the message says why. Nothing was written."""
