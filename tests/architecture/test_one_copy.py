"""One copy of each piece of car maths: the bicycle model (curvature, the wheel angle of a
curvature, yaw rate, pure pursuit, Ackermann) is written only in firmware_bridge/geometry.py;
everything else calls it. Checked by reading the source, so a re-typed copy fails here."""

from __future__ import annotations

import re
from pathlib import Path

ROOT = Path(__file__).resolve().parents[2]
PACKAGES = ("firmware_bridge", "onboard", "sim", "offboard", "calib", "benchmarks")
HOME = "firmware_bridge/geometry.py"
TAN = r"(?:np\.|math\.|numpy\.)?(?:tan|arctan|arctan2|atan|atan2)\("
BICYCLE = {  # the shapes the maths takes when it is re-typed
    "curvature or yaw rate (tan(delta) / L)": rf"{TAN}[^\n]*\)\s*/\s*[\w.]*wheelbase",
    "turning radius (L / tan(delta))": rf"wheelbase[\w.]*\s*/\s*{TAN}",
    "wheel angle of a curvature or pure pursuit (atan(.. L ..))": rf"{TAN}[^\n]*wheelbase",
}


def source_lines():
    for pkg in PACKAGES:
        for path in sorted((ROOT / pkg).rglob("*.py")):
            rel = path.relative_to(ROOT).as_posix()
            for i, line in enumerate(path.read_text().splitlines(), 1):
                code = line.split("#")[0]
                if code.strip() and not code.lstrip().startswith(('"', "'")):
                    yield rel, i, code


def copies(lines) -> list[str]:
    """One entry per line outside the home that looks like the maths (its first shape)."""
    out = []
    for rel, i, code in lines:
        what = next((w for w, p in BICYCLE.items() if re.search(p, code)), None)
        if rel != HOME and what:
            out.append(f"{rel}:{i}: {what}: {code.strip()}")
    return out


def test_the_bicycle_model_is_written_once():
    found = copies(source_lines())
    assert not found, "bicycle-model maths outside firmware_bridge/geometry.py:\n" + \
        "\n".join(found)


def test_the_one_copy_is_where_the_rule_says():
    from firmware_bridge import geometry

    for name in ("curvature", "steering_for_curvature", "yaw_rate", "pure_pursuit", "ackermann"):
        assert callable(getattr(geometry, name)), name
    home = [(HOME, i, c) for rel, i, c in source_lines() if rel == HOME]
    assert len(copies([("elsewhere.py", i, c) for _, i, c in home])) >= 3  # the patterns bite


def test_a_re_typed_copy_is_found():
    planted = [("onboard/loop/safety.py", 44, "    kappa = np.tan(steer) / g.wheelbase_m"),
               ("sim/world.py", 9, "    radius = wheelbase / np.tan(steer)"),
               ("sim/expert.py", 72, "    d = np.arctan2(2 * w.cfg.car.wheelbase_m * s, ld)")]
    assert len(copies(planted)) == 3


def test_the_router_sidecar_has_one_reader():
    """``onboard.loop.routers.read_sidecar`` parses a router's ``<file>.json``; nothing else
    reads one (writers may write it)."""
    reads = re.compile(r"json\.loads\([^\n]*(side|sidecar|with_suffix\(\"\.json\"\))")
    found = [f"{rel}: {code.strip()}" for rel, i, code in source_lines() if reads.search(code)]
    assert found == ["onboard/loop/routers.py: doc = json.loads(side.read_text())"], found


SCHEDULE_HOME = "firmware_bridge/schedule.py"
SCHEDULE = re.compile(r"\+=\s*[\w.]*period\b|max\([^\n]*period\b|=\s*now\s*\+\s*[\w.]*period\b")


def schedule_copies(lines) -> list[str]:
    return [f"{rel}:{i}: {code.strip()}" for rel, i, code in lines
            if rel != SCHEDULE_HOME and SCHEDULE.search(code)]


def test_the_rate_scheduler_is_written_once():
    """Deadline arithmetic (``next_t += period``, ``max(next + period, now)``, ``now + period``)
    lives only in ``firmware_bridge.schedule``: the bridge's sender, ``firmware_bridge drive``,
    the twin's real-time server, the camera's file playback, the serving bench, ``calib
    network`` and the onboard loop all use its ``Deadlines`` / ``RateLoop``."""
    found = schedule_copies(source_lines())
    assert not found, "rate-scheduler arithmetic outside firmware_bridge/schedule.py:\n" + \
        "\n".join(found)
    home = [("elsewhere.py", i, c) for rel, i, c in source_lines() if rel == SCHEDULE_HOME]
    assert len(schedule_copies(home)) >= 2  # the pattern bites on the one copy


def test_a_re_typed_scheduler_is_found():
    planted = [("firmware_bridge/safety.py", 366, "            next_t += period"),
               ("sim/serve.py", 182, "                    next_ctrl = now + period"),
               ("offboard/serving/bench.py", 273, "  next_t = max(next_t + period, time.monotonic())"),
               ("onboard/sensors/camera.py", 204,
                "  next_due = max(next_due + self._period, time.monotonic() - self._period)")]
    assert len(schedule_copies(planted)) == 4


