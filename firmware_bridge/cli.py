"""``python -m firmware_bridge {probe,drive,install-deadman}`` (console script ``unilcd-bridge``).

probe: connect passively (no arming, no motion commands, no parameter writes), print what the
vehicle reports, its failsafe parameters, the deadman script's state and the last e-stop trip.
drive: a manual test drive through the full safety layer: a fixed command for N seconds, or the
keyboard. install-deadman: the autopilot-side deadman (firmware_bridge/deadman.lua). Errors a user can cause print one line ``error: <Type>: <message>`` and exit 1.
"""

from __future__ import annotations

import argparse
import contextlib
import json
import sys
import time
from typing import get_args

from firmware_bridge.config import BridgeConfig, CommandStyle, load_config
from firmware_bridge.connect import LINKS, make_link, open_vehicle
from firmware_bridge.errors import BridgeError, NotReadyError
from firmware_bridge.safety import last_trip, sigterm_to_exit
from firmware_bridge.schedule import RateLoop

PROBE_KEYS = ("vehicle_type", "mode", "armed", "speed_mps", "battery_V", "link_ok", "failsafes",
              "gcs_sysid", "deadman", "overspeed_guard", "last_trip")
URL_HELP = ("mavlink: udpout:HOST:PORT (vehicle listens, e.g. `python -m sim serve`), "
            "udpin:HOST:PORT, tcp:HOST:PORT, /dev/ttyACM0,115200; can: can:INTERFACE:CHANNEL, "
            "e.g. can:socketcan:can0, can:virtual:vesc0, can:udp_multicast:239.74.163.2")


def _common(p: argparse.ArgumentParser) -> None:
    p.add_argument("--link", choices=LINKS, default="mavlink", help="backend (default mavlink)")
    p.add_argument("--url", help=f"link URL; default from the config. {URL_HELP}")
    p.add_argument("--config", help="bridge config TOML ([limits], [mavlink], [vesc] tables)")
    p.add_argument("--style", choices=get_args(CommandStyle),
                   help="MAVLink command style (default from the config: velocity, the "
                        "firmware's speed loop in GUIDED; rc_override/manual_control are open-loop "
                        "MANUAL throttle, capped until `calib actuators` has run)")


def build_parser() -> argparse.ArgumentParser:
    ap = argparse.ArgumentParser(prog="python -m firmware_bridge",
                                 description="The car's low-level link: probe it or drive it.")
    sub = ap.add_subparsers(dest="cmd", required=True)
    p = sub.add_parser("probe", help="report vehicle type, mode, arming, speed, battery, link")
    _common(p)
    p.add_argument("--json", action="store_true", help=f"print one JSON object {PROBE_KEYS}")
    p.add_argument("--wait", type=float, default=1.0,
                   help="seconds to wait for telemetry after connecting (default 1)")
    d = sub.add_parser("drive", help="test drive with the safety layer on (arms the vehicle!)")
    _common(d)
    d.add_argument("--steering", type=float, default=0.0, help="wheel angle, rad, + = left")
    d.add_argument("--speed", type=float, default=0.0, help="m/s, clamped by the limits")
    d.add_argument("--seconds", type=float, default=5.0, help="duration of the fixed command")
    d.add_argument("--keyboard", action="store_true", help="teleoperate (w/a/s/d, space, e, r, q)")
    d.add_argument("--rate", type=float, default=20.0, help="agent command rate, Hz (default 20)")
    d.add_argument("--quiet", action="store_true", help="no telemetry lines")
    i = sub.add_parser(
        "install-deadman",
        help="put the deadman Lua script on an ArduPilot autopilot (stops the car when this "
             "computer's heartbeat is silent, even if the bridge is killed)")
    i.add_argument("--url", required=True, help=f"MAVLink URL of the autopilot. {URL_HELP}")
    i.add_argument("--silence-ms", type=int, default=500,
                   help="companion heartbeat silence that stops the car, ms (default 500; the "
                        "bridge sends 10 heartbeats/s)")
    i.add_argument("--dir", default="auto",
                   help="scripts folder on the autopilot (default auto: APM/scripts on a flight "
                        "controller, scripts in SITL)")
    i.add_argument("--no-reboot", action="store_true",
                   help="if SCR_ENABLE had to be turned on, do not reboot the autopilot")
    i.add_argument("--json", action="store_true", help="print the result as one JSON object")
    return ap


def _config(args: argparse.Namespace) -> BridgeConfig:
    cfg = load_config(args.config).with_url(args.link, args.url)
    if args.style:
        data = cfg.model_dump()
        data["mavlink"]["command_style"] = args.style
        cfg = BridgeConfig.model_validate(data)
    return cfg


