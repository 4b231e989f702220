"""``python -m onboard drive --profile FILE``: the one way to run the agent, on a car or the twin.

The profile says which: a car's sensors come from its drivers and the loop runs on the wall
clock until Ctrl-C / SIGTERM, ``--seconds`` or the route's end; a twin profile (``onboard init
--twin``) takes its sensors from ``sim serve --link`` while the commands go over the real bus
(MAVLink or CAN) to the twin's mock Rover or VESC. In lockstep the twin plays episodes (its
routes, seeds from ``--seed``) on its own clock; in real time the loop runs as on a car.
Either way it is the same ``ControlLoop`` (onboard/loop/control.py) and the same recording.

Flags that name a profile setting override it for this run (validated with the profile).
Each run folder holds ``run.mcap``, ``summary.json`` and, on the twin, ``trajectories.json``.
"""

from __future__ import annotations

import argparse
import contextlib
import json
import signal
import sys
import threading
import time
from pathlib import Path

from onboard.loop.routers import ROUTERS
from onboard.teleop import SOURCES

STAMP_FORMAT = "%Y%m%d-%H%M%S"
# flag -> profile setting it overrides
OVERRIDES = {"router": "router.kind", "period": "router.period", "models": "models.bundle",
             "cloud": "cloud.address", "cloud_mode": "cloud.mode",
             "deadline_ms": "cloud.deadline_ms", "latency": "cloud.latency",
             "twin_address": "twin.link", "vehicle_url": "vehicle.url",
             "route": "control.route"}


def load_run_profile(args: argparse.Namespace):
    """The profile with this run's flags applied (one validation for both)."""
    from onboard.profile import load_profile, with_overrides

    overrides = {key: getattr(args, flag) for flag, key in OVERRIDES.items()
                 if getattr(args, flag, None) is not None}
    if args.no_supervisor:
        overrides["safety.enabled"] = False
    if getattr(args, "teleop", None) and args.router is None:
        overrides["router.kind"] = "local"  # a person drives: no router, no cloud client
    if overrides.get("models.bundle") is not None:
        overrides["models.bundle"] = str(Path(overrides["models.bundle"]).resolve())
    return with_overrides(load_profile(args.profile), overrides)


def add_twin_args(p: argparse.ArgumentParser) -> None:
    """``--profile FILE`` or ``--twin`` (the default twin profile), with the link overrides."""
    g = p.add_mutually_exclusive_group(required=True)
    g.add_argument("--profile", help="car profile TOML (a twin profile drives the twin)")
    g.add_argument("--twin", action="store_true",
                   help="the twin with its default profile (`sim serve --link 127.0.0.1:7500`)")
    p.add_argument("--twin-address", metavar="HOST:PORT", help="twin.link")
    p.add_argument("--vehicle-url", help="vehicle.url (the twin's bus)")
    p.add_argument("--models", help="models.bundle")
    p.add_argument("--cloud", metavar="HOST:PORT", help="cloud.address")


def twin_run_profile(args: argparse.Namespace, overrides: dict | None = None):
    """The profile of ``--profile`` or ``--twin`` with the flags' overrides applied."""
    from onboard.profile import load_profile, twin_profile, with_overrides

    profile = load_profile(args.profile) if args.profile else twin_profile()
    extra = {key: getattr(args, flag) for flag, key in OVERRIDES.items()
             if getattr(args, flag, None) is not None}
    if extra.get("models.bundle") is not None:
        extra["models.bundle"] = str(Path(extra["models.bundle"]).resolve())
    return with_overrides(profile, {**extra, **(overrides or {})})


def cmd_drive(args: argparse.Namespace) -> int:
    from onboard.assemble import assemble

    profile = load_run_profile(args)
    if not profile.is_twin and (args.episodes is not None or args.pedestrians is not None):
        raise ValueError("--episodes and --pedestrians apply to the twin; a car drives its "
                         "route once")
    if args.teleop == "scripted" and not profile.is_twin:
        raise ValueError("--teleop scripted is the twin's expert driving: it needs a twin "
                         "profile (`onboard init --twin`, `sim serve --link`)")
    out_dir = Path(args.out or Path(profile.telemetry.dir) / time.strftime(STAMP_FORMAT))
    parts = assemble(profile)
    stop = threading.Event()
    previous = {s: signal.signal(s, lambda *_: stop.set()) for s in (signal.SIGINT,
                                                                      signal.SIGTERM)}
    ports = recorder = teleop = None
    try:
        ports = parts.open_ports()
        parts.vehicle.connect()
        parts.vehicle.arm()
        out_dir.mkdir(parents=True, exist_ok=True)
        recorder = parts.open_recorder(out_dir / "run.mcap")
        loop = parts.loop(ports, recorder)
        if args.teleop:
            from onboard.teleop import make_source

            teleop = loop.teleop = make_source(args.teleop, parts.vehicle,
                                               profile.vehicle.bridge_config().limits)
            loop.shadow = args.router is not None
        lockstep = profile.is_twin and ports.lockstep
        budget = DrivingBudget(stop, loop, 60.0 * args.minutes if args.minutes else None,
                               ports.link.welcome.period_s if lockstep else None)
        if lockstep:
            result = drive_episodes(loop, ports, profile.control.route, args, budget, out_dir)
        else:
            seconds = budget.seconds if budget.seconds is not None else args.seconds
            result = drive_realtime(loop, parts.rate_hz, seconds, budget, args.warmup)
        if teleop is not None:
            result["teleop"] = {"source": args.teleop, "driven_s": round(budget.driven_s, 2)}
    finally:
        if teleop is not None:
            teleop.close()
        if recorder is not None:
            recorder.close()
        parts.vehicle.close()
        if ports is not None:
            with contextlib.suppress(OSError):
                ports.close()
        for s, h in previous.items():
            signal.signal(s, h)
    result["config"] = {"profile": str(profile.path), "vehicle": profile.vehicle.backend,
                        "router": profile.router.kind, "twin": profile.is_twin,
                        "lockstep": profile.is_twin and profile.twin.lockstep,
                        "cloud_mode": profile.cloud.mode, "latency": profile.cloud.latency,
                        **result.get("config", {})}
    (out_dir / "summary.json").write_text(json.dumps(result, indent=1))
    if args.json:
        print(json.dumps(result))
    else:
        print_result(result, profile.router.kind, out_dir)
    return 0


