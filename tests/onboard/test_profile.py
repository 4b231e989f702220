"""The car profile: round trip, one clear line per validation error, paths, the init command."""

from __future__ import annotations

import os
import subprocess
import sys
from pathlib import Path

import pytest

from firmware_bridge.config import BridgeConfig
from onboard.profile import (
    ProfileError,
    default_profile,
    load_profile,
    profile_from_dict,
    render_profile_toml,
    twin_profile,
)
from onboard.profile.schema import SHIPPED_BUNDLE

if sys.version_info >= (3, 11):
    import tomllib
else:  # pragma: no cover
    import tomli as tomllib

ROOT = Path(__file__).resolve().parents[2]


def write(tmp_path: Path, text: str) -> Path:
    path = tmp_path / "car.toml"
    path.write_text(text)
    return path


def problems(tmp_path: Path, text: str) -> list[str]:
    with pytest.raises(ProfileError) as e:
        load_profile(write(tmp_path, text))
    assert str(e.value) == "\n".join(e.value.problems)
    return e.value.problems


# -- round trip -----------------------------------------------------------------------------

@pytest.mark.parametrize("make", [lambda: default_profile("mavlink"), lambda: default_profile("can"),
                                  lambda: twin_profile("can")])
def test_render_round_trips(tmp_path, make):
    profile = make()
    path = write(tmp_path, render_profile_toml(profile))
    assert load_profile(path) == profile


def test_round_trip_of_a_customised_profile_relative_to_its_folder(tmp_path):
    (tmp_path / "net").mkdir()
    (tmp_path / "net" / "rtt.txt").write_text("0.05\n0.07\n")
    path = write(tmp_path, """
[vehicle]
backend = "can"
url = "can:socketcan:can1"
watchdog_s = 0.2
[vehicle.limits]
speed_max_mps = 1.0
[vehicle.vesc]
erpm_per_mps = 5000.0
[camera]
source = "clips/drive.avi"
distortion = [-0.3, 0.1, 0.0, 0.0, 0.01]
[camera.intrinsics]
fx = 500.0
fy = 510.0
cx = 320.0
cy = 240.0
[lidar]
source = "socket://127.0.0.1:9000"
[car.lidar_mount]
yaw = 3.14159
[cloud]
token_file = "secrets/token"
latency = "trace:net/rtt.txt"
[router]
kind = "onnx"
onnx = "router.onnx"
[control]
route = "routes/lab.json"
""")
    profile = load_profile(path)
    assert profile.vehicle.url == "can:socketcan:can1"
    assert profile.camera.intrinsics.fx == 500.0
    text = render_profile_toml(profile, relative_to=tmp_path)
    assert 'source = "clips/drive.avi"' in text and 'onnx = "router.onnx"' in text
    again = load_profile(write(tmp_path, text))
    assert again == profile
    # and written absolute, from anywhere
    other = tmp_path / "elsewhere"
    other.mkdir()
    (other / "car.toml").write_text(render_profile_toml(profile))
    assert load_profile(other / "car.toml") == profile


def test_to_dict_round_trips_and_is_json():
    import json

    p = default_profile("can")
    data = json.loads(json.dumps(p.to_dict()))
    assert data["vehicle"]["backend"] == "can" and "link" not in data["vehicle"]
    assert profile_from_dict(data) == p


def test_every_field_has_a_comment_and_all_sections_are_there():
    text = render_profile_toml(default_profile())
    lines = text.splitlines()
    keys = 0
    for i, line in enumerate(lines):
        if line and not line.startswith("#") and not line.startswith("["):
            keys += 1
            assert lines[i - 1].startswith("# "), f"no comment above {line!r}"
    assert keys > 80
    doc = tomllib.loads(text)
    assert set(doc) == {"vehicle", "car", "camera", "lidar", "odometry", "twin", "cloud",
                        "energy", "models", "router", "control", "safety", "telemetry"}
    assert "url" not in doc["vehicle"]["mavlink"]  # one URL per car: vehicle.url
    assert "# [camera.intrinsics]" in text and "# token_file = " in text


