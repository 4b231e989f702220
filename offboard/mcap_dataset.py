"""``offboard dataset --from-mcap``: drives recorded on the car (MCAP) -> an IL dataset.

    python -m offboard dataset --from-mcap runs/ --profile cars/red/car.toml --out data/car \\
        [--lag-ms auto|N] [--val-frac 0.2] [--workers 2] [--json]

Reads what ``onboard drive`` records (onboard/telemetry.py: ``/camera`` JPEG frames, ``/pose``,
``/lidar``, the commands on ``/actions`` or ``/agent/decision``) and writes the project's
dataset format (docs/dataset.md, ``unilcd-dataset/1``), so ``train-policies`` learns from the
car's own camera.

Decisions, documented:
- Frames get the agent's own preprocessing: ``onboard.sensors.camera.FrameProcessor`` built from the
  profile's ``[camera]`` exactly as ``onboard.sensors.camera.open_camera`` builds it (undistortion with
  the calibrated intrinsics, scaled to the recorded size, then the resize to camera.width x
  height), then the resize ``onboard.bundle.preprocess`` applies when the bundle's image size
  differs. A frame already at camera.width x height is the agent's own processed view (what
  ``onboard drive`` records) and is not undistorted twice.
- The lag: a command reaches the wheels later than it is recorded. ``--lag-ms auto`` finds it
  from the recording: the yaw rate the car measured (from ``/pose``) against the yaw rate the
  recorded steering gives at the measured speed (the bicycle model of the profile's
  ``[car]``, ``CarGeometry.yaw_rate``), and the measured speed against the recorded speed
  command through a first-order response (time constant fitted too), over lags -200..500 ms
  (every 20 ms, then every 5 ms around the best, then a parabola through the best three); the
  lag with the least sum of both channels' normalised squared errors wins. Each channel's own
  best lag is reported too (they should agree).
- The label of a frame taken at t is the command the car was executing then: the last
  command recorded at or before t - lag (within 1 us: timestamps are rounded to ns); the
  executed commands are the labels. ``--lag-ms 0`` labels a frame with the command recorded
  with it.
- Dropped, and counted by reason: frames outside the odometry (``no_odometry``), before the
  first command or more than 0.5 s after the last one (``no_command``), while the vehicle was
  e-stopped or disarmed (``estop``, ``disarmed``: boolean ``estop`` / ``armed`` fields on
  ``/vehicle``, ``/teleop`` or the command topic), and stationary stretches: 1 s or longer with
  the measured speed and the commanded speed both under 0.05 m/s (shorter stops are kept: they
  teach halting).
- Goals: the route tracker's goal if the drive recorded it (``/route``: ``goal_x``, ``goal_y``),
  else the profile's ``control.route`` followed by ``onboard.loop.route.RouteTracker`` over the
  recorded poses, as the car follows it.
- One drive (file) is never split across train and validation: whole drives are drawn for
  validation (``--val-frac``, seeded), and each episode entry carries its ``split``, which
  ``split_episodes`` then keeps. A drive is written as episodes of at most 600 frames (30 s),
  each compressed on a thread of its own while the next is decoded.
- A file that cannot be converted (truncated, a needed topic missing, no camera frames) is one
  ``error:`` line naming it; the other files convert. Exit status 2 only when none converts.
- ``report.json`` and ``report.png`` in ``--out``: frames, minutes, speed and steering
  histograms, drops by reason, the lag of each drive.
"""

from __future__ import annotations

import argparse
import base64
import json
import math
import random
import sys
import time
from collections import Counter
from collections.abc import Callable, Iterator, Sequence
from concurrent.futures import ThreadPoolExecutor
from contextlib import contextmanager
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import cv2
import numpy as np

from offboard.dataset import (
    FORMAT,
    DatasetError,
    episode_file,
    new_manifest,
    write_episode,
    write_manifest,
)
from onboard.telemetry import TOPIC_CAMERA, TOPIC_LIDAR, TOPIC_POSE

COMMAND_TOPICS = ("/actions", "/agent/decision")  # the first one present holds the labels
GOAL_TOPIC = "/route"
STATE_TOPICS = ("/vehicle", "/teleop")  # plus the command topic: estop / armed fields
LAG_SEARCH_S = (-0.2, 0.5)
LAG_STEP_S = 0.005
SPEED_TAUS_S = (0.0, 0.05, 0.1, 0.15, 0.2, 0.3, 0.45, 0.7)
GRID_DT_S = 0.02
LAG_WINDOW_S = 600.0  # the lag is estimated on at most this much of a drive
STATIONARY_MPS = 0.05
STATIONARY_MIN_S = 1.0
COMMAND_STALE_S = 0.5
SCAN_STALE_S = 0.5
EPISODE_FRAMES = 600  # 30 s at 20 Hz: each is compressed while the next is decoded
EPISODE_ZLIB_LEVEL = 1  # faster than numpy's default level 6, files a little larger
LAG_COARSE_S = 0.02  # the lag search: every 20 ms, then every 5 ms around the best
DROP_REASONS = ("no_odometry", "no_command", "estop", "disarmed", "stationary")
HIST_BINS = 20


