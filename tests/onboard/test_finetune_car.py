"""``Finetune.train_on_car`` driven through a fake vehicle, camera and LiDAR on an injected
clock, at the real 20 Hz schedule: each stored transition is exactly (the vector the router ran,
the action it took, the reward that action earned from the next reading, the vector the router
ran next)."""

from __future__ import annotations

import argparse
from types import SimpleNamespace

import numpy as np
import pytest

from onboard.assemble import Assembly
from onboard.bundle import load_bundle
from onboard.cloud.link import EmulatedCloud
from onboard.inference import OnnxModel
from onboard.learn.learner import make_crossq
from onboard.loop.control import CarPorts, DirectVehicle, Staleness
from onboard.loop.route import Polyline, RouteTracker
from onboard.loop.routers import CloudRouter
from onboard.profile import default_profile
from onboard.score.energy import EnergyModel
from onboard.types import Image, LaserScan

PERIOD = 0.05
STALE_TICK = 30  # the camera hands over an old frame at this tick: the car stops, no decision


class Clock:
    def __init__(self) -> None:
        self.t = 100.0

    def __call__(self) -> float:
        return self.t

    def sleep(self, dt: float) -> None:
        self.t += dt


class FakeCamera:
    """A fresh random frame per read; at ``STALE_TICK`` an old one."""

    def __init__(self, clock: Clock) -> None:
        self.clock, self.reads = clock, 0
        self.rng = np.random.default_rng(5)

    def read(self) -> Image:
        self.reads += 1
        rgb = self.rng.integers(0, 255, (96, 96, 3), dtype=np.uint8)
        age = 1.0 if self.reads == STALE_TICK + 1 else 0.0
        return Image(self.clock() - age, rgb)

    def close(self) -> None:
        pass


class FakeLidar:
    """A wall 3 m ahead, fresh every read."""

    def __init__(self, clock: Clock) -> None:
        self.clock = clock

    def read(self) -> LaserScan:
        ranges = np.zeros(360, np.float32)
        ranges[170:190] = 3.0
        return LaserScan(self.clock(), -np.pi, 2 * np.pi / 360, 0.1, 8.0, ranges)

    def close(self) -> None:
        pass


class FakeVehicle(DirectVehicle):
    """Moves 4 cm along x per telemetry read, at 0.8 m/s measured; records commands."""

    def __init__(self, clock: Clock) -> None:
        self.clock, self.n, self.sent = clock, 0, []
        self.readings: list[SimpleNamespace] = []

    def command(self, steering_rad: float, speed_mps: float) -> None:
        self.sent.append((steering_rad, speed_mps))

    def telemetry(self) -> SimpleNamespace:
        self.n += 1
        t = self.clock()
        pose = SimpleNamespace(t=t, x=0.04 * self.n, y=0.01 * np.sin(self.n), yaw=0.0)
        tel = SimpleNamespace(speed_mps=0.8, speed_t=t, pose=pose, command=None)
        self.readings.append(tel)
        return tel


class RecordingSession:
    """The router's real ONNX session, recording every input vector it runs."""

    def __init__(self, session) -> None:
        self.session, self.inputs = session, []

    def run(self, feeds):
        self.inputs.append(feeds["features"][0].copy())
        return self.session.run(feeds)


@pytest.fixture
def car(exported_bundle, tmp_path):
    clock = Clock()
    bundle = load_bundle(exported_bundle)
    cloud = EmulatedCloud(OnnxModel.load(bundle.model("cloud_head")))
    from onboard.loop.agent import Agent, AgentConfig

    agent = Agent(bundle, CloudRouter(), cloud, None, AgentConfig(history=4))
    vehicle = FakeVehicle(clock)
    profile = default_profile("mavlink", base_dir=tmp_path)
    parts = Assembly(profile, agent, vehicle, Staleness(), EnergyModel())
    tracker = RouteTracker(Polyline(np.array([[0.0, 0.0], [40.0, 0.0]])))
    ports = CarPorts(FakeCamera(clock), FakeLidar(clock), vehicle, tracker, profile.car)
    return SimpleNamespace(clock=clock, parts=parts, ports=ports, vehicle=vehicle,
                           bundle=bundle, profile=profile)