def test_defaults_match_the_brief():
    p = default_profile()
    assert (p.vehicle.backend, p.vehicle.url) == ("mavlink", "/dev/ttyACM0,115200")
    assert default_profile("can").vehicle.url == "can:socketcan:can0"
    assert (p.camera.source, p.camera.stale_after_s, p.camera.intrinsics) == ("0", 0.25, None)
    assert (p.lidar.source, p.lidar.baudrate, p.lidar.beams) == ("/dev/ttyUSB0", 115200, 360)
    assert (p.lidar.range_min_m, p.lidar.range_max_m, p.lidar.stale_after_s) == (0.1, 8.0, 0.5)
    assert (p.odometry.source, p.odometry.stale_after_s) == ("vehicle", 0.25)
    c = p.cloud
    assert (c.address, c.deadline_ms, c.mode, c.payload, c.latency) == (
        "127.0.0.1:8001", 150.0, "deadline", "fp16", "none")
    assert (p.energy.local_J, p.energy.cloud_J, p.energy.per_byte_J) == (0.15, 1.5, 6.94e-5)
    assert p.energy.idle_W == 3.0 and p.control.route is None
    assert (p.car.wheelbase_m, p.car.lidar_mount.x, p.car.camera_mount.pitch) == (0.325, 0.265,
                                                                                  0.12)
    assert p.energy.model().step_J(cloud=False) == 0.15
    assert p.models.bundle == SHIPPED_BUNDLE and p.models.providers == ("tensorrt", "cuda", "cpu")
    assert (p.router.period, p.router.lidar_threshold_m, p.router.history) == (5, 2.0, 4)
    assert (p.control.rate_hz, p.safety.ttc_brake_s, p.safety.ttc_slow_s) == (20.0, 0.8, 1.5)
    assert (p.safety.min_clearance_m, p.safety.corridor_half_width_m) == (0.35, 0.25)
    assert (p.telemetry.image_every, p.telemetry.jpeg_quality) == (1, 80)
    assert not p.is_twin


def test_twin_profile_and_bridge_config():
    p = twin_profile("mavlink", url="udpout:127.0.0.1:14560")
    assert p.is_twin and p.odometry.source == "twin" and p.twin.lockstep
    assert p.vehicle.limits.accel_mps2 >= 100  # lockstep: the twin models the actuators
    bridge = p.vehicle.bridge_config()
    assert type(bridge) is BridgeConfig
    assert (bridge.link, bridge.mavlink.url) == ("mavlink", "udpout:127.0.0.1:14560")
    can = twin_profile("can").vehicle.bridge_config()
    assert (can.link, can.vesc.url) == ("can", "can:virtual:vesc0")
    with pytest.raises(ProfileError, match="unknown vehicle backend 'bus'"):
        twin_profile("bus")


# -- validation errors ----------------------------------------------------------------------

@pytest.mark.parametrize("text, expected", [
    ('[lidar]\nbeams = 3\n', "lidar.beams = 3: should be greater than or equal to 8"),
    ('[lidar]\nbeam = 360\n', "lidar.beam: unknown key; did you mean 'beams'?"),
    ('[camra]\nsource = "0"\n', "camra: unknown key; did you mean 'camera'?"),
    ('[vehicle]\nbackend = "serial"\n', "vehicle.backend = 'serial': should be 'mavlink' or 'can'"),
    ('[vehicle]\nlink = "can"\n', "vehicle.link: unknown key"),
    ('[vehicle.limits]\nspeed_max_mps = -1\n', "vehicle.limits.speed_max_mps = -1: should be "
                                               "greater than 0"),
    ('[vehicle]\nwatchdog_s = 1.5\n', "vehicle: mavlink.rc_override_time_s (0.5) must exceed "
                                      "watchdog_s (1.5)"),
    ('[vehicle.mavlink]\nurl = "udpout:1.2.3.4:5"\n', "vehicle: vehicle.mavlink.url is not used"),
    ('[vehicle]\nurl = "ttyACM0"\n', "vehicle: vehicle.url 'ttyACM0' is not a MAVLink URL"),
    ('[vehicle.mavlink.rc_steering]\nmin = 1600\n', "vehicle.mavlink.rc_steering: need min < "
                                                    "trim < max"),
    ('[camera]\nwidth = "wide"\n', "camera.width = 'wide': should be a valid integer"),
    ('[camera]\ndistortion = [0.1, 0.2]\n', "camera.distortion: OpenCV takes 4, 5, 8, 12 or 14 "
                                            "distortion coefficients, got 2"),
    ('[camera]\ndistortion = [0.1, 0.2, 0.0, 0.0]\n', "camera: camera.distortion needs "
                                                      "camera.intrinsics"),
    ('[lidar]\nrange_min_m = 9.0\n', "lidar: need lidar.range_min_m < lidar.range_max_m"),
    ('[cloud]\naddress = "localhost"\n', "cloud.address: 'localhost' is not HOST:PORT"),
    ('[cloud]\nmode = "async"\n', "cloud.mode = 'async': should be 'deadline' or 'blocking'"),
    ('[cloud]\naddress = "10.0.0.5:8001"\ntoken_file = "t"\n', "cloud: cloud.token_file would "
                                                             "send the token to 10.0.0.5:8001 in "
                                                             "the clear"),
    ('[camera]\nsource = "twin"\n', "camera from the twin but not lidar, odometry"),
    ('[router]\nonnx = "r.onnx"\n', "router.onnx is set but router.kind is 'local'"),
    ('[control]\nroute = "eval"\n', "control.route 'eval' names a twin route: a car needs a "
                                     "route file"),
    ('[car]\nwheelbase_m = 0\n', "car.wheelbase_m = 0: should be greater than 0"),
    ('[cloud]\npayload = "int8"\n', "cloud.payload = 'int8': should be 'fp16' or 'fp32'"),
    ('[cloud]\nlatency = "gauss:1"\n', "cloud.latency: unknown latency profile kind 'gauss'"),
    ('[cloud]\nlatency = "trace:missing.txt"\n', "cloud.latency: cannot read latency trace "),
    ('[models]\nproviders = ["cuda", "rocm"]\n', "models.providers.1 = 'rocm': should be "
                                                 "'tensorrt', 'cuda' or 'cpu'"),
    ('[models]\nproviders = ["cpu", "cpu"]\n', "models.providers: providers listed twice in "
                                               "['cpu', 'cpu']"),
    ('[models]\nproviders = []\n', "models.providers = []: should have at least 1 item"),
    ('[router]\nkind = "random"\n', "router.kind = 'random': should be 'local', 'cloud', "
                                    "'periodic', 'lidar' or 'onnx'"),
    ('[router]\nperiod = 0\n', "router.period = 0: should be greater than or equal to 1"),
    ('[safety]\nttc_brake_s = 2.0\n', "safety: need safety.ttc_brake_s < safety.ttc_slow_s"),
    ('[telemetry]\njpeg_quality = 101\n', "telemetry.jpeg_quality = 101: should be less than or "
                                          "equal to 100"),
    ('[control]\nrate_hz = 0\n', "control.rate_hz = 0: should be greater than 0"),
    ('lidar = 5\n', "lidar = 5: should be a valid dictionary or instance of LidarConfig"),
])
def test_each_error_is_one_line_naming_file_and_field(tmp_path, text, expected):
    found = problems(tmp_path, text)
    assert len(found) == 1, found
    line = found[0]
    assert "\n" not in line
    assert line.startswith(f"{tmp_path / 'car.toml'}: ")
    assert expected in line, line


