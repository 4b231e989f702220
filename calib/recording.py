"""What an actuator test records, and reading it back from an MCAP file.

A ``Timeline`` is one phase of driving: the bridge configuration the commands went through (so
that every command can be turned back into the raw actuator value it became: a servo position,
an ERPM, an RC pulse) and the samples: the command, and what an independent source measured.

Two MCAP layouts are read by ``read_log``:

- calib's own (``calib actuators --record FILE``): topic ``/calib/sample`` (one JSON object per
  sample, the fields of ``Sample`` plus ``phase``) and one metadata record ``calib`` holding each
  phase's bridge configuration as JSON;
- a drive recorded by ``onboard`` (or anything written the same way): poses on ``/pose``
  (``foxglove.PoseInFrame``) and commands on ``/agent/decision`` (``steering_rad``,
  ``speed_mps``); the mapping is then the profile's own vehicle configuration, which must be the
  one the drive was made with.

Poses must come from a source independent of the commands (the twin, a motion-capture or SLAM
tracker, an autopilot's EKF): a pose dead-reckoned from the commanded steering would only give
back the mapping that was assumed.
"""

from __future__ import annotations

import json
import math
from dataclasses import asdict, dataclass, field, fields
from pathlib import Path
from typing import Any

from calib.common import CalibError
from firmware_bridge.config import BridgeConfig

SAMPLE_TOPIC = "/calib/sample"
POSE_TOPIC = "/pose"
COMMAND_TOPICS = ("/agent/decision", "/actions")


@dataclass(frozen=True)
class Sample:
    t: float  # seconds, on the clock of the measurement source
    steering_cmd: float  # rad, as the bridge was asked (its clamps apply after)
    speed_cmd: float  # m/s, as the bridge was asked
    x: float | None = None  # independent pose of the car (m, m, rad ENU)
    y: float | None = None
    yaw: float | None = None
    speed: float | None = None  # independent ground speed, m/s (None: from the poses)
    motor_speed: float | None = None  # the bridge's speed telemetry (VESC: ERPM / erpm_per_mps)


@dataclass
class Timeline:
    phase: str  # "vesc", "rc" (RC override, MANUAL) or "guided" (SET_ATTITUDE_TARGET)
    config: BridgeConfig  # the mapping the commands went through
    samples: list[Sample] = field(default_factory=list)


# -- writing --------------------------------------------------------------------------------

def write_log(path: Path, timelines: list[Timeline]) -> None:
    """calib's own layout (see the module docstring)."""
    from mcap.writer import Writer

    schema = {"type": "object", "title": "unilcd.calib.sample",
              "properties": {f.name: {"type": ["number", "null"]} for f in fields(Sample)}
              | {"phase": {"type": "string"}}}
    try:
        path.parent.mkdir(parents=True, exist_ok=True)
        with open(path, "wb") as f:
            w = Writer(f)
            w.start(profile="", library="unilcd-rc calib")
            w.add_metadata("calib", {t.phase: t.config.model_dump_json() for t in timelines})
            sid = w.register_schema(name="unilcd.calib.sample", encoding="jsonschema",
                                    data=json.dumps(schema).encode())
            cid = w.register_channel(topic=SAMPLE_TOPIC, message_encoding="json",
                                     schema_id=sid)
            for tl in timelines:
                for s in tl.samples:
                    ns = max(int(round(s.t * 1e9)), 0)
                    data = json.dumps({**asdict(s), "phase": tl.phase}).encode()
                    w.add_message(channel_id=cid, log_time=ns, publish_time=ns, data=data)
            w.finish()
    except OSError as e:
        raise CalibError(f"cannot write {path}: {e.strerror or e}") from None


# -- reading --------------------------------------------------------------------------------

