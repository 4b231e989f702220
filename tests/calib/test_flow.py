"""A new car, in the order docs/calibration.md gives: ``onboard init``, then the four
calibrations; the profile they leave loads, holds every measured value, and its comments and
untouched sections are as init wrote them."""

from __future__ import annotations

import shutil
import subprocess
import sys

import pytest

from calib.cli import COMMANDS
from onboard.cloud.netem import parse_latency
from onboard.profile import load_profile
from tests.calib import synthetic as syn
from tests.calib.conftest import ROOT, one_line_error, run_cli
from tests.calib.test_actuators import record_drive


def test_init_then_the_four_calibrations(tmp_path, cloud_server, capsys):
    from onboard.profile import init_profile

    profile = init_profile(tmp_path / "red", "can")
    text0 = profile.read_text()
    views = syn.write_views(tmp_path / "views", poses=syn.poses()[:6], blank=0)
    log = tmp_path / "drive.mcap"
    record_drive(log, load_profile(profile).vehicle.bridge_config())

    code, cam, _ = run_cli(capsys, "camera", "--images", views, "--board", "9x6",
                           "--square-mm", 25, "--profile", profile, "--json")
    assert code == 0
    code, act, _ = run_cli(capsys, "actuators", "--profile", profile, "--log", log,
                           "--settle", 0.5, "--json")
    assert code == 0
    code, net, _ = run_cli(capsys, "network", "--address", cloud_server, "--seconds", 0.5,
                           "--rate", 30, "--out", tmp_path / "red" / "rtt.txt", "--model",
                           "trace", "--profile", profile, "--set-latency", "--json")
    assert code == 0
    code, energy, _ = run_cli(capsys, "energy", "--profile", profile, "--power-source",
                              "constant", "--watts", 12, "--seconds", 0.2, "--address",
                              cloud_server, "--json")
    assert code == 0

    p = load_profile(profile)
    assert p.camera.intrinsics.fx == pytest.approx(cam["fx"])
    assert p.vehicle.vesc.erpm_per_mps == act["vehicle"]["vesc"]["erpm_per_mps"]
    assert p.vehicle.limits.accel_mps2 == act["vehicle"]["limits"]["accel_mps2"]
    assert p.cloud.latency.endswith("rtt.txt")  # relative to the car's folder, as written
    assert 'latency = "trace:rtt.txt"' in profile.read_text()
    assert len(parse_latency(p.cloud.latency).base.samples) == net["samples"] == 15
    assert p.energy.local_J == pytest.approx(energy["local_J"])
    # the car folder moves as a whole: the trace goes with it
    moved = shutil.copytree(tmp_path / "red", tmp_path / "blue")
    assert str(moved) in load_profile(moved).cloud.latency
    # four backups; the comment lines init wrote are all still there
    assert len(list((tmp_path / "red").glob("car.toml.*.bak"))) == 4
    comments = [line for line in text0.splitlines() if line.startswith("#")
                and not line.startswith(("# [", "# fx", "# fy", "# cx", "# cy", "# width",
                                         "# height", "# distortion"))]
    now = profile.read_text().splitlines()
    missing = [c for c in comments if c not in now and not c.endswith("uncomment to set)")]
    assert not missing
    # sections no calibration touches are byte-identical
    for section in ("[lidar]", "[router]", "[safety]"):
        assert text0.split(f"\n{section}\n")[1].split("\n[")[0] == \
            profile.read_text().split(f"\n{section}\n")[1].split("\n[")[0]


@pytest.mark.parametrize("command", [None, *COMMANDS])
def test_every_command_has_help(command, capsys):
    from calib.cli import main

    assert main([*([command] if command else []), "--help"]) == 0
    assert "usage:" in capsys.readouterr().out


def test_bad_arguments_are_one_line(capsys):
    assert "invalid choice" in one_line_error(capsys, "calibrate")
    assert "required" in one_line_error(capsys, "energy", "--seconds", 1)


def test_the_module_runs_as_a_program():
    r = subprocess.run([sys.executable, "-m", "calib", "network", "--help"], cwd=ROOT,
                       capture_output=True, text=True, timeout=60)
    assert r.returncode == 0 and "--rate" in r.stdout
