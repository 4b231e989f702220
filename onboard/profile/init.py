"""``python -m onboard init DIR [--twin]``: write a commented car profile to edit."""

from __future__ import annotations

import argparse
import json
import os
from pathlib import Path

from onboard.profile.loading import ProfileError, default_profile, load_profile, twin_profile
from onboard.profile.render import render_profile_toml
from onboard.profile.schema import BACKENDS, CAR_URLS, PROFILE_NAME


def register(subparsers: argparse._SubParsersAction) -> None:
    p = subparsers.add_parser(
        "init", help="write a commented car profile DIR/car.toml",
        description="Write DIR/car.toml: a commented profile with every setting at its default, "
                    "ready to edit: a real car (ports, calibration, cloud address), or with "
                    "--twin one whose buses and sensors point at `python -m sim serve`.")
    p.add_argument("dir", metavar="DIR", type=Path, help="the car's folder (created if missing)")
    p.add_argument("--vehicle", choices=BACKENDS, default="mavlink",
                   help="vehicle link: mavlink (ArduPilot Rover) or can (VESC); default mavlink")
    p.add_argument("--twin", action="store_true",
                   help="a profile for the twin: sensors from `sim serve --link`, the bus to its "
                        "mock Rover or VESC, lockstep")
    p.add_argument("--realtime", action="store_true",
                   help="with --twin: the twin runs on the wall clock (`sim serve --realtime`)")
    p.add_argument("--force", action="store_true", help="overwrite an existing car.toml")
    p.add_argument("--json", action="store_true", help="print the result as JSON")
    p.set_defaults(func=_cmd_init)


def init_profile(folder: str | Path, vehicle: str = "mavlink", force: bool = False,
                 twin: bool = False, lockstep: bool = True) -> Path:
    """Write FOLDER/car.toml for ``vehicle`` (a real car, or the twin); refuse to overwrite
    unless ``force``. What is written must load back."""
    folder = Path(folder).expanduser()
    path = folder / PROFILE_NAME
    if path.exists() and not force:
        raise ProfileError(f"{path} already exists; edit it, or pass --force to overwrite it")
    base = folder.resolve()
    profile = (twin_profile(vehicle, lockstep=lockstep, base_dir=base) if twin
               else default_profile(vehicle, base_dir=base))
    try:
        folder.mkdir(parents=True, exist_ok=True)
        text = render_profile_toml(profile, relative_to=folder)
        tmp = path.with_name(f".{PROFILE_NAME}.tmp")
        tmp.write_text(text, encoding="utf-8")
        os.replace(tmp, path)
    except OSError as e:
        raise ProfileError(f"cannot write {path}: {e.strerror or e}") from None
    load_profile(path)
    return path


def _cmd_init(args: argparse.Namespace) -> int:
    if args.realtime and not args.twin:
        raise ProfileError("--realtime applies to --twin profiles only")
    path = init_profile(args.dir, args.vehicle, args.force, twin=args.twin,
                        lockstep=not args.realtime)
    if args.json:
        print(json.dumps({"path": str(path), "vehicle": args.vehicle, "twin": args.twin}))
        return 0
    if args.twin:
        mode = "--realtime" if args.realtime else "(lockstep)"
        device = "mavlink" if args.vehicle == "mavlink" else "vesc"
        print(f"wrote {path} (the twin, {args.vehicle}). Start the twin, then drive:\n"
              f"  python -m sim serve --vehicle {device} --link 127.0.0.1:7500 {mode}\n"
              f"  python -m onboard drive --profile {path}\n"
              "(`python -m sim demo` does both, with a cloud server, for every router)")
        return 0
    port = "the autopilot's port" if args.vehicle == "mavlink" else "the CAN interface"
    print(f"wrote {path} ({args.vehicle} car). Edit next:\n"
          f"  [vehicle] url        {port} (now {CAR_URLS[args.vehicle]}) and [vehicle.limits]\n"
          "  [car]     geometry   wheelbase, footprint, camera and LiDAR mounts\n"
          "  [camera]  source     device index, video file or GStreamer pipeline; intrinsics and\n"
          "                       distortion from `python -m calib camera`\n"
          "  [lidar]   source     the X2's serial port (now /dev/ttyUSB0)\n"
          "  [cloud]   address    the offboard server, token_file, tls_ca\n"
          "  [control] route      the route file to follow\n"
          f"Then drive: python -m onboard drive --profile {path}")
    return 0
