"""ArduPilot Rover SITL (the real firmware, shared/peers/ardupilot-sitl) for the ``sitl`` tests.

Each instance gets its own two TCP ports (SERIAL0 for the process under test, SERIAL1 for the
test's listener) and its own ``-I`` instance, in a run folder of its own. The listener speaks as
sysid 250 and sends no heartbeats, so it never counts as the ground station whose silence the
GCS failsafe and the deadman watch.
"""

from __future__ import annotations

import os
import signal
import socket
import subprocess
import threading
import time
from dataclasses import dataclass, field
from pathlib import Path

from pymavlink import mavutil

ROOT = Path(__file__).resolve().parents[2]
SITL_DIR = Path(os.environ.get("UNILCD_SITL_DIR", ROOT.parent / "shared" / "peers" /
                               "ardupilot-sitl"))
BOOT_TIMEOUT_S = 120.0  # the EKF needs ~35 s after boot before GUIDED and arming work
mavlink = mavutil.mavlink
MODE_NAMES = dict(mavutil.mode_mapping_rover)


def sitl_missing() -> str | None:
    """Why the SITL tests cannot run here, or None."""
    if not (SITL_DIR / "ardurover").is_file() or not (SITL_DIR / "start-sitl.sh").is_file():
        return (f"ArduPilot Rover SITL not found at {SITL_DIR} (set UNILCD_SITL_DIR to the folder "
                "holding ardurover and start-sitl.sh)")
    return None


_instance_lock = threading.Lock()
_next_instance = [1]


def _free_port_pair(start: int = 5900) -> int:
    """Two consecutive free TCP ports (SITL binds 0.0.0.0, so check that)."""
    for base in range(start, 6400, 2):
        ok = True
        for p in (base, base + 1):
            with socket.socket() as s:
                try:
                    s.bind(("0.0.0.0", p))
                except OSError:
                    ok = False
                    break
        if ok:
            return base
    raise RuntimeError("no free TCP port pair for SITL")


@dataclass
class Sample:
    t: float
    speed: float | None
    mode: str
    armed: bool


@dataclass
class Listener:
    """Records groundspeed, mode and arming from SITL's second port at 20 Hz, and the
    steering and throttle servo outputs (SERVO1/SERVO3 pulses)."""

    url: str
    samples: list[Sample] = field(default_factory=list)
    texts: list[tuple[float, str]] = field(default_factory=list)
    servos: list[tuple[float, int, int]] = field(default_factory=list)

    def __post_init__(self) -> None:
        self._stop = threading.Event()
        self._conn = mavutil.mavlink_connection(self.url, source_system=250, source_component=1,
                                                dialect="ardupilotmega")
        self._conn.wait_heartbeat(timeout=10)
        for mid in (mavlink.MAVLINK_MSG_ID_VFR_HUD, mavlink.MAVLINK_MSG_ID_HEARTBEAT,
                    mavlink.MAVLINK_MSG_ID_SERVO_OUTPUT_RAW):
            self._conn.mav.command_long_send(1, 1, mavlink.MAV_CMD_SET_MESSAGE_INTERVAL, 0,
                                             mid, 50_000, 0, 0, 0, 0, 0)
        self._mode, self._armed = "UNKNOWN", False
        self._thread = threading.Thread(target=self._run, daemon=True)
        self._thread.start()

    def _run(self) -> None:
        while not self._stop.is_set():
            m = self._conn.recv_match(blocking=True, timeout=0.1)
            if m is None:
                continue
            now = time.monotonic()
            kind = m.get_type()
            if kind == "HEARTBEAT" and m.get_srcSystem() == 1 and m.type != mavlink.MAV_TYPE_GCS:
                self._mode = MODE_NAMES.get(m.custom_mode, str(m.custom_mode))
                self._armed = bool(m.base_mode & mavlink.MAV_MODE_FLAG_SAFETY_ARMED)
                self.samples.append(Sample(now, None, self._mode, self._armed))
            elif kind == "VFR_HUD":
                self.samples.append(Sample(now, float(m.groundspeed), self._mode, self._armed))
            elif kind == "SERVO_OUTPUT_RAW":
                self.servos.append((now, int(m.servo1_raw), int(m.servo3_raw)))
            elif kind == "STATUSTEXT":
                self.texts.append((now, str(m.text).rstrip("\x00")))

    def speeds(self, t0: float = 0.0, t1: float = float("inf")) -> list[tuple[float, float]]:
        return [(s.t, s.speed) for s in list(self.samples)
                if s.speed is not None and t0 <= s.t <= t1]

    def latest(self) -> Sample | None:
        return self.samples[-1] if self.samples else None

    def first(self, pred, after: float) -> float | None:
        """Time of the first sample after ``after`` for which ``pred(sample)`` holds."""
        for s in list(self.samples):
            if s.t >= after and pred(s):
                return s.t
        return None

    def wait(self, pred, timeout: float) -> bool:
        end = time.monotonic() + timeout
        while time.monotonic() < end:
            s = self.latest()
            if s is not None and pred(s):
                return True
            time.sleep(0.05)
        return False

    def close(self) -> None:
        self._stop.set()
        self._thread.join(2.0)
        self._conn.close()