class DrivingBudget:
    """``stop`` for the drive loops: Ctrl-C / SIGTERM, a teleop source's quit, or ``--minutes``
    of driving: in a lockstep twin (``lockstep_period_s``: its period) simulated time (one
    period per tick, as many episodes as it takes, the last one cut where the budget ends),
    else the wall clock."""

    def __init__(self, stop: threading.Event, loop, seconds: float | None,
                 lockstep_period_s: float | None = None, clock=time.monotonic) -> None:
        self.stop, self.loop, self.seconds, self.clock = stop, loop, seconds, clock
        self.lockstep = lockstep_period_s is not None
        self.period_s = lockstep_period_s or 0.0
        self.t0 = clock()

    @property
    def driven_s(self) -> float:
        if self.lockstep:
            return self.loop.counts["ticks"] * self.period_s
        return self.clock() - self.t0

    def is_set(self) -> bool:
        given = self.loop.teleop_input
        return (self.stop.is_set() or (given is not None and given.quit)
                or (self.seconds is not None and self.driven_s >= self.seconds))


EPISODE_GAP_S = 1.0  # recording time left between two lockstep episodes


class EpisodeClock:
    """The recorder of a lockstep drive, on one clock across episodes: the twin's time starts
    at 0 in every episode, so each episode's stamps are shifted past the previous one's end
    (plus ``EPISODE_GAP_S``). A recording's log times then never go back, and a converter
    (``offboard dataset --from-mcap``) never pairs a frame with another episode's command."""

    def __init__(self, recorder) -> None:
        self.recorder = recorder
        self.offset = 0.0
        self.last = 0.0  # the newest shifted stamp

    def next_episode(self) -> None:
        self.offset = self.last + EPISODE_GAP_S

    def _t(self, t: float) -> float:
        self.last = max(self.last, t + self.offset)
        return t + self.offset

    def image(self, t, rgb):
        return self.recorder.image(self._t(t), rgb)

    def scan(self, t, scan):
        return self.recorder.scan(self._t(t), scan)

    def pose(self, t, pose):
        return self.recorder.pose(self._t(t), pose)

    def scalars(self, topic, t, values):
        return self.recorder.scalars(topic, self._t(t), values)


def drive_episodes(loop, ports, route: str | None, args, stop: DrivingBudget, out_dir: Path
                   ) -> dict:
    """Lockstep twin: the planned episodes (``route``, else every route of the twin in turn),
    each through ``ControlLoop.tick``; with ``--minutes``, as many as that much driving takes."""
    from onboard.loop.episodes import (
        LoopDriver,
        episode_plan,
        progress_printer,
        run_episode,
        summarize_outcomes,
        write_trajectories,
    )

    welcome = ports.link.welcome
    routes = [route] if route else list(welcome.routes)
    pedestrians = args.pedestrians if args.pedestrians is not None else welcome.pedestrians
    report = progress_printer(loop.agent.router.name)
    outcomes = []
    episodes = args.episodes or (10**6 if stop.seconds is not None else 6)
    clock = loop.recorder = EpisodeClock(loop.recorder) if loop.recorder is not None else None
    driver = LoopDriver(loop)
    for route, seed in episode_plan(routes, episodes, args.seed):
        if clock is not None and outcomes:
            clock.next_episode()
        outcomes.append(run_episode(ports, driver, route, seed, pedestrians, stop=stop))
        report(outcomes[-1])
        if stop.is_set():
            break
    write_trajectories(out_dir / "trajectories.json", outcomes, welcome.route_set, pedestrians)
    result = summarize_outcomes(outcomes, "lockstep")
    result["loop"] = loop_figures(loop)
    result["config"] = {"routes": welcome.route_set, "pedestrians": pedestrians,
                        "seed": args.seed, "episodes": len(outcomes)}
    return result


