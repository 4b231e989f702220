"""One profile -> the running parts: each section takes effect (none is validated, then ignored)."""

from __future__ import annotations

import socket
import threading
import time

import numpy as np
import pytest

from offboard.serving.server import InferenceServer, ServerConfig
from offboard.serving.tls import make_self_signed
from onboard.assemble import assemble
from onboard.loop.control import DirectVehicle, Snapshot
from onboard.profile import profile_from_dict
from onboard.types import Image, LaserScan

FRAME = np.random.default_rng(0).integers(0, 255, (96, 96, 3), dtype=np.uint8)
TOKEN = "car-7-secret-token"


def profile(bundle, **sections):
    """A car profile (car sources, so nothing is opened) with the given sections."""
    data = {"models": {"bundle": str(bundle)}, **sections}
    return profile_from_dict(data)


class Ports:
    def __init__(self, ranges=None):
        self.ranges = np.zeros(360, np.float32) if ranges is None else ranges

    def read(self, now):
        scan = LaserScan(now, -np.pi, 2 * np.pi / 360, 0.1, 8.0, self.ranges)
        return Snapshot(Image(now, FRAME), scan, 1.0, now, np.array([2.0, 0.0], np.float32))


class Sink(DirectVehicle):
    def command(self, steering, speed):
        self.last = (steering, speed)


def ticks(parts, n, ports=None):
    loop = parts.loop(ports or Ports(), None)
    loop.vehicle = Sink()
    for k in range(n):
        loop.tick(k, time.monotonic())
    return loop


@pytest.fixture(scope="module")
def plain_server(exported_bundle):
    s = InferenceServer.from_bundle(exported_bundle, ServerConfig(port=0, log_every_s=0))
    s.start()
    yield s
    s.stop(grace=0)


@pytest.fixture(scope="module")
def tls_server(exported_bundle, tmp_path_factory):
    cert, key = make_self_signed(tmp_path_factory.mktemp("tls"))
    s = InferenceServer.from_bundle(exported_bundle, ServerConfig(
        port=0, log_every_s=0, tokens=(TOKEN,), tls_cert=cert, tls_key=key))
    s.start()
    yield s, cert
    s.stop(grace=0)


def test_cloud_tls_and_token_reach_a_tls_server(exported_bundle, tls_server, tmp_path):
    server, cert = tls_server
    (tmp_path / "token").write_text(TOKEN + "\n")
    parts = assemble(profile(exported_bundle, router={"kind": "cloud"}, cloud={
        "address": f"localhost:{server.port}", "tls_ca": str(cert),
        "token_file": str(tmp_path / "token"), "deadline_ms": 2000}))
    loop = ticks(parts, 3)
    assert loop.sources == ["cloud"] * 3  # TLS handshake and token accepted


class RawListener:
    """A TCP server that records the first bytes a client sends (a plaintext endpoint)."""

    def __init__(self):
        self.sock = socket.create_server(("127.0.0.1", 0))
        self.port = self.sock.getsockname()[1]
        self.received = b""
        threading.Thread(target=self._run, daemon=True).start()

    def _run(self):
        conn, _ = self.sock.accept()
        conn.settimeout(1.0)
        try:
            while len(self.received) < 4096:
                chunk = conn.recv(4096)
                if not chunk:
                    break
                self.received += chunk
        except OSError:
            pass


def test_a_tls_profile_refuses_a_plaintext_server_and_never_sends_the_token(exported_bundle,
                                                                           tls_server,
                                                                           tmp_path):
    _, cert = tls_server
    (tmp_path / "token").write_text(TOKEN + "\n")
    raw = RawListener()
    parts = assemble(profile(exported_bundle, router={"kind": "cloud"}, cloud={
        "address": f"127.0.0.1:{raw.port}", "tls_ca": str(cert),
        "token_file": str(tmp_path / "token"), "deadline_ms": 50}))
    loop = ticks(parts, 5)
    time.sleep(0.3)
    assert set(loop.sources) == {"fallback"}  # no reply from a server that is not TLS
    assert raw.received[:1] == b"\x16"  # what reached it is a TLS handshake record ...
    assert b"PRI * HTTP/2.0" not in raw.received and TOKEN.encode() not in raw.received