class RecordingError(DatasetError):
    """A drive that cannot be converted; the message is one line naming the file."""


# -- reading a drive -------------------------------------------------------------------------


@dataclass
class Drive:
    """The arrays of one recorded drive (times in seconds, on the recording's clock)."""

    path: Path
    frame_t: np.ndarray  # (N,) /camera log times
    pose_t: np.ndarray  # (P,)
    poses: np.ndarray  # (P, 3) x, y, yaw (yaw unwrapped)
    cmd_t: np.ndarray  # (C,)
    commands: np.ndarray  # (C, 2) steering_rad, speed_mps
    command_topic: str
    scan_t: np.ndarray  # (S,)
    scans: np.ndarray  # (S, B) metres, 0 = no return
    goal_t: np.ndarray | None = None  # (G,) when the drive recorded its goals
    goals: np.ndarray | None = None  # (G, 2) car frame
    state_t: np.ndarray = field(default_factory=lambda: np.zeros(0))
    states: list[tuple[bool, bool]] = field(default_factory=list)  # (armed, estop)


def read_drive(path: Path) -> Drive:
    """Every topic but the camera's pixels (pass 2 decodes those); RecordingError on a file
    that is truncated or lacks what a dataset needs."""
    from mcap.reader import make_reader

    frame_t, poses, cmds, scans, goals, states = [], [], {}, [], [], []
    try:
        with open(path, "rb") as f:
            for _, channel, msg in make_reader(f).iter_messages():
                topic, t = channel.topic, msg.log_time * 1e-9
                if topic == TOPIC_CAMERA:
                    frame_t.append(t)
                    continue
                if topic not in _WANTED:
                    continue
                data = json.loads(msg.data)
                if topic == TOPIC_POSE:
                    poses.append((t, *_pose_xyyaw(data)))
                elif topic == TOPIC_LIDAR:
                    scans.append((t, data.get("ranges") or []))
                elif topic == GOAL_TOPIC and "goal_x" in data and "goal_y" in data:
                    goals.append((t, float(data["goal_x"]), float(data["goal_y"])))
                if topic in COMMAND_TOPICS and "speed_mps" in data and "steering_rad" in data:
                    cmds.setdefault(topic, []).append(
                        (t, float(data["steering_rad"]), float(data["speed_mps"])))
                if topic in STATE_TOPICS + COMMAND_TOPICS and ("armed" in data
                                                                or "estop" in data):
                    states.append((t, bool(data.get("armed", True)), bool(data.get("estop",
                                                                                  False))))
    except FileNotFoundError:
        raise RecordingError(f"{path}: no such file") from None
    except Exception as e:  # mcap raises several types for a damaged or cut file
        raise RecordingError(f"{path}: {_damage(path, e)}") from None
    return _assemble(path, frame_t, poses, cmds, scans, goals, states)


_WANTED = {TOPIC_POSE, TOPIC_LIDAR, GOAL_TOPIC, *COMMAND_TOPICS, *STATE_TOPICS}


def _damage(path: Path, e: Exception) -> str:
    """Why a file could not be read, in words: a cut recording says what to do."""
    from mcap.writer import MCAP0_MAGIC

    try:
        with open(path, "rb") as f:
            head = f.read(len(MCAP0_MAGIC))
            f.seek(max(0, path.stat().st_size - len(MCAP0_MAGIC)))
            tail = f.read()
    except OSError as oe:
        return f"cannot be read: {oe.strerror or oe}"
    if head != MCAP0_MAGIC:
        return "not an MCAP file"
    if tail != MCAP0_MAGIC:
        return ("truncated: the recording did not end cleanly (no MCAP footer); recover what "
                "it holds with `mcap recover FILE -o FIXED.mcap` and convert that")
    return f"not a readable MCAP file ({type(e).__name__}: {e})"