class Sitl:
    """One running SITL; ``url`` for the process under test, ``listener`` for the test."""

    def __init__(self, run_dir: Path, params: dict[str, float] | None = None,
                 scripts: dict[str, str] | None = None) -> None:
        with _instance_lock:
            self.instance = _next_instance[0]
            _next_instance[0] = _next_instance[0] % 15 + 1
        self.port = _free_port_pair()
        self.url = f"tcp:127.0.0.1:{self.port}"
        self.listen_url = f"tcp:127.0.0.1:{self.port + 1}"
        self.run_dir = run_dir
        run_dir.mkdir(parents=True, exist_ok=True)
        extra = run_dir / "extra.parm"
        extra.write_text("".join(f"{k} {v}\n" for k, v in (params or {}).items()))
        if scripts:
            (run_dir / "scripts").mkdir(exist_ok=True)
            for name, text in scripts.items():
                (run_dir / "scripts" / name).write_text(text)
        env = dict(os.environ, SITL_RUNDIR=str(run_dir), SITL_SERIAL1=f"tcp:{self.port + 1}")
        out = subprocess.run([str(SITL_DIR / "start-sitl.sh"), str(self.port), str(self.instance),
                              str(extra)], env=env, capture_output=True, text=True, timeout=60)
        if out.returncode != 0:
            raise RuntimeError(f"start-sitl.sh failed: {out.stderr.strip()}")
        self.pid = int(out.stdout.strip().splitlines()[-1])
        self.listener: Listener | None = None

    def listen(self) -> Listener:
        self.listener = Listener(self.listen_url)
        return self.listener

    def wait_ready(self) -> None:
        """Block until GUIDED is possible: the EKF uses GPS (STATUSTEXT), else a timeout."""
        lst = self.listener or self.listen()
        end = time.monotonic() + BOOT_TIMEOUT_S
        while time.monotonic() < end:
            if any("is using GPS" in t for _, t in list(lst.texts)):
                time.sleep(2.0)  # the origin is set a moment after
                return
            time.sleep(0.2)
        raise TimeoutError(f"SITL on port {self.port} never reported the EKF using GPS "
                           f"within {BOOT_TIMEOUT_S:g} s (see {self.run_dir}/sitl.log)")

    def stop(self) -> None:
        if self.listener is not None:
            self.listener.close()
        try:
            os.kill(self.pid, signal.SIGTERM)
        except ProcessLookupError:
            return
        for _ in range(50):
            try:
                os.kill(self.pid, 0)
            except ProcessLookupError:
                return
            time.sleep(0.1)
        os.kill(self.pid, signal.SIGKILL)