def test_without_tls_the_same_listener_sees_plaintext_http2(exported_bundle):
    raw = RawListener()  # the control for the test above: it can tell plaintext from TLS
    parts = assemble(profile(exported_bundle, router={"kind": "cloud"}, cloud={
        "address": f"127.0.0.1:{raw.port}", "deadline_ms": 50}))
    ticks(parts, 3)
    time.sleep(0.3)
    assert raw.received.startswith(b"PRI * HTTP/2.0")


def test_cloud_latency_applies_on_the_wall_clock(exported_bundle, plain_server):
    cloud = {"address": plain_server.address, "deadline_ms": 100}
    fast = ticks(assemble(profile(exported_bundle, router={"kind": "cloud"}, cloud=cloud)), 4)
    slow = ticks(assemble(profile(exported_bundle, router={"kind": "cloud"},
                                  cloud={**cloud, "latency": "const:0.25"})), 4)
    assert fast.sources == ["cloud"] * 4
    assert slow.sources == ["fallback"] * 4  # every reply held back past the deadline


def test_cloud_mode_and_payload_apply(exported_bundle, plain_server):
    parts = assemble(profile(exported_bundle, router={"kind": "cloud"}, cloud={
        "address": plain_server.address, "mode": "blocking", "payload": "fp32",
        "latency": "const:0.2", "deadline_ms": 30}))
    assert parts.agent.cfg.mode == "blocking" and parts.agent.cloud.datatype == "FP32"
    loop = ticks(parts, 2)
    assert loop.sources == ["hold", "hold"]  # blocking: keep the last command while waiting


def test_router_onnx_loads_that_file(exported_bundle, tmp_path):
    from onboard.bundle import load_bundle
    from tests.onboard.test_onnx_router import export_router

    features = load_bundle(exported_bundle).model("local_head").output(
        "router_features").shape[-1]
    export_router(tmp_path / "mine.onnx", features + 2 + 3 * 4)
    parts = assemble(profile(exported_bundle, router={"kind": "onnx",
                                                      "onnx": str(tmp_path / "mine.onnx")}))
    assert parts.agent.router.name == "onnx:mine"
    assert parts.agent.router.width == features + 14
    with pytest.raises(ValueError, match="trained on a history of 4"):
        assemble(profile(exported_bundle, router={"kind": "onnx", "history": 2,
                                                  "onnx": str(tmp_path / "mine.onnx")}))
    export_router(tmp_path / "other.onnx", features + 1 + 14)
    with pytest.raises(ValueError, match="trained with another bundle"):
        assemble(profile(exported_bundle, router={"kind": "onnx",
                                                  "onnx": str(tmp_path / "other.onnx")}))


def test_energy_changes_the_books(exported_bundle):
    default = ticks(assemble(profile(exported_bundle)), 5).book.energy_J
    costly = ticks(assemble(profile(exported_bundle, energy={"local_J": 1.0})), 5).book.energy_J
    assert default == pytest.approx(5 * 0.15) and costly == pytest.approx(5 * 1.0)


def test_car_lidar_mount_moves_the_supervisors_rays(exported_bundle):
    ranges = np.zeros(360, np.float32)
    ranges[0] = 1.0  # 1 m along the LiDAR's -pi bearing
    ahead = {"car": {"lidar_mount": {"yaw": 0.0}}}
    rotated = {"car": {"lidar_mount": {"yaw": float(np.pi)}}}
    normal = assemble(profile(exported_bundle, **ahead))
    turned = assemble(profile(exported_bundle, **rotated))
    assert turned.agent.supervisor.geometry.lidar_mount.yaw == pytest.approx(np.pi)
    out_normal = normal.agent.tick(0.0, FRAME, np.array([2.0, 0.0]), Ports(ranges).read(0).scan,
                                   1.0)
    out_turned = turned.agent.tick(0.0, FRAME, np.array([2.0, 0.0]), Ports(ranges).read(0).scan,
                                   1.0)
    assert not out_normal.verdict.intervened  # behind the car
    assert out_turned.verdict.intervened and out_turned.command.speed_mps == 0.0  # dead ahead