def probe(args: argparse.Namespace) -> int:
    cfg = _config(args)
    link = make_link(cfg)
    passive = cfg.link == "mavlink"
    if passive:  # read the vehicle's failsafes, write nothing
        link.connect(configure=False)
    else:
        link.connect()
    try:
        deadline = time.monotonic() + max(args.wait, 0.0)
        while time.monotonic() < deadline:
            st = link.state()
            if st.speed_mps is not None and st.battery_V is not None:
                break
            time.sleep(0.02)
        st = link.state()
        extra = link.describe() if passive else \
            {"failsafes": None, "gcs_sysid": None, "deadman": None}  # the VESC has none
    finally:
        link.close()
    report = {"vehicle_type": st.vehicle_type, "mode": st.mode, "armed": st.armed,
              "speed_mps": st.speed_mps, "battery_V": st.battery_V, "link_ok": st.link_ok,
              **extra, "overspeed_guard": cfg.overspeed.model_dump(), "last_trip": last_trip()}
    if args.json:
        print(json.dumps(report))
    else:
        print(" ".join(f"{k}={v}" for k, v in report.items()))
    return 0


def _line(v) -> str:
    t = v.telemetry()
    speed = "n/a" if t.speed_mps is None else f"{t.speed_mps:+.2f}"
    batt = "n/a" if t.battery_V is None else f"{t.battery_V:.1f}"
    return (f"mode={t.mode} armed={t.armed} speed={speed} m/s battery={batt} V "
            f"cmd=({t.command.steering_rad:+.2f} rad, {t.command.speed_mps:+.2f} m/s) "
            f"link={'ok' if t.link_ok else 'LOST'}{' ESTOP' if t.estop else ''}")


def drive(args: argparse.Namespace) -> int:
    if args.keyboard and not sys.stdin.isatty():  # check before anything is armed
        raise BridgeError("--keyboard needs an interactive terminal on stdin")
    sigterm_to_exit()
    vehicle = open_vehicle(config=_config(args))
    period = 1.0 / max(args.rate, 1.0)
    with vehicle:
        for w in vehicle.link.warnings:
            print(f"warning: {w}", file=sys.stderr, flush=True)
        vehicle.arm()
        if args.keyboard:
            return _keyboard(vehicle, period, args.quiet)
        end = time.monotonic() + args.seconds
        next_print = time.monotonic()

        def tick(_k: int, now: float) -> bool:
            nonlocal next_print
            if now >= end:
                return False
            try:
                vehicle.command(args.steering, args.speed)
            except NotReadyError:
                t = vehicle.telemetry()
                if t.estop:
                    raise BridgeError(f"e-stop latched: {t.estop_reason}") from None
                raise
            if not args.quiet and time.monotonic() >= next_print:
                print(_line(vehicle), flush=True)
                next_print += 0.5
            return True

        RateLoop(1.0 / period).run(tick)
    return 0


def _keyboard(vehicle, period: float, quiet: bool) -> int:
    from firmware_bridge.keyboard import Teleop, raw_terminal, read_keys

    teleop = Teleop()
    print("w/s speed, a/d steer, space stop, e e-stop, r re-arm, q quit", flush=True)
    with raw_terminal():
        next_print = time.monotonic()
        while True:
            for key in read_keys(period):
                action = teleop.apply(key)
                if action == "quit":
                    return 0
                if action == "estop":
                    vehicle.estop()
                elif action == "rearm":
                    vehicle.clear_estop()
                    vehicle.arm()
            # not ready (e.g. e-stop latched) shows in the status line; neutral is sent meanwhile
            with contextlib.suppress(NotReadyError):
                vehicle.command(teleop.steering_rad, teleop.speed_mps)
            if not quiet and time.monotonic() >= next_print:
                print("\r" + _line(vehicle), end="", flush=True)
                next_print += 0.5


def install_deadman(args: argparse.Namespace) -> int:
    from firmware_bridge.deadman import DeadmanSettings, install

    result = install(args.url, DeadmanSettings(silence_ms=args.silence_ms), folder=args.dir,
                     reboot=not args.no_reboot)
    if args.json:
        print(json.dumps(result))
    else:
        print(" ".join(f"{k}={v}" for k, v in result.items()))
    return 0


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    commands = {"probe": probe, "drive": drive, "install-deadman": install_deadman}
    try:
        return commands[args.cmd](args)
    except BridgeError as e:
        print(f"error: {type(e).__name__}: {e}", file=sys.stderr)
        return 1
    except (KeyboardInterrupt, SystemExit) as e:
        return e.code if isinstance(e, SystemExit) and isinstance(e.code, int) else 130
    except OSError as e:
        print(f"error: {type(e).__name__}: {e}", file=sys.stderr)
        return 1


if __name__ == "__main__":
    sys.exit(main())
