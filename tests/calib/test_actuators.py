"""calib actuators: against the twin with deliberately changed car parameters (servo offset,
gain, motor constant, steering stop, acceleration, RC trim, WP_SPEED), the recovered values are
within 5 %, and the profile they write makes the twin track a route as well as the truth."""

from __future__ import annotations

import json
import uuid
from dataclasses import dataclass

import numpy as np
import pytest
from mcap.writer import Writer

from calib.actuator_fit import fit_linear_with_stops, fit_trim
from calib.common import CalibError
from calib.recording import pose_message
from calib.stepdrive import Guards, PoseReading, Segment, drive
from firmware_bridge.config import BridgeConfig
from firmware_bridge.geometry import DEFAULT_GEOMETRY
from onboard.profile import load_profile
from sim.devices.mavlink_rover import MavlinkRover, RoverConfig
from sim.serve import KinematicTwin
from sim.types import Command
from tests.calib.conftest import one_line_error, run_cli, within
from tests.calib.twin_rigs import (
    TRUE_SERVO_RANGE,
    TRUE_TWIN,
    TRUE_VESC,
    LockstepVesc,
    TruthSender,
    free_udp_port,
    pure_pursuit,
    realtime_vesc,
    s_route,
    true_vesc_config,
)
from tests.firmware_bridge.bridge_rig import Rig

# short holds keep the test quick (the defaults suit a real car: 2 s holds, 1 s settling)
FAST = ["--hold", "0.5", "--settle", "0.2", "--brake", "0.4", "--max-speed", "0.8",
        "--points", "7", "--yes"]
TRUE_ROVER = {"steering": 0.40, "throttle": 3.2, "trim": 1530, "wp_speed": 1.6}


def check_vesc(vesc: dict, limits: dict, servo_limits: bool = True) -> None:
    assert within(vesc["servo_gain"], TRUE_VESC.servo_gain, 0.05), vesc
    assert within(vesc["servo_offset"], TRUE_VESC.servo_offset, 0.05), vesc
    assert within(vesc["erpm_per_mps"], TRUE_VESC.erpm_per_mps, 0.05), vesc
    if servo_limits:
        assert within(vesc["servo_min"], TRUE_SERVO_RANGE[0], 0.05), vesc
        assert within(vesc["servo_max"], TRUE_SERVO_RANGE[1], 0.05), vesc
        assert within(limits["steering_max_rad"], TRUE_VESC.steering_max_rad, 0.05), limits
    assert within(limits["accel_mps2"], TRUE_TWIN["accel_mps2"], 0.05), limits
    assert within(limits["decel_mps2"], TRUE_TWIN["decel_mps2"], 0.05), limits


# -- a VESC car, live through the bridge ----------------------------------------------------

def test_vesc_step_tests_through_the_bridge_recover_the_car_and_track_a_route(can_profile,
                                                                               capsys):
    channel = uuid.uuid4().hex
    rig = realtime_vesc(channel)
    port = free_udp_port()
    tracker = TruthSender(rig, port)  # a motion-capture system sending the car's pose
    try:
        code, out, err = run_cli(capsys, "actuators", "--profile", can_profile, "--link",
                                 f"can:virtual:{channel}", "--poses", f"udp:127.0.0.1:{port}",
                                 *FAST, "--points", 5, "--json")
    finally:
        tracker.close()
        rig.close()
        rig.bus.shutdown()
    assert code == 0, err
    assert set(out["vehicle"]) == {"vesc", "limits"}
    check_vesc(out["vehicle"]["vesc"], out["vehicle"]["limits"])
    profile = load_profile(can_profile)
    assert profile.vehicle.vesc.servo_gain == out["vehicle"]["vesc"]["servo_gain"]
    assert "# servo position per radian of wheel angle" in can_profile.read_text()

    route = s_route()
    calibrated = profile.vehicle.bridge_config()
    truth = true_vesc_config(calibrated)
    default = load_profile(can_profile.with_name(next(
        p.name for p in can_profile.parent.glob("car.toml.*.bak")))).vehicle.bridge_config()
    runs = {}
    for name, cfg in (("truth", truth), ("calibrated", calibrated), ("default", default)):
        car = LockstepVesc(cfg)
        runs[name] = pure_pursuit(car.step, route)
        car.close()
    assert all(r.done for r in runs.values())
    assert runs["calibrated"].mean_error_m <= 1.1 * runs["truth"].mean_error_m + 0.002, runs
    assert runs["calibrated"].max_error_m <= 1.1 * runs["truth"].max_error_m + 0.005, runs
    assert within(runs["calibrated"].seconds, runs["truth"].seconds, 0.02), runs
    # the test can tell: the uncalibrated profile tracks visibly worse
    assert runs["default"].mean_error_m > 1.5 * runs["truth"].mean_error_m, runs
    assert runs["default"].seconds > 1.08 * runs["truth"].seconds, runs


