"""Run recording: one MCAP file per run, in Foxglove's JSON schemas, written off the loop's thread.

Topics (all ``json`` message encoding, ``jsonschema`` schemas)::

    /camera   foxglove.CompressedImage  JPEG frames (frame_id "camera")
    /lidar    foxglove.LaserScan        ranges in metres, 0.0 = no return (frame_id "lidar")
    /pose     foxglove.PoseInFrame      the car in frame "world"
    /tf       foxglove.FrameTransform   world -> base_link per pose; base_link -> lidar once
    /actions, /route, /latency, /energy, /reward, /safety, ...   scalars: unilcd.<topic>

A scalar topic's schema is a small object schema made from its first message's fields (numbers,
strings, booleans, arrays, objects) plus ``timestamp``; Foxglove's Plot panel reads any of them
(e.g. ``/latency.cloud_rtt_ms``). Open a file in Foxglove with *Open local file*; convert it for
Rerun with ``rerun mcap convert run.mcap -o run.rrd``.

Decisions, documented:
- ``log_time`` = ``publish_time`` = the value's own ``t`` (seconds -> integer nanoseconds), the
  clock the value was stamped on (simulated time in the twin, ``time.monotonic()`` on the car).
- The control loop never waits on the disk: calls only put the value on a bounded queue (and
  copy arrays); a background thread encodes JPEG/JSON and writes. When the queue is full a new
  image is dropped; any other message evicts the oldest queued image, and is dropped only when no
  image is left to evict. Every drop is counted per topic (``stats()``), and the counts are
  written into the file itself (metadata ``recorder``) when it is closed.
- ``close()`` drains the queue and ``finish()``es the file (summary, indexes, footer), so it is
  complete and readable. It is idempotent, and also runs at interpreter exit (``atexit``), which
  is how a SIGTERM handled by ``install_signal_handlers`` ends with a complete file.
- A write error (disk full) stops writing, is kept in ``stats()["error"]``, and what follows is
  counted as dropped; the recorder never raises into the loop after construction.
"""

from __future__ import annotations

import atexit
import base64
import json
import math
import signal
import threading
import weakref
from collections import Counter, deque
from collections.abc import Callable, Mapping
from pathlib import Path
from typing import Any

import cv2
import numpy as np

from onboard.types import LaserScan, Pose2D

TOPIC_CAMERA = "/camera"
TOPIC_LIDAR = "/lidar"
TOPIC_POSE = "/pose"
TOPIC_TF = "/tf"
SCALAR_TOPICS = ("/actions", "/route", "/latency", "/energy", "/reward", "/safety")
WORLD, BASE, CAMERA, LIDAR = "world", "base_link", "camera", "lidar"


# -- Foxglove JSON schemas (github.com/foxglove/schemas, schemas/jsonschema) -------------------

def _time_schema(what: str) -> dict:
    return {"type": "object", "title": "time", "description": f"Timestamp of {what}",
            "properties": {"sec": {"type": "integer", "minimum": 0},
                           "nsec": {"type": "integer", "minimum": 0, "maximum": 999999999}}}


def _numbers(title: str, names: str) -> dict:
    return {"title": title, "type": "object",
            "properties": {n: {"type": "number"} for n in names}}


def _pose_schema() -> dict:
    return {"title": "foxglove.Pose", "type": "object",
            "properties": {"position": _numbers("foxglove.Vector3", "xyz"),
                           "orientation": _numbers("foxglove.Quaternion", "xyzw")}}


def _schema(title: str, description: str, properties: dict) -> dict:
    return {"title": title, "description": description, "type": "object",
            "properties": properties}