def _assemble(path: Path, frame_t, poses, cmds, scans, goals, states) -> Drive:
    need = f"(a drive needs {TOPIC_CAMERA}, {TOPIC_POSE} and {' or '.join(COMMAND_TOPICS)})"
    if not frame_t:
        raise RecordingError(f"{path}: no camera frames on {TOPIC_CAMERA} {need}")
    if len(poses) < 2:
        raise RecordingError(f"{path}: no odometry on {TOPIC_POSE} {need}")
    topic = next((t for t in COMMAND_TOPICS if cmds.get(t)), None)
    if topic is None:
        raise RecordingError(f"{path}: no commands on {' or '.join(COMMAND_TOPICS)} {need}")
    p = np.array(sorted(poses), float)
    c = np.array(sorted(cmds[topic]), float)
    beams = len(scans[0][1]) if scans else 0
    scans = [s for s in sorted(scans, key=lambda s: s[0]) if len(s[1]) == beams]
    drive = Drive(path, np.sort(np.array(frame_t)), p[:, 0], np.column_stack(
        [p[:, 1], p[:, 2], np.unwrap(p[:, 3])]), c[:, 0], c[:, 1:], topic,
        np.array([s[0] for s in scans], float),
        np.array([s[1] for s in scans], np.float32).reshape(len(scans), beams))
    if goals:
        g = np.array(sorted(goals), float)
        drive.goal_t, drive.goals = g[:, 0], g[:, 1:]
    if states:
        st = sorted(states)
        drive.state_t = np.array([s[0] for s in st])
        drive.states = [(s[1], s[2]) for s in st]
    return drive


def _pose_xyyaw(msg: dict) -> tuple[float, float, float]:
    pose = msg.get("pose", msg)
    p, q = pose["position"], pose["orientation"]
    yaw = math.atan2(2 * (q["w"] * q["z"] + q["x"] * q["y"]), 1 - 2 * (q["y"] ** 2 + q["z"] ** 2))
    return float(p["x"]), float(p["y"]), yaw


def camera_messages(path: Path) -> Iterator[bytes]:
    """The raw ``/camera`` messages (JSON), in time order; ``jpeg_of`` decodes one."""
    from mcap.reader import make_reader

    with open(path, "rb") as f:
        for _, _, msg in make_reader(f).iter_messages(topics=[TOPIC_CAMERA]):
            yield msg.data


def jpeg_of(message: bytes) -> bytes:
    """The JPEG bytes of a ``foxglove.CompressedImage`` JSON message."""
    return base64.b64decode(json.loads(message)["data"])


# -- odometry and the command lag --------------------------------------------------------------


def measured_motion(drive: Drive) -> tuple[np.ndarray, np.ndarray]:
    """Speed (m/s, along the heading) and yaw rate (rad/s) at the pose times."""
    t, p = drive.pose_t, drive.poses
    vx, vy = np.gradient(p[:, 0], t), np.gradient(p[:, 1], t)
    speed = vx * np.cos(p[:, 2]) + vy * np.sin(p[:, 2])
    return speed, np.gradient(p[:, 2], t)


@dataclass(frozen=True)
class Lag:
    lag_s: float
    yaw_lag_s: float | None  # each channel's own best lag (None: the drive did not excite it)
    speed_lag_s: float | None
    speed_tau_s: float | None
    at_edge: bool  # the best lag is at the end of the search range: not trustworthy


def estimate_lag(drive: Drive, yaw_rate_of: Callable[[float, float], float]) -> Lag:
    """The delay from a recorded command to the car's measured response (module docstring)."""
    speed, yaw_rate = measured_motion(drive)
    lo, hi = LAG_SEARCH_S
    start = max(drive.cmd_t[0], drive.pose_t[0]) + hi
    stop = min(drive.cmd_t[-1], drive.pose_t[-1], start + LAG_WINDOW_S) + lo
    if stop - start < 2.0:
        raise RecordingError(f"{drive.path}: under 2 s of commands and odometry together: too "
                             "short to estimate the command lag (give --lag-ms N)")
    t = np.arange(start, stop, GRID_DT_S)
    v, w = np.interp(t, drive.pose_t, speed), np.interp(t, drive.pose_t, yaw_rate)
    curvature = np.array([yaw_rate_of(1.0, s) for s in drive.commands[:, 0]])
    coarse = _lag_costs(drive, t, v, w, curvature,
                        np.arange(lo, hi + LAG_COARSE_S / 2, LAG_COARSE_S))
    if coarse is None:
        raise RecordingError(f"{drive.path}: neither the steering nor the speed command varies: "
                             "the command lag cannot be estimated (give --lag-ms N)")
    around = coarse.lags[int(np.argmin(coarse.total))]
    lags = np.arange(max(lo, around - 2 * LAG_COARSE_S),
                     min(hi, around + 2 * LAG_COARSE_S) + LAG_STEP_S / 2, LAG_STEP_S)
    fine = _lag_costs(drive, t, v, w, curvature, lags)
    k = int(np.argmin(fine.total))
    # each channel's own best over the whole range (a check: both should agree)
    return Lag(_refine(lags, fine.total, k), _best(coarse.lags, coarse.yaw),
               _best(coarse.lags, coarse.speed),
               fine.tau_at(k), bool(abs(lags[k] - lo) < 1e-9 or abs(lags[k] - hi) < 1e-9))