def read_log(path: Path, profile_config: BridgeConfig, phase: str) -> list[Timeline]:
    """The timelines in an MCAP file (either layout)."""
    from mcap.reader import make_reader

    try:
        with open(path, "rb") as f:
            reader = make_reader(f)
            meta = {m.name: dict(m.metadata) for m in reader.iter_metadata()}
            f.seek(0)
            reader = make_reader(f)
            topics = [SAMPLE_TOPIC, POSE_TOPIC, *COMMAND_TOPICS]
            messages = [(ch.topic, msg.log_time, json.loads(msg.data))
                        for _, ch, msg in reader.iter_messages(topics=topics)]
    except FileNotFoundError:
        raise CalibError(f"--log {path}: no such file") from None
    except Exception as e:  # mcap raises several types for a damaged file
        raise CalibError(f"--log {path}: not a readable MCAP file ({type(e).__name__}: {e})"
                         ) from None
    if any(topic == SAMPLE_TOPIC for topic, _, _ in messages):
        return _calib_layout(messages, meta.get("calib", {}), path)
    return [Timeline(phase, profile_config, _drive_layout(messages, path))]


def _calib_layout(messages, configs: dict[str, str], path: Path) -> list[Timeline]:
    timelines: dict[str, Timeline] = {}
    names = {f.name for f in fields(Sample)}
    for topic, _, data in messages:
        if topic != SAMPLE_TOPIC:
            continue
        phase = data.get("phase", "")
        if phase not in timelines:
            if phase not in configs:
                raise CalibError(f"--log {path}: phase {phase!r} has no bridge configuration "
                                 "in the file's 'calib' metadata")
            timelines[phase] = Timeline(phase, BridgeConfig.model_validate_json(configs[phase]))
        timelines[phase].samples.append(Sample(**{k: data.get(k) for k in names}))
    return list(timelines.values())


def _drive_layout(messages, path: Path) -> list[Sample]:
    commands = [(ns, d) for topic, ns, d in messages if topic in COMMAND_TOPICS]
    poses = [(ns, d) for topic, ns, d in messages if topic == POSE_TOPIC]
    if not commands or not poses:
        raise CalibError(f"--log {path}: needs poses on {POSE_TOPIC} and commands on "
                         f"{' or '.join(COMMAND_TOPICS)} (or calib's {SAMPLE_TOPIC})")
    commands.sort(key=lambda c: c[0])
    out, k = [], -1
    for ns, d in sorted(poses, key=lambda p: p[0]):
        while k + 1 < len(commands) and commands[k + 1][0] <= ns:
            k += 1
        if k < 0:
            continue
        cmd = commands[k][1]
        x, y, yaw = _pose_of(d)
        out.append(Sample(ns * 1e-9, float(_field(cmd, "steering_rad", "steering")),
                          float(_field(cmd, "speed_mps", "speed")), x, y, yaw))
    return out


def _field(d: dict[str, Any], *names: str) -> Any:
    for n in names:
        if n in d:
            return d[n]
    raise CalibError(f"a command message has none of {names}")


def _pose_of(msg: dict[str, Any]) -> tuple[float, float, float]:
    pose = msg.get("pose", msg)
    p, q = pose["position"], pose["orientation"]
    yaw = math.atan2(2 * (q["w"] * q["z"] + q["x"] * q["y"]), 1 - 2 * (q["y"] ** 2 + q["z"] ** 2))
    return float(p["x"]), float(p["y"]), yaw


def pose_message(t: float, x: float, y: float, yaw: float) -> dict[str, Any]:
    """A ``foxglove.PoseInFrame`` (what onboard records on /pose), for writers of drive logs."""
    sec = int(t)
    return {"timestamp": {"sec": sec, "nsec": int(round((t - sec) * 1e9))}, "frame_id": "world",
            "pose": {"position": {"x": x, "y": y, "z": 0.0},
                     "orientation": {"x": 0.0, "y": 0.0, "z": math.sin(yaw / 2),
                                     "w": math.cos(yaw / 2)}}}