SCHEMAS: dict[str, dict] = {
    "foxglove.CompressedImage": _schema("foxglove.CompressedImage", "A compressed image", {
        "timestamp": _time_schema("image"),
        "frame_id": {"type": "string"},
        "data": {"type": "string", "contentEncoding": "base64"},
        "format": {"type": "string"}}),
    "foxglove.LaserScan": _schema(
        "foxglove.LaserScan", "A single scan from a planar laser range-finder", {
            "timestamp": _time_schema("scan"),
            "frame_id": {"type": "string"},
            "pose": _pose_schema(),
            "start_angle": {"type": "number"},
            "end_angle": {"type": "number"},
            "ranges": {"type": "array", "items": {"type": "number"}},
            "intensities": {"type": "array", "items": {"type": "number"}}}),
    "foxglove.PoseInFrame": _schema(
        "foxglove.PoseInFrame", "A timestamped pose for an object or reference frame in 3D space",
        {"timestamp": _time_schema("pose"), "frame_id": {"type": "string"},
         "pose": _pose_schema()}),
    "foxglove.FrameTransform": _schema(
        "foxglove.FrameTransform", "A transform between two reference frames in 3D space", {
            "timestamp": _time_schema("transform"),
            "parent_frame_id": {"type": "string"},
            "child_frame_id": {"type": "string"},
            "translation": _numbers("foxglove.Vector3", "xyz"),
            "rotation": _numbers("foxglove.Quaternion", "xyzw")}),
}
_TOPIC_SCHEMA = {TOPIC_CAMERA: "foxglove.CompressedImage", TOPIC_LIDAR: "foxglove.LaserScan",
                 TOPIC_POSE: "foxglove.PoseInFrame", TOPIC_TF: "foxglove.FrameTransform"}


def scalar_schema(topic: str, values: Mapping[str, Any]) -> tuple[str, dict]:
    """(name, schema) for a scalar topic, from its first message."""
    name = "unilcd." + topic.strip("/").replace("/", ".")
    props: dict[str, Any] = {"timestamp": _time_schema("value")}
    for key, value in values.items():
        if key != "timestamp":
            props[key] = {"type": _json_type(value)}
    return name, _schema(name, f"UniLCD {topic} scalars", props)


def _json_type(value: Any) -> str | list[str]:
    if isinstance(value, (bool, np.bool_)):
        return "boolean"
    if isinstance(value, (int, np.integer)):
        return "integer"
    if isinstance(value, (float, np.floating)):
        return ["number", "null"]  # non-finite floats are written as null
    if isinstance(value, str):
        return "string"
    if isinstance(value, (list, tuple, np.ndarray)):
        return "array"
    if isinstance(value, Mapping):
        return "object"
    return ["string", "number", "boolean", "null", "array", "object"]