@dataclass(frozen=True)
class LagCosts:
    lags: np.ndarray
    yaw: np.ndarray | None
    speed: np.ndarray | None
    taus: np.ndarray  # the best speed time constant per lag

    @property
    def total(self) -> np.ndarray:
        return np.sum([c for c in (self.yaw, self.speed) if c is not None], axis=0)

    def tau_at(self, k: int) -> float | None:
        return None if self.speed is None else float(self.taus[k])


def _lag_costs(drive: Drive, t, v, w, curvature, lags) -> LagCosts | None:
    yaw = _yaw_cost(drive, t, v, w, curvature, lags)
    speed, taus = _speed_cost(drive, t, v, lags)
    if yaw is None and speed is None:
        return None
    return LagCosts(lags, yaw, speed, taus)


def _held(cmd_t: np.ndarray, at: np.ndarray) -> np.ndarray:
    """Index of the command in force at each time (the last one at or before it; 0 before)."""
    return np.maximum(np.searchsorted(cmd_t, at, side="right") - 1, 0)


def _yaw_cost(drive: Drive, t, v, w, curvature, lags) -> np.ndarray | None:
    excitation = np.var(v * curvature[_held(drive.cmd_t, t)])
    if excitation < 1e-4 or np.var(w) < 1e-6:
        return None
    return np.array([np.mean((w - v * curvature[_held(drive.cmd_t, t - lag)]) ** 2)
                     for lag in lags]) / np.var(w)


def _speed_cost(drive: Drive, t, v, lags) -> tuple[np.ndarray | None, np.ndarray]:
    """Per lag, the least error over the first-order time constants; and the best tau per lag."""
    taus = np.array(SPEED_TAUS_S)
    if np.var(v) < 1e-4 or np.var(drive.commands[:, 1]) < 1e-4:
        return None, np.full(len(lags), np.nan)
    per_tau = np.empty((len(taus), len(lags)))
    for i, tau in enumerate(taus):
        response = FirstOrder(drive.cmd_t, drive.commands[:, 1], tau)
        for j, lag in enumerate(lags):
            per_tau[i, j] = np.mean((v - response(t - lag)) ** 2)
    best_tau = np.argmin(per_tau, axis=0)
    return per_tau.min(axis=0) / np.var(v), taus[best_tau]


class FirstOrder:
    """The exact first-order response (time constant ``tau``) to commands held between their
    times (zero-order hold), starting at the first command."""

    def __init__(self, cmd_t: np.ndarray, u: np.ndarray, tau: float) -> None:
        self.cmd_t, self.u, self.tau = cmd_t, u, tau
        y = np.empty(len(u))
        y[0] = u[0]
        if tau > 0:
            decay = np.exp(-np.diff(cmd_t) / tau)
            for k in range(len(u) - 1):
                y[k + 1] = u[k] + (y[k] - u[k]) * decay[k]
        self.y = y if tau > 0 else u

    def __call__(self, at: np.ndarray) -> np.ndarray:
        k = _held(self.cmd_t, at)
        if self.tau <= 0:
            return self.u[k]
        dt = np.maximum(at - self.cmd_t[k], 0.0)
        return self.u[k] + (self.y[k] - self.u[k]) * np.exp(-dt / self.tau)


def _refine(lags: np.ndarray, cost: np.ndarray, k: int) -> float:
    """The minimum between grid points (a parabola through the best and its neighbours)."""
    if 0 < k < len(lags) - 1:
        c0, c1, c2 = cost[k - 1], cost[k], cost[k + 1]
        den = c0 - 2 * c1 + c2
        if den > 0:
            return float(lags[k] + 0.5 * (c0 - c2) / den * (lags[1] - lags[0]))
    return float(lags[k])


def _best(lags: np.ndarray, cost: np.ndarray | None) -> float | None:
    return None if cost is None else _refine(lags, cost, int(np.argmin(cost)))


# -- aligning labels to frames -------------------------------------------------------------------


@dataclass
class Aligned:
    """Per frame of a drive: kept or the reason it is dropped, and its rows when kept."""

    keep: np.ndarray  # (N,) bool
    reasons: Counter
    actions_raw: np.ndarray  # (N, 2) steering_rad, speed_mps executed at the frame
    poses: np.ndarray  # (N, 3)
    speeds: np.ndarray  # (N,)
    goals: np.ndarray  # (N, 2)
    ranges: np.ndarray  # (N, B)


