"""MCAP telemetry: schemas and channels as Foxglove expects, content, drops, SIGTERM."""

from __future__ import annotations

import base64
import json
import math
import os
import signal
import subprocess
import sys
import textwrap
import threading
from pathlib import Path

import cv2
import numpy as np
import pytest
from mcap.reader import make_reader

from onboard.telemetry import Recorder, install_signal_handlers, stamp
from onboard.types import LaserScan, Pose2D

ROOT = Path(__file__).resolve().parents[2]
MAGIC = b"\x89MCAP0\r\n"


def read_all(path: Path):
    with open(path, "rb") as f:
        data = f.read()
    assert data.startswith(MAGIC) and data.endswith(MAGIC)  # header and footer magic
    with open(path, "rb") as f:
        reader = make_reader(f)
        summary = reader.get_summary()
        messages = [(s, c, m, json.loads(m.data)) for s, c, m in reader.iter_messages()]
    with open(path, "rb") as f:
        metadata = {m.name: m.metadata for m in make_reader(f).iter_metadata()}
    return summary, messages, metadata


def scan_of(ranges, t=0.0) -> LaserScan:
    n = len(ranges)
    return LaserScan(t=t, angle_min=-math.pi, angle_increment=2 * math.pi / n, range_min=0.1,
                     range_max=8.0, ranges=np.asarray(ranges, np.float32))


def test_write_then_read_back(tmp_path):
    path = tmp_path / "run.mcap"
    rgb = np.zeros((48, 64, 3), np.uint8)
    rgb[..., 0] = 250  # red
    ranges = np.linspace(0.5, 3.0, 360)
    ranges[10] = 0.0
    with Recorder(path, lidar_mount=(0.265, 0.0, 0.0), metadata={"router": "local"}) as rec:
        for k in range(5):
            t = 100.0 + 0.05 * k
            assert rec.image(t, rgb)
            assert rec.scan(t, scan_of(ranges, t))
            assert rec.pose(t, Pose2D(t=t, x=1.0 + k, y=2.0, yaw=math.pi / 2))
            assert rec.scalars("/actions", t, {"steer": 0.1 * k, "speed": np.float32(1.5),
                                               "source": "local", "cloud": False})
            assert rec.scalars("/latency", t, {"cloud_rtt_ms": float("nan") if k == 0 else 12.5,
                                               "timed_out": k == 0})
    summary, messages, metadata = read_all(path)

    schemas = {s.id: s for s in summary.schemas.values()}
    by_topic = {c.topic: schemas[c.schema_id] for c in summary.channels.values()}
    assert {t: s.name for t, s in by_topic.items()} == {
        "/camera": "foxglove.CompressedImage", "/lidar": "foxglove.LaserScan",
        "/pose": "foxglove.PoseInFrame", "/tf": "foxglove.FrameTransform",
        "/actions": "unilcd.actions", "/latency": "unilcd.latency"}
    assert all(s.encoding == "jsonschema" for s in by_topic.values())
    assert all(c.message_encoding == "json" for c in summary.channels.values())
    laser = json.loads(by_topic["/lidar"].data)
    assert set(laser["properties"]) == {"timestamp", "frame_id", "pose", "start_angle",
                                        "end_angle", "ranges", "intensities"}
    image = json.loads(by_topic["/camera"].data)
    assert image["properties"]["data"]["contentEncoding"] == "base64"
    actions = json.loads(by_topic["/actions"].data)["properties"]
    assert actions["steer"]["type"] == ["number", "null"] and actions["source"]["type"] == "string"
    assert actions["cloud"]["type"] == "boolean"

    counts = {summary.channels[cid].topic: n
              for cid, n in summary.statistics.channel_message_counts.items()}
    assert counts == {"/camera": 5, "/lidar": 5, "/pose": 5, "/tf": 6, "/actions": 5,
                      "/latency": 5}
    assert summary.statistics.message_count == len(messages) == 31

    first = {}
    for _, channel, msg, doc in messages:
        first.setdefault(channel.topic, (msg, doc))
    msg, doc = first["/lidar"]
    assert msg.log_time == msg.publish_time == 100_000_000_000
    assert doc["timestamp"] == {"sec": 100, "nsec": 0} and doc["frame_id"] == "lidar"
    assert doc["start_angle"] == pytest.approx(-math.pi)
    assert doc["end_angle"] == pytest.approx(-math.pi + 359 * 2 * math.pi / 360)
    np.testing.assert_allclose(doc["ranges"], ranges, atol=1e-4)
    assert doc["ranges"][10] == 0.0

    _, doc = first["/camera"]
    assert doc["format"] == "jpeg" and doc["frame_id"] == "camera"
    jpeg = np.frombuffer(base64.b64decode(doc["data"]), np.uint8)
    bgr = cv2.imdecode(jpeg, cv2.IMREAD_COLOR)
    assert bgr.shape == (48, 64, 3)
    assert bgr[..., 2].mean() > 230 and bgr[..., 0].mean() < 20  # still red

    _, doc = first["/pose"]
    assert doc["frame_id"] == "world" and doc["pose"]["position"] == {"x": 1.0, "y": 2.0,
                                                                      "z": 0.0}
    q = doc["pose"]["orientation"]
    assert q["z"] == pytest.approx(math.sin(math.pi / 4)) and q["w"] == pytest.approx(
        math.cos(math.pi / 4))
    tfs = [d for _, c, _, d in messages if c.topic == "/tf"]
    assert {(d["parent_frame_id"], d["child_frame_id"]) for d in tfs} == {
        ("base_link", "lidar"), ("world", "base_link")}

    _, doc = first["/actions"]
    assert doc == {"timestamp": {"sec": 100, "nsec": 0}, "steer": 0.0, "speed": 1.5,
                   "source": "local", "cloud": False}
    _, doc = first["/latency"]
    assert doc["cloud_rtt_ms"] is None and doc["timed_out"] is True  # NaN is not JSON

    assert metadata["run"] == {"router": "local"}
    assert json.loads(metadata["recorder"]["dropped"]) == {}
    assert json.loads(metadata["recorder"]["written"])["/camera"] == 5


