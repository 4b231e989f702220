"""One scripted failsafe sequence, run the same way against the mock Rover and against ArduPilot
Rover SITL, so their timelines can be compared (issue 22: "the same script shows the same mode
changes, within timing tolerances").

The script (``run_failsafe_script``): a commander connects as the GCS (sysid 255), sets
FS_GCS_ENABLE=1, FS_GCS_TIMEOUT=2, FS_TIMEOUT=1 and checks each PARAM_VALUE echo, arms in GUIDED
(polling until the firmware allows it: SITL needs ~35 s after boot), drives a 1.0 m/s body-frame
velocity target (SET_POSITION_TARGET_LOCAL_NED, type_mask 1479) at 10 Hz, then falls silent:
no targets and no heartbeats. A listener on its own link (sysid 254; it sends no heartbeats, which
would not count for the failsafe anyway, only a command asking for telemetry every 2 s) records
``(t, mode, armed, groundspeed)`` from VFR_HUD and HEARTBEAT (both asked for at 10 Hz), t in
seconds since the commander fell silent, until the vehicle has been in HOLD and slower than 0.2 m/s for a moment.

``start_sitl`` starts one SITL (``start-sitl.sh PORT INSTANCE`` with ``SITL_SERIAL1=tcp:PORT2``:
one TCP client per serial port, so the listener needs the second one). ``sitl_dir`` finds it:
``$UNILCD_SITL_DIR``, else ``../shared/peers/ardupilot-sitl`` beside the project root.
"""

from __future__ import annotations

import os
import socket
import subprocess
import threading
import time
from dataclasses import dataclass, field
from pathlib import Path

os.environ.setdefault("MAVLINK20", "1")
from pymavlink import mavutil  # noqa: E402

M = mavutil.mavlink
ROOT = Path(__file__).resolve().parents[2]
GCS_SYSID, LISTENER_SYSID = 255, 254
FAILSAFE_PARAMS = {"FS_GCS_ENABLE": 1.0, "FS_GCS_TIMEOUT": 2.0, "FS_TIMEOUT": 1.0}
VELOCITY_MASK = 1479  # position, acceleration and yaw ignored: velocity and yaw rate used


class ScriptError(RuntimeError):
    """The vehicle did not do what the script needs (names the step)."""


@dataclass
class Timeline:
    """What the listener saw; t is seconds since the commander fell silent (< 0 before)."""

    rows: list[tuple[float, str, bool, float]] = field(default_factory=list)
    echoes: dict[str, float] = field(default_factory=dict)  # PARAM_VALUE answers to the sets
    texts: list[tuple[float, str]] = field(default_factory=list)  # STATUSTEXT, same clock
    ready_s: float = 0.0  # how long GUIDED + armed took

    def first(self, pred, after: float = 0.0) -> float | None:
        """The first t >= ``after`` whose row satisfies ``pred(mode, armed, speed)``."""
        return next((t for t, mode, armed, v in self.rows if t >= after and pred(mode, armed, v)),
                    None)

    def modes_after(self, t0: float = 0.0) -> list[str]:
        """The modes seen from t0 on, each change once: e.g. ['GUIDED', 'HOLD']."""
        out: list[str] = []
        for t, mode, _, _ in self.rows:
            if t >= t0 and (not out or out[-1] != mode):
                out.append(mode)
        return out

    def speeds(self, t0: float, t1: float) -> list[float]:
        return [v for t, _, _, v in self.rows if t0 <= t < t1]


class _Listener(threading.Thread):
    """Records mode, arming and groundspeed from a second link; sends no heartbeats."""

    def __init__(self, url: str) -> None:
        super().__init__(daemon=True, name="rover-script-listener")
        self.conn = mavutil.mavlink_connection(url, source_system=LISTENER_SYSID,
                                               source_component=191)
        self.rows: list[tuple[float, str, bool, float]] = []  # (monotonic, mode, armed, v)
        self.texts: list[tuple[float, str]] = []
        self.mode, self.armed = "", False
        self.heard = threading.Event()
        self._halt = threading.Event()

    def ask_for_telemetry(self) -> None:
        """VFR_HUD and HEARTBEAT (the mode) at 10 Hz; commands, which also tell a UDP device
        where we are."""
        for mid in (M.MAVLINK_MSG_ID_VFR_HUD, M.MAVLINK_MSG_ID_HEARTBEAT):
            self.conn.mav.command_long_send(1, 1, M.MAV_CMD_SET_MESSAGE_INTERVAL, 0, mid,
                                            100_000, 0, 0, 0, 0, 0)

    def run(self) -> None:
        asked = 0.0
        while not self._halt.is_set():
            now = time.monotonic()
            if now - asked > (2.0 if self.heard.is_set() else 0.5):  # a UDP peer that falls
                # silent is forgotten (the mock: after 10 s), so keep asking
                self.ask_for_telemetry()
                asked = now
            msg = self.conn.recv_match(blocking=True, timeout=0.05)
            if msg is None:
                continue
            kind = msg.get_type()
            if kind == "HEARTBEAT" and msg.get_srcSystem() == 1 and msg.type != M.MAV_TYPE_GCS:
                self.mode = mavutil.mode_string_v10(msg)
                self.armed = bool(msg.base_mode & M.MAV_MODE_FLAG_SAFETY_ARMED)
                self.heard.set()
            elif kind == "VFR_HUD" and self.heard.is_set():
                self.rows.append((time.monotonic(), self.mode, self.armed, msg.groundspeed))
            elif kind == "STATUSTEXT":
                self.texts.append((time.monotonic(), msg.text))

    def stop(self) -> None:
        self._halt.set()
        self.join(timeout=2.0)
        self.conn.close()