def align(drive: Drive, lag_s: float, goal_of: Callable[[np.ndarray], np.ndarray] | None
          ) -> Aligned:
    """Labels, poses, goals and scans at each frame's time; drops counted (module docstring)."""
    ft = drive.frame_t
    n = len(ft)
    reason = np.full(n, "", dtype=object)
    outside = (ft < drive.pose_t[0]) | (ft > drive.pose_t[-1])
    reason[outside] = "no_odometry"
    executed_at = ft - lag_s + 1e-6  # a command stamped with a frame counts (ns rounding)
    idx = np.searchsorted(drive.cmd_t, executed_at, side="right") - 1
    stale = (idx < 0) | (executed_at - drive.cmd_t[np.maximum(idx, 0)] > COMMAND_STALE_S)
    reason[(reason == "") & stale] = "no_command"
    actions = drive.commands[np.maximum(idx, 0)]
    _mark_states(drive, ft, reason)
    speed, _ = measured_motion(drive)
    speeds = np.interp(ft, drive.pose_t, speed)
    poses = np.column_stack([np.interp(ft, drive.pose_t, drive.poses[:, i]) for i in range(3)])
    _mark_stationary(ft, speeds, actions[:, 1], reason)
    keep = reason == ""
    goals = _goals(drive, ft, poses, goal_of)
    poses[:, 2] = (poses[:, 2] + math.pi) % (2 * math.pi) - math.pi
    return Aligned(keep, Counter(str(r) for r in reason if r), actions, poses,
                   speeds.astype(np.float32), goals, _ranges(drive, ft))


def _mark_states(drive: Drive, ft: np.ndarray, reason: np.ndarray) -> None:
    if not drive.states:
        return
    k = np.searchsorted(drive.state_t, ft, side="right") - 1
    armed = np.array([s[0] for s in drive.states])
    estop = np.array([s[1] for s in drive.states])
    known = k >= 0
    free = reason == ""
    e = known & estop[np.maximum(k, 0)]
    reason[free & e] = "estop"
    d = known & ~armed[np.maximum(k, 0)] & (reason == "")
    reason[d] = "disarmed"


def _mark_stationary(ft: np.ndarray, speeds: np.ndarray, commanded: np.ndarray,
                     reason: np.ndarray) -> None:
    """Runs of at least STATIONARY_MIN_S with measured and commanded speed under the limit."""
    still = (np.abs(speeds) < STATIONARY_MPS) & (np.abs(commanded) < STATIONARY_MPS)
    period = float(np.median(np.diff(ft))) if len(ft) > 1 else 0.0
    k = 0
    while k < len(ft):
        if not still[k]:
            k += 1
            continue
        end = k
        while end + 1 < len(ft) and still[end + 1]:
            end += 1
        if ft[end] - ft[k] + period >= STATIONARY_MIN_S:
            run = slice(k, end + 1)
            reason[run] = np.where(reason[run] == "", "stationary", reason[run])
        k = end + 1


def _goals(drive: Drive, ft, poses, goal_of) -> np.ndarray:
    if drive.goal_t is not None:
        k = np.maximum(np.searchsorted(drive.goal_t, ft, side="right") - 1, 0)
        return drive.goals[k].astype(np.float32)
    if goal_of is None:
        raise RecordingError(f"{drive.path}: no goals on {GOAL_TOPIC} (goal_x, goal_y) and the "
                             "profile has no control.route to follow: set control.route to the "
                             "route file the drive followed")
    return goal_of(poses)


def route_goals(route_file: str) -> Callable[[np.ndarray], np.ndarray]:
    """The car's own goal: ``RouteTracker`` over the poses in time order (onboard.loop.control)."""
    from onboard.loop.route import RouteTracker, load_route_line

    line = load_route_line(route_file)

    def goals(poses: np.ndarray) -> np.ndarray:
        tracker = RouteTracker(line)
        out = np.empty((len(poses), 2), np.float32)
        for i, (x, y, yaw) in enumerate(poses):
            tracker.update(x, y)
            out[i] = tracker.goal(x, y, yaw)
        return out

    return goals


def _ranges(drive: Drive, ft: np.ndarray) -> np.ndarray:
    beams = drive.scans.shape[1]
    out = np.zeros((len(ft), beams), np.float16)
    if not len(drive.scan_t):
        return out
    k = np.searchsorted(drive.scan_t, ft, side="right") - 1
    ok = (k >= 0) & (ft - drive.scan_t[np.maximum(k, 0)] <= SCAN_STALE_S)
    out[ok] = drive.scans[k[ok]]
    return out


# -- the agent's preprocessing -----------------------------------------------------------------


@dataclass(frozen=True)
class Preprocess:
    """The car's frame processing for recorded JPEGs (module docstring)."""

    processor: Any  # onboard.sensors.camera.FrameProcessor
    agent_size: tuple[int, int]  # camera.width, height
    image_size: tuple[int, int]  # the bundle's (height, width)

    def __call__(self, message: bytes) -> np.ndarray:
        """A ``/camera`` message -> the RGB frame the agent's model gets."""
        bgr = cv2.imdecode(np.frombuffer(jpeg_of(message), np.uint8), cv2.IMREAD_COLOR)
        if bgr is None:
            raise ValueError("a /camera frame is not a decodable JPEG")
        if (bgr.shape[1], bgr.shape[0]) == self.agent_size:
            rgb = cv2.cvtColor(bgr, cv2.COLOR_BGR2RGB)  # already the agent's processed view
        else:
            rgb = self.processor(bgr)
        h, w = self.image_size
        if rgb.shape[:2] != (h, w):  # as onboard.bundle.preprocess resizes
            rgb = cv2.resize(rgb, (w, h), interpolation=cv2.INTER_AREA)
        return rgb


