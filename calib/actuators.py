"""``calib actuators``: steering gain, offset and limits, the speed map, acceleration limits.

    python -m calib actuators --profile cars/red/car.toml                  # a Rover: live
    python -m calib actuators --profile cars/blue/car.toml --poses udp:0.0.0.0:9870   # a VESC
    python -m calib actuators --profile cars/blue/car.toml --log calib.mcap           # offline

Live, the command drives step tests through the bridge (calib/stepdrive.py: the safety layer
on, speed clamped to ``--max-speed``, e-stop on a key, a geofence) and records what an
independent source measures; ``--log`` analyses a recording instead (calib/recording.py).
The fits are in calib/actuator_fit.py. What is written, with the profile's names:

- a VESC (``backend = "can"``): ``vehicle.vesc`` servo_gain, servo_offset, servo_min, servo_max,
  erpm_per_mps (and speed_at_full_duty_mps in duty mode); ``vehicle.limits`` steering_max_rad,
  accel_mps2, decel_mps2;
- an ArduPilot Rover: ``vehicle.mavlink`` rc_full_steering_rad, rc_full_throttle_mps,
  ``rc_steering.trim`` (from RC override in MANUAL) and wp_speed_mps (in GUIDED, when the
  profile drives with the attitude style); ``vehicle.limits`` as above.

How the steering is seen, and the limits of it:
- Rover: the autopilot's own pose (LOCAL_POSITION_NED with ATTITUDE's heading, its EKF) and
  speed, which do not depend on the RC mapping. The curvature is heading change per metre, so
  it needs no clock; it is only as good as the EKF's heading (compass, GPS).
- VESC: the VESC reports motor speed only, nothing about the servo, so a pose source outside
  the car is required: ``--poses udp:HOST:PORT`` (JSON datagrams from a motion-capture or LiDAR
  SLAM tracker, or the twin) or a ``--log`` with such poses. Dead-reckoned poses would only
  return the mapping they assumed. The motor constant is the VESC's ERPM against that
  tracker's ground speed, so wheel slip (a slippery floor, hard acceleration) biases it.
- Acceleration and braking are the slopes of the measured speed in the middle of each step;
  with a tracker they are differentiated positions (a noisy tracker needs longer steps).
"""

from __future__ import annotations

import argparse
import signal
import sys
import threading
from collections.abc import Callable
from pathlib import Path
from typing import Any

from calib.actuator_fit import Result, fit_all
from calib.common import CalibError, print_json, progress_enabled, wheelbase_m
from calib.recording import Timeline, read_log, write_log
from calib.stepdrive import (
    EstopKeys,
    Guards,
    PlanSettings,
    PoseSource,
    TelemetryPoses,
    UdpPoses,
    phases_for,
    plan_seconds,
)
from firmware_bridge.config import BridgeConfig


def run_step_tests(cfg: BridgeConfig, settings: PlanSettings, servo_range: tuple[float, float],
                   poses: Callable[[Any], PoseSource], guards: Guards,
                   rate_hz: float = 50.0, show: bool = False) -> list[Timeline]:
    """Every phase: connect with its calibration config, drive its plan, close (neutral,
    disarm). ``poses(vehicle)`` makes the pose source for a connected vehicle; one ``guards``
    watches all phases (the area is where the first one started)."""
    from calib.stepdrive import drive
    from firmware_bridge.connect import open_vehicle

    timelines = []
    for phase in phases_for(cfg, settings, servo_range):
        vehicle = open_vehicle(config=phase.config)
        source = None
        try:
            vehicle.connect()
            source = poses(vehicle)
            tl = Timeline(phase.name, phase.config)
            drive(vehicle, tl, phase.segments, source, guards, rate_hz, show)
            timelines.append(tl)
        finally:
            if source is not None:
                source.close()
            vehicle.close()
    return timelines