def test_from_profile_and_image_every(tmp_path):
    from onboard.profile import default_profile, profile_from_dict

    assert default_profile().telemetry.image_every == 1
    profile = profile_from_dict({"telemetry": {"image_every": 3, "jpeg_quality": 50},
                                 "car": {"lidar_mount": {"x": 0.3, "y": 0.01, "yaw": 0.5}}})
    path = tmp_path / "run.mcap"
    img = np.zeros((8, 8, 3), np.uint8)
    with Recorder.from_profile(path, profile) as rec:
        assert (rec.jpeg_quality, rec.lidar_mount) == (50, (0.3, 0.01, 0.5))
        recorded = [rec.image(0.1 * k, img) for k in range(7)]
        rec.pose(1.0, Pose2D(1.0, 0.0, 0.0, 0.0))
    assert recorded == [True, False, False, True, False, False, True]
    summary, messages, metadata = read_all(path)
    assert [m.log_time for _, c, m, _ in messages if c.topic == "/camera"] == [
        0, 300_000_000, 600_000_000]
    lidar_tf = next(d for _, c, _, d in messages if c.topic == "/tf"
                    and d["child_frame_id"] == "lidar")
    assert lidar_tf["translation"] == {"x": 0.3, "y": 0.01, "z": 0.0}
    assert metadata["run"]["router"] == "local" and metadata["run"]["vehicle"] == "mavlink"
    rec0 = Recorder(tmp_path / "none.mcap", image_every=0)
    assert not rec0.image(0.0, img)
    rec0.close()


def test_stamp_and_log_time_conversion():
    assert stamp(1.25) == {"sec": 1, "nsec": 250_000_000}
    assert stamp(-3.0) == {"sec": 0, "nsec": 0}


def test_close_is_idempotent_and_later_values_are_counted(tmp_path):
    path = tmp_path / "run.mcap"
    rec = Recorder(path)
    rec.scalars("/reward", 1.0, {"r": 1.0})
    rec.close()
    rec.close()
    assert not rec.scalars("/reward", 2.0, {"r": 2.0})
    stats = rec.stats()
    assert stats["written"] == {"/reward": 1} and stats["dropped"] == {"/reward": 1}
    assert stats["closed"]
    summary, messages, _ = read_all(path)
    assert len(messages) == 1
    with pytest.raises(OSError, match="already exists"):
        Recorder(path)


def test_bad_calls_raise_at_once(tmp_path):
    with Recorder(tmp_path / "run.mcap") as rec:
        with pytest.raises(ValueError, match="topic"):
            rec.scalars("actions", 0.0, {})
        with pytest.raises(ValueError, match="topic"):
            rec.scalars("/camera", 0.0, {})
        with pytest.raises(TypeError, match="dict"):
            rec.scalars("/x", 0.0, [1, 2])
        with pytest.raises(ValueError, match="RGB uint8"):
            rec.image(0.0, np.zeros((4, 4), np.uint8))


