"""Rate loop accounting, routers, history, and the safety supervisor's braking geometry."""

import numpy as np
import pytest

from onboard.loop.routers import (
    History,
    LidarProximityRouter,
    PeriodicRouter,
    RouterInput,
    make_router,
)
from onboard.loop.safety import SafetySupervisor, SupervisorConfig
from onboard.loop.schedule import Profiler, RateLoop
from onboard.types import LaserScan


class FakeClock:
    def __init__(self):
        self.t = 0.0

    def __call__(self):
        return self.t

    def sleep(self, dt):
        self.t += dt


def test_rate_loop_keeps_period_and_counts_overruns():
    clock = FakeClock()
    loop = RateLoop(20, clock=clock, sleep=clock.sleep)
    durations = [0.01] * 5 + [0.12] + [0.01] * 4  # one tick takes 2.4 periods

    def tick(k, t):
        clock.t += durations[k]

    loop.run(tick, max_ticks=len(durations))
    assert loop.stats.ticks == 10
    assert loop.stats.overruns == 1
    assert loop.stats.skipped_periods == 1  # the ticks after it are on the 50 ms grid again
    starts = np.asarray(loop.starts)
    assert np.allclose(np.diff(starts[:6]), 0.05)
    assert starts[6] == pytest.approx(0.37)  # right after the long tick, once...
    assert np.allclose(np.round(starts[7:] / 0.05) * 0.05, starts[7:])  # ...then on the grid
    assert loop.stats.longest_tick_s == pytest.approx(0.12)


def test_rate_loop_rejects_bad_rate():
    with pytest.raises(ValueError, match="control rate"):
        RateLoop(0)


def test_profiler_percentiles():
    p = Profiler()
    for v in range(1, 101):
        p.add("local", v / 1000)
    s = p.summary()["local"]
    assert s["n"] == 100 and 50 <= s["p50_ms"] <= 51 and 99 <= s["p99_ms"] <= 100


def scan_with(points_xy, beams=360, mount_x=0.265):
    """A scan (mount frame) with returns at the given car-frame points."""
    ranges = np.zeros(beams, np.float32)
    inc = 2 * np.pi / beams
    for x, y in points_xy:
        dx, dy = x - mount_x, y
        i = int(round((np.arctan2(dy, dx) + np.pi) / inc)) % beams
        ranges[i] = np.hypot(dx, dy)
    return LaserScan(0.0, -np.pi, inc, 0.1, 8.0, ranges)


def rin(scan=None, features=np.zeros(4, np.float32), k=4):
    return RouterInput(0.0, features, np.zeros((k, 3), np.float32), scan)


def test_basic_routers():
    assert make_router("local").decide(rin()) is False
    assert make_router("cloud").decide(rin()) is True
    p = PeriodicRouter(3)
    assert [p.decide(rin()) for _ in range(7)] == [True, False, False, True, False, False, True]
    p.reset()
    assert p.decide(rin()) is True
    with pytest.raises(ValueError, match="unknown router"):
        make_router("magic")
    with pytest.raises(ValueError, match="needs a model bundle"):
        make_router("onnx")


def test_lidar_router_uses_cloud_only_when_something_is_near_in_front():
    r = LidarProximityRouter(threshold_m=2.0)
    assert r.decide(rin(scan_with([(1.5, 0.0)]))) is True
    assert r.decide(rin(scan_with([(3.5, 0.0)]))) is False
    assert r.decide(rin(scan_with([(-1.0, 0.0)]))) is False  # behind
    assert r.decide(rin(None)) is False


def test_history_is_fixed_length_oldest_first():
    h = History(3)
    assert h.array().shape == (3, 3) and not h.array().any()
    for i in range(5):
        h.push(i / 10, 0.5, i % 2 == 1)
    a = h.array()
    assert np.allclose(a[:, 0], [0.2, 0.3, 0.4]) and list(a[:, 2]) == [0, 1, 0]


def test_supervisor_brakes_for_an_obstacle_in_the_corridor():
    sup = SafetySupervisor()
    v = sup.check(0.0, 1.5, scan_with([(1.2, 0.0)]), measured_speed_mps=1.5)
    assert v.intervened and v.speed_mps == 0.0 and v.reason == "brake"
    assert v.free_m == pytest.approx(1.2 - 0.43, abs=0.06)


