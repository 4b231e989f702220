"""Fixtures of the calibration tests: car profiles, a running cloud server, the CLI."""

from __future__ import annotations

import json
import select
import subprocess
import sys
import time
from collections.abc import Iterator
from pathlib import Path

import pytest

from calib.cli import main
from onboard.profile import init_profile

ROOT = Path(__file__).resolve().parents[2]
SHIPPED_BUNDLE = ROOT / "models" / "default"


@pytest.fixture
def can_profile(tmp_path: Path) -> Path:
    return init_profile(tmp_path / "vesc_car", "can")


@pytest.fixture
def rover_profile(tmp_path: Path) -> Path:
    return init_profile(tmp_path / "rover_car", "mavlink")


@pytest.fixture(scope="session")
def cloud_server() -> Iterator[str]:
    """``python -m offboard serve`` on a free port with the shipped models; its address."""
    proc = subprocess.Popen([sys.executable, "-m", "offboard", "serve", "--models",
                             str(SHIPPED_BUNDLE), "--host", "127.0.0.1", "--port", "0",
                             "--log-every", "0", "--log-level", "warning"],
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, cwd=ROOT)
    address = None
    end = time.monotonic() + 30.0
    while address is None and time.monotonic() < end:
        if select.select([proc.stdout], [], [], 0.2)[0]:
            line = proc.stdout.readline()
            if not line and proc.poll() is not None:
                break
            if line.startswith("{"):
                address = json.loads(line).get("address")
    if address is None:
        proc.kill()
        pytest.fail(f"offboard serve did not start: {proc.stderr.read()}")
    yield address
    proc.terminate()
    try:
        proc.wait(timeout=5)
    except subprocess.TimeoutExpired:
        proc.kill()


def run_cli(capsys, *argv: str) -> tuple[int, dict | None, str]:
    """``python -m calib ARGV`` in-process: (exit status, the --json object or None, stderr)."""
    code = main([str(a) for a in argv])
    out, err = capsys.readouterr()
    data = json.loads(out) if "--json" in argv and code == 0 else None
    return code, data, err


def one_line_error(capsys, *argv: str) -> str:
    """Run a command that must fail as a user error: exit 2, one ``error:`` line, no traceback."""
    code = main([str(a) for a in argv])
    err = capsys.readouterr().err.strip().splitlines()
    assert code == 2, err
    assert len(err) == 1 and err[0].startswith("error: "), err
    assert "Traceback" not in err[0]
    return err[0]


def within(got: float, truth: float, rel: float) -> bool:
    return abs(got - truth) <= rel * abs(truth)