def test_several_errors_give_one_line_each(tmp_path):
    found = problems(tmp_path, '[lidar]\nbeams = 3\n[router]\nperiod = 0\n[cloud]\nmod = "x"\n')
    assert len(found) == 3
    assert any("cloud.mod: unknown key; did you mean 'mode'?" in p for p in found)


def test_missing_required_fields_one_line_each(tmp_path):
    found = problems(tmp_path, "[camera.intrinsics]\nfx = 500.0\n")
    assert [p.split(": ", 1)[1] for p in found] == [
        f"camera.intrinsics.{k}: required; add it" for k in ("fy", "cx", "cy")]


def test_unknown_key_without_a_close_match_lists_the_known_ones(tmp_path):
    (line,) = problems(tmp_path, '[odometry]\nzzz = 1\n')
    assert "odometry.zzz: unknown key; known keys here: source, stale_after_s" in line


def test_file_level_errors(tmp_path):
    with pytest.raises(ProfileError, match=r"not found; create one with: python -m onboard init"):
        load_profile(tmp_path / "nope.toml")
    with pytest.raises(ProfileError, match=r"car.toml: not valid TOML: .*line 2"):
        load_profile(write(tmp_path, "[camera]\nsource = \n"))
    assert isinstance(ProfileError("x"), ValueError)


def test_integer_camera_source_is_a_device_index(tmp_path):
    p = load_profile(write(tmp_path, "[camera]\nsource = 2\n"))
    assert p.camera.source == "2" and p.camera.kind == "device"


# -- paths ----------------------------------------------------------------------------------

def test_relative_paths_resolve_against_the_profile_folder(tmp_path, monkeypatch):
    car = tmp_path / "cars" / "red"
    car.mkdir(parents=True)
    monkeypatch.chdir(tmp_path)
    path = car / "car.toml"
    path.write_text("""
[camera]
source = "clips/a.avi"
[lidar]
source = "./x2.pty"
[cloud]
token_file = "token"
tls_ca = "/etc/ssl/ca.pem"
[models]
bundle = "../../models/mine"
[router]
kind = "onnx"
onnx = "router.onnx"
[control]
route = "lab.json"
""")
    p = load_profile(Path("cars/red/car.toml"))
    assert p.path == path
    assert p.camera.source == str(car / "clips" / "a.avi") and p.camera.kind == "file"
    assert p.lidar.source == str(car / "x2.pty")
    assert p.cloud.token_file == car / "token"
    assert p.cloud.tls_ca == Path("/etc/ssl/ca.pem")
    assert p.models.bundle == tmp_path / "models" / "mine"
    assert p.router.onnx == car / "router.onnx"
    assert p.control.route == str(car / "lab.json")
    assert p.telemetry.dir == car / "runs"  # a default is relative to the profile too
    assert load_profile(car) == p  # a folder means its car.toml


