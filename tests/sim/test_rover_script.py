"""The same failsafe script (tests/sim/rover_script.py) against the mock Rover and, opt-in
(``-m sitl``, ``make test-sitl``), against ArduPilot Rover SITL 4.7: the same mode changes at the
same times, within tolerances (the mode travels in HEARTBEAT, asked for at 10 Hz)."""

from __future__ import annotations

import pytest

from sim.devices.mavlink_rover import DEFAULT_PARAMS, MavlinkRover
from sim.serve import KinematicTwin
from tests.firmware_bridge.bridge_rig import Rig
from tests.sim.rover_script import (
    FAILSAFE_PARAMS,
    ScriptError,
    Timeline,
    _Commander,
    free_tcp_ports,
    run_failsafe_script,
    sitl_dir,
    start_sitl,
)

SITL_PORTS = (5800, 5900)  # SERIAL0/SERIAL1 pairs; instances 20-29 (lead's: 5760-5799, 0-19)
#: where the mock's defaults differ from a stock Rover 4.7 SITL, and why
SITL_DIFFERENCES = {
    "FS_GCS_ENABLE": "the twin enables the GCS failsafe; ArduPilot ships it off",
    "WP_SPEED": "Rover's default is 2 m/s; the SITL's rover.parm sets 5",
    "CRUISE_SPEED": "Rover's default is 2 m/s; the SITL's rover.parm sets 5",
    "CRUISE_THROTTLE": "Rover's default is 50 %; the SITL's rover.parm sets 30",
    **{f"RC{n}_{k}": "the SITL's rover.parm sets 1000-2000 us; Rover's default is 1100-1900"
       for n in (1, 3) for k in ("MIN", "MAX")},
}


def check_failsafe_timeline(tl: Timeline) -> dict[str, float]:
    """What both vehicles must show; -> the times compared between them."""
    assert tl.echoes == FAILSAFE_PARAMS
    driving = [r for r in tl.rows if -1.0 <= r[0] < 0.0]
    assert driving and all(mode == "GUIDED" and armed for _, mode, armed, _ in driving), driving
    assert all(abs(v - 1.0) < 0.2 for v in tl.speeds(-1.0, 0.0)), tl.speeds(-1.0, 0.0)
    # silent: the firmware's timers run, the car keeps its speed until they fire
    assert all(abs(v - 1.0) < 0.2 for v in tl.speeds(0.3, 2.5)), tl.speeds(0.3, 2.5)
    assert tl.modes_after(0.0) == ["GUIDED", "HOLD"], tl.modes_after(0.0)
    hold = tl.first(lambda mode, armed, v: mode == "HOLD")
    # FS_GCS_TIMEOUT 2 + FS_TIMEOUT 1 after the last heartbeat (the mode seen at 10 Hz)
    assert 2.95 <= hold <= 3.5, hold
    assert all(armed for t, _, armed, _ in tl.rows if t >= 0)  # HOLD does not disarm
    # HOLD does not brake: ~1 m/s coasts below 0.2 m/s in ~3.2 s (tau 2 s)
    stopped = tl.first(lambda mode, armed, v: v < 0.2)
    assert stopped is not None and 4.5 <= stopped <= 7.5, stopped
    assert all(v > 0.2 for v in tl.speeds(3.4, 4.4)), tl.speeds(3.4, 4.4)  # still rolling
    said = [t for t, text in tl.texts if text.startswith("target not received last 3secs")]
    assert len(said) <= 1 and all(2.5 <= t <= 3.6 for t in said), tl.texts
    return {"hold": hold, "stopped": stopped}