def test_car_geometry_reaches_the_bridge(exported_bundle):
    parts = assemble(profile(exported_bundle, car={"wheelbase_m": 0.5}, vehicle={
        "url": "udpout:127.0.0.1:9", "watchdog_s": 0.2}))
    assert parts.vehicle.link.geometry.wheelbase_m == 0.5
    assert parts.vehicle.cfg.watchdog_s == 0.2 and parts.vehicle.link.url == "udpout:127.0.0.1:9"


def test_safety_staleness_and_models_apply(exported_bundle):
    parts = assemble(profile(exported_bundle, safety={"enabled": False},
                             camera={"stale_after_s": 0.1}, lidar={"stale_after_s": 0.2},
                             odometry={"stale_after_s": 0.3}, models={
                                 "bundle": str(exported_bundle), "threads": 2},
                             router={"kind": "periodic", "period": 3, "history": 2}))
    assert parts.agent.supervisor is None
    assert (parts.staleness.camera_s, parts.staleness.lidar_s, parts.staleness.odometry_s) == (
        0.1, 0.2, 0.3)
    assert parts.agent.local.session.get_session_options().intra_op_num_threads == 2
    assert parts.agent.router.period == 3 and parts.agent.history.k == 2
    assert parts.agent.cloud.address == "127.0.0.1:8001"  # a cloud router gets the client


def test_telemetry_settings_reach_the_recorder(exported_bundle, tmp_path):
    parts = assemble(profile(exported_bundle, telemetry={"image_every": 3, "jpeg_quality": 40}))
    rec = parts.open_recorder(tmp_path / "run.mcap")
    try:
        assert (rec.image_every, rec.jpeg_quality) == (3, 40)
        assert rec.lidar_mount == (0.265, 0.0, 0.0)
    finally:
        rec.close()


def test_twin_link_is_where_the_ports_connect(exported_bundle):
    from onboard.profile import twin_profile_data
    from onboard.twin.protocol import LinkError

    data = twin_profile_data(link="127.0.0.1:9")
    data["models"] = {"bundle": str(exported_bundle)}
    parts = assemble(profile_from_dict(data))
    with pytest.raises(LinkError, match="127.0.0.1:9"):
        parts.open_ports()


@pytest.mark.parametrize("lockstep", [True, False])
def test_the_lockstep_twin_times_the_cloud_in_simulated_time(exported_bundle, plain_server,
                                                             lockstep):
    from onboard.assemble import agent_from_profile
    from onboard.cloud.client import CloudClient
    from onboard.cloud.link import LockstepCloud
    from onboard.profile import twin_profile_data

    data = twin_profile_data(link="127.0.0.1:9", lockstep=lockstep)
    data["models"] = {"bundle": str(exported_bundle)}
    data["router"] = {"kind": "cloud"}
    data["cloud"] = {"address": plain_server.address, "deadline_ms": 100,
                     "latency": "const:0.02"}
    agent = agent_from_profile(profile_from_dict(data))
    assert isinstance(agent.cloud, LockstepCloud if lockstep else CloudClient)
    assert agent.cfg.measure_time and agent.cfg.modelled_waits == lockstep
    waits = [agent.tick(0.05 * k, FRAME, np.array([2.0, 0.0], np.float32), None, 1.0)
             for k in range(3)]
    assert [w.source for w in waits] == ["cloud"] * 3
    if lockstep:  # the emulated 20 ms exactly; FPS still counts the real wait
        assert [w.wait_s for w in waits] == [0.02] * 3
        assert all(w.decision_s > 0.0 for w in waits)
    else:  # the wall clock: the held-back reply plus the real round trip
        assert all(w.wait_s > 0.02 for w in waits)
