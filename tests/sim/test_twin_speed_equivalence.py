"""The twin's speed-ups change nothing it produces (sim/world.py, sim/sensors.py).

GOLDEN holds digests of seven episodes recorded with the twin as it was before the speed-ups
(commit 0c2c6a3): scripted drives at Low/High/Crowd, a drive into a pedestrian and one into a
pole (physical contact in the last tick), and two whole expert episodes (High, Crowd). Camera
images, LiDAR scans and every pose/odometry/crowd value must match bit for bit, the episode must
end the same way at the same step, and the episode's random stream must be left in the same state
(the next draw is compared). Models in models/default were trained on these images.

The digests depend on the PyBullet build and numpy's random streams, so they are checked only with
the versions they were recorded with (RECORDED_WITH), and on the CPU: the same wheels give other
floating-point results on another processor (libm's and numpy's per-CPU code paths; the poses
differ from the 7th digit, images and scans with them). So there is one set per machine kind
seen (GOLDEN_SETS), and an episode must match one set exactly; a change to the twin matches
none. To record a set, copy this file into a checkout of the pre-speed-up commit and run
``python tests/sim/test_twin_speed_equivalence.py`` from its root (it prints the set as JSON). The other tests here compare each fast path with its
reference path live and need no golden values.
"""

from __future__ import annotations

import hashlib
import importlib.metadata
import json
import sys
from collections.abc import Callable
from pathlib import Path

import numpy as np
import pytest

if __name__ == "__main__":  # recording mode: run from the repository root of any checkout
    sys.path.insert(0, str(Path(__file__).resolve().parents[2]))

from sim.config import LidarConfig, TwinConfig
from sim.expert import Expert
from sim.routes import Obstacle, load_routes
from sim.types import Command
from sim.world import TwinWorld
from tests.sim.conftest import straight_route

RECORDED_WITH = {"pybullet": "3.2.7", "numpy": "2.4.6"}


def _scripted(route, seed: int, people: int, steps: int, steer: Callable[[int], float],
              speed: float, extra: Callable[[TwinWorld], None] | None = None) -> Callable:
    """An episode driven by a fixed command sequence."""
    def run(world: TwinWorld, sink: Callable) -> None:
        sink(world.reset(seed, route, people))
        if extra is not None:
            extra(world)
        for k in range(steps):
            res = world.step(Command(steer(k), speed))
            sink(res.obs, res)
            if res.done:
                return
    return run


def _expert(route, seed: int, people: int) -> Callable:
    """A whole expert episode (goal, collision, deviation or timeout)."""
    def run(world: TwinWorld, sink: Callable) -> None:
        expert = Expert()
        obs = world.reset(seed, route, people)
        expert.reset(world)
        sink(obs)
        while True:
            res = world.step(expert.act(obs).command)
            obs = res.obs
            sink(obs, res)
            if res.done:
                return
    return run


def episodes() -> dict[str, Callable]:
    ev, tr = load_routes("eval"), load_routes("train")
    pole = Obstacle("pole", 3.0, 0.05, radius=0.1, height=2.0)
    return {
        "scripted_high": _scripted(ev[1], 5, 30, 60, lambda k: 0.1 * np.sin(k / 5), 1.2),
        "scripted_crowd": _scripted(ev[3], 11, 70, 60, lambda k: 0.15 * np.sin(k / 7), 1.0),
        "scripted_low": _scripted(tr[5], 2, 5, 40, lambda k: -0.2 * np.cos(k / 9), 1.5),
        "into_pedestrian": _scripted(straight_route(), 0, 0, 100, lambda k: 0.0, 1.5,
                                     lambda w: w.add_pedestrians([[2.5, 0.0]])),
        "into_pole": _scripted(straight_route(obstacles=(pole,)), 3, 15, 100, lambda k: 0.0,
                               1.5),
        "expert_high": _expert(ev[0], 0, 30),
        "expert_crowd": _expert(ev[2], 3, 70),
    }


def record(world: TwinWorld, run: Callable) -> dict:
    """Digests of everything an episode produces."""
    img, scan, state = hashlib.sha256(), hashlib.sha256(), hashlib.sha256()
    end: dict = {}

    def sink(obs, res=None) -> None:
        img.update(obs.image.rgb.tobytes())
        scan.update(obs.scan.ranges.tobytes())
        tr, od = obs.truth, obs.odom
        state.update(np.array([obs.t, tr.pose.x, tr.pose.y, tr.pose.yaw, tr.speed_mps,
                               tr.steering_rad, od.pose.x, od.pose.y, od.pose.yaw, od.speed_mps,
                               od.yaw_rate, *obs.goal], dtype=np.float64).tobytes())
        state.update(world.crowd.positions().tobytes())
        pr = world.progress
        end.update(steps=pr.steps, done=res.done if res else False,
                   reason=res.reason if res else None,
                   collided_with=res.collided_with if res else None,
                   pose=[tr.pose.x, tr.pose.y, tr.pose.yaw],
                   progress=[pr.progress_m, pr.distance_m, pr.max_deviation_m, pr.collisions])

    run(world, sink)
    return {"images": img.hexdigest()[:24], "scans": scan.hexdigest()[:24],
            "state": state.hexdigest()[:24], "next_draw": float(world.rng.random()), **end}