def test_supervisor_slows_then_leaves_clear_paths_alone():
    sup = SafetySupervisor()
    slow = sup.check(0.0, 1.5, scan_with([(2.8, 0.0)]), measured_speed_mps=1.0)
    assert slow.intervened and 0 < slow.speed_mps <= 0.5 and slow.reason == "slow"
    clear = sup.check(0.0, 1.5, scan_with([(1.5, 1.0), (6.0, 0.0)]), measured_speed_mps=1.5)
    assert not clear.intervened and clear.speed_mps == 1.5
    assert sup.interventions == 1


def test_supervisor_follows_the_steering_arc():
    sup = SafetySupervisor()
    # an obstacle ahead-left is in the way only when turning left
    scan = scan_with([(1.3, 0.55)])
    assert sup.check(0.35, 1.0, scan, 1.0).intervened
    assert not sup.check(-0.35, 1.0, scan, 1.0).intervened


def test_supervisor_matches_an_independent_oracle_when_driving_straight():
    """Straight ahead the corridor is a rectangle: stop when the nearest return in it leaves
    less than the clearance or under ttc_brake_s at the commanded speed, else at most the
    speed that can still stop in the room (and the slow cap under ttc_slow_s)."""
    cfg, g = SupervisorConfig(), SafetySupervisor().geometry
    sup = SafetySupervisor(cfg)
    rng = np.random.default_rng(0)
    braked = passed = 0
    for _ in range(300):
        pts = rng.uniform([0.3, -1.0], [5.0, 1.0], size=(rng.integers(1, 6), 2))
        speed = rng.uniform(0.3, 1.5)
        scan = scan_with(pts)
        # the scan's beams quantise the points: recover them as the supervisor sees them
        seen = sup.points(scan)
        inside = (np.abs(seen[:, 1]) < g.half_width_m + cfg.corridor_half_width_m) & (
            seen[:, 0] - g.front_m > -0.05) & (seen[:, 0] - g.front_m < cfg.lookahead_m)
        room = (max((seen[inside, 0] - g.front_m).min(), 0.0) if inside.any() else np.inf
                ) - cfg.min_clearance_m
        v = sup.check(0.0, speed, scan, speed)
        if room <= 0 or room / speed < cfg.ttc_brake_s:
            assert v.speed_mps == 0.0 and v.intervened, (pts, speed, room)
            braked += 1
        else:
            cap = np.sqrt(2 * cfg.decel_mps2 * room)
            if room / speed < cfg.ttc_slow_s:
                cap = min(cap, cfg.slow_speed_mps)
            assert v.speed_mps == pytest.approx(min(cap, speed)), (pts, speed, room)
            passed += 1
    assert braked > 30 and passed > 30  # both branches were exercised


def test_the_lidar_mount_moves_the_supervisors_rays():
    from firmware_bridge.geometry import CarGeometry, Mount

    # a return at the LiDAR's own 180-degree bearing, 1 m away
    ranges = np.zeros(360, np.float32)
    ranges[0] = 1.0  # beam 0 looks along -pi in the sensor frame
    scan = LaserScan(0.0, -np.pi, 2 * np.pi / 360, 0.1, 8.0, ranges)
    forward = SafetySupervisor(geometry=CarGeometry())  # mark ahead: the return is behind
    backward = SafetySupervisor(geometry=CarGeometry(lidar_mount=Mount(x=0.265, z=0.325,
                                                                        yaw=np.pi)))
    assert not forward.check(0.0, 1.0, scan, 1.0).intervened
    v = backward.check(0.0, 1.0, scan, 1.0)  # mounted backwards: the return is dead ahead
    assert v.intervened and v.speed_mps == 0.0
    assert backward.points(scan)[0] == pytest.approx([0.265 + 1.0, 0.0], abs=1e-6)


def test_disabled_supervisor_never_intervenes():
    sup = SafetySupervisor(SupervisorConfig(enabled=False))
    assert not sup.check(0.0, 1.5, scan_with([(0.6, 0.0)]), 1.5).intervened