ROUTER_HOME = "onboard/loop/routers.py"
ROUTER_CLASSES = re.compile(r"\b(LocalRouter|CloudRouter|PeriodicRouter|LidarProximityRouter|"
                            r"StallProbeRouter|OracleRouter|RandomRouter|SelectiveQueryRouter|"
                            r"patient_probe)\(|def make_router\b|"
                            r"[\[(]\"local\", \"cloud\", \"periodic\"")


def router_copies(lines) -> list[str]:
    return [f"{rel}:{i}: {code.strip()}" for rel, i, code in lines
            if rel != ROUTER_HOME and ROUTER_CLASSES.search(code)]


def test_routers_have_one_factory_and_one_list_of_kinds():
    """Routers are built by name only in ``onboard.loop.routers.make_router`` (the car, the twin,
    ``sim eval``, warm starts, benchmarks), and the profile's kinds are listed once
    (``ROUTERS``): the CLIs' choices and the schema read it."""
    found = router_copies(source_lines())
    assert not found, "routers built or listed outside onboard/loop/routers.py:\n" + \
        "\n".join(found)
    home = [("elsewhere.py", i, c) for rel, i, c in source_lines() if rel == ROUTER_HOME]
    assert len(router_copies(home)) >= 8  # the pattern bites on the one copy


def test_a_second_router_factory_is_found():
    planted = [("sim/eval_suite.py", 130, "def make_router(method: str, bundle, cloud, setting):"),
               ("sim/eval_suite.py", 149, "        return PeriodicRouter(int(method[8:]))"),
               ("sim/run.py", 80, '   choices=["local", "cloud", "periodic", "lidar", "onnx"],')]
    assert len(router_copies(planted)) == 3


def test_the_one_factory_knows_every_name_sim_eval_runs():
    from onboard.loop import routers as r

    class Bundle:  # a tuned baseline's record, as tune-baselines writes it
        manifest = {"baselines": {"periodic": {"method": "periodic7"},
                                  "lidar": {"method": "lidar1.5m"}}}

    built = {name: r.make_router(name, bundle=Bundle(), cloud=object())
             for name in ("local", "cloud", "cloud-raw", "periodic2", "periodic10", "random",
                          "lidar1.5m", "lidar3m", "oracle", "stall-probe", "patient-probe",
                          "periodic-tuned", "lidar-tuned", "periodic", "lidar")}
    assert built["periodic10"].period == 10 and built["periodic-tuned"].period == 7
    assert built["lidar1.5m"].threshold_m == 1.5 and built["lidar-tuned"].threshold_m == 1.5
    assert built["periodic"].period == 5 and built["lidar"].threshold_m == 2.0
    assert isinstance(built["cloud-raw"], r.CloudRouter)
    assert isinstance(built["oracle"], r.OracleRouter)
    assert built["patient-probe"].patience == r.PATIENT_PROBE["patience"]


def test_one_process_pool():
    """Pools of worker processes are started only by ``sim.pool.map_jobs`` (sim eval, offboard
    evaluate and collect); the one other process is the fine-tuning learner's snapshot worker
    (``onboard.learn.worker``: export, parity and checkpoints off the loop's process)."""
    pools = re.compile(r"ProcessPool|multiprocessing|\.Pool\(|get_context\(")
    found = sorted({rel for rel, _, code in source_lines() if pools.search(code)})
    assert found == ["onboard/learn/worker.py", "sim/pool.py"], found


LIMIT_NAMES = r"(steering_max_rad|speed_max_mps|max_speed_mps|max_steering_rad|max_reverse_mps)"
# a default typed: `name: float = 1.5`, `name: float = Field(0.45`, `"name": 0.45`, `get("name", 1.5`
LIMIT_TYPED = re.compile(LIMIT_NAMES + r"(?::\s*float\s*=\s*(?:Field\()?|[\"']\s*[:,]\s*)\d+\.\d+")
# the bridge envelope's upper bound, lifted for a step test: not a car default
LIMIT_OVERRIDES = {"calib/stepdrive.py"}


def limit_copies(lines) -> list[str]:
    return [f"{rel}:{i}: {code.strip()}" for rel, i, code in lines
            if rel != HOME and rel not in LIMIT_OVERRIDES and LIMIT_TYPED.search(code)]


def test_the_car_limits_are_typed_once():
    """The car's speed and steering range (and its slew, acceleration, braking) are
    ``firmware_bridge.geometry.CarLimits``, beside the geometry; the bridge's envelope, the
    twin's CarConfig, the bus twin, the mock devices and the bundle's action scale read it."""
    found = limit_copies(source_lines())
    assert not found, "car limits typed outside firmware_bridge/geometry.py:\n" + "\n".join(found)
    from firmware_bridge.config import Limits
    from firmware_bridge.geometry import DEFAULT_LIMITS
    from sim.config import CarConfig

    car = CarConfig()
    assert (Limits().steering_max_rad, Limits().speed_max_mps) == \
        (car.max_steering_rad, car.max_speed_mps) == \
        (DEFAULT_LIMITS.steering_max_rad, DEFAULT_LIMITS.speed_max_mps)
    assert (car.accel_mps2, car.decel_mps2, car.steering_rate_rad_s) == \
        (DEFAULT_LIMITS.accel_mps2, DEFAULT_LIMITS.decel_mps2, DEFAULT_LIMITS.steering_rate_rad_s)