class _Commander:
    """The GCS: heartbeats at 1 Hz while alive, parameter sets, mode, arming and targets."""

    def __init__(self, url: str) -> None:
        self.conn = mavutil.mavlink_connection(url, source_system=GCS_SYSID, source_component=190)
        self.texts: list[str] = []
        self._last_hb = 0.0

    def heartbeat(self, force: bool = False) -> None:
        now = time.monotonic()
        if force or now - self._last_hb >= 1.0:
            self.conn.mav.heartbeat_send(M.MAV_TYPE_GCS, M.MAV_AUTOPILOT_INVALID, 0, 0, 0)
            self._last_hb = now

    def pump(self, seconds: float, want=None):
        """Keep the heartbeat going and read for ``seconds``; -> the first message ``want``
        accepts (then return at once), else None."""
        end = time.monotonic() + seconds
        while True:
            self.heartbeat()
            left = end - time.monotonic()
            if left <= 0:
                return None
            msg = self.conn.recv_match(blocking=True, timeout=min(left, 0.05))
            if msg is None:
                continue
            if msg.get_type() == "STATUSTEXT":
                self.texts.append(msg.text)
            if want is not None and want(msg):
                return msg

    def connect(self, timeout_s: float) -> None:
        if self.pump(timeout_s, lambda m: m.get_type() == "HEARTBEAT" and m.type != M.MAV_TYPE_GCS
                     ) is None:
            raise ScriptError(f"no HEARTBEAT from the vehicle within {timeout_s:g} s")

    def set_param(self, name: str, value: float, tries: int = 3) -> float:
        """PARAM_SET and its PARAM_VALUE echo (the value the vehicle now holds)."""
        for _ in range(tries):
            self.conn.mav.param_set_send(1, 1, name.encode(), value, M.MAV_PARAM_TYPE_REAL32)
            echo = self.pump(1.0, lambda m, n=name: m.get_type() == "PARAM_VALUE"
                             and m.param_id == n)
            if echo is not None:
                return float(echo.param_value)
        raise ScriptError(f"no PARAM_VALUE echo for {name} after {tries} PARAM_SETs: the "
                          "vehicle does not have that parameter")

    def guided_and_armed(self, timeout_s: float) -> None:
        """Ask for GUIDED and arming until the heartbeat shows both (SITL refuses both for ~35 s
        after boot, until its EKF uses GPS)."""
        end = time.monotonic() + timeout_s
        while time.monotonic() < end:
            self.conn.mav.command_long_send(1, 1, M.MAV_CMD_DO_SET_MODE, 0,
                                            M.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED, 15, 0, 0, 0, 0, 0)
            self.pump(0.3)
            self.conn.mav.command_long_send(1, 1, M.MAV_CMD_COMPONENT_ARM_DISARM, 0, 1, 0, 0, 0,
                                            0, 0, 0)
            hb = self.pump(1.5, lambda m: m.get_type() == "HEARTBEAT" and m.type != M.MAV_TYPE_GCS
                           and m.base_mode & M.MAV_MODE_FLAG_SAFETY_ARMED and m.custom_mode == 15)
            if hb is not None:
                return
        raise ScriptError(f"the vehicle was not GUIDED and armed within {timeout_s:g} s; its "
                          f"last words: {self.texts[-3:]}")

    def velocity(self, vx: float) -> None:
        self.conn.mav.set_position_target_local_ned_send(0, 1, 1, M.MAV_FRAME_BODY_NED,
                                                         VELOCITY_MASK, 0, 0, 0, vx, 0, 0, 0, 0,
                                                         0, 0, 0)

    def drive(self, vx: float, seconds: float, rate_hz: float = 10.0) -> None:
        end, next_t = time.monotonic() + seconds, 0.0
        while time.monotonic() < end:
            if time.monotonic() >= next_t:
                self.velocity(vx)
                next_t = time.monotonic() + 1.0 / rate_hz
            self.pump(min(0.02, max(0.0, end - time.monotonic())))

    def listen_silently(self, seconds: float) -> None:
        """Read (so that a TCP link does not back up) without sending anything."""
        end = time.monotonic() + seconds
        while time.monotonic() < end:
            msg = self.conn.recv_match(blocking=True, timeout=0.05)
            if msg is not None and msg.get_type() == "STATUSTEXT":
                self.texts.append(msg.text)

    def close(self) -> None:
        self.conn.close()