def run_on_mock() -> Timeline:
    """The script against the mock in real time (the twin's 20 Hz, light enough for a loaded
    machine: a late serve loop slows the twin's clock, and with it the car's coasting)."""
    rover = MavlinkRover(("127.0.0.1", 0))
    rig = Rig(rover, twin=KinematicTwin(period_s=0.05), io_rate_hz=100.0).start()
    host, port = rover.address
    try:
        timeline = run_failsafe_script(f"udpout:{host}:{port}", f"udpout:{host}:{port}",
                                       ready_timeout_s=10.0)
    finally:
        rig.close()
    print(f"mock: {rig.server.overruns} late ticks of {rig.server.ticks}")
    return timeline


def test_the_failsafe_script_on_the_mock():
    times = check_failsafe_timeline(run_on_mock())
    assert times["stopped"] - times["hold"] > 2.0  # coasting, not the twin's 6 m/s/s brake


def test_the_script_names_a_parameter_the_vehicle_lacks():
    rover = MavlinkRover(("127.0.0.1", 0))
    rig = Rig(rover).start()
    host, port = rover.address
    commander = _Commander(f"udpout:{host}:{port}")
    try:
        commander.connect(5.0)
        assert commander.set_param("FS_TIMEOUT", 1.0) == 1.0
        with pytest.raises(ScriptError, match="no PARAM_VALUE echo for GUID_TIMEOUT"):
            commander.set_param("GUID_TIMEOUT", 1.0, tries=1)
    finally:
        commander.close()
        rig.close()


# -- ArduPilot Rover SITL (opt-in) ----------------------------------------------------------

@pytest.fixture(scope="module")
def sitl(request):
    """One SITL for this module, on its own ports and instance; stopped afterwards."""
    if "sitl" not in (request.config.getoption("markexpr") or ""):
        pytest.skip("SITL tests are opt-in: run with -m sitl (make test-sitl)")
    directory = sitl_dir()
    if directory is None:
        pytest.skip("ArduPilot Rover SITL not found at ../shared/peers/ardupilot-sitl (or "
                    "$UNILCD_SITL_DIR): it needs ardurover and start-sitl.sh")
    port = free_tcp_ports(2, *SITL_PORTS)[0]
    s = start_sitl(directory, port, instance=20 + (port - SITL_PORTS[0]) // 2 % 10)
    yield s
    s.stop()


@pytest.mark.sitl
def test_the_mocks_parameters_exist_on_rover_sitl_with_its_defaults(sitl):
    commander = _Commander(f"tcp:127.0.0.1:{sitl.port}")
    try:
        commander.connect(30.0)
        got = {}
        for name in DEFAULT_PARAMS:
            commander.conn.mav.param_request_read_send(1, 1, name.encode(), -1)
            pv = commander.pump(2.0, lambda m, n=name: m.get_type() == "PARAM_VALUE"
                                and m.param_id == n)
            got[name] = None if pv is None else pv.param_value
        commander.conn.mav.param_request_read_send(1, 1, b"GUID_TIMEOUT", -1)
        assert commander.pump(2.0, lambda m: m.get_type() == "PARAM_VALUE"
                              and m.param_id == "GUID_TIMEOUT") is None  # Copter's
    finally:
        commander.close()
    missing = [n for n, v in got.items() if v is None]
    assert not missing, f"the mock has parameters Rover 4.7 does not: {missing}"
    differ = {n: (DEFAULT_PARAMS[n], v) for n, v in got.items()
              if n not in SITL_DIFFERENCES and v != pytest.approx(DEFAULT_PARAMS[n])}
    assert not differ, f"mock default != SITL: {differ}"


@pytest.mark.sitl
def test_the_failsafe_script_on_sitl_matches_the_mock(sitl):
    real = run_failsafe_script(f"tcp:127.0.0.1:{sitl.port}", f"tcp:127.0.0.1:{sitl.listen_port}",
                               ready_timeout_s=120.0, log=print)
    real_times = check_failsafe_timeline(real)
    mock_times = check_failsafe_timeline(run_on_mock())
    print(f"SITL {real_times}, mock {mock_times}")
    for key in ("hold", "stopped"):
        assert abs(real_times[key] - mock_times[key]) < 0.6, (key, real_times, mock_times)
