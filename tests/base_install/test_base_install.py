"""The car's install: the base dependencies only (no torch, no PyBullet, no trainers) run
``onboard drive --help`` and one control tick against a fake vehicle and sensors.

The default suite checks it in this interpreter with the twin's and the trainers' packages made
unimportable (seconds). ``-m baseinstall`` (``make test-base-install``) builds a real venv from
the registry with ``pip install .`` (base dependencies only) and runs the same script there.
"""

from __future__ import annotations

import os
import subprocess
import sys
import venv
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[2]
SCRIPT = ROOT / "tests" / "base_install" / "one_tick.py"
MODELS = ROOT / "models" / "default"
HEAVY = ("torch", "pybullet", "gymnasium", "stable_baselines3", "sb3_contrib", "tensorboard",
         "matplotlib")
BLOCKED = f"""
import runpy, sys
class Blocked:
    def find_spec(self, name, path=None, target=None):
        if name.split('.')[0] in {HEAVY!r}:
            raise ImportError(f'{{name}} is not in the base install')
sys.meta_path.insert(0, Blocked())
sys.argv = [{str(SCRIPT)!r}, {str(MODELS)!r}]
runpy.run_path(sys.argv[0], run_name='__main__')
"""


def test_drive_help_and_one_tick_without_the_twin_or_the_trainers():
    env = {**os.environ, "PYTHONPATH": str(ROOT)}
    r = subprocess.run([sys.executable, "-c", BLOCKED], capture_output=True, text=True,
                       timeout=120, env=env, cwd=ROOT)
    assert r.returncode == 0, r.stdout + r.stderr
    assert "tick: local" in r.stdout and "heavy modules imported: none" in r.stdout


def test_the_twins_runner_and_policy_protocol_import_without_pybullet():
    code = BLOCKED.split("sys.argv =")[0] + "import sim.runner\nprint(sim.runner.Policy)\n"
    r = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True,
                       timeout=120, env={**os.environ, "PYTHONPATH": str(ROOT)}, cwd=ROOT)
    assert r.returncode == 0, r.stderr


@pytest.mark.baseinstall
@pytest.mark.timeout(1800)  # it downloads and installs the base wheels
def test_a_venv_with_the_base_install_only_drives_one_tick(tmp_path):
    env_dir = tmp_path / "venv"
    venv.create(env_dir, with_pip=True)
    py = env_dir / "bin" / "python"
    subprocess.run([py, "-m", "pip", "install", "-q", str(ROOT)], check=True, timeout=1800)
    listed = subprocess.run([py, "-m", "pip", "list", "--format=freeze"], capture_output=True,
                            text=True, check=True).stdout.lower()
    names = {line.split("==")[0] for line in listed.split()}
    assert not names & {"torch", "pybullet", "gymnasium", "stable-baselines3", "sb3-contrib",
                        "tensorboard", "matplotlib"}, sorted(names)
    env = {k: v for k, v in os.environ.items() if k != "PYTHONPATH"}
    r = subprocess.run([py, str(SCRIPT), str(MODELS)], capture_output=True, text=True,
                       timeout=300, cwd=tmp_path, env=env)
    assert r.returncode == 0, r.stdout + r.stderr
    assert "tick: local" in r.stdout
    r = subprocess.run([env_dir / "bin" / "unilcd-onboard", "drive", "--help"],
                       capture_output=True, text=True, timeout=120, cwd=tmp_path, env=env)
    assert r.returncode == 0 and "usage:" in r.stdout, r.stderr