def drive_realtime(loop, rate_hz: float, seconds: float | None, stop: threading.Event,
                   warmup_s: float = 0.0) -> dict:
    """A car, or the real-time twin: the wall clock paces the loop (after ``warmup_s`` that
    are driven but not measured)."""
    from onboard.loop.control import run_loop
    from onboard.loop.schedule import Profiler

    if warmup_s > 0:
        run_loop(loop, rate_hz, warmup_s, stop, until_done=True)
        loop.profiler = Profiler()
        loop.counts = dict.fromkeys(loop.counts, 0)
        loop.reset_episode()
    sched = run_loop(loop, rate_hz, seconds, stop, until_done=True)
    b = loop.book
    decisions = b.n_local + b.n_cloud
    return {"run": {"decisions": decisions, "cloud_fraction": b.n_cloud / decisions
                    if decisions else 0.0, "energy_J": round(b.energy_J, 4),
                    "fps": decisions / b.decision_s if b.decision_s > 0 else 0.0,
                    "timing": "wall clock",
                    "reason": loop.snapshot.reason if loop.snapshot else None},
            "loop": {**loop_figures(loop), "overruns": sched.stats.overruns,
                     "jitter_ms": {k: round(v, 3) for k, v in sched.jitter_ms().items()},
                     "rate_hz": rate_hz}}


def loop_figures(loop) -> dict:
    return {"ticks": dict(loop.counts), "stages": loop.profiler.summary(),
            "last_error": loop.last_error}


def print_result(result: dict, router: str, out_dir: Path) -> None:
    from onboard.score.report import format_table

    if "summary" in result:
        print(format_table({f"agent {router}": result["summary"]}, "lockstep"))
        print(f"barrier timeouts: {result['summary']['barrier_timeouts']}")
    else:
        run, loop = result["run"], result["loop"]
        print(f"{run['decisions']} decisions, cloud {run['cloud_fraction']:.0%}, "
              f"{run['energy_J']:.1f} J, FPS {run['fps']:.1f} (wall clock); loop jitter p99 "
              f"{loop['jitter_ms']['p99']:.2f} ms, {loop['overruns']} overruns")
    print(f"wrote {out_dir}/summary.json, run.mcap", file=sys.stderr)


def register(sub) -> None:
    p = sub.add_parser(
        "drive", help="run the UniLCD loop as a car profile says (a car, or the twin)",
        description="Run the agent as the car profile says: a real car (its drivers, the wall "
                    "clock) or the twin (`onboard init --twin`; sensors from `sim serve "
                    "--link`, commands over the real bus). Flags override profile settings.")
    p.add_argument("--profile", required=True, help="car profile TOML (`python -m onboard init`)")
    g = p.add_argument_group("overrides of profile settings")
    g.add_argument("--router", choices=ROUTERS,
                   help="router.kind")
    g.add_argument("--period", type=int, help="router.period (periodic router)")
    g.add_argument("--models", help="models.bundle: the model bundle folder")
    g.add_argument("--cloud", metavar="HOST:PORT", help="cloud.address of `offboard serve`")
    g.add_argument("--cloud-mode", choices=["deadline", "blocking"], help="cloud.mode")
    g.add_argument("--deadline-ms", type=float, help="cloud.deadline_ms")
    g.add_argument("--latency", help="cloud.latency: extra emulated latency, e.g. const:0.05")
    g.add_argument("--twin-address", metavar="HOST:PORT", help="twin.link")
    g.add_argument("--vehicle-url", help="vehicle.url (the bus)")
    g.add_argument("--route", help="control.route: a car's route file, or one twin route name")
    g.add_argument("--no-supervisor", action="store_true", help="safety.enabled = false")
    t = p.add_argument_group("the twin in lockstep")
    t.add_argument("--episodes", type=int, default=None, help="episodes to drive (default 6)")
    t.add_argument("--seed", type=int, default=0, help="seed of the first episode")
    t.add_argument("--pedestrians", type=int, default=None,
                   help="pedestrians per episode (default: the twin's --density)")
    p.add_argument("--teleop", choices=SOURCES, default=None,
                   help="a person drives and the loop records (rc: the transmitter through "
                        "RC_CHANNELS, ArduPilot; keyboard; gamepad: evdev; scripted: the "
                        "twin's expert); the supervisor still limits every command; router "
                        "and cloud stay off unless --router is given (then the agent runs in "
                        "shadow: recorded on /agent/shadow, never executed)")
    p.add_argument("--minutes", type=float, default=None,
                   help="drive this long: simulated minutes in a lockstep twin (as many "
                        "episodes as it takes), wall-clock minutes otherwise")
    p.add_argument("--seconds", type=float, default=None,
                   help="a car or the real-time twin: stop after this long (default: until "
                        "Ctrl-C / SIGTERM or the route's end)")
    p.add_argument("--warmup", type=float, default=0.0, metavar="S",
                   help="a car or the real-time twin: drive S seconds first, not measured")
    p.add_argument("--out", default=None, help="run folder (default telemetry.dir/<stamp>)")
    p.add_argument("--json", action="store_true", help="print the result as one JSON line")
    p.set_defaults(func=cmd_drive)