def test_a_vesc_without_a_pose_source_cannot_be_calibrated_live(can_profile, capsys):
    line = one_line_error(capsys, "actuators", "--profile", can_profile, *FAST)
    assert "a VESC reports no pose" in line and "--poses udp:" in line


# -- a recorded drive -----------------------------------------------------------------------

def record_drive(path, cfg: BridgeConfig) -> None:
    """A drive through the profile's own mapping, recorded as onboard does (/pose,
    /agent/decision): a steering sweep at 0.5 m/s, then speed steps on a gentle curve."""
    plan = [Segment(s, 0.5, 1.0) for s in np.linspace(-0.45, 0.45, 11)]
    for v in (0.6, 0.9, 1.2):
        plan += [Segment(0.1, v, 1.0), Segment(0.1, 0.0, 0.8)]
    car = LockstepVesc(cfg)
    with open(path, "wb") as f:
        w = Writer(f)
        w.start()
        schema = w.register_schema("x", "jsonschema", b"{}")
        pose = w.register_channel("/pose", "json", schema)
        decision = w.register_channel("/agent/decision", "json", schema)
        for seg in plan:
            ns = int(round(car.t * 1e9))
            w.add_message(decision, ns, json.dumps({"steering_rad": seg.steering,
                                                    "speed_mps": seg.speed}).encode(), ns)
            for _ in range(int(round(seg.seconds / 0.01))):
                s = car.step(seg.steering, seg.speed)
                ns = int(round(s.t * 1e9))
                msg = pose_message(s.t, s.pose.x, s.pose.y, s.pose.yaw)
                w.add_message(pose, ns, json.dumps(msg).encode(), ns)
        w.finish()
    car.close()


def test_a_recorded_drive_gives_the_same_calibration(can_profile, tmp_path, capsys):
    log = tmp_path / "drive.mcap"
    record_drive(log, load_profile(can_profile).vehicle.bridge_config())
    code, out, err = run_cli(capsys, "actuators", "--profile", can_profile, "--log", log,
                             "--settle", 0.5, "--json")
    assert code == 0, err
    vesc, limits = out["vehicle"]["vesc"], out["vehicle"]["limits"]
    # the drive's +-0.45 rad reached the steering's stop on one side only: that side is the
    # limit, the other is what the drive reached, and the note says so
    check_vesc(vesc, limits, servo_limits=False)
    reached = (0.5 + 0.75 * 0.45 - TRUE_VESC.servo_offset) / -TRUE_VESC.servo_gain
    assert within(limits["steering_max_rad"], reached, 0.05)
    lo, hi = sorted(vesc["servo_offset"] + s * vesc["servo_gain"] * limits["steering_max_rad"]
                    for s in (1, -1))
    assert (vesc["servo_min"], vesc["servo_max"]) == pytest.approx((lo, hi), abs=1e-5)
    assert any("did not reach its stop at the high servo end" in n for n in out["notes"])


def test_logs_without_poses_or_commands_are_refused(can_profile, tmp_path, capsys):
    log = tmp_path / "empty.mcap"
    with open(log, "wb") as f:
        w = Writer(f)
        w.start()
        w.finish()
    assert "needs poses on /pose" in one_line_error(capsys, "actuators", "--profile",
                                                    can_profile, "--log", log)
    (tmp_path / "junk.mcap").write_bytes(b"not an mcap file")
    assert "not a readable MCAP" in one_line_error(capsys, "actuators", "--profile",
                                                   can_profile, "--log", tmp_path / "junk.mcap")


# -- an ArduPilot Rover, live through the bridge --------------------------------------------

