"""Fixtures for the ``sitl`` tests: real ArduPilot Rover firmware, booted once per session."""

from __future__ import annotations

import contextlib
import threading
import time
from collections.abc import Iterator

import pytest

from tests.sitl.sitl_rig import Sitl, sitl_missing


def pytest_collection_modifyitems(config: pytest.Config, items: list[pytest.Item]) -> None:
    why = sitl_missing()
    for item in items:
        if "sitl" in item.keywords and why:
            item.add_marker(pytest.mark.skip(reason=why))


def boot(tmp_path_factory: pytest.TempPathFactory, specs: dict[str, dict]) -> dict[str, Sitl]:
    """Start several SITLs at once (each needs ~40 s before GUIDED works) and wait for all."""
    sitls = {name: Sitl(tmp_path_factory.mktemp(f"sitl-{name}"), **spec)
             for name, spec in specs.items()}
    errors: list[BaseException] = []

    def ready(s: Sitl) -> None:
        try:
            s.wait_ready()
        except BaseException as e:  # noqa: BLE001 - reported below, once
            errors.append(e)

    threads = [threading.Thread(target=ready, args=(s,)) for s in sitls.values()]
    for t in threads:
        t.start()
    for t in threads:
        t.join()
    if errors:
        for s in sitls.values():
            s.stop()
        raise errors[0]
    return sitls


@pytest.fixture(scope="session")
def sitls(tmp_path_factory: pytest.TempPathFactory) -> Iterator[dict[str, Sitl]]:
    if sitl_missing():
        pytest.skip(sitl_missing())
    rigs = boot(tmp_path_factory, {"plain": {}, "scripting": {"params": {"SCR_ENABLE": 1}}})
    yield rigs
    for s in rigs.values():
        s.stop()


@pytest.fixture
def sitl(sitls: dict[str, Sitl]) -> Iterator[Sitl]:
    """The plain SITL, stopped, disarmed and in MANUAL before and after each test."""
    s = sitls["plain"]
    settle(s)
    yield s
    settle(s)


def settle(s: Sitl, timeout: float = 20.0) -> None:
    """Wait until the rover is disarmed and nearly still (a previous test's coasting)."""
    from pymavlink import mavutil

    lst = s.listener
    end = time.monotonic() + timeout
    while time.monotonic() < end:
        last = lst.latest()
        speeds = lst.speeds(time.monotonic() - 0.5)
        if last is not None and not last.armed and speeds and max(v for _, v in speeds) < 0.1:
            return
        if last is not None and last.armed:  # a killed bridge left it armed in HOLD: disarm
            with contextlib.closing(mavutil.mavlink_connection(
                    s.url, source_system=255, source_component=190)) as c:
                if c.wait_heartbeat(timeout=5):
                    c.mav.command_long_send(1, 1, mavutil.mavlink.MAV_CMD_COMPONENT_ARM_DISARM,
                                            0, 0, 21196, 0, 0, 0, 0, 0)
                    time.sleep(0.5)
        time.sleep(0.2)
    raise TimeoutError("SITL did not come to rest disarmed between tests")