GOLDEN: dict[str, dict] = {  # recorded at commit 0c2c6a3 (before the speed-ups), 2026-12-15
    "scripted_high": {
        "images": "04c32c6e7ab76192974c8962", "scans": "29e305d8297fbb3346648f69",
        "state": "41a8cf2105cbd23ce2f95fca", "next_draw": 0.8763445899578114,
        "steps": 60, "done": False, "reason": None, "collided_with": None,
        "pose": [3.439601334200164, 0.2924442316176496, 0.015322108910609505],
        "progress": [3.439601334200164, 3.4583485643813856, 0.2924442316176496, 0],
    },
    "scripted_crowd": {
        "images": "b982c3bd34539c77f6b3a6a6", "scans": "6d8f1552e982a9bcb3145626",
        "state": "7dab0840accd77c925e74341", "next_draw": 0.8169411843704713,
        "steps": 60, "done": False, "reason": None, "collided_with": None,
        "pose": [2.8491133695532733, 0.4046969301830159, 0.22860961532519194],
        "progress": [2.8491133695532733, 2.8947792674140356, 0.4046969301830159, 0],
    },
    "scripted_low": {
        "images": "42ab0015c71b631c5ad66ff5", "scans": "99e1340efb48ef70d0c45407",
        "state": "6430cff69917dcd51f29f2aa", "next_draw": 0.39563763180604705,
        "steps": 40, "done": False, "reason": None, "collided_with": None,
        "pose": [2.582489319302923, 0.019107990965645354, 0.5284455157739377],
        "progress": [2.582489319302923, 2.665804325134671, 0.2727642715436954, 0],
    },
    "into_pedestrian": {
        "images": "f6bc827699c5e4e654ca51b4", "scans": "df624a6a58f982de88b79e50",
        "state": "78b40ad98da56b9ba031bdad", "next_draw": 0.6605769464704668,
        "steps": 30, "done": True, "reason": "collision", "collided_with": "pedestrian",
        "pose": [1.89522138742752, -0.0035137245564775092, -0.007499788778503712],
        "progress": [1.89522138742752, 1.8952398048694574, 0.0035137245564775092, 1],
    },
    "into_pole": {
        "images": "768968b1b06db71356ade872", "scans": "6435664ed72998913df0e333",
        "state": "391ac43972daee21ccf84b6a", "next_draw": 0.33164791447126485,
        "steps": 37, "done": True, "reason": "collision", "collided_with": "obstacle",
        "pose": [2.4724274054910658, -0.007986464342361116, -0.010120970065577724],
        "progress": [2.4724274054910658, 2.4724571045081873, 0.007986464342361116, 1],
    },
    "expert_high": {
        "images": "39b6ce9bfa38cb63526b3efc", "scans": "8dc0df94fd7ef8401c3b7c4b",
        "state": "7a82080fefd4c0068baf0d27", "next_draw": 0.9502772678928053,
        "steps": 733, "done": True, "reason": "goal", "collided_with": None,
        "pose": [35.279967836044506, -0.002963464961186105, -0.006138465796221958],
        "progress": [36.0, 35.28047305736526, 0.006155814648689907, 0],
    },
    "expert_crowd": {
        "images": "185daaa3420fe5e9f137450b", "scans": "ae35f3e3f40742b840b833de",
        "state": "a6000266f2a0a0ae5fc5f16b", "next_draw": 0.9430271068779011,
        "steps": 942, "done": True, "reason": "goal", "collided_with": None,
        "pose": [16.654077075630063, 16.755010291760154, 1.5570091417738297],
        "progress": [32.89998368844774, 32.166966758449334, 0.07739128411714771, 0],
    },
}