@contextmanager
def opencv_threads(n: int) -> Iterator[None]:
    """OpenCV's own thread pool at ``n`` while converting: the decoding threads already fill the
    cores, and OpenCV splitting each small remap/resize across them only adds hand-offs."""
    before = cv2.getNumThreads()
    cv2.setNumThreads(n)
    try:
        yield
    finally:
        cv2.setNumThreads(before)


def preprocess_for(profile, image_size: tuple[int, int]) -> Preprocess:
    """``FrameProcessor`` with the arguments ``onboard.sensors.camera.open_camera`` gives it."""
    from onboard.sensors.camera import FrameProcessor

    cfg = profile.camera
    intr = cfg.intrinsics
    calibrated = (intr.width, intr.height) if intr is not None and intr.width else None
    processor = FrameProcessor((cfg.width, cfg.height),
                               intr.as_tuple() if intr is not None else None, cfg.distortion,
                               calibrated)
    return Preprocess(processor, (cfg.width, cfg.height), tuple(image_size))


# -- converting a set --------------------------------------------------------------------------


@dataclass
class Settings:
    lag_ms: float | None = None  # None: estimated per drive
    val_frac: float = 0.2
    seed: int = 0
    workers: int = 2
    progress: bool = False


def recordings(inputs: Sequence[str | Path]) -> list[Path]:
    """The .mcap files named, and those inside the folders named (recursively, sorted)."""
    files: list[Path] = []
    for item in inputs:
        p = Path(item).expanduser()
        if p.is_dir():
            found = sorted(p.rglob("*.mcap"))
            if not found:
                raise DatasetError(f"--from-mcap {p}: no .mcap file in this folder")
            files += found
        else:
            files.append(p)  # a missing file is reported with the others
    return list(dict.fromkeys(files))


def convert(inputs: Sequence[str | Path], profile_path: str | Path, out: str | Path,
            settings: Settings | None = None, log: Callable[[str], None] | None = None
            ) -> dict[str, Any]:
    """Convert every drive; the report (also written to OUT/report.json and report.png)."""
    from onboard.bundle import load_bundle
    from onboard.profile import load_profile

    settings = settings or Settings()
    log = log or (lambda line: print(line, file=sys.stderr))
    out = Path(out)
    if (out / "manifest.json").exists():
        raise DatasetError(f"{out} already holds a dataset: pick a new --out")
    profile = load_profile(profile_path)
    bundle = load_bundle(profile.models.bundle, check_hashes=False)
    pre = preprocess_for(profile, bundle.preprocessing.image_size)
    action = {"steering_max_rad": bundle.steering_max_rad, "speed_max_mps": bundle.speed_max_mps}
    goal_of = route_goals(profile.control.route) if _is_file(profile.control.route) else None
    files = recordings(inputs)
    val = _val_drives(len(files), settings.val_frac, settings.seed)
    manifest = new_manifest(source="mcap", created=time.strftime("%Y-%m-%dT%H:%M:%S%z"),
                            profile=str(profile.path), bundle=str(profile.models.bundle),
                            image_size=list(bundle.preprocessing.image_size), action=action,
                            density_note="car drives: density 'car'", drives=[])
    report = _empty_report()
    started = time.perf_counter()
    for d, path in enumerate(files):
        try:
            drive = read_drive(path)
            lag = (Lag(settings.lag_ms / 1000.0, None, None, None, False)
                   if settings.lag_ms is not None else estimate_lag(drive, profile.car.yaw_rate))
            aligned = align(drive, lag.lag_s, goal_of)
            split = "val" if d in val else "train"
            entries = _write_drive(out, manifest, drive, aligned, pre, action, d, split,
                                   settings)
        except DatasetError as e:
            log(f"error: {e}")
            report["failed"].append({"file": str(path), "error": str(e)})
            continue
        if lag.at_edge:
            log(f"warning: {path}: the lag estimate {lag.lag_s * 1e3:.0f} ms is at the end of "
                f"the search range {LAG_SEARCH_S}: check the drive's odometry, or give --lag-ms")
        _add_drive(report, manifest, path, drive, aligned, lag, split, entries)
        write_manifest(out, manifest)
    report["wall_s"] = round(time.perf_counter() - started, 3)
    report["frames_per_s"] = round(report["frames_read"] / report["wall_s"], 1) \
        if report["wall_s"] > 0 else None
    if not manifest["episodes"]:
        raise DatasetError(f"no drive converted ({len(files)} tried); see the errors above")
    _finish_report(report, out, action)
    return report