def json_updates(result: Result) -> dict:
    """The updates nested as the profile nests them: {"vehicle": {"vesc": {...}, ...}}."""
    out: dict = {}
    for table, values in result.updates.items():
        node = out
        for part in table.split("."):
            node = node.setdefault(part, {})
        node.update(values)
    return out


# -- command --------------------------------------------------------------------------------

def _pair(text: str) -> tuple[float, float]:
    try:
        lo, hi = (float(v) for v in text.split(","))
    except ValueError:
        raise argparse.ArgumentTypeError(f"want LO,HI, e.g. 0.1,0.9; got {text!r}") from None
    if not 0.0 <= lo < hi <= 1.0:
        raise argparse.ArgumentTypeError(f"need 0 <= LO < HI <= 1, got {text!r}")
    return lo, hi



def _points(text: str) -> int:
    if not text.isdigit() or int(text) < 5:
        raise argparse.ArgumentTypeError(f"want a whole number >= 5, got {text!r}")
    return int(text)


def register(sub) -> None:
    from calib.args import add_progress_flags
    from calib.common import summary
    from onboard.argtypes import positive_float

    p = sub.add_parser("actuators", help="steering, speed map and acceleration limits from "
                       "step tests or a recorded drive",
                       description=summary(__doc__) + " Writes vehicle.vesc or "
                       "vehicle.mavlink, and vehicle.limits.")
    p.add_argument("--profile", type=Path, required=True, metavar="FILE",
                   help="the car profile (car.toml or its folder)")
    p.add_argument("--link", metavar="URL", help="vehicle link URL (default: vehicle.url)")
    p.add_argument("--log", type=Path, metavar="FILE", help="analyse this MCAP recording "
                   "instead of driving (calib --record output, or /pose + /agent/decision)")
    p.add_argument("--record", type=Path, metavar="FILE", help="save the step tests as MCAP")
    p.add_argument("--poses", default="vehicle", metavar="SOURCE",
                   help="pose source: vehicle (the autopilot's, default) or udp:HOST:PORT")
    p.add_argument("--max-speed", type=positive_float, default=1.0,
                   help="speed clamp during the tests, m/s (default 1.0)")
    p.add_argument("--sweep-speed", type=positive_float, default=0.4,
                   help="speed of the steering sweep, m/s (default 0.4)")
    p.add_argument("--points", type=_points, default=11, help="steering positions (default 11)")
    p.add_argument("--hold", type=positive_float, default=2.0, metavar="S",
                   help="seconds each command is held (default 2.0)")
    p.add_argument("--settle", type=positive_float, default=1.0, metavar="S",
                   help="seconds of each hold not measured (default 1.0)")
    p.add_argument("--brake", type=positive_float, default=1.5, metavar="S",
                   help="seconds standing still between speed steps (default 1.5)")
    p.add_argument("--servo-range", type=_pair, default=(0.1, 0.9), metavar="LO,HI",
                   help="VESC: servo positions swept (default 0.1,0.9)")
    p.add_argument("--area-m", type=positive_float, default=6.0, metavar="R",
                   help="e-stop when the car is farther than R m from its start (default 6)")
    p.add_argument("--rate", type=positive_float, default=50.0, metavar="HZ",
                   help="command rate (default 50)")
    p.add_argument("--yes", action="store_true",
                   help="the area is clear: start without asking (needed without a terminal)")
    p.add_argument("--json", action="store_true",
                   help="print the values written, nested with the profile's names")
    add_progress_flags(p)
    p.set_defaults(func=run)


def _pose_factory(spec: str) -> Callable[[Any], PoseSource]:
    if spec == "vehicle":
        return TelemetryPoses
    if spec.startswith("udp:"):
        address = spec[4:]
        return lambda vehicle: UdpPoses(address)
    raise CalibError(f"--poses {spec!r}: use vehicle or udp:HOST:PORT")