GOLDEN_EPYC: dict[str, dict] = {  # the same episodes on an AMD EPYC machine (2026-12-17)
    "scripted_high": {
        "images": "cc064381f11ffbfbe54aa8b6", "scans": "dba5dd9eb9bae4122bf709c4",
        "state": "f66ff58b86c224255f5d5e6b", "next_draw": 0.8763445899578114,
        "steps": 60, "done": False, "reason": None, "collided_with": None,
        "pose": [3.439602055138636, 0.29244467994604595, 0.015322150637071942],
        "progress": [3.439602055138636, 3.4583493214546652, 0.29244467994604595, 0],
    },
    "scripted_crowd": {
        "images": "7152c2be23d793efe956ae56", "scans": "fb777cdd914ccfc490292b1d",
        "state": "f274562ac31c32086f71b73f", "next_draw": 0.8169411843704713,
        "steps": 60, "done": False, "reason": None, "collided_with": None,
        "pose": [2.84911336871264, 0.40469692772008026, 0.2286096043888814],
        "progress": [2.84911336871264, 2.89477926637612, 0.40469692772008026, 0],
    },
    "scripted_low": {
        "images": "42ab0015c71b631c5ad66ff5", "scans": "5e5b93d9c4b58051e9cef4ba",
        "state": "0ae86b525c34471fb8d79a61", "next_draw": 0.39563763180604705,
        "steps": 40, "done": False, "reason": None, "collided_with": None,
        "pose": [2.5824893183879465, 0.01910799040655322, 0.5284455159385779],
        "progress": [2.5824893183879465, 2.6658043241066793, 0.272764271480373, 0],
    },
    "into_pedestrian": {
        "images": "f6bc827699c5e4e654ca51b4", "scans": "df624a6a58f982de88b79e50",
        "state": "78b40ad98da56b9ba031bdad", "next_draw": 0.6605769464704668,
        "steps": 30, "done": True, "reason": "collision", "collided_with": "pedestrian",
        "pose": [1.89522138742752, -0.0035137245564775092, -0.007499788778503712],
        "progress": [1.89522138742752, 1.8952398048694574, 0.0035137245564775092, 1],
    },
    "into_pole": {
        "images": "768968b1b06db71356ade872", "scans": "6435664ed72998913df0e333",
        "state": "391ac43972daee21ccf84b6a", "next_draw": 0.33164791447126485,
        "steps": 37, "done": True, "reason": "collision", "collided_with": "obstacle",
        "pose": [2.4724274054910658, -0.007986464342361116, -0.010120970065577724],
        "progress": [2.4724274054910658, 2.4724571045081873, 0.007986464342361116, 1],
    },
    "expert_high": {
        "images": "39b6ce9bfa38cb63526b3efc", "scans": "82d830febf97a6ff38147f98",
        "state": "7a82080fefd4c0068baf0d27", "next_draw": 0.9502772678928053,
        "steps": 733, "done": True, "reason": "goal", "collided_with": None,
        "pose": [35.279967836044506, -0.002963464961186105, -0.006138465796221958],
        "progress": [36.0, 35.28047305736526, 0.006155814648689907, 0],
    },
    "expert_crowd": {
        "images": "dbfb031208345f435b01ff7e", "scans": "51a8b2a0e87ee8e6923a75ba",
        "state": "b0df79a17695db2674fbb4bc", "next_draw": 0.462474571301943,
        "steps": 946, "done": True, "reason": "goal", "collided_with": None,
        "pose": [16.660064260600947, 16.755542811283494, 1.557816380674319],
        "progress": [32.89998368844774, 32.16695856974429, 0.0782716060110035, 0],
    },
}

# recorded at commit 0c2c6a3 on each machine kind the project has run on
GOLDEN_SETS = {"2026-12-15 machine": GOLDEN, "AMD EPYC, 2026-12-17": GOLDEN_EPYC}


def _versions_match() -> bool:
    return all(importlib.metadata.version(k) == v for k, v in RECORDED_WITH.items())


@pytest.fixture(scope="module")
def twin():
    """The twin as recorded: its LiDAR without the X2 artefacts added since (issue 25)."""
    w = TwinWorld(TwinConfig(lidar=LidarConfig().without_artefacts()))
    yield w
    w.close()


@pytest.mark.skipif(not _versions_match(), reason=f"golden digests recorded with {RECORDED_WITH}")
@pytest.mark.parametrize("name", list(GOLDEN))
def test_episode_matches_the_pre_speed_up_twin(twin, name):
    got = record(twin, episodes()[name])
    if any(got == golden[name] for golden in GOLDEN_SETS.values()):
        return
    for machine, golden in GOLDEN_SETS.items():  # say how it differs from each machine's set
        want = golden[name]
        differ = [k for k in ("steps", "reason", "collided_with", "pose", "images", "scans",
                              "state", "next_draw", "progress") if got[k] != want[k]]
        print(f"{name} vs the {machine} set: {', '.join(differ)} differ")
    pytest.fail(f"{name}: the episode matches no recorded set {list(GOLDEN_SETS)} (camera "
                "images, LiDAR scans, poses, odometry, pedestrians, the end and the random "
                "stream must all match one; the output above says what differs)")