def test_a_re_typed_limit_is_found():
    planted = [("sim/config.py", 62, "    max_speed_mps: float = 1.5"),
               ("onboard/bundle.py", 298, '  steering_max_rad=float(action.get("steering_max_rad", 0.45)),'),
               ("offboard/train.py", 279, '"action": {"steering_max_rad": 0.45, "speed_max_mps": 1.5}'),
               ("sim/serve.py", 54, "     max_speed_mps: float = 1.5, max_reverse_mps: float = 1.5,")]
    assert len(limit_copies(planted)) == 4


DEADLINE_TYPED = re.compile(r"deadline\w*\s*(?::\s*float\s*)?=\s*(?:Field\()?\d|"
                            r"deadline[-\w]*[\"'][^\n]*default=\d", re.I)
DEADLINE_SETTINGS = {  # the one default, and the one experiment setting that states its own
    ("onboard/profile/schema.py", "DEFAULT_DEADLINE_MS = 150.0"),
    ("sim/conditions.py", "SIM_RUN_DEADLINE_MS = 30.0"),
}


def deadline_copies(lines) -> list[str]:
    return [f"{rel}:{i}: {code.strip()}" for rel, i, code in lines
            if DEADLINE_TYPED.search(code) and (rel, code.strip()) not in DEADLINE_SETTINGS]


def test_the_cloud_deadline_default_is_typed_once():
    """A car profile's cloud deadline (``DEFAULT_DEADLINE_MS``) is the agent's and the client's
    default too; `sim run`/`hil-bench`/AgentPolicy's 30 ms is one named setting
    (``sim.conditions.SIM_RUN_DEADLINE_MS``); the evaluation's conditions use the car's period."""
    found = deadline_copies(source_lines())
    assert not found, "cloud deadlines typed outside their two settings:\n" + "\n".join(found)
    lines = [(rel, code.strip()) for rel, _, code in source_lines()]
    assert set(lines) >= DEADLINE_SETTINGS


def test_a_re_typed_deadline_is_found():
    planted = [("onboard/loop/agent.py", 47, "    deadline_s: float = 0.030"),
               ("onboard/profile/schema.py", 270, "    deadline_ms: float = Field(150.0, gt=0,"),
               ("sim/run.py", 87, '    run.add_argument("--deadline-ms", type=float, default=30.0)'),
               ("onboard/cloud/client.py", 177, "    default_deadline_s: float = 0.1,"),
               ("sim/demo.py", 117, "      deadline_ms: float = 50.0, latency: str = \"none\")")]
    assert len(deadline_copies(planted)) == 5


EPISODE_HOME = "onboard/loop/episodes.py"


def episode_loops(sources) -> list[str]:
    """Functions (their nested functions included) that reset a twin and tick the loop: each is
    an episode loop of its own."""
    import ast

    found = []
    for rel, text in sources:
        tree = ast.parse(text)
        outer = [n for n in ast.walk(tree) if isinstance(n, (ast.FunctionDef, ast.AsyncFunctionDef))
                 and not any(n in ast.walk(o) for o in ast.walk(tree)
                             if isinstance(o, (ast.FunctionDef, ast.AsyncFunctionDef)) and o is not n)]
        for fn in outer:
            calls = {c.func.attr for c in ast.walk(fn)
                     if isinstance(c, ast.Call) and isinstance(c.func, ast.Attribute)}
            if {"reset", "tick"} <= calls and rel != EPISODE_HOME:
                found.append(f"{rel}:{fn.lineno}: {fn.name}")
    return found


def package_sources():
    for pkg in PACKAGES:
        for path in sorted((ROOT / pkg).rglob("*.py")):
            yield path.relative_to(ROOT).as_posix(), path.read_text()


def test_the_episode_loop_exists_once():
    found = episode_loops(package_sources())
    assert not found, f"episode loops outside {EPISODE_HOME} (use run_episode / Episode):\n" + \
        "\n".join(found)


def test_a_second_episode_loop_is_found():
    planted = '''
def drive(loop, ports, n):
    ports.reset(0, "r")
    for k in range(n):
        loop.tick(k, ports.now)
        ports.advance(loop.sent)

class Trainer:
    def train(self):
        def new_episode():
            self.ports.reset(1, "r")
        def step(k, now):
            self.loop.tick(k, now)
        new_episode()
        self.sched.run(step)
'''
    assert [f.split(": ")[1] for f in episode_loops([("onboard/x.py", planted)])] == \
        ["drive", "train"]