def test_queue_full_drops_images_first_and_counts_everything(tmp_path):
    path = tmp_path / "run.mcap"
    rec = Recorder(path, queue_size=4)
    entered, release = threading.Event(), threading.Event()
    original = rec._write

    def slow_write(item):
        entered.set()
        release.wait(10)
        original(item)

    rec._write = slow_write  # the writer thread stalls, as on a slow disk
    img = np.zeros((8, 8, 3), np.uint8)
    assert rec.scalars("/x", 0.0, {"i": 0})
    assert entered.wait(5)  # the writer holds item 0; the queue is empty again
    assert rec.image(1.0, img) and rec.image(2.0, img)
    assert rec.scalars("/x", 3.0, {"i": 1}) and rec.scalars("/x", 4.0, {"i": 2})  # full
    assert not rec.image(5.0, img)  # a new image is dropped
    assert rec.scalars("/x", 6.0, {"i": 3})  # evicts the image at 1.0
    assert rec.scan(7.0, scan_of([1.0] * 8))  # evicts the image at 2.0
    assert not rec.scalars("/x", 8.0, {"i": 4})  # nothing left to evict: dropped, counted
    stats = rec.stats()
    assert stats["dropped"] == {"/camera": 3, "/x": 1} and stats["queued"] == 4
    release.set()
    rec.close()
    assert rec.stats()["written"] == {"/x": 4, "/lidar": 1}
    summary, messages, metadata = read_all(path)
    assert [d["i"] for _, c, _, d in messages if c.topic == "/x"] == [0, 1, 2, 3]
    assert json.loads(metadata["recorder"]["dropped"]) == {"/camera": 3, "/x": 1}


RECORD_LOOP = textwrap.dedent("""
    import math, sys, time
    import numpy as np
    from onboard.telemetry import Recorder, install_signal_handlers
    from onboard.types import LaserScan, Pose2D

    path, mode = sys.argv[1], sys.argv[2]
    rec = Recorder(path)
    stop = []
    install_signal_handlers(rec, on_stop=(lambda: stop.append(1)) if mode == "on_stop" else None)
    img = np.full((48, 64, 3), 128, np.uint8)
    k = 0
    while not stop:
        t = time.monotonic()
        rec.image(t, img)
        rec.scan(t, LaserScan(t, -math.pi, math.pi / 180, 0.1, 8.0, np.ones(360, np.float32)))
        rec.pose(t, Pose2D(t, 0.01 * k, 0.0, 0.0))
        rec.scalars("/actions", t, {"k": k})
        k += 1
        if k == 20:
            print("recording", flush=True)
        time.sleep(0.005)
    rec.close()
    print("closed", flush=True)
""")


@pytest.mark.parametrize("mode", ["exit", "on_stop"])
def test_sigterm_leaves_a_complete_readable_file(tmp_path, mode):
    path = tmp_path / "run.mcap"
    script = tmp_path / "record.py"
    script.write_text(RECORD_LOOP)
    env = {**os.environ, "PYTHONPATH": str(ROOT)}
    proc = subprocess.Popen([sys.executable, str(script), str(path), mode], env=env,
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    try:
        assert proc.stdout.readline().strip() == "recording"
        proc.send_signal(signal.SIGTERM)
        out, err = proc.communicate(timeout=30)
    finally:
        if proc.poll() is None:
            proc.kill()
    if mode == "exit":
        assert proc.returncode == 128 + signal.SIGTERM, err
    else:
        assert proc.returncode == 0 and "closed" in out, err
    summary, messages, metadata = read_all(path)
    assert summary is not None and summary.statistics.message_count == len(messages)
    topics = {c.topic for _, c, _, _ in messages}
    assert topics == {"/camera", "/lidar", "/pose", "/tf", "/actions"}
    actions = [d["k"] for _, c, _, d in messages if c.topic == "/actions"]
    assert len(actions) >= 20 and actions == list(range(len(actions)))  # none lost
    assert metadata["recorder"]["stop_signal"] == "SIGTERM"


def test_install_signal_handlers_restores_previous(tmp_path):
    before = signal.getsignal(signal.SIGTERM)
    with Recorder(tmp_path / "run.mcap") as rec:
        restore = install_signal_handlers(rec, on_stop=lambda: None)
        assert signal.getsignal(signal.SIGTERM) is not before
        restore()
    assert signal.getsignal(signal.SIGTERM) is before