def _sigterm_stops() -> Callable[[], None]:
    """SIGTERM becomes SystemExit while the car drives, so the bridge's close() sends neutral
    and disarms (instead of the process vanishing and the firmware's timeout stopping it).
    Returns the undo; a no-op off the main thread."""
    if threading.current_thread() is not threading.main_thread():
        return lambda: None
    old = signal.getsignal(signal.SIGTERM)

    def handler(signum: int, frame: object) -> None:
        raise SystemExit(128 + signum)

    signal.signal(signal.SIGTERM, handler)
    return lambda: signal.signal(signal.SIGTERM, old)


def _confirm(args: argparse.Namespace, seconds: float) -> None:
    what = (f"the car will drive step tests for about {seconds:.0f} s at up to "
            f"{args.max_speed:g} m/s within {args.area_m:g} m of where it stands")
    if args.yes:
        return
    if not sys.stdin.isatty():
        raise CalibError(f"{what}; pass --yes once the area is clear (no terminal to ask on)")
    print(f"{what}. E-stop: e, space or q. Clear area? Enter to start, Ctrl-C to cancel: ",
          end="", file=sys.stderr, flush=True)
    sys.stdin.readline()


def _drive_live(args: argparse.Namespace, cfg: BridgeConfig, settings: PlanSettings
                ) -> list[Timeline]:
    """The step tests on the car (confirmed, e-stop keys and SIGTERM handling in place)."""
    if cfg.link == "can" and args.poses == "vehicle":
        raise CalibError("a VESC reports no pose, so its steering cannot be seen: give "
                         "--poses udp:HOST:PORT (a tracker) or --log of a drive with poses")
    total = sum(plan_seconds(p) for p in phases_for(cfg, settings, args.servo_range))
    _confirm(args, total)
    keys = EstopKeys()
    restore = _sigterm_stops()
    if not keys.active:
        print("note: no terminal, so no e-stop key: Ctrl-C (SIGINT) e-stops the car",
              file=sys.stderr)
    try:
        timelines = run_step_tests(cfg, settings, args.servo_range, _pose_factory(args.poses),
                                   Guards(args.max_speed, args.area_m, keys), args.rate,
                                   progress_enabled(args.progress))
    finally:
        keys.close()
        restore()
    if args.record is not None:
        write_log(args.record, timelines)
    return timelines


def _timelines(args: argparse.Namespace, cfg: BridgeConfig) -> list[Timeline]:
    if args.settle >= args.hold:
        raise CalibError(f"--settle {args.settle:g} must be shorter than --hold {args.hold:g}")
    if cfg.link == "mavlink" and args.poses != "vehicle":
        raise CalibError("--poses is for a VESC car; a Rover's autopilot gives its own pose")
    if args.log is None:
        settings = PlanSettings(args.max_speed, args.sweep_speed, args.points, args.hold,
                                args.brake)
        return _drive_live(args, cfg, settings)
    phase = "vesc" if cfg.link == "can" else (
        "guided" if cfg.mavlink.command_style == "attitude" else "rc")
    return read_log(args.log, cfg, phase)


def run(args: argparse.Namespace) -> int:
    from calib.common import load
    from calib.profile_edit import update_profile

    profile = load(args.profile)
    cfg = profile.vehicle.bridge_config()
    if args.link:
        cfg = cfg.with_url(cfg.link, args.link)
    timelines = _timelines(args, cfg)
    result = fit_all(timelines, args.settle, wheelbase_m(profile))
    if not result.updates:
        raise CalibError("nothing could be measured; the profile is unchanged")
    written = update_profile(args.profile, result.updates)
    if args.json:
        print_json({**json_updates(result), "notes": result.notes})
        return 0
    print(f"actuators ({', '.join(t.phase for t in timelines)}):")
    for table, values in result.updates.items():
        print(f"  [{table}] " + "  ".join(f"{k} = {v}" for k, v in values.items()))
    for n in result.notes:
        print(f"  note: {n}")
    print(f"wrote {', '.join(result.updates)} to {written.path} (backup {written.backup.name})")
    return 0