def test_rover_step_tests_recover_trim_full_stick_throttle_and_wp_speed(rover_profile,
                                                                        tmp_path, capsys):
    device = MavlinkRover(("127.0.0.1", 0), params={"RC1_TRIM": TRUE_ROVER["trim"],
                                                     "WP_SPEED": TRUE_ROVER["wp_speed"]},
                          config=RoverConfig(steering_max_rad=TRUE_ROVER["steering"],
                                             full_throttle_mps=TRUE_ROVER["throttle"],
                                             throttle_tau_s=0.0))
    # its owner lets the uncalibrated limit reach half stick (1.6 m/s) and steps up to 1.5 m/s:
    # a braking ramp then lasts 0.2-0.4 s, 10-20 poses at 50 Hz, so a loaded machine's few ms
    # of jitter cost under 3 % (steps to 0.8 m/s, 5 poses, came out 10 % off under load);
    # the attitude style, whose thrust is a fraction of WP_SPEED, has WP_SPEED measured too
    text = rover_profile.read_text()
    assert "uncalibrated_throttle_max = 0.08" in text and 'command_style = "velocity"' in text
    rover_profile.write_text(text.replace("uncalibrated_throttle_max = 0.08",
                                          "uncalibrated_throttle_max = 0.5")
                             .replace('command_style = "velocity"', 'command_style = "attitude"'))
    rig = Rig(device, twin=KinematicTwin(period_s=0.01, **TRUE_TWIN), period_s=0.01).start()
    host, port = device.address
    record = tmp_path / "steps.mcap"
    try:
        code, out, err = run_cli(capsys, "actuators", "--profile", rover_profile, "--link",
                                 f"udpout:{host}:{port}", "--record", record, *FAST,
                                 "--max-speed", "1.5", "--json")
    finally:
        rig.close()
    assert code == 0, err
    mav, limits = out["vehicle"]["mavlink"], out["vehicle"]["limits"]
    # the trim within 2 % of the stick's half range (400 us): 0.2 degrees of wheel angle
    assert abs(mav["rc_steering"]["trim"] - TRUE_ROVER["trim"]) <= 8, mav
    assert within(mav["rc_full_steering_rad"], TRUE_ROVER["steering"], 0.05), mav
    assert within(mav["rc_full_throttle_mps"], TRUE_ROVER["throttle"], 0.05), mav
    assert within(mav["wp_speed_mps"], TRUE_ROVER["wp_speed"], 0.05), mav
    assert within(limits["accel_mps2"], TRUE_TWIN["accel_mps2"], 0.05), limits
    assert within(limits["decel_mps2"], TRUE_TWIN["decel_mps2"], 0.05), limits
    p = load_profile(rover_profile).vehicle.mavlink
    assert p.rc_steering.trim == mav["rc_steering"]["trim"] and p.rc_steering.min == 1100
    # the recording of the step tests gives the same answer offline
    code, again, _ = run_cli(capsys, "actuators", "--profile", rover_profile, "--log", record,
                             "--settle", 0.2, "--json")
    assert code == 0 and again["vehicle"] == out["vehicle"]


def test_an_uncalibrated_rover_at_the_profiles_defaults(rover_profile, tmp_path, capsys):
    """A new profile (velocity style: the RC phase only; the throttle uncalibrated, capped at
    8 %) against Rover's defaults (RCn_DZ 30 us; open-loop MANUAL, 20 m/s at full stick):
    the steps and the sweep must move the car, past the dead zone and under --max-speed."""
    device = MavlinkRover(("127.0.0.1", 0), params={"RC1_TRIM": 1512},
                          config=RoverConfig(throttle_tau_s=0.0))
    rig = Rig(device, twin=KinematicTwin(period_s=0.01, **TRUE_TWIN), period_s=0.01).start()
    host, port = device.address
    try:
        code, out, err = run_cli(capsys, "actuators", "--profile", rover_profile, "--link",
                                 f"udpout:{host}:{port}", *FAST, "--json")
    finally:
        rig.close()
    assert code == 0, err
    mav = out["vehicle"]["mavlink"]
    assert abs(mav["rc_steering"]["trim"] - 1512) <= 8, mav
    assert within(mav["rc_full_steering_rad"], RoverConfig().steering_max_rad, 0.05), mav
    assert within(mav["rc_full_throttle_mps"], RoverConfig().full_throttle_mps, 0.05), mav