def test_non_paths_are_left_alone(tmp_path):
    p = load_profile(write(tmp_path, """
[camera]
source = "nvarguscamerasrc ! video/x-raw(memory:NVMM),width=1280 ! nvvidconv ! appsink drop=1"
[lidar]
source = "/dev/ttyUSB1"
"""))
    assert p.camera.kind == "pipeline" and p.camera.source.startswith("nvarguscamerasrc !")
    assert p.lidar.source == "/dev/ttyUSB1"


def test_trace_latency_path_resolves_against_the_profile(tmp_path):
    (tmp_path / "rtt.txt").write_text("0.1\n")
    p = load_profile(write(tmp_path, '[cloud]\nlatency = "trace:rtt.txt,unit=s"\n'))
    assert p.cloud.latency == f"trace:{tmp_path / 'rtt.txt'},unit=s"


def test_profile_from_dict_without_a_file_uses_cwd(tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)
    p = profile_from_dict({"telemetry": {"dir": "out"}})
    assert p.telemetry.dir == tmp_path / "out" and p.path is None


# -- python -m onboard init -----------------------------------------------------------------

def run_onboard(*args: str, cwd: Path) -> subprocess.CompletedProcess:
    env = {**os.environ, "PYTHONPATH": str(ROOT)}
    return subprocess.run([sys.executable, "-m", "onboard", *args], cwd=cwd, env=env,
                          capture_output=True, text=True, timeout=60)


def test_init_help(tmp_path):
    r = run_onboard("init", "--help", cwd=tmp_path)
    assert r.returncode == 0
    assert "DIR" in r.stdout and "--vehicle" in r.stdout and "--force" in r.stdout


def test_init_writes_refuses_and_forces(tmp_path):
    r = run_onboard("init", "cars/blue", "--vehicle", "can", cwd=tmp_path)
    assert r.returncode == 0, r.stderr
    path = tmp_path / "cars" / "blue" / "car.toml"
    assert f"wrote {Path('cars/blue/car.toml')}" in r.stdout and "[camera]" in r.stdout
    profile = load_profile(path)
    assert profile == default_profile("can", base_dir=path.parent)
    assert 'dir = "runs"' in path.read_text()

    path.write_text(path.read_text() + "\n# my edits\n")
    r = run_onboard("init", "cars/blue", cwd=tmp_path)
    assert r.returncode == 2
    assert r.stderr.strip().count("\n") == 0  # one line
    assert "already exists" in r.stderr and "--force" in r.stderr
    assert "# my edits" in path.read_text()

    r = run_onboard("init", "cars/blue", "--force", "--json", cwd=tmp_path)
    assert r.returncode == 0, r.stderr
    assert '"vehicle": "mavlink"' in r.stdout
    assert "# my edits" not in path.read_text()
    assert load_profile(path).vehicle.backend == "mavlink"


def test_a_lockstep_twin_profile_with_wall_clock_slew_limits_is_refused(tmp_path):
    text = render_profile_toml(twin_profile()).replace("accel_mps2 = 100.0", "accel_mps2 = 2.5")
    (line,) = problems(tmp_path, text)
    assert "slew rates act on the wall clock" in line
    realtime = twin_profile(lockstep=False)
    assert realtime.vehicle.limits.accel_mps2 == 2.5  # on the wall clock they apply


def test_twin_route_names_and_car_route_files(tmp_path):
    twin = render_profile_toml(twin_profile()) + ""
    p = load_profile(write(tmp_path, twin.replace('# route = "route.json"', 'route = "loop"')))
    assert p.control.route == "loop"
    (line,) = problems(tmp_path, twin.replace('# route = "route.json"', 'route = "a/r.json"'))
    assert "is a file: the twin drives its own routes" in line


def test_overrides_are_validated_with_the_profile(tmp_path):
    from onboard.profile import with_overrides

    p = load_profile(write(tmp_path, render_profile_toml(twin_profile())))
    q = with_overrides(p, {"router.kind": "periodic", "twin.link": "127.0.0.1:9"})
    assert (q.router.kind, q.twin.link, q.path) == ("periodic", "127.0.0.1:9", p.path)
    with pytest.raises(ProfileError, match=r"with router.kind from the command line.*"
                                           r"router.kind = 'magic'"):
        with_overrides(p, {"router.kind": "magic"})


def test_init_twin_writes_a_twin_profile(tmp_path):
    r = run_onboard("init", "twin", "--twin", "--vehicle", "can", cwd=tmp_path)
    assert r.returncode == 0, r.stderr
    p = load_profile(tmp_path / "twin")
    assert p.is_twin and p.vehicle.backend == "can" and p.twin.lockstep
    assert "python -m sim serve --vehicle vesc" in r.stdout
