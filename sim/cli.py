"""``python -m sim COMMAND`` / ``unilcd-twin``: the twin's command line (one module a command)."""

from __future__ import annotations

from collections.abc import Sequence

from onboard.cli import lazy_parser, run_command
from sim.config import ConfigError
from sim.routes import RouteError

COMMAND_MODULES = {
    "run": "sim.run",
    "bench": "sim.bench",
    "plot": "sim.plot",
    "routes": "sim.routes",
    "serve": "sim.serve",
    "demo": "sim.demo",
    "hil-bench": "sim.hil_bench",
    "eval": "sim.eval_suite",
    "paper-tables": "sim.paper_tables",
}


def build_parser(command: str | None = None):
    return lazy_parser(
        "python -m sim",
        "The PyBullet twin of the UniLCD RC car: run policies on routes with pedestrians, "
        "benchmark the simulator, plot episodes, serve the twin as a MAVLink/VESC vehicle, and "
        "run the whole system on loopback (demo, hil-bench).", COMMAND_MODULES, command)


def main(argv: Sequence[str] | None = None) -> int:
    return run_command(build_parser, argv, (ConfigError, RouteError, ValueError, OSError))