def _is_file(route: str | None) -> bool:
    return route is not None and Path(route).is_file()


def _val_drives(n: int, val_frac: float, seed: int) -> set[int]:
    if not 0 <= val_frac < 1:
        raise DatasetError(f"--val-frac must be in [0, 1), got {val_frac}")
    k = round(val_frac * n)
    if val_frac > 0 and k == 0 and n >= 2:
        k = 1
    order = list(range(n))
    random.Random(seed).shuffle(order)
    return set(order[:k])


def _write_drive(out: Path, manifest: dict, drive: Drive, aligned: Aligned, pre: Preprocess,
                 action: dict, d: int, split: str, settings: Settings) -> list[dict]:
    """Decode, preprocess and write the kept frames as episodes of <= EPISODE_FRAMES."""
    kept = np.flatnonzero(aligned.keep)
    if not len(kept):
        return []
    scale = np.array([action["steering_max_rad"], action["speed_max_mps"]], np.float32)
    norm = aligned.actions_raw / scale
    norm = np.column_stack([np.clip(norm[:, 0], -1, 1), np.clip(norm[:, 1], 0, 1)])
    from tqdm import tqdm

    bar = tqdm(total=len(kept), desc=drive.path.name, unit="frame", file=sys.stderr,
               disable=not settings.progress, leave=False, dynamic_ncols=True)
    entries: list[dict] = []
    index0 = len(manifest["episodes"])
    wanted = set(kept.tolist())
    messages = (m for i, m in enumerate(camera_messages(drive.path)) if i in wanted)
    writing = None
    with ThreadPoolExecutor(max(1, settings.workers)) as pool, \
            ThreadPoolExecutor(1) as writer, opencv_threads(1):
        for start in range(0, len(kept), EPISODE_FRAMES):
            rows = kept[start:start + EPISODE_FRAMES]
            batch = [next(messages) for _ in rows]
            try:
                images = np.stack(list(pool.map(pre, batch)))
            except (ValueError, KeyError, TypeError) as e:  # a damaged /camera message
                raise RecordingError(f"{drive.path}: a {TOPIC_CAMERA} frame cannot be decoded "
                                     f"({type(e).__name__}: {e})") from None
            index = index0 + len(entries)
            if writing is not None:
                writing.result()  # one episode compressing while the next one decodes
            writing = writer.submit(write_episode, out, index, {
                "images": images, "goals": aligned.goals[rows], "actions": norm[rows],
                "ranges": aligned.ranges[rows], "poses": aligned.poses[rows],
                "speeds": aligned.speeds[rows], "t": drive.frame_t[rows],
                "blocked": np.zeros(len(rows), bool)}, EPISODE_ZLIB_LEVEL)
            entries.append({"index": index, "file": episode_file(index), "seed": 0,
                            "density": "car", "route": drive.path.stem, "drive": d,
                            "source": str(drive.path), "split": split, "steps": len(rows),
                            "ticks": len(rows), "reason": "recorded"})
            bar.update(len(rows))
        if writing is not None:
            writing.result()
    bar.close()
    manifest["episodes"] += entries  # only once every file of the drive is on disk
    return entries


# -- the report --------------------------------------------------------------------------------


def _empty_report() -> dict[str, Any]:
    return {"format": FORMAT, "drives": [], "failed": [], "frames": 0, "frames_read": 0,
            "minutes": 0.0, "dropped": {r: 0 for r in DROP_REASONS},
            "_steering": [], "_speed": []}


def _add_drive(report: dict, manifest: dict, path: Path, drive: Drive, aligned: Aligned,
               lag: Lag, split: str, entries: list[dict]) -> None:
    kept = aligned.keep
    frames = int(kept.sum())
    period = float(np.median(np.diff(drive.frame_t))) if len(drive.frame_t) > 1 else 0.05
    entry = {"file": str(path), "split": split, "frames": frames,
             "frames_recorded": len(drive.frame_t),
             "minutes": round(frames * period / 60.0, 3), "lag_ms": round(lag.lag_s * 1e3, 1),
             "lag": {"yaw_ms": _ms(lag.yaw_lag_s), "speed_ms": _ms(lag.speed_lag_s),
                     "speed_tau_ms": _ms(lag.speed_tau_s), "at_edge": lag.at_edge},
             "dropped": dict(aligned.reasons), "command_topic": drive.command_topic,
             "episodes": [e["index"] for e in entries]}
    report["drives"].append(entry)
    manifest["drives"].append(entry)
    manifest.setdefault("control_hz", round(1.0 / period, 3) if period > 0 else None)
    report["frames"] += frames
    report["frames_read"] += len(drive.frame_t)
    report["minutes"] = round(report["minutes"] + entry["minutes"], 3)
    for r, k in aligned.reasons.items():
        report["dropped"][r] = report["dropped"].get(r, 0) + int(k)
    report["_steering"].append(aligned.actions_raw[kept, 0])
    report["_speed"].append(aligned.actions_raw[kept, 1])