# --- live checks of each speed-up against its reference path ----------------------------------


def _render_both(world: TwinWorld) -> tuple[np.ndarray, np.ndarray]:
    """The frame with the car's unseen links hidden, and the same frame with them drawn."""
    pos, orn = world._car_pose
    hidden = world.camera.render(pos, orn)
    shapes = {s[1]: s[7] for s in world._p.getVisualShapeData(world.car)}
    for link in world.hidden_car_links:
        world._p.changeVisualShape(world.car, link, rgbaColor=[*shapes[link][:3], 1.0])
    shown = world.camera.render(pos, orn)
    for link in world.hidden_car_links:
        world._p.changeVisualShape(world.car, link, rgbaColor=[*shapes[link][:3], 0.0])
    return hidden, shown


def test_hidden_car_links_draw_no_pixel_at_any_steering():
    """The car's meshes are outside the camera's frustum: hiding them changes no pixel, with the
    wheels steered to both limits and spinning (the default camera hides all nine)."""
    w = TwinWorld()
    try:
        w.reset(4, load_routes("eval")[2], 30)
        assert sorted(w.hidden_car_links) == [0, 2, 3, 4, 5, 6, 7, 8, 9]
        lim = w.cfg.car.max_steering_rad
        for k in range(36):
            res = w.step(Command(lim if k < 18 else -lim, 1.5))
            if k % 6 == 5:
                hidden, shown = _render_both(w)
                assert np.array_equal(hidden, shown), f"step {k}"
            assert not res.done
    finally:
        w.close()


def test_car_links_in_view_are_not_hidden():
    """A camera behind and above the car sees it: its chassis and wheels must stay drawn."""
    from dataclasses import replace

    from sim.config import MountPose

    cfg = TwinConfig(randomize=False)
    cfg = replace(cfg, camera=replace(cfg.camera, mount=MountPose(x=-0.6, z=0.6, pitch=0.5)))
    w = TwinWorld(cfg)
    try:
        w.reset(0, straight_route(), 0)
        assert 0 not in w.hidden_car_links and 2 not in w.hidden_car_links
        hidden, shown = _render_both(w)
        assert np.array_equal(hidden, shown)
    finally:
        w.close()


def test_pedestrian_bodies_follow_the_crowd_with_fewer_teleports(twin):
    """Bodies are teleported only when their pedestrian moved, and still sit where the crowd
    says (standing people and those pausing at an end are skipped)."""
    calls = []
    reset = twin._reset_pose
    twin._reset_pose = lambda *a, **k: (calls.append(a[0]), reset(*a, **k))[1]
    try:
        twin.reset(2, load_routes("eval")[1], 30)
        for k in range(40):
            twin.step(Command(0.05 * np.sin(k / 4), 1.0))
    finally:
        twin._reset_pose = reset
    assert 30 <= len(calls) < 30 * 41 * 0.9
    pos, yaw = twin.crowd.pose()
    for pid, (x, y), h in zip(twin.ped_ids, pos, yaw, strict=True):
        p, q = twin._p.getBasePositionAndOrientation(pid)
        assert p == (x, y, twin.cfg.pedestrians.height_m / 2)
        q_want = [0, 0, np.sin(h / 2), np.cos(h / 2)]
        assert abs(np.dot(q, q_want)) == pytest.approx(1.0, abs=1e-12)  # q and -q: same turn


def test_obstacle_reach_precheck_agrees_with_the_full_sat_test(twin):
    """Skipping boxes whose circumcircles are apart never misses an overlap."""
    from sim.geometry import Box2D, boxes_overlap

    twin.reset(0, load_routes("eval")[1], 0)
    rng = np.random.default_rng(0)
    boxes = twin._obstacle_boxes
    assert boxes
    hits = 0
    for ob in boxes:
        for _ in range(150):
            car = Box2D(ob.x + rng.uniform(-2, 2), ob.y + rng.uniform(-2, 2),
                        rng.uniform(-np.pi, np.pi), 0.255, 0.155)
            want = any(boxes_overlap(car, b) for b in boxes)
            twin._poles = np.zeros((0, 3))  # boxes only (and no pedestrians in this episode)
            assert (twin._collision(car) == "obstacle") == want
            hits += want
    assert hits > 20


if __name__ == "__main__":
    w = TwinWorld()
    out = {name: record(w, run) for name, run in episodes().items()}
    w.close()
    print(json.dumps(out, indent=1))
