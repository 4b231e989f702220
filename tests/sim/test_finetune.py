"""`onboard finetune` against the lockstep twin: the car's loop learns, swaps, checkpoints; a
SIGKILLed run resumes from its last checkpoint."""

from __future__ import annotations

import json
import shutil
import signal
import subprocess
import sys
import time

import pytest

from sim.demo import Processes, start_cloud, start_twin, write_twin_profile

PY = sys.executable


@pytest.fixture(scope="module")
def crossq_bundle(exported_bundle, tmp_path_factory):
    """The tiny bundle with a (barely) pre-trained CrossQ router installed."""
    bundle = tmp_path_factory.mktemp("cq") / "bundle"
    shutil.copytree(exported_bundle, bundle)
    r = subprocess.run([PY, "-m", "offboard", "train-router", "--algo", "crossq", "--models",
                        str(bundle), "--timesteps", "300", "--envs", "1", "--density", "low",
                        "--routes", "eval", "--out", str(bundle.parent / "run"), "--install",
                        "--no-progress"], capture_output=True, text=True, timeout=600)
    assert r.returncode == 0, r.stderr[-3000:]
    assert (bundle / "checkpoints" / "router_crossq.zip").is_file()
    return bundle


@pytest.fixture
def twin_profile(crossq_bundle, tmp_path):
    procs = Processes()
    cloud = start_cloud(procs, str(crossq_bundle))
    bus, link = start_twin(procs, "mavlink", "eval", "low")
    yield write_twin_profile(tmp_path / "twin.toml", "mavlink", bus, link, str(crossq_bundle),
                             cloud)
    procs.stop_all()


def finetune(profile, out, *extra, timeout=600):
    r = subprocess.run([PY, "-m", "onboard", "finetune", "--profile", str(profile), "--out",
                        str(out), "--json", *extra], capture_output=True, text=True,
                       timeout=timeout)
    assert r.returncode == 0, r.stderr[-3000:]
    return json.loads(r.stdout.strip().splitlines()[-1])


def test_finetune_learns_in_the_loop_and_reports(twin_profile, tmp_path):
    got = finetune(twin_profile, tmp_path / "ft", "--minutes", "0.3", "--eval-episodes", "1",
                   "--swap-every", "20", "--guard-window", "50", "--rate", "0")
    for key in ("ens_before", "ens_after", "steps", "updates", "swaps", "reverts", "wall_s"):
        assert key in got
    assert got["steps"] > 100 and got["updates"] > 20 and got["swaps"] >= 1
    assert got["learner_error"] is None and got["dropped"] == 0
    assert got["transitions"] == got["steps"]  # every tick's transition, the last one too
    assert 0 <= got["ens_before"] <= 100 and 0 <= got["ens_after"] <= 100
    (ep,) = got["held_out"]  # the paired rows the benchmark compares
    assert ep["seed"] == 90000 and ep["before"]["ENS"] == pytest.approx(got["ens_before"])
    assert ep["after"]["NS"] == pytest.approx(got["ns_after"]) and "sr_before" in got
    from mcap.reader import make_reader

    with open(tmp_path / "ft" / "run.mcap", "rb") as f:
        topics = {c.topic for c in make_reader(f).get_summary().channels.values()}
    assert {"/reward", "/learner", "/events/swap"} <= topics


@pytest.mark.kills  # 3-4 min of real processes: opt-in (make test-kills)
def test_a_killed_finetune_resumes_from_its_last_checkpoint(twin_profile, tmp_path):
    out = tmp_path / "killed"
    proc = subprocess.Popen([PY, "-m", "onboard", "finetune", "--profile", str(twin_profile),
                             "--out", str(out), "--minutes", "3", "--eval-episodes", "1",
                             "--checkpoint-s", "1", "--rate", "0"],
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    mark = out / "learner" / "manifest.json"
    deadline = time.monotonic() + 240
    while time.monotonic() < deadline:
        if mark.exists() and json.loads(mark.read_text())["counters"]["transitions"] > 100:
            break
        time.sleep(0.2)
    else:
        pytest.fail("the learner never checkpointed 100 transitions")
    time.sleep(0.5)  # kill it in the middle of whatever it does next
    proc.send_signal(signal.SIGKILL)
    proc.wait(timeout=30)
    from onboard.bundle import load_bundle
    from onboard.learn.learner import Learner
    from onboard.profile import load_profile

    bundle = load_bundle(load_profile(twin_profile).models.bundle)
    width = bundle.model("local_head").output("router_features").shape[-1] + 2 + 3 * 4
    saved = Learner.resume(out / "learner", width).replay_buffer.size()
    counters = json.loads(mark.read_text())["counters"]
    assert saved == counters["transitions"] > 100  # model, buffer and counters: one checkpoint
    got = finetune(twin_profile, tmp_path / "resumed", "--resume", str(out / "learner"),
                   "--minutes", "0.1", "--eval-episodes", "1", "--rate", "0")
    assert got["resumed_from"] == str(out / "learner") and got["start_transitions"] == saved
    assert got["updates"] > counters["updates"] and got["learner_error"] is None, got
    # the counters go on from the checkpoint's
    assert counters["steps"] > 100 and got["total_steps"] == counters["steps"] + got["steps"]
    assert got["episode_index"] >= counters["episode"] + 1  # new training episodes, not replays