def stamp(t: float) -> dict[str, int]:
    """Seconds -> Foxglove {sec, nsec} (clamped at 0: the schema's time is unsigned)."""
    ns = to_ns(t)
    return {"sec": ns // 1_000_000_000, "nsec": ns % 1_000_000_000}


def to_ns(t: float) -> int:
    return max(0, int(round(float(t) * 1e9)))


def _yaw_quaternion(yaw: float) -> dict[str, float]:
    return {"x": 0.0, "y": 0.0, "z": math.sin(yaw / 2), "w": math.cos(yaw / 2)}


def _clean(value: Any) -> Any:
    """JSON-safe: numpy scalars and arrays to Python, non-finite floats to None."""
    if isinstance(value, (bool, np.bool_)):
        return bool(value)
    if isinstance(value, (int, np.integer)):
        return int(value)
    if isinstance(value, (float, np.floating)):
        v = float(value)
        return v if math.isfinite(v) else None
    if isinstance(value, np.ndarray):
        return _clean(value.tolist())
    if isinstance(value, Mapping):
        return {str(k): _clean(v) for k, v in value.items()}
    if isinstance(value, (list, tuple)):
        return [_clean(v) for v in value]
    if value is None or isinstance(value, str):
        return value
    return str(value)


# -- the recorder ---------------------------------------------------------------------------

class Recorder:
    """One MCAP file. ``image/scan/pose/scalars`` return at once (True if queued)."""

    def __init__(self, path: str | Path, *, queue_size: int = 512, jpeg_quality: int = 80,
                 image_every: int = 1, lidar_mount: tuple[float, float, float] | None = None,
                 metadata: Mapping[str, str] | None = None, chunk_size: int = 1 << 20,
                 overwrite: bool = False) -> None:
        from mcap.writer import CompressionType, Writer

        if queue_size < 1 or not 1 <= jpeg_quality <= 100 or image_every < 0:
            raise ValueError(f"need queue_size >= 1, jpeg_quality in 1..100, image_every >= 0, "
                             f"got {queue_size}, {jpeg_quality}, {image_every}")
        self.path = Path(path)
        try:
            self.path.parent.mkdir(parents=True, exist_ok=True)
            self._file = open(self.path, "wb" if overwrite else "xb")  # noqa: SIM115
        except FileExistsError:
            raise OSError(f"recording {self.path} already exists; a run never overwrites "
                          "another (pick a new file)") from None
        except OSError as e:
            raise OSError(f"cannot create recording {self.path}: {e.strerror or e}") from None
        try:
            import zstandard  # noqa: F401 - mcap's ZSTD needs it

            compression = CompressionType.ZSTD
        except ImportError:  # pragma: no cover - mcap installs it
            compression = CompressionType.NONE
        self._writer = Writer(self._file, chunk_size=chunk_size, compression=compression)
        self._writer.start(profile="", library="unilcd-rc onboard.telemetry")
        if metadata:
            self._writer.add_metadata("run", {str(k): str(v) for k, v in metadata.items()})
        self.jpeg_quality = jpeg_quality
        self.image_every = image_every
        self._images_offered = 0
        self.lidar_mount = lidar_mount
        self.queue_size = queue_size
        self._queue: deque[tuple[str, str, float, Any]] = deque()
        self._images_queued = 0
        self._cond = threading.Condition()
        self._closing = False
        self._channels: dict[str, int] = {}
        self._schemas: dict[str, int] = {}
        self._written: Counter[str] = Counter()
        self._dropped: Counter[str] = Counter()
        self._error: str | None = None
        self._value_error: str | None = None  # the last value that could not be encoded
        self.stop_signal: int | None = None  # set by install_signal_handlers' handler
        self._static_done = False
        self._thread = threading.Thread(target=self._run, name=f"mcap-{self.path.name}",
                                        daemon=True)
        self._thread.start()
        atexit.register(_close_at_exit, weakref.ref(self))

    @classmethod
    def from_profile(cls, path: str | Path, profile, **kwargs) -> Recorder:
        """A recorder set up from a car profile's [telemetry] and [car.lidar_mount]."""
        m = profile.car.lidar_mount
        meta = {"profile": str(profile.path or ""), "vehicle": profile.vehicle.backend,
                "router": profile.router.kind, "cloud_mode": profile.cloud.mode,
                "latency": profile.cloud.latency, "bundle": str(profile.models.bundle)}
        kwargs.setdefault("metadata", meta)
        return cls(path, jpeg_quality=profile.telemetry.jpeg_quality,
                   image_every=profile.telemetry.image_every, lidar_mount=(m.x, m.y, m.yaw),
                   **kwargs)

    # -- the loop's side: cheap, never blocks on disk ----------------------------------------

    def image(self, t: float, rgb: np.ndarray) -> bool:
        """An RGB uint8 (H, W, 3) frame, recorded as JPEG on ``/camera``.

        Only every ``image_every``-th call records (0: none); False for the others.
        """
        rgb = np.asarray(rgb)
        if rgb.ndim != 3 or rgb.shape[2] != 3 or rgb.dtype != np.uint8:
            raise ValueError(f"expected an RGB uint8 image (H, W, 3), got {rgb.dtype} "
                             f"{rgb.shape}")
        self._images_offered += 1
        if not self.image_every or (self._images_offered - 1) % self.image_every:
            return False
        return self._put("image", TOPIC_CAMERA, t, rgb.copy())

    def scan(self, t: float, scan: LaserScan) -> bool:
        """A LaserScan on ``/lidar``."""
        ranges = np.array(scan.ranges, dtype=np.float32)
        return self._put("scan", TOPIC_LIDAR, t, (scan.angle_min, scan.angle_increment, ranges))

    def pose(self, t: float, pose: Pose2D) -> bool:
        """The car's pose on ``/pose`` (and the world -> base_link transform on ``/tf``)."""
        return self._put("pose", TOPIC_POSE, t, (float(pose.x), float(pose.y), float(pose.yaw)))

    def scalars(self, topic: str, t: float, values: Mapping[str, Any]) -> bool:
        """A dict of scalars on ``topic`` (e.g. ``/actions``, ``/route``, ``/latency``)."""
        if not isinstance(topic, str) or not topic.startswith("/") or topic in _TOPIC_SCHEMA:
            raise ValueError(f"scalar topic must start with '/' and not be one of "
                             f"{sorted(_TOPIC_SCHEMA)}, got {topic!r}")
        if not isinstance(values, Mapping):
            raise TypeError(f"scalars on {topic} must be a dict, got {type(values).__name__}")
        return self._put("scalars", topic, t, dict(values))

    def _put(self, kind: str, topic: str, t: float, payload: Any) -> bool:
        item = (kind, topic, float(t), payload)
        with self._cond:
            if self._closing or self._error is not None:
                self._dropped[topic] += 1
                return False
            full = len(self._queue) >= self.queue_size
            if full and (kind == "image" or not self._evict_image()):  # images go first
                self._dropped[topic] += 1
                return False
            self._queue.append(item)
            self._images_queued += kind == "image"
            self._cond.notify()
        return True

    def _evict_image(self) -> bool:
        if not self._images_queued:
            return False
        for i, queued in enumerate(self._queue):
            if queued[0] == "image":
                del self._queue[i]
                self._images_queued -= 1
                self._dropped[queued[1]] += 1
                return True
        return False  # pragma: no cover - the count says there is one

    def stats(self) -> dict[str, Any]:
        """Messages written and dropped per topic, queue length, the write error if any."""
        with self._cond:
            return {"written": dict(self._written), "dropped": dict(self._dropped),
                    "queued": len(self._queue), "error": self._error,
                    "value_error": self._value_error,
                    "closed": self._closing and not self._thread.is_alive()}

    def close(self, timeout: float | None = 30.0) -> None:
        """Drain the queue and finish the file (idempotent; safe to call from any thread)."""
        with self._cond:
            self._closing = True
            self._cond.notify_all()
        if self._thread is not threading.current_thread():
            self._thread.join(timeout)

    def __enter__(self) -> Recorder:
        return self

    def __exit__(self, *exc) -> None:
        self.close()

    # -- the writer thread --------------------------------------------------------------------

    def _run(self) -> None:
        while True:
            with self._cond:
                while not self._queue and not self._closing:
                    self._cond.wait(0.5)
                batch = list(self._queue)
                self._queue.clear()
                self._images_queued = 0
                done = self._closing and not batch
            for item in batch:
                if self._error is None:
                    self._write(item)
                else:
                    with self._cond:
                        self._dropped[item[1]] += 1
            if done:
                break
        self._finish()

    def _write(self, item: tuple[str, str, float, Any]) -> None:
        kind, topic, t, payload = item
        try:
            if kind == "image":
                self._emit(topic, t, self._image_msg(t, payload))
            elif kind == "scan":
                self._emit(topic, t, self._scan_msg(t, *payload))
            elif kind == "pose":
                self._pose(t, *payload)
            else:
                self._emit(topic, t, {"timestamp": stamp(t), **_clean(payload)}, payload)
        except OSError as e:
            with self._cond:
                self._error = f"writing {self.path} failed: {e.strerror or e}"
                self._dropped[topic] += 1
        except Exception as e:  # one value that cannot be encoded: skip it, say so
            with self._cond:
                self._value_error = f"{topic}: {e}"
                self._dropped[topic] += 1

    def _emit(self, topic: str, t: float, msg: dict, first_values: Mapping | None = None) -> None:
        cid = self._channels.get(topic)
        if cid is None:
            if topic in _TOPIC_SCHEMA:
                name, schema = _TOPIC_SCHEMA[topic], SCHEMAS[_TOPIC_SCHEMA[topic]]
            else:
                name, schema = scalar_schema(topic, first_values or {})
            sid = self._writer.register_schema(name=name, encoding="jsonschema",
                                               data=json.dumps(schema).encode())
            cid = self._writer.register_channel(topic=topic, message_encoding="json",
                                                schema_id=sid)
            self._channels[topic] = cid
        ns = to_ns(t)
        data = json.dumps(msg, separators=(",", ":"), allow_nan=False).encode()
        self._writer.add_message(channel_id=cid, log_time=ns, publish_time=ns, data=data)
        with self._cond:
            self._written[topic] += 1

    def _image_msg(self, t: float, rgb: np.ndarray) -> dict:
        ok, jpeg = cv2.imencode(".jpg", cv2.cvtColor(rgb, cv2.COLOR_RGB2BGR),
                                [cv2.IMWRITE_JPEG_QUALITY, self.jpeg_quality])
        if not ok:
            raise ValueError("JPEG encoding failed")
        return {"timestamp": stamp(t), "frame_id": CAMERA, "format": "jpeg",
                "data": base64.b64encode(jpeg.tobytes()).decode("ascii")}

    def _scan_msg(self, t: float, angle_min: float, inc: float, ranges: np.ndarray) -> dict:
        ranges = np.where(np.isfinite(ranges), ranges, 0.0)
        return {"timestamp": stamp(t), "frame_id": LIDAR,
                "pose": {"position": {"x": 0.0, "y": 0.0, "z": 0.0},
                         "orientation": _yaw_quaternion(0.0)},
                "start_angle": float(angle_min),
                "end_angle": float(angle_min + inc * (len(ranges) - 1)),
                "ranges": np.round(ranges.astype(np.float64), 4).tolist(), "intensities": []}

    def _pose(self, t: float, x: float, y: float, yaw: float) -> None:
        position = {"x": x, "y": y, "z": 0.0}
        q = _yaw_quaternion(yaw)
        self._emit(TOPIC_POSE, t, {"timestamp": stamp(t), "frame_id": WORLD,
                                   "pose": {"position": position, "orientation": q}})
        if not self._static_done and self.lidar_mount is not None:
            mx, my, myaw = self.lidar_mount
            self._emit(TOPIC_TF, t, {"timestamp": stamp(t), "parent_frame_id": BASE,
                                     "child_frame_id": LIDAR,
                                     "translation": {"x": mx, "y": my, "z": 0.0},
                                     "rotation": _yaw_quaternion(myaw)})
        self._static_done = True
        self._emit(TOPIC_TF, t, {"timestamp": stamp(t), "parent_frame_id": WORLD,
                                 "child_frame_id": BASE, "translation": position, "rotation": q})

    def _finish(self) -> None:
        try:
            with self._cond:
                summary = {"written": dict(self._written), "dropped": dict(self._dropped),
                           "error": self._error or "", "value_error": self._value_error or "",
                           "stop_signal": (signal.Signals(self.stop_signal).name
                                           if self.stop_signal else "")}
            self._writer.add_metadata("recorder", {k: json.dumps(v) if not isinstance(v, str)
                                                   else v for k, v in summary.items()})
            self._writer.finish()
        except OSError as e:
            with self._cond:
                self._error = self._error or f"finishing {self.path} failed: {e.strerror or e}"
        finally:
            self._file.close()


def _close_at_exit(ref: weakref.ref) -> None:
    recorder = ref()
    if recorder is not None:
        recorder.close()


def install_signal_handlers(recorder: Recorder, on_stop: Callable[[], None] | None = None,
                            signals: tuple[int, ...] = (signal.SIGINT, signal.SIGTERM)
                            ) -> Callable[[], None]:
    """SIGINT/SIGTERM end the run with a complete MCAP file. Returns a function that restores.

    With ``on_stop`` (e.g. the loop's stop request) the first signal calls it and lets the
    program wind down and ``close()`` the recorder itself; a second signal, or any signal without
    ``on_stop``, raises ``SystemExit(128 + signum)``, and the recorder closes at exit. The
    handler never touches the recorder's locks, so it cannot deadlock with an interrupted call.
    """
    previous = {s: signal.getsignal(s) for s in signals}
    state = {"signals": 0}

    def handler(signum, frame) -> None:
        state["signals"] += 1
        recorder.stop_signal = signum  # written into the file's "recorder" metadata
        if on_stop is not None and state["signals"] == 1:
            on_stop()
            return
        raise SystemExit(128 + signum)

    for s in signals:
        signal.signal(s, handler)

    def restore() -> None:
        for s, h in previous.items():
            signal.signal(s, h)

    return restore