def finetune_args(tmp_path, width: int, **kw) -> argparse.Namespace:
    warm = tmp_path / "warm.zip"
    make_crossq(width).save(str(warm))
    base = dict(resume=None, warm_start=str(warm), network=False, band=0.1, seed=0,
                checkpoint_s=30.0, swap_every=500, guard_margin=0.1, guard_window=100,
                guard_block=20, energy_cap="period",
                rate=20.0, minutes=1.0)
    return argparse.Namespace(**{**base, **kw})


def stored(learner) -> list[tuple]:
    out = []
    while not learner.inbox.empty():
        out.append(learner.inbox.get_nowait())
    return out


def test_the_energy_cap_flag_reaches_finetune_args():
    from onboard.cli import build_parser

    parser = build_parser("finetune")
    assert parser.parse_args(["finetune", "--twin"]).energy_cap == "step"  # chosen on validation
    assert parser.parse_args(["finetune", "--twin", "--energy-cap", "period"]).energy_cap == \
        "period"
    with pytest.raises(SystemExit):
        parser.parse_args(["finetune", "--twin", "--energy-cap", "both"])


def test_the_held_out_splits_are_disjoint_from_training_and_from_each_other():
    """Settings chosen on --split validation never see an evaluation or training episode."""
    from onboard.cli import build_parser
    from onboard.learn.finetune import TRAIN_SEED, held_out_plan
    from onboard.loop.episodes import episode_plan

    parser = build_parser("finetune")
    routes = ["a", "b", "c"]
    seeds = {split: {s for _, s in held_out_plan(routes, 5000, parser.parse_args(
        ["finetune", "--twin", *flags]).split)}
        for split, flags in (("evaluation", []), ("validation", ["--split", "validation"]))}
    train = {s for _, s in episode_plan(routes, 5000, TRAIN_SEED)}
    assert not seeds["validation"] & seeds["evaluation"]
    assert not (seeds["validation"] | seeds["evaluation"]) & train


@pytest.mark.parametrize("cap", ["period", "step"])
def test_train_on_car_stores_what_the_router_saw_did_earned_and_saw_next(car, tmp_path, cap):
    from onboard.learn.finetune import Finetune, router_layout
    from onboard.learn.reward import energy_cap_J
    from onboard.learn.self_reward import SelfReward

    layout = router_layout(car.parts, SimpleNamespace(network=False))
    ft = Finetune(car.parts, car.ports, finetune_args(tmp_path, layout.width, energy_cap=cap),
                  tmp_path / "out")
    ft.router.model = RecordingSession(ft.router.model)
    actions, ticked = [], []
    decide, tick = ft.router.decide, ft.loop.tick

    def deciding(x):
        d = decide(x)
        actions.append(ft.router.last_action)
        return d

    def ticking(k, now):
        out = tick(k, now)
        ticked.append((now, ft.loop.snapshot, ft.loop.sent, ft.loop.energy_J))
        return out

    ft.router.decide, ft.loop.tick = deciding, ticking
    got = ft.train_on_car(3.0 / 60.0, clock=car.clock, sleep=car.clock.sleep)
    ft.recorder.close()
    ticks = got["steps"]
    assert ticks >= 3.0 / PERIOD and len(ticked) == ticks  # the 20 Hz schedule, 3 s of it
    seen = ft.router.model.inputs
    assert len(seen) == len(actions) == ticks - 1  # every tick decided but the stale one
    tuples = stored(ft.learner)
    # consecutive decisions are paired, except across the stale tick
    tick_of = [k for k in range(ticks) if k != STALE_TICK]  # the tick of each decision
    pairs = [(i, i + 1) for i in range(len(tick_of) - 1)
             if tick_of[i + 1] - tick_of[i] == 1]
    assert len(tuples) == len(pairs) == ticks - 3
    # the reward of decision i: tick i's command and energy, judged on the next tick's reading
    agent = car.parts.agent
    sr = SelfReward(Polyline(np.array([[0.0, 0.0], [40.0, 0.0]])),
                    energy_cap_J(car.parts.energy, agent.cloud.bytes_per_request, PERIOD, cap),
                    car.profile.car)
    steer_max = car.bundle.steering_max_rad
    hist = slice(layout.features + 2, layout.features + 2 + 3 * layout.history)
    for (i, j), (obs, a, r, nxt, term, trunc) in zip(pairs, tuples, strict=True):
        assert np.array_equal(obs, seen[i]), f"transition {i}: not the vector the router ran"
        assert np.array_equal(nxt, seen[j]), f"transition {i}: not the next vector it ran"
        assert a == actions[i] and not term and not trunc
        _, _, sent, energy = ticked[tick_of[i]]
        now, snap, _, _ = ticked[tick_of[j]]
        want, _ = sr.step(now, snap.pose, snap.scan, snap.speed_mps, sent.speed_mps,
                          sent.steering_rad / steer_max, energy)
        assert r == pytest.approx(want.reward), f"transition {i}: the reward of another tick"
        # the history it holds stops at the tick before: this tick's own action is not in it
        assert not np.array_equal(obs[hist], nxt[hist])


