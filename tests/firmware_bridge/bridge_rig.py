"""Test rig: a mock device driven in real time against a twin, recording what the firmware drives.

The device runs in a ``sim.serve.Server`` thread; every control tick is logged with the wall-clock
time (``time.monotonic``) so tests can measure how fast the car stops after an event.
"""

from __future__ import annotations

import random
import select
import subprocess
import sys
import threading
import time
from collections import deque
from pathlib import Path

from sim.serve import KinematicTwin, Server

ROOT = Path(__file__).resolve().parents[2]
PY = sys.executable


class Rig:
    def __init__(self, device, twin=None, period_s: float = 0.01, io_rate_hz: float = 200.0):
        self.device = device
        self.twin = twin or KinematicTwin(period_s=period_s)
        self.log: deque = deque(maxlen=50000)  # (wall time, Command, VehicleState)
        self.server = Server(self.twin, device, io_rate_hz=io_rate_hz, on_tick=self._record)
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None

    def _record(self, now, cmd, state) -> None:
        self.log.append((time.monotonic(), cmd, state))

    def start(self) -> Rig:
        self._stop.clear()
        self._thread = threading.Thread(target=self.server.run, args=(self._stop,), daemon=True)
        self._thread.start()
        return self

    def stop(self) -> None:
        self._stop.set()
        if self._thread is not None:
            self._thread.join(timeout=2.0)
            self._thread = None

    def close(self) -> None:
        self.stop()
        self.device.close()

    @property
    def output(self):
        return self.log[-1][1] if self.log else None

    @property
    def truth(self):
        return self.log[-1][2] if self.log else self.twin.state

    def wait_until(self, pred, timeout: float = 3.0, after: float | None = None) -> float | None:
        """Wall time of the first logged tick (after ``after``) whose command satisfies pred."""
        after = time.monotonic() if after is None else after
        end = time.monotonic() + timeout
        while time.monotonic() < end:
            for t, cmd, _ in list(self.log):
                if t >= after and pred(cmd):
                    return t
            time.sleep(0.005)
        return None

    def stop_time_after(self, t0: float, timeout: float = 3.0) -> float | None:
        """Seconds from ``t0`` until the device first drives zero speed."""
        t = self.wait_until(lambda c: c.speed_mps == 0.0, timeout, after=t0)
        return None if t is None else t - t0


def wait_for(pred, timeout: float = 2.0, step: float = 0.005) -> bool:
    end = time.monotonic() + timeout
    while time.monotonic() < end:
        if pred():
            return True
        time.sleep(step)
    return bool(pred())


def rover_url(rig: Rig) -> str:
    host, port = rig.device.address
    return f"udpout:{host}:{port}"


def mcast_url() -> str:
    """A udp_multicast CAN URL on a random port, so parallel test runs do not hear each other."""
    return f"can:udp_multicast:239.74.163.2?port={random.randint(40000, 60000)}"


def run_cli(*args: str, timeout: float = 30.0) -> subprocess.CompletedProcess:
    return subprocess.run([PY, "-m", "firmware_bridge", *args], capture_output=True, text=True,
                          cwd=ROOT, timeout=timeout, stdin=subprocess.DEVNULL)


def start_cli(*args: str) -> subprocess.Popen:
    return subprocess.Popen([PY, "-m", "firmware_bridge", *args], stdout=subprocess.PIPE,
                            stderr=subprocess.PIPE, text=True, cwd=ROOT,
                            stdin=subprocess.DEVNULL)


def start_serve(*args: str, timeout: float = 20.0) -> tuple[subprocess.Popen, str]:
    """``python -m sim serve ...``; returns the process and its ``twin: ...`` banner line."""
    proc = subprocess.Popen([PY, "-m", "sim", "serve", *args], stdout=subprocess.PIPE,
                            stderr=subprocess.PIPE, text=True, cwd=ROOT)
    end = time.monotonic() + timeout
    while time.monotonic() < end:
        ready, _, _ = select.select([proc.stdout], [], [], 0.1)
        if ready:
            line = proc.stdout.readline()
            if line.startswith("twin:"):
                return proc, line.strip()
            if not line and proc.poll() is not None:
                break
    proc.kill()
    raise RuntimeError(f"sim serve did not start: {proc.stderr.read()}")
