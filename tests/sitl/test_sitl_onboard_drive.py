"""``onboard drive`` with an ArduPilot car profile against real Rover firmware (SITL), 60 s, the
local router: the whole car-side stack (profile, bridge in the default style, X2 LiDAR driver,
camera driver, route tracker, agent, recorder) with a recorded camera file and an X2 streamed over
a socket standing in for the hardware."""

from __future__ import annotations

import json
import socket
import subprocess
import sys
import threading
import time

import cv2
import numpy as np
import pytest

from onboard.sensors.lidar_x2 import encode_revolution
from onboard.types import LaserScan
from tests.sitl.sitl_rig import ROOT

pytestmark = pytest.mark.sitl
SECONDS = 60.0


def write_test_video(path, seconds: float = SECONDS + 15, fps: int = 10) -> None:
    """A moving checkerboard, the camera's capture size (640 x 480)."""
    w = cv2.VideoWriter(str(path), cv2.VideoWriter_fourcc(*"MJPG"), fps, (640, 480))
    yy, xx = np.mgrid[0:480, 0:640]
    for k in range(int(seconds * fps)):
        board = (((xx + 4 * k) // 40 + yy // 40) % 2 * 200 + 30).astype(np.uint8)
        w.write(cv2.merge([board, board // 2, 255 - board]))
    w.release()


class X2Server:
    """An X2 on a TCP socket (pyserial's socket://): 7 revolutions a second, all clear at 5 m."""

    def __init__(self) -> None:
        self.srv = socket.create_server(("127.0.0.1", 0))
        self.port = self.srv.getsockname()[1]
        self.stop = threading.Event()
        threading.Thread(target=self._serve, daemon=True).start()

    def _serve(self) -> None:
        conn, _ = self.srv.accept()
        scan = LaserScan(0.0, -np.pi, 2 * np.pi / 360, 0.1, 8.0, np.full(360, 5.0, np.float32))
        packets = b"".join(encode_revolution(scan, scan_hz=7.0))
        while not self.stop.is_set():
            try:
                conn.sendall(packets)
            except OSError:
                return
            time.sleep(1 / 7.0)

    def close(self) -> None:
        self.stop.set()
        self.srv.close()


def car_profile(tmp_path, sitl_url: str, lidar_port: int) -> str:
    init = subprocess.run([sys.executable, "-m", "onboard", "init", str(tmp_path / "car")],
                          cwd=ROOT, capture_output=True, text=True, timeout=60)
    assert init.returncode == 0, init.stderr
    video = tmp_path / "car" / "camera.avi"
    write_test_video(video)
    route = tmp_path / "car" / "route.json"  # 200 m north of the SITL home (ENU: +y)
    route.write_text(json.dumps({"format": "unilcd-routes/1", "routes": [
        {"name": "north", "waypoints": [[0.0, float(y)] for y in range(0, 201, 2)]}]}))
    import tomlkit

    path = tmp_path / "car" / "car.toml"
    doc = tomlkit.parse(path.read_text())
    doc["vehicle"]["url"] = sitl_url
    doc["camera"]["source"] = str(video)
    doc["camera"]["fps"] = 10.0  # a file plays at camera.fps: the file's own 10 fps
    doc["camera"]["stale_after_s"] = 0.5
    doc["lidar"]["source"] = f"socket://127.0.0.1:{lidar_port}"
    doc["router"]["kind"] = "local"
    doc["control"]["route"] = str(route)
    path.write_text(tomlkit.dumps(doc))
    return str(path)


def test_onboard_drive_with_an_ardupilot_profile_for_60s(sitl, tmp_path):
    x2 = X2Server()
    try:
        profile = car_profile(tmp_path, sitl.url, x2.port)
        t0 = time.monotonic()
        r = subprocess.run([sys.executable, "-m", "onboard", "drive", "--profile", profile,
                            "--seconds", str(SECONDS), "--out", str(tmp_path / "run"), "--json"],
                           cwd=ROOT, capture_output=True, text=True, timeout=SECONDS + 90)
    finally:
        x2.close()
    assert r.returncode == 0, r.stderr[-3000:]
    result = json.loads(r.stdout.strip().splitlines()[-1])
    assert json.loads((tmp_path / "run" / "summary.json").read_text()) == result
    counts = result["loop"]["ticks"]
    print(json.dumps({"counts": counts, "run": result["run"],
                      "jitter_ms": result["loop"]["jitter_ms"],
                      "overruns": result["loop"]["overruns"]}))
    assert result["config"]["vehicle"] == "mavlink" and result["run"]["decisions"] > 0
    assert counts["errors"] == 0 and counts["refused"] == 0
    assert counts["ticks"] >= 0.9 * SECONDS * 20  # 20 Hz on the wall clock
    assert counts["stale"] <= 0.05 * counts["ticks"]  # the sensors kept up
    speeds = sitl.listener.speeds(t0)
    distance = sum(v * (t1 - t0_) for (t0_, v), (t1, _) in zip(speeds, speeds[1:], strict=False))
    print(f"the rover drove {distance:.1f} m, top {max(v for _, v in speeds):.2f} m/s")
    assert distance > 3.0  # the agent drove the real firmware's rover (the local head, shown a
    # checkerboard, asks for ~0.25 m/s)
    assert (tmp_path / "run" / "run.mcap").stat().st_size > 100_000
    assert sitl.listener.wait(lambda x: not x.armed, 5.0)  # disarmed on the way out