def test_a_bad_warm_start_or_damaged_checkpoint_is_one_error_before_arming(tmp_path,
                                                                           exported_bundle):
    """On a car profile whose vehicle is not there: the model's error comes first, before
    the bridge is even connected (connecting would fail with the bridge's own error)."""
    import shutil

    from onboard.learn.learner import Learner, LearnerConfig
    from tests.onboard.test_drive import car_profile, run

    profile = car_profile(tmp_path, exported_bundle)
    not_zip = tmp_path / "router.zip"
    not_zip.write_text("not a model")
    out = run("finetune", "--profile", str(profile), "--warm-start", str(not_zip))
    assert out.returncode == 2 and "Traceback" not in out.stderr, out.stderr[-2000:]
    errors = [ln for ln in out.stderr.splitlines() if ln.startswith("error:")]
    assert errors == [f"error: {not_zip} is not a CrossQ model (not a zip file saved by "
                      "stable-baselines3: truncated, or another kind of file)"]
    bundle = load_bundle(exported_bundle)
    from onboard.learn.finetune import router_layout

    agent = SimpleNamespace(bundle=bundle, cfg=SimpleNamespace(history=4))
    width = router_layout(SimpleNamespace(agent=agent), SimpleNamespace(network=False)).width
    ck = tmp_path / "ck"
    learner = Learner(make_crossq(width), width, ck, lambda s, f: None, LearnerConfig())
    x = np.zeros(width, np.float32)
    for _ in range(20):
        learner.offer(x, 0.0, 0.0, x, False, False)
    learner._drain()
    learner.checkpoint()
    seg = ck / "replay-000001.npy"
    seg.write_bytes(seg.read_bytes()[:1000])  # truncated
    out = run("finetune", "--profile", str(profile), "--resume", str(ck))
    errors = [ln for ln in out.stderr.splitlines() if ln.startswith("error:")]
    assert out.returncode == 2 and "Traceback" not in out.stderr, out.stderr[-2000:]
    assert len(errors) == 1 and "replay-000001.npy: its checksum differs" in errors[0]
    shutil.rmtree(ck)
    out = run("finetune", "--profile", str(profile), "--resume", str(ck))
    assert out.returncode == 2 and "holds no learner checkpoint" in out.stderr


def test_resume_restores_the_step_counters_and_the_episode_index(car, tmp_path):
    """A checkpoint keeps the loop's steps and the next episode index with the learner's
    counters; a Finetune started from it goes on from them."""
    from onboard.learn.finetune import Finetune, load_start_model, router_layout
    from onboard.learn.learner import Learner

    layout = router_layout(car.parts, SimpleNamespace(network=False))
    args = finetune_args(tmp_path, layout.width)
    ft = Finetune(car.parts, car.ports, args, tmp_path / "one")
    ft.progress.update(steps=1234, episode=7)
    ft.learner.stats.updates, ft.learner.stats.swaps = 321, 4
    got = ft.train_on_car(0.5 / 60.0, clock=car.clock, sleep=car.clock.sleep)
    ft.learner._drain()
    ft.learner.checkpoint()
    ft.recorder.close()
    mark = Learner.read_mark(tmp_path / "one" / "learner")
    assert mark["steps"] == 1234 + got["steps"] and mark["episode"] == 7
    assert (mark["updates"], mark["swaps"]) == (321, 4)
    assert mark["received"] == mark["transitions"] == got["steps"] - 1
    args = finetune_args(tmp_path, layout.width, resume=str(tmp_path / "one" / "learner"))
    start = load_start_model(car.parts, args)
    again = Finetune(car.parts, car.ports, args, tmp_path / "two", start)
    again.recorder.close()
    assert again.progress == {"steps": 1234 + got["steps"], "episode": 7}
    st = again.learner.stats
    assert (st.updates, st.swaps, st.transitions) == (321, 4, got["steps"] - 1)
    assert again.start_transitions == got["steps"] - 1