def _ms(s: float | None) -> float | None:
    return None if s is None else round(s * 1e3, 1)


def _finish_report(report: dict, out: Path, action: dict) -> None:
    steering = np.concatenate(report.pop("_steering"))
    speed = np.concatenate(report.pop("_speed"))
    report["split"] = {s: sum(d["frames"] for d in report["drives"] if d["split"] == s)
                       for s in ("train", "val")}
    report["histograms"] = {
        "steering_rad": _histogram(steering, -action["steering_max_rad"],
                                   action["steering_max_rad"]),
        "speed_mps": _histogram(speed, 0.0, action["speed_max_mps"])}
    (out / "report.json").write_text(json.dumps(report, indent=1) + "\n")
    plot_report(report, out / "report.png")


def _histogram(x: np.ndarray, lo: float, hi: float) -> dict[str, list]:
    counts, edges = np.histogram(np.clip(x, lo, hi), bins=HIST_BINS, range=(lo, hi))
    return {"edges": [round(float(e), 4) for e in edges], "counts": counts.tolist()}


def plot_report(report: dict, path: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(1, 3, figsize=(13, 3.6))
    for ax, key, label in ((axes[0], "steering_rad", "steering, rad"),
                           (axes[1], "speed_mps", "speed, m/s")):
        h = report["histograms"][key]
        edges = np.array(h["edges"])
        ax.bar(edges[:-1], h["counts"], width=np.diff(edges), align="edge", color="#4477aa")
        ax.set_xlabel(label)
        ax.set_ylabel("frames")
    drops = report["dropped"]
    axes[2].barh(list(drops), list(drops.values()), color="#cc6677")
    axes[2].set_xlabel("frames dropped")
    fig.suptitle(f"{report['frames']} frames, {report['minutes']:.1f} min from "
                 f"{len(report['drives'])} drives ({len(report['failed'])} failed)")
    fig.tight_layout()
    fig.savefig(path, dpi=90)
    plt.close(fig)


# -- command -----------------------------------------------------------------------------------


def parse_lag(text: str) -> float | None:
    """``auto`` -> None, else milliseconds."""
    if text.strip().lower() == "auto":
        return None
    try:
        value = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"--lag-ms wants auto or milliseconds, got {text!r}"
                                         ) from None
    if not math.isfinite(value) or abs(value) > 5000:
        raise argparse.ArgumentTypeError(f"--lag-ms must be within +-5000 ms, got {text}")
    return value


def register(subparsers: argparse._SubParsersAction) -> None:
    p = subparsers.add_parser("dataset", help="recorded car drives (MCAP) -> IL dataset",
                              description=__doc__,
                              formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--from-mcap", nargs="+", required=True, metavar="FILE_OR_DIR",
                   help="recordings of `onboard drive` (run.mcap), or folders holding them")
    p.add_argument("--profile", required=True, help="the car's profile (camera calibration, "
                   "models.bundle for the image size and action scale, control.route)")
    p.add_argument("--out", required=True, help="the dataset folder to create")
    p.add_argument("--lag-ms", type=parse_lag, default=None, metavar="auto|N",
                   help="command lag: auto (estimated per drive, default) or N milliseconds")
    p.add_argument("--val-frac", type=float, default=0.2,
                   help="fraction of the drives (whole drives) for validation (default 0.2)")
    p.add_argument("--seed", type=int, default=0, help="which drives go to validation")
    p.add_argument("--workers", type=int, default=2, help="threads decoding frames (default 2)")
    p.add_argument("--no-progress", action="store_true")
    p.add_argument("--json", action="store_true", help="print the report as one JSON object")
    p.set_defaults(func=_main)


def _main(args: argparse.Namespace) -> int:
    settings = Settings(args.lag_ms, args.val_frac, args.seed, args.workers,
                        progress=not args.no_progress and sys.stderr.isatty())
    report = convert(args.from_mcap, args.profile, args.out, settings)
    if args.json:
        print(json.dumps(report))
        return 0
    print(f"dataset {args.out}: {report['frames']} frames, {report['minutes']:.1f} min from "
          f"{len(report['drives'])} drives (train {report['split']['train']}, val "
          f"{report['split']['val']} frames); {len(report['failed'])} failed")
    for d in report["drives"]:
        print(f"  {d['file']}: {d['frames']} of {d['frames_recorded']} frames, lag "
              f"{d['lag_ms']:.0f} ms, {d['split']}, dropped {d['dropped'] or 'none'}")
    print(f"  dropped: {report['dropped']}; report: {Path(args.out) / 'report.png'}")
    return 0
