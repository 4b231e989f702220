"""`onboard drive --profile twin.toml` against `sim serve`: the car's own loop drives the twin
through its real buses, and matches `sim run` in lockstep."""

from __future__ import annotations

import json
import signal
import subprocess
import sys
import time

import pytest

from sim.demo import Processes, start_twin, write_twin_profile

PY = sys.executable


@pytest.fixture
def twin(tmp_path, exported_bundle):
    """start(vehicle, density) -> a twin profile pointing at a freshly started `sim serve`."""
    procs = Processes()

    def start(vehicle: str = "mavlink", density: str = "low", cloud: str = "127.0.0.1:1"):
        bus, link = start_twin(procs, vehicle, "eval", density)
        return write_twin_profile(tmp_path / f"{vehicle}-{density}.toml", vehicle, bus, link,
                                  str(exported_bundle), cloud)

    yield start
    procs.stop_all()


def drive(profile, out, *extra, timeout=300):
    r = subprocess.run([PY, "-m", "onboard", "drive", "--profile", str(profile), "--out",
                        str(out), "--json", *extra], capture_output=True, text=True,
                       timeout=timeout)
    assert r.returncode == 0, r.stderr[-3000:]
    return json.loads(r.stdout.strip().splitlines()[-1]), r.stderr


def sim_run(bundle, router="local", density="low", episodes=1):
    r = subprocess.run([PY, "-m", "sim", "run", "--policy", "agent", "--router", router,
                        "--models", str(bundle), "--density", density, "--episodes",
                        str(episodes), "--seed", "0", "--cloud-mode", "deadline", "--json"],
                       capture_output=True, text=True, timeout=300)
    assert r.returncode == 0, r.stderr
    return json.loads(r.stdout)


@pytest.mark.parametrize("vehicle", ["mavlink", "can"])
def test_the_cars_loop_through_the_buses_matches_sim_run(twin, exported_bundle, tmp_path,
                                                          vehicle):
    reference = sim_run(exported_bundle, episodes=2)
    got, _ = drive(twin(vehicle), tmp_path / vehicle, "--router", "local", "--episodes", "2")
    assert [e["reason"] for e in got["episodes"]] == [e["reason"] for e in
                                                      reference["episodes"]]
    for ep, ref in zip(got["episodes"], reference["episodes"], strict=True):
        assert ep["NS"] == pytest.approx(ref["NS"], abs=0.5), (ep, ref)
        assert abs(ep["steps"] - ref["steps"]) <= max(2, 0.01 * ref["steps"]), (ep, ref)
    assert got["summary"]["barrier_timeouts"] == 0
    assert got["summary"]["timing"] == "lockstep" and got["config"]["vehicle"] == (
        "mavlink" if vehicle == "mavlink" else "can")
    run = tmp_path / vehicle
    assert (run / "summary.json").is_file() and (run / "trajectories.json").is_file()
    assert (run / "run.mcap").stat().st_size > 1000


def mcap_fields(path) -> dict[str, set[str]]:
    """Topic -> the fields of its messages (events excluded: they depend on what happened)."""
    from mcap.reader import make_reader

    out: dict[str, set[str]] = {}
    with open(path, "rb") as f:
        for _, channel, message in make_reader(f).iter_messages():
            if not channel.topic.startswith("/events/"):
                out.setdefault(channel.topic, set()).update(json.loads(message.data))
    return out


def car_run_mcap(bundle, path):
    """A car run: the car's ports (camera and LiDAR drivers stand-ins, the bridge's telemetry
    from a real-time mock Rover) through the same ControlLoop, on the wall clock."""
    import threading

    import numpy as np

    from firmware_bridge.config import BridgeConfig
    from firmware_bridge.connect import open_vehicle
    from onboard.bundle import load_bundle
    from onboard.loop.agent import Agent
    from onboard.loop.control import CarPorts, ControlLoop, run_loop
    from onboard.loop.route import Polyline, RouteTracker
    from onboard.loop.routers import LocalRouter
    from onboard.loop.safety import SafetySupervisor
    from onboard.telemetry import Recorder
    from onboard.types import Image, LaserScan
    from sim.devices.mavlink_rover import MavlinkRover
    from sim.serve import KinematicTwin, Server

    class Driver:  # what Camera / X2Lidar give the loop: the newest stamped value
        def __init__(self, make):
            self.make = make

        def read(self):
            return self.make(time.monotonic())

        def close(self):
            pass

    rover = MavlinkRover("127.0.0.1:0")
    server, stop = Server(KinematicTwin(), rover), threading.Event()
    threading.Thread(target=server.run, args=(stop,), daemon=True).start()
    host, port = rover.address
    vehicle = open_vehicle(config=BridgeConfig().with_url("mavlink", f"udpout:{host}:{port}"))
    vehicle.connect()
    vehicle.arm()
    noise = np.random.default_rng(0)  # a real camera's frames never repeat byte for byte
    ports = CarPorts(Driver(lambda t: Image(t, noise.integers(0, 4, (96, 96, 3), np.uint8))),
                     Driver(lambda t: LaserScan(t, -np.pi, 2 * np.pi / 360, 0.1, 8.0,
                                                np.full(360, 5.0, np.float32))),
                     vehicle, RouteTracker(Polyline(np.array([[0.0, 0.0], [30.0, 0.0]]))))
    recorder = Recorder(path)
    loop = ControlLoop(Agent(load_bundle(bundle), LocalRouter(), supervisor=SafetySupervisor()),
                       ports, vehicle, recorder=recorder)
    try:
        run_loop(loop, 20, seconds=2.0)
    finally:
        recorder.close()
        vehicle.close()
        stop.set()
        rover.close()
    assert loop.counts["ticks"] > 20 and loop.book.n_local > 10, loop.counts