def test_an_uncalibrated_rc_plan_sends_the_stick_the_profile_would():
    """--max-speed below the profile's limit is a smaller stick, not the whole uncalibrated cap
    (which the limit maps to): the cap at 0.8 m/s would have been 1.9x too fast."""
    from calib.stepdrive import PlanSettings, rc_plan

    cfg = BridgeConfig.model_validate({"mavlink": {"command_style": "rc_override"}})
    for max_speed in (0.5, 0.8, 1.5, 3.0):
        phase = rc_plan(cfg, PlanSettings(max_speed=max_speed))
        m, top = phase.config.mavlink, phase.config.limits.speed_max_mps
        sent = max(m.throttle_stick(min(seg.speed, top), top) for seg in phase.segments)
        want = cfg.mavlink.throttle_stick(min(max_speed, cfg.limits.speed_max_mps),
                                          cfg.limits.speed_max_mps)
        assert sent == pytest.approx(want), max_speed


# -- the guards and the fits ----------------------------------------------------------------

@dataclass
class FakeTelemetry:
    speed_mps: float | None = 0.0
    pose: object = None


class FakeVehicle:
    def __init__(self) -> None:
        self.commands, self.estops, self.armed = [], 0, False

    def arm(self) -> None:
        self.armed = True

    def command(self, steering: float, speed: float) -> None:
        self.commands.append((steering, speed))

    def telemetry(self) -> FakeTelemetry:
        return FakeTelemetry()

    def estop(self) -> None:
        self.estops += 1


class Track:
    """Poses of a car driving straight along x at ``speed`` m/s, 100 Hz."""

    def __init__(self, speed: float) -> None:
        self.speed, self.t = speed, 0.0

    def read(self) -> PoseReading:
        self.t += 0.01
        return PoseReading(self.t, self.speed * self.t, 0.0, 0.0)

    def close(self) -> None:
        pass


class Keys:
    def __init__(self, after: int) -> None:
        self.n = after

    def pressed(self) -> bool:
        self.n -= 1
        return self.n < 0


@pytest.mark.parametrize("speed,area,keys,reason", [
    (2.0, None, None, "exceeds 1.3 x --max-speed"),
    (0.9, 0.5, None, "left the test area"),
    (0.5, None, Keys(after=5), "e-stop key pressed"),
])
def test_guards_estop_the_car(speed, area, keys, reason):
    from calib.recording import Timeline

    car = FakeVehicle()
    with pytest.raises(CalibError, match=reason):
        drive(car, Timeline("vesc", BridgeConfig()), [Segment(0.0, 0.8, 2.0)], Track(speed),
              Guards(1.0, area, keys), rate_hz=200.0)
    assert car.estops == 1 and car.armed
    assert len(car.commands) < 400  # stopped early


class Freezes(Track):
    """A tracker that stops sending after ``n`` poses (its last pose stays the newest)."""

    def __init__(self, n: int) -> None:
        super().__init__(0.5)
        self.n, self.last = n, None

    def read(self) -> PoseReading | None:
        if self.n > 0:
            self.n -= 1
            self.last = super().read()
        return self.last


def test_a_silent_pose_source_stops_the_car_and_none_at_all_never_moves_it():
    from calib.recording import Timeline

    car = FakeVehicle()
    with pytest.raises(CalibError, match="tracker went silent"):
        drive(car, Timeline("vesc", BridgeConfig()), [Segment(0.0, 0.5, 3.0)], Freezes(20),
              Guards(1.0, None), rate_hz=100.0)
    assert car.estops == 1
    car = FakeVehicle()
    with pytest.raises(CalibError, match="was not moved"):
        drive(car, Timeline("vesc", BridgeConfig()), [Segment(0.0, 0.5, 3.0)], Freezes(0),
              Guards(1.0, None), rate_hz=100.0, first_pose_s=0.1)
    assert not car.armed and not car.commands


def test_guards_let_a_good_drive_finish():
    from calib.recording import Timeline

    car = FakeVehicle()
    tl = drive(car, Timeline("vesc", BridgeConfig()), [Segment(0.1, 0.8, 0.1)], Track(0.8),
               Guards(1.0, 5.0, Keys(after=10**6)), rate_hz=200.0)
    assert car.estops == 0 and len(tl.samples) >= 15 and car.commands[-1] == (0.0, 0.0)


def test_steering_fit_finds_the_line_and_both_stops():
    raw = np.linspace(0.1, 0.9, 13)
    delta = np.clip((raw - 0.53) / -0.85, -0.38, 0.38)
    fit = fit_linear_with_stops(raw, delta)
    assert fit.gain == pytest.approx(-0.85) and fit.offset == pytest.approx(0.53)
    assert fit.limit_low == pytest.approx(0.38) and fit.limit_high == pytest.approx(-0.38)
    inner = fit_linear_with_stops(raw[3:10], delta[3:10])  # the sweep never reached a stop
    assert inner.limit_low is None and inner.limit_high is None
    with pytest.raises(CalibError, match="lie on a line"):
        fit_linear_with_stops(raw, np.sign(raw - 0.5) * 0.38 + 1e-3 * np.sin(40 * raw))


