"""The loop's ports and vehicle are declared protocols that every implementation meets, so the
loop calls ``limited`` and ``wait_sent`` instead of probing for them."""

from __future__ import annotations

import re
from pathlib import Path

import pytest

from firmware_bridge.safety import SafeVehicle
from onboard.loop.control import CarPorts, DirectVehicle, LoopVehicle, Ports
from onboard.twin.ports import TwinPorts
from sim.world_ports import CommandSink, WorldPorts

ROOT = Path(__file__).resolve().parents[2]


@pytest.mark.parametrize("cls", [SafeVehicle, CommandSink, DirectVehicle])
def test_every_loop_vehicle_meets_the_protocol(cls):
    assert issubclass(cls, LoopVehicle)


@pytest.mark.parametrize("cls", [CarPorts, TwinPorts, WorldPorts])
def test_every_port_set_meets_the_protocol(cls):
    assert issubclass(cls, Ports)


def test_a_vehicle_without_the_bridge_calls_is_not_one():
    class CommandOnly:
        def command(self, steering_rad, speed_mps): ...

    assert not issubclass(CommandOnly, LoopVehicle)


def test_a_direct_vehicle_passes_commands_through_and_has_nothing_to_send():
    sink = CommandSink()
    sp = sink.limited(0.2, 1.1)
    assert (sp.steering_rad, sp.speed_mps) == (0.2, 1.1) and sink.wait_sent(0.0)


def test_nothing_probes_the_vehicle_for_its_methods():
    probe = re.compile(r"(getattr|hasattr)\([^)]*vehicle[^)]*\)")
    found = [f"{p.relative_to(ROOT)}:{i}" for pkg in ("onboard", "sim", "offboard")
             for p in (ROOT / pkg).rglob("*.py")
             for i, line in enumerate(p.read_text().splitlines(), 1) if probe.search(line)]
    assert not found, found