def test_the_twin_run_records_the_topics_and_fields_of_a_car_run(twin, tmp_path,
                                                                 exported_bundle):
    drive(twin(), tmp_path / "twin", "--router", "local", "--episodes", "1")
    car_run_mcap(exported_bundle, tmp_path / "car.mcap")
    twin_fields, car_fields = mcap_fields(tmp_path / "twin" / "run.mcap"), mcap_fields(
        tmp_path / "car.mcap")
    assert set(twin_fields) == set(car_fields), (sorted(twin_fields), sorted(car_fields))
    for topic in car_fields:
        assert twin_fields[topic] == car_fields[topic], topic
    assert {"/camera", "/lidar", "/pose", "/agent/decision", "/agent/timing_ms"} <= set(car_fields)


def test_sigterm_leaves_a_complete_readable_mcap(twin, tmp_path):
    from mcap.reader import make_reader

    profile = twin(density="high")
    proc = subprocess.Popen([PY, "-m", "onboard", "drive", "--profile", str(profile),
                             "--router", "local", "--episodes", "5", "--out",
                             str(tmp_path / "run")], stdout=subprocess.PIPE,
                            stderr=subprocess.PIPE, text=True)
    mcap = tmp_path / "run" / "run.mcap"
    deadline = time.monotonic() + 120
    while time.monotonic() < deadline and not (mcap.exists() and mcap.stat().st_size > 50_000):
        time.sleep(0.2)
    proc.send_signal(signal.SIGTERM)
    proc.wait(timeout=60)
    with open(mcap, "rb") as f:
        reader = make_reader(f)
        summary = reader.get_summary()
        assert summary is not None and summary.statistics.message_count > 10
        assert {"/camera", "/lidar"} <= {c.topic for c in summary.channels.values()}
        assert sum(1 for _ in reader.iter_messages()) == summary.statistics.message_count
    assert json.loads((tmp_path / "run" / "summary.json").read_text())["episodes"]


def test_an_unreachable_cloud_server_is_one_warning_and_the_car_drives_locally(twin, tmp_path):
    got, err = drive(twin(), tmp_path / "c", "--router", "cloud", "--episodes", "1")
    assert err.count("is not answering") == 1 and "Traceback" not in err
    assert got["summary"]["episodes"] == 1 and got["summary"]["cloud_fraction"] == 1.0
    assert got["loop"]["ticks"]["fallback"] > 0  # every cloud request fell back to local


def test_no_twin_at_the_profiles_address_is_one_clear_line(tmp_path, exported_bundle):
    profile = write_twin_profile(tmp_path / "t.toml", "mavlink", "udpout:127.0.0.1:9",
                                 "127.0.0.1:9", str(exported_bundle), "127.0.0.1:1")
    r = subprocess.run([PY, "-m", "onboard", "drive", "--profile", str(profile)],
                       capture_output=True, text=True, timeout=60)
    assert r.returncode == 2 and "Traceback" not in r.stderr
    assert "cannot reach the twin's sensor link at 127.0.0.1:9" in r.stderr


def test_scripted_teleop_drives_the_twin_over_the_bus_and_records_it(twin, tmp_path):
    """`--teleop scripted`: the twin's expert drives through the real MAVLink bus for the
    asked minutes of twin time; /teleop holds its commands, the supervisor stays on."""
    from mcap.reader import make_reader

    got, _ = drive(twin(), tmp_path / "run", "--teleop", "scripted", "--minutes", "0.1")
    assert got["teleop"] == {"source": "scripted", "driven_s": 6.0}
    assert got["loop"]["ticks"]["ticks"] == 120 and got["loop"]["ticks"]["errors"] == 0
    assert got["config"]["router"] == "local"  # no router, no cloud while a person drives
    tele, decided = [], []
    with open(tmp_path / "run" / "run.mcap", "rb") as f:
        for _, ch, msg in make_reader(f).iter_messages(topics=["/teleop", "/agent/decision"]):
            (tele if ch.topic == "/teleop" else decided).append(json.loads(msg.data))
    assert len(tele) == len(decided) == 120
    assert {t["source"] for t in tele} == {"scripted"} and not any(t["lost"] for t in tele)
    assert {d["source"] for d in decided} == {"teleop"}
    assert max(t["speed_mps"] for t in tele) > 0.5  # the expert drove
    assert got["summary"]["RC"] > 0


def test_scripted_teleop_needs_the_twin(tmp_path, exported_bundle):
    r = subprocess.run([PY, "-m", "onboard", "init", str(tmp_path / "car")], capture_output=True,
                       text=True)
    assert r.returncode == 0
    r = subprocess.run([PY, "-m", "onboard", "drive", "--profile", str(tmp_path / "car" /
                        "car.toml"), "--teleop", "scripted"], capture_output=True, text=True,
                       timeout=120)
    assert r.returncode == 2 and "needs a twin profile" in r.stderr
    assert len(r.stderr.strip().splitlines()) == 1