def run_failsafe_script(command_url: str, listen_url: str, drive_s: float = 6.0,
                        speed_mps: float = 1.0, ready_timeout_s: float = 90.0,
                        stop_timeout_s: float = 15.0, log=None) -> Timeline:
    """The sequence in the module docstring; -> the listener's timeline. ``log(str)`` gets one
    line per step (progress: SITL takes a minute)."""
    say = log or (lambda _line: None)
    listener = _Listener(listen_url)
    commander = _Commander(command_url)
    timeline = Timeline()
    try:
        listener.start()
        commander.connect(timeout_s=min(30.0, ready_timeout_s))
        if not listener.heard.wait(10.0):
            raise ScriptError(f"the listener on {listen_url} heard no HEARTBEAT within 10 s")
        for name, value in FAILSAFE_PARAMS.items():
            timeline.echoes[name] = commander.set_param(name, value)
        say(f"failsafe parameters set: {timeline.echoes}")
        t0 = time.monotonic()
        commander.guided_and_armed(ready_timeout_s)
        timeline.ready_s = time.monotonic() - t0
        say(f"GUIDED and armed after {timeline.ready_s:.1f} s; driving {speed_mps} m/s for "
            f"{drive_s:g} s")
        commander.drive(speed_mps, drive_s)
        commander.heartbeat(force=True)  # the last word: the failsafe counts from here
        silent_t = time.monotonic()
        say("silent: no targets, no heartbeats")
        end = silent_t + stop_timeout_s
        while time.monotonic() < end:
            commander.listen_silently(0.25)
            recent = [r for r in listener.rows if r[0] > time.monotonic() - 0.5]
            if recent and all(mode == "HOLD" and v < 0.2 for _, mode, _, v in recent):
                break
        commander.listen_silently(0.5)
        timeline.rows = [(t - silent_t, mode, armed, v) for t, mode, armed, v in listener.rows]
        timeline.texts = [(t - silent_t, text) for t, text in listener.texts]
        say(f"modes after silence: {timeline.modes_after()}")
        return timeline
    finally:
        listener.stop()
        commander.close()


# -- ArduPilot Rover SITL -------------------------------------------------------------------

def sitl_dir() -> Path | None:
    """The SITL folder (``ardurover`` + ``start-sitl.sh``), or None when it is not here."""
    env = os.environ.get("UNILCD_SITL_DIR")
    d = Path(env) if env else ROOT.parent / "shared" / "peers" / "ardupilot-sitl"
    return d if (d / "start-sitl.sh").is_file() and (d / "ardurover").is_file() else None


def free_tcp_ports(count: int, start: int, stop: int) -> list[int]:
    """``count`` consecutive free TCP ports in [start, stop) (SITL binds 0.0.0.0)."""
    for base in range(start, stop - count + 1, count):
        socks = []
        try:
            for port in range(base, base + count):
                s = socket.socket()
                socks.append(s)
                s.bind(("0.0.0.0", port))
            return list(range(base, base + count))
        except OSError:
            continue
        finally:
            for s in socks:
                s.close()
    raise ScriptError(f"no {count} free TCP ports in {start}-{stop}")


@dataclass
class Sitl:
    pid: int
    port: int  # the commander's (SERIAL0)
    listen_port: int  # the listener's (SERIAL1)
    instance: int

    def stop(self) -> None:
        try:
            os.kill(self.pid, 15)
        except ProcessLookupError:
            return
        for _ in range(50):
            try:
                os.kill(self.pid, 0)
            except ProcessLookupError:
                return
            time.sleep(0.1)
        os.kill(self.pid, 9)


def start_sitl(directory: Path, port: int, instance: int) -> Sitl:
    """One SITL with SERIAL0 on tcp PORT and SERIAL1 on tcp PORT+1 (-I INSTANCE)."""
    env = dict(os.environ, SITL_SERIAL1=f"tcp:{port + 1}")
    r = subprocess.run([str(directory / "start-sitl.sh"), str(port), str(instance)],
                       capture_output=True, text=True, env=env, timeout=60)
    if r.returncode != 0 or not r.stdout.strip().isdigit():
        raise ScriptError(f"start-sitl.sh {port} {instance} failed: {r.stderr.strip()[-500:]}")
    return Sitl(int(r.stdout.strip()), port, port + 1, instance)
