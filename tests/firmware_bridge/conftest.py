import pytest

from firmware_bridge.config import config_from_dict
from firmware_bridge.connect import open_vehicle
from sim.devices.mavlink_rover import MavlinkRover
from tests.firmware_bridge.bridge_rig import Rig


@pytest.fixture
def rover():
    """A mock ArduPilot Rover on a free UDP port, driven in real time at 100 Hz."""
    rigs = []

    def make(params=None, **kw):
        rig = Rig(MavlinkRover(("127.0.0.1", 0), params=params), **kw).start()
        rigs.append(rig)
        return rig

    yield make
    for r in rigs:
        r.close()


@pytest.fixture
def bridge():
    """``bridge(link, url, **config)`` -> a connected SafeVehicle, closed after the test."""
    vehicles = []

    def make(link, url, connect=True, **cfg):
        v = open_vehicle(link, url, config_from_dict(cfg))
        if connect:
            v.connect()
        vehicles.append(v)
        return v

    yield make
    for v in vehicles:
        v.close()