def test_trim_fit_is_exact_for_rovers_normalisation():
    from firmware_bridge.config import RcChannel

    ch = RcChannel()  # RCn_DZ 30, as Rover has it
    pwm = np.linspace(1100, 1900, 9)
    true_trim, full, dz = 1542, 0.41, 30

    def rover(p: float) -> float:  # RC_Channel::pwm_to_angle_dz_trim, in floats
        if p > true_trim + dz:
            return (p - true_trim - dz) / (1900 - true_trim - dz)
        if p < true_trim - dz:
            return (p - true_trim + dz) / (true_trim - dz - 1100)
        return 0.0
    n = np.array([rover(p) for p in pwm])
    trim, got, rms = fit_trim(pwm, -full * n, ch)
    assert trim == true_trim and got == pytest.approx(full) and rms < 1e-9


def test_actuator_user_errors(can_profile, rover_profile, capsys):
    assert "shorter than --hold" in one_line_error(
        capsys, "actuators", "--profile", can_profile, "--hold", 1, "--settle", 2, "--poses",
        "udp:127.0.0.1:0")
    assert "pass --yes" in one_line_error(capsys, "actuators", "--profile", rover_profile,
                                          "--link", "udpout:127.0.0.1:9")
    assert "--poses is for a VESC" in one_line_error(
        capsys, "actuators", "--profile", rover_profile, "--poses", "udp:127.0.0.1:0")
    assert "LO < HI" in one_line_error(capsys, "actuators", "--profile", can_profile,
                                       "--servo-range", "0.9,0.1")


def _twin_drive(cfg, segments, true_trim: int, full_rad: float, hz: float = 50.0):
    """Samples of a kinematic car driven by RC pulses (Rover's normalisation around
    ``true_trim``), poses and EKF speed at ``hz``: what a Rover recording holds, the heading
    (ATTITUDE, a separate message) one sample older than the position."""
    from calib.actuator_fit import steering_pulse
    from calib.recording import Sample

    ch = cfg.mavlink.rc_steering
    twin = KinematicTwin(period_s=1.0 / hz, **TRUE_TWIN)
    out, yaw = [], 0.0
    for steer_cmd, speed_cmd, seconds in segments:
        delta = -full_rad * ch.norm(steering_pulse(cfg, steer_cmd), true_trim)
        for _ in range(int(round(seconds * hz))):
            s = twin.step(Command(delta, speed_cmd))
            out.append(Sample(s.t, steer_cmd, speed_cmd, s.pose.x, s.pose.y, yaw, s.speed_mps))
            yaw = s.pose.yaw
    return out


def test_the_rc_steering_fit_leaves_out_windows_still_accelerating():
    """The speed steps drive on a gentle circle while the car accelerates: with the heading a
    sample older than the position, such a window's wheel angle reads small, which pulled the
    trim 3-5 us off on the twin. The fit uses the settled windows only, so the trim comes out
    exact beside those steps."""
    from calib.actuator_fit import fit_rc, windows
    from calib.recording import Timeline

    cfg = BridgeConfig.model_validate({"mavlink": {"command_style": "rc_override",
                                                   "rc_full_steering_rad": 1.0},
                                       "limits": {"steering_max_rad": 1.0}})
    steps = [(0.3, v, 0.5) for v in (0.75, 1.12, 1.5)] + [(0.3, 0.0, 0.5)]
    sweep = [(st, 0.4, 0.5) for st in np.linspace(-1.0, 1.0, 7)]
    tl = Timeline("rc", cfg, _twin_drive(cfg, steps + sweep, 1530, 0.40))
    ws = [w for w in windows(tl.samples, 0.2, DEFAULT_GEOMETRY.wheelbase_m) if w.delta is not None]
    assert sum(not w.steady for w in ws) >= 2  # the steps are in the recording
    fit = fit_rc(tl, 0.2, DEFAULT_GEOMETRY.wheelbase_m).updates
    assert abs(fit["vehicle.mavlink.rc_steering"]["trim"] - 1530) <= 1, fit
    assert fit["vehicle.mavlink"]["rc_full_steering_rad"] == pytest.approx(0.40, rel=0.01)
