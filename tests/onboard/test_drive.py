"""`onboard drive --profile FILE` on a car: what a user gets wrong gets one clear line.
(The twin's side, through the real buses: tests/sim/test_drive_twin.py.)"""

import json
import subprocess
import sys

PY = sys.executable


def run(*args, timeout=120):
    return subprocess.run([PY, "-m", "onboard", *args], capture_output=True, text=True,
                          timeout=timeout)


def car_profile(tmp_path, bundle, **replace):
    car = tmp_path / "car"
    assert run("init", str(car)).returncode == 0
    route = tmp_path / "route.json"
    route.write_text(json.dumps({"format": "unilcd-routes/1", "routes": [
        {"name": "yard", "waypoints": [[0, 0], [5, 0]], "obstacles": []}]}))
    text = (car / "car.toml").read_text()
    text = text.replace('bundle = "', f'bundle = "{bundle}"  # was "', 1)
    text = text.replace('# route = "route.json"', f'route = "{route}"')
    for old, new in replace.items():
        text = text.replace(old, new)
    (car / "car.toml").write_text(text)
    return car / "car.toml"


def test_a_missing_profile_or_bundle_is_one_clear_line(tmp_path, exported_bundle):
    out = run("drive", "--profile", "/nonexistent/car.toml")
    assert out.returncode == 2 and "not found" in out.stderr and "Traceback" not in out.stderr
    profile = car_profile(tmp_path, exported_bundle)
    out = run("drive", "--profile", str(profile), "--models", "/nonexistent/bundle")
    assert out.returncode == 2 and "does not exist" in out.stderr
    assert len(out.stderr.strip().splitlines()) == 1


def test_a_car_profile_with_absent_devices_gives_one_clear_message(tmp_path, exported_bundle):
    profile = car_profile(tmp_path, exported_bundle, **{'source = "0"': 'source = "7"'})
    out = run("drive", "--profile", str(profile))  # no /dev/video7 here
    assert out.returncode == 2, out.stderr[-2000:]
    assert "camera" in out.stderr and "Traceback" not in out.stderr
    assert len(out.stderr.strip().splitlines()) == 1


def test_a_car_without_a_route_is_told_to_give_one(tmp_path, exported_bundle):
    profile = car_profile(tmp_path, exported_bundle)
    text = profile.read_text()
    profile.write_text("\n".join(ln for ln in text.splitlines() if not ln.startswith("route =")))
    out = run("drive", "--profile", str(profile))
    assert out.returncode == 2 and "control.route is unset" in out.stderr


def test_a_bad_profile_or_override_names_the_field(tmp_path, exported_bundle):
    bad = tmp_path / "car.toml"
    bad.write_text('[control]\nrate_hz = -5\n')
    out = run("drive", "--profile", str(bad), timeout=60)
    assert out.returncode == 2 and "control.rate_hz" in out.stderr
    assert "Traceback" not in out.stderr
    profile = car_profile(tmp_path, exported_bundle)
    out = run("drive", "--profile", str(profile), "--latency", "gauss:1")
    assert out.returncode == 2 and "cloud.latency" in out.stderr and "command line" in out.stderr
    out = run("drive", "--profile", str(profile), "--episodes", "3")
    assert out.returncode == 2 and "apply to the twin" in out.stderr
