"""`onboard drive --twin`: the agent drives `sim serve` through MAVLink and CAN, same code."""

import json
import signal
import subprocess
import sys
import time

import pytest

PY = sys.executable


def sim_run(bundle, router="local"):
    out = subprocess.run([PY, "-m", "sim", "run", "--policy", "agent", "--router", router,
                          "--models", str(bundle), "--density", "low", "--episodes", "1",
                          "--seed", "0", "--cloud-mode", "deadline", "--json"],
                         capture_output=True, text=True, timeout=300)
    assert out.returncode == 0, out.stderr
    return json.loads(out.stdout)


def drive(bundle, tmp_path, vehicle, *extra):
    out = subprocess.run([PY, "-m", "onboard", "drive", "--twin", "--vehicle", vehicle,
                          "--models", str(bundle), "--router", "local", "--density", "low",
                          "--episodes", "1", "--seed", "0", "--out", str(tmp_path / vehicle),
                          "--json", *extra], capture_output=True, text=True, timeout=300)
    assert out.returncode == 0, out.stderr[-3000:]
    return json.loads(out.stdout.strip().splitlines()[-1])


@pytest.mark.parametrize("vehicle", ["mavlink", "can"])
def test_agent_through_the_buses_matches_sim_run(exported_bundle, tmp_path, vehicle):
    reference = sim_run(exported_bundle)
    got = drive(exported_bundle, tmp_path, vehicle)
    ref_ep, ep = reference["episodes"][0], got["episodes"][0]
    assert ep["reason"] == ref_ep["reason"]
    assert abs(ep["steps"] - ref_ep["steps"]) <= 3
    for key in ("RC", "NS", "ENS"):  # the bus quantises commands a little (PWM, float16)
        assert got["summary"][key] == pytest.approx(reference["summary"][key], abs=1.0)
    run = tmp_path / vehicle
    assert (run / "summary.json").is_file() and (run / "trajectories.png").is_file()
    assert (run / "run.mcap").stat().st_size > 1000


def test_sigterm_leaves_a_complete_readable_mcap(exported_bundle, tmp_path):
    from mcap.reader import make_reader

    proc = subprocess.Popen([PY, "-m", "onboard", "drive", "--twin", "--models",
                             str(exported_bundle), "--router", "local", "--density", "high",
                             "--episodes", "5", "--out", str(tmp_path / "run")],
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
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
        topics = {c.topic for c in summary.channels.values()}
        schemas = {s.name for s in summary.schemas.values()}
        assert {"/camera", "/lidar"} <= topics
        assert {"foxglove.CompressedImage", "foxglove.LaserScan"} <= schemas
        assert sum(1 for _ in reader.iter_messages()) == summary.statistics.message_count


@pytest.mark.parametrize("args, message", [
    (["--twin", "--models", "/nonexistent/bundle"], "does not exist"),
    (["--twin", "--router", "cloud"], "needs a cloud server"),
    (["--profile", "/nonexistent/car.toml"], "not found"),
    ([], "give --profile"),
])
def test_bad_setups_give_one_clear_message(exported_bundle, args, message):
    if "--models" not in args and "--twin" in args:
        args = [*args, "--models", str(exported_bundle)]
    out = subprocess.run([PY, "-m", "onboard", "drive", *args], capture_output=True, text=True,
                         timeout=120)
    assert out.returncode == 2
    assert message in out.stderr and "Traceback" not in out.stderr


def test_every_onboard_command_has_help():
    for cmd in ("init", "drive", "bench", "demo"):
        out = subprocess.run([PY, "-m", "onboard", cmd, "--help"], capture_output=True,
                             text=True, timeout=60)
        assert out.returncode == 0 and "usage:" in out.stdout, cmd


def test_unreachable_cloud_server_is_one_warning_and_the_car_drives_locally(exported_bundle,
                                                                            tmp_path):
    got = drive(exported_bundle, tmp_path, "mavlink", "--cloud", "127.0.0.1:1")
    assert got["summary"]["episodes"] == 1  # it drove (router "local" needs no cloud at all)
    out = subprocess.run([PY, "-m", "onboard", "drive", "--twin", "--models",
                          str(exported_bundle), "--router", "cloud", "--cloud", "127.0.0.1:1",
                          "--density", "low", "--episodes", "1", "--out", str(tmp_path / "c"),
                          "--json"], capture_output=True, text=True, timeout=300)
    assert out.returncode == 0, out.stderr[-2000:]
    assert out.stderr.count("is not answering") == 1 and "Traceback" not in out.stderr
    assert json.loads(out.stdout.strip().splitlines()[-1])["summary"]["episodes"] == 1


def test_a_car_profile_with_absent_devices_gives_one_clear_message(exported_bundle, tmp_path):
    car = tmp_path / "car"
    subprocess.run([PY, "-m", "onboard", "init", str(car)], check=True, capture_output=True,
                   timeout=60)
    toml = (car / "car.toml").read_text()
    lines = [f'bundle = "{exported_bundle}"' if ln.strip().startswith("bundle =") else ln
             for ln in toml.splitlines()]
    lines = [ln.replace('source = "0"', 'source = "7"') for ln in lines]  # no /dev/video7 here
    (car / "car.toml").write_text("\n".join(lines) + "\n")
    route = tmp_path / "route.json"
    route.write_text(json.dumps({"format": "unilcd-routes/1", "routes": [
        {"name": "yard", "waypoints": [[0, 0], [5, 0]], "obstacles": []}]}))
    text = (car / "car.toml").read_text()
    text = text.replace('route = "eval"', f'route = "{route}"')
    (car / "car.toml").write_text(text)
    out = subprocess.run([PY, "-m", "onboard", "drive", "--profile", str(car / "car.toml")],
                         capture_output=True, text=True, timeout=120)
    assert out.returncode == 2, out.stderr[-2000:]
    assert "camera" in out.stderr and "Traceback" not in out.stderr
    assert len(out.stderr.strip().splitlines()) == 1


def test_a_bad_profile_names_the_field(tmp_path):
    bad = tmp_path / "car.toml"
    bad.write_text('[control]\nrate_hz = -5\n')
    out = subprocess.run([PY, "-m", "onboard", "drive", "--profile", str(bad)],
                         capture_output=True, text=True, timeout=60)
    assert out.returncode == 2 and "control.rate_hz" in out.stderr
    assert "Traceback" not in out.stderr


def test_the_profile_alone_selects_mavlink_or_can(exported_bundle, tmp_path):
    from onboard.profile import profile_from_dict, render_profile_toml, twin_profile

    results = {}
    for backend in ("mavlink", "can"):
        data = twin_profile(backend).to_dict()
        data["models"]["bundle"] = str(exported_bundle)
        data["router"]["kind"] = "local"
        path = tmp_path / f"{backend}.toml"
        path.write_text(render_profile_toml(profile_from_dict(data)))
        out = subprocess.run([PY, "-m", "onboard", "drive", "--twin", "--profile", str(path),
                              "--density", "low", "--episodes", "1", "--out",
                              str(tmp_path / backend), "--json"],
                             capture_output=True, text=True, timeout=300)
        assert out.returncode == 0, out.stderr[-2000:]
        doc = json.loads(out.stdout.strip().splitlines()[-1])
        assert doc["config"]["vehicle"] == backend
        results[backend] = doc["summary"]
    assert results["mavlink"]["RC"] == pytest.approx(results["can"]["RC"], abs=1.0)
