"""The twin's commands: JSON contract, reproducibility, one-line errors for bad input."""

import json
import subprocess
import sys

import pytest

RUN = [sys.executable, "-m", "sim", "run", "--policy", "expert", "--routes", "eval",
       "--episodes", "1", "--seed", "3", "--json"]


def sim(*args, check=True):
    proc = subprocess.run([sys.executable, "-m", "sim", *args], capture_output=True, text=True,
                          timeout=240)
    if check:
        assert proc.returncode == 0, proc.stderr
    return proc


def test_run_json_contract_and_identical_output_twice():
    a = subprocess.run(RUN + ["--density", "low"], capture_output=True, text=True, timeout=240)
    b = subprocess.run(RUN + ["--density", "low"], capture_output=True, text=True, timeout=240)
    assert a.returncode == 0, a.stderr
    assert a.stdout == b.stdout
    doc = json.loads(a.stdout)
    assert set(doc["summary"]) >= {"ENS", "NS", "SR", "RC", "infractions_per_m",
                                   "energy_J_per_m", "fps", "cloud_fraction", "episodes"}
    assert doc["summary"]["episodes"] == 1 and len(doc["episodes"]) == 1
    assert doc["episodes"][0]["pedestrians"] == 5


def test_pedestrians_flag_overrides_density():
    doc = json.loads(subprocess.run(RUN + ["--pedestrians", "2"], capture_output=True, text=True,
                                    timeout=240).stdout)
    assert doc["episodes"][0]["pedestrians"] == 2


@pytest.mark.parametrize("args, message", [
    (["--density", "dense"], "invalid choice"),
    (["--routes", "/nonexistent/routes.json"], "not found"),
    (["--pedestrians", "-3"], "must be >= 0"),
    (["--camera", "1000x1000"], "camera width"),
    (["--camera", "big"], "resolution must look like"),
    (["--episodes", "-1"], "must be >= 0"),
    (["--policy", "local"], "needs --models"),
])
def test_bad_input_gives_one_clear_error(args, message):
    proc = sim("run", *args, check=False)
    assert proc.returncode == 2
    assert message in proc.stderr
    assert "Traceback" not in proc.stderr


def test_bench_json_contract():
    doc = json.loads(sim("bench", "--density", "low", "--steps", "20", "--json").stdout)
    assert set(doc) >= {"steps_per_s", "render_ms_p50", "lidar_ms_p50", "physics_ms_p50",
                        "pedestrians"}
    assert doc["pedestrians"] == 5 and doc["steps_per_s"] > 0


def test_plot_writes_a_png(tmp_path):
    out = tmp_path / "routes.png"
    sim("plot", "--routes", "eval", "--density", "low", "--out", str(out))
    assert out.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"