class NaNSession:
    """An exported actor gone bad: NaN mu and log_std for every input."""

    def run(self, feeds):
        n = len(feeds["features"])
        return {"mu": np.full((n, 1), np.nan, np.float32),
                "log_std": np.full((n, 1), np.nan, np.float32)}


def test_a_nan_router_on_trial_is_reverted_the_learner_rolled_back_and_the_run_says_so(
        car, tmp_path, capsys):
    from mcap.reader import make_reader

    from onboard.learn.finetune import Finetune, router_layout
    from onboard.learn.swap_guard import RouterSnapshot

    layout = router_layout(car.parts, SimpleNamespace(network=False))
    ft = Finetune(car.parts, car.ports, finetune_args(tmp_path, layout.width, guard_window=5),
                  tmp_path / "out")
    start_model, start_weights = ft.router.model, ft.guard.best.weights
    ft._on_swap(RouterSnapshot(1, NaNSession(), {"policy": {}}, 0), None)  # the learner's
    ft.train_on_car(1.0 / 60.0, clock=car.clock, sleep=car.clock.sleep)
    ft.recorder.close()
    assert ft.router.model is start_model and ft.driving == 0  # back on the kept router
    assert ft.guard.reverts == 1 and ft.trials == 1
    weights, generation = ft.learner._rollback  # the learner is told: back to those weights
    assert weights is start_weights and generation == ft.guard.generation == 1
    assert ft.dropped_transitions == {"action": 1}  # the NaN decision was not stored
    stored_actions = [t[1] for t in stored(ft.learner)]
    assert stored_actions and np.isfinite(stored_actions).all()
    err = capsys.readouterr().err
    assert "rejected snapshot 1 (non-finite router output on trial)" in err
    assert "the learner rolls back" in err
    with open(tmp_path / "out" / "run.mcap", "rb") as f:
        reverts = [m for _, ch, m in make_reader(f).iter_messages(topics=["/events/revert"])]
    assert len(reverts) == 1


def test_training_time_counts_from_the_learners_readiness_or_the_wait_bound():
    """Property over random readiness times and clocks: the clock runs until exactly
    ``minutes`` after the first tick that saw the learner ready (or the wait bound passed),
    and never stops before."""
    import threading

    from onboard.learn.finetune import TrainingClock

    rng = np.random.default_rng(5)
    for _ in range(200):
        minutes, wait_s = rng.uniform(0.01, 2.0), rng.uniform(1.0, 200.0)
        ready_at = rng.uniform(0.0, 300.0) if rng.random() < 0.8 else np.inf
        ready = threading.Event()
        t0 = rng.uniform(0.0, 1e5)
        clock = TrainingClock(minutes, ready, t0, wait_s)
        t, started = t0, None
        while True:
            if t - t0 >= ready_at:
                ready.set()
            going = clock.running(t)
            if started is None and (ready.is_set() or t >= t0 + wait_s):
                started = t
            if not going:
                break
            assert started is None or t < started + 60 * minutes
            t += rng.uniform(0.001, 0.5)
        assert started is not None and t >= started + 60 * minutes
        assert started <= min(t0 + ready_at, t0 + wait_s) + 0.5


def test_held_out_rows_pair_before_and_after_by_episode_or_refuse():
    from onboard.learn.finetune import held_out_mean, paired_rows

    before = [{"route": "a", "seed": 1, "reason": "timeout", "ENS": 40.0, "NS": 50.0, "SR": 0.0},
              {"route": "b", "seed": 2, "reason": "goal", "ENS": 60.0, "NS": 90.0, "SR": 100.0}]
    after = [dict(r, ENS=r["ENS"] + 5.0) for r in before]
    rows = paired_rows(before, after)
    assert [(r["route"], r["before"]["ENS"], r["after"]["ENS"]) for r in rows] == \
        [("a", 40.0, 45.0), ("b", 60.0, 65.0)]
    assert held_out_mean(after, "ENS") == 55.0 and held_out_mean(before, "SR") == 50.0
    with pytest.raises(ValueError, match="different held-out episodes"):
        paired_rows(before, after[::-1])
