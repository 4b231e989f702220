"""The car's camera: OpenCV capture on a daemon thread that keeps only the newest frame.

Sources (the profile's ``[camera] source``):
- a device index, ``"0"`` = /dev/video0 (V4L2 on Linux);
- a video file (replayed at its own frame rate, or ``fps`` when given; ends at its end);
- a URL (``rtsp://...``, ``http://...``);
- a GStreamer pipeline, any string containing ``!``, opened with ``cv2.CAP_GSTREAMER``. It must
  end in ``appsink`` and deliver BGR, e.g. a Jetson CSI camera::

    nvarguscamerasrc ! video/x-raw(memory:NVMM),width=1280,height=720,framerate=30/1 !
    nvvidconv ! video/x-raw,format=BGRx ! videoconvert ! video/x-raw,format=BGR ! appsink drop=1

  The pip wheels of OpenCV are built without GStreamer; on a Jetson use JetPack's OpenCV.

Decisions, documented:
- A frame is stamped with ``time.monotonic()`` right after ``grab()`` returns, before decoding,
  undistortion and resizing, so its age measures what the camera saw, not our processing.
- Processing happens on the capture thread: ``read()`` only hands over the newest ``Image``
  (never blocks; None before the first frame). Frames the agent did not read are dropped.
- Undistortion uses the calibrated intrinsics K as the new camera matrix (the undistorted frame
  keeps K; corners that have no source pixel are black). The maps are built once per input size
  (``cv2.initUndistortRectifyMap``), each frame is one ``cv2.remap``. Intrinsics describe the
  captured frame; if they were calibrated at another size (``width``/``height`` given), they are
  scaled to the captured one.
- Order: undistort, resize to ``width x height`` (area interpolation when shrinking), then
  BGR -> RGB. When the output is much smaller than the capture (640x480 -> 96x96), the frame is
  first area-averaged by the largest integer factor r that divides the capture size and keeps it
  at least twice the output size (640x480: r = 2, 320x240), and undistorted there with K
  scaled to it (pixel centres kept: c' = (c + 0.5) / r - 0.5). Integer area averaging is cheap
  and the bilinear blur of the remap stays below half an output pixel, so the output matches
  undistorting the full frame (``reference_process``) within a few grey levels at edges (tested:
  mean |diff| < 1, 99.9th percentile <= 12 on a textured 640x480 frame) at about a quarter of
  the CPU (benchmarks/bench_mcap_dataset.py). Without a size or without distortion the frame is
  processed exactly as before.
"""

from __future__ import annotations

import re
import threading
import time
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import TYPE_CHECKING

import cv2
import numpy as np

from firmware_bridge.schedule import Deadlines
from onboard.sensors.camera_source import source_kind
from onboard.sensors.latest import Latest
from onboard.types import Image

if TYPE_CHECKING:
    from onboard.profile import CameraConfig


class CameraError(OSError):
    """The camera cannot be opened or read; the message says what to check."""


class FrameProcessor:
    """BGR frame as captured -> RGB ``uint8`` (height, width, 3) as the agent wants it."""

    def __init__(self, size: tuple[int, int] | None = None,
                 intrinsics: Sequence[float] | None = None,
                 distortion: Sequence[float] | None = None,
                 calibrated_size: tuple[int, int] | None = None) -> None:
        """``size`` and ``calibrated_size`` are (width, height); ``intrinsics`` (fx, fy, cx, cy)."""
        if distortion is not None and intrinsics is None:
            raise ValueError("undistortion needs intrinsics (fx, fy, cx, cy)")
        self.size = size
        self.intrinsics = tuple(float(v) for v in intrinsics) if intrinsics is not None else None
        self.distortion = (np.asarray(distortion, dtype=np.float64)
                           if distortion is not None else None)
        self.calibrated_size = calibrated_size
        self._maps: tuple[tuple[int, int], int, np.ndarray, np.ndarray] | None = None

    @property
    def undistorts(self) -> bool:
        return self.distortion is not None

    def camera_matrix(self, frame_size: tuple[int, int]) -> np.ndarray:
        """K for a captured frame of ``frame_size`` (width, height)."""
        fx, fy, cx, cy = self.intrinsics
        if self.calibrated_size is not None and self.calibrated_size != frame_size:
            sx = frame_size[0] / self.calibrated_size[0]
            sy = frame_size[1] / self.calibrated_size[1]
            fx, cx, fy, cy = fx * sx, cx * sx, fy * sy, cy * sy
        return np.array([[fx, 0.0, cx], [0.0, fy, cy], [0.0, 0.0, 1.0]])

    def prescale(self, frame_size: tuple[int, int]) -> int:
        """Integer area factor to undistort at (1: the capture size); see the module docstring."""
        if self.size is None or not self.undistorts:
            return 1
        w, h = frame_size
        bound = min(w // (2 * self.size[0]), h // (2 * self.size[1]))
        return next((r for r in range(bound, 1, -1) if w % r == 0 and h % r == 0), 1)

    def undistort(self, bgr: np.ndarray) -> np.ndarray:
        """Undistorted frame at the capture size divided by ``prescale`` (maps built once)."""
        h, w = bgr.shape[:2]
        if self._maps is None or self._maps[0] != (w, h):
            self._maps = ((w, h), self.prescale((w, h)), *self._build_maps((w, h)))
        _, r, m1, m2 = self._maps
        if r > 1:
            bgr = cv2.resize(bgr, (w // r, h // r), interpolation=cv2.INTER_AREA)
        return cv2.remap(bgr, m1, m2, cv2.INTER_LINEAR, borderMode=cv2.BORDER_CONSTANT)

    def _build_maps(self, frame_size: tuple[int, int]) -> tuple[np.ndarray, np.ndarray]:
        r = self.prescale(frame_size)
        k = self.camera_matrix(frame_size)
        if r > 1:  # K of the area-averaged frame: pixel centres map as c' = (c + 0.5) / r - 0.5
            k = k.copy()
            k[:2, :2] /= r
            k[:2, 2] = (k[:2, 2] + 0.5) / r - 0.5
        size = (frame_size[0] // r, frame_size[1] // r)
        return cv2.initUndistortRectifyMap(k, self.distortion, None, k, size, cv2.CV_16SC2)

    def __call__(self, bgr: np.ndarray) -> np.ndarray:
        if bgr.ndim == 2:
            bgr = cv2.cvtColor(bgr, cv2.COLOR_GRAY2BGR)
        if self.undistorts:
            bgr = self.undistort(bgr)
        return cv2.cvtColor(self._resize(bgr), cv2.COLOR_BGR2RGB)

    def _resize(self, bgr: np.ndarray) -> np.ndarray:
        if self.size is None or (bgr.shape[1], bgr.shape[0]) == self.size:
            return bgr
        shrink = self.size[0] < bgr.shape[1] or self.size[1] < bgr.shape[0]
        return cv2.resize(bgr, self.size,
                          interpolation=cv2.INTER_AREA if shrink else cv2.INTER_LINEAR)


def reference_process(processor: FrameProcessor, bgr: np.ndarray) -> np.ndarray:
    """The processing before the prescale: undistort the full frame, then resize (for tests)."""
    if bgr.ndim == 2:
        bgr = cv2.cvtColor(bgr, cv2.COLOR_GRAY2BGR)
    if processor.undistorts:
        h, w = bgr.shape[:2]
        k = processor.camera_matrix((w, h))
        m1, m2 = cv2.initUndistortRectifyMap(k, processor.distortion, None, k, (w, h),
                                             cv2.CV_16SC2)
        bgr = cv2.remap(bgr, m1, m2, cv2.INTER_LINEAR, borderMode=cv2.BORDER_CONSTANT)
    return cv2.cvtColor(processor._resize(bgr), cv2.COLOR_BGR2RGB)


def _quiet_open(*args) -> cv2.VideoCapture:
    """VideoCapture without OpenCV's warnings on stderr for a device that is not there."""
    logging = getattr(getattr(cv2, "utils", None), "logging", None)
    level = logging.getLogLevel() if logging else None
    try:
        if logging:
            logging.setLogLevel(logging.LOG_LEVEL_ERROR)
        return cv2.VideoCapture(*args)
    finally:
        if logging:
            logging.setLogLevel(level)


def open_capture(source: str | int) -> tuple[cv2.VideoCapture, str]:
    """Open ``source``; raises CameraError naming what to check. Returns (capture, kind)."""
    kind = source_kind(source)
    s = str(source).strip()
    if kind == "device":
        cap = _quiet_open(int(s))
        if not cap.isOpened():
            raise CameraError(f"camera {s} could not be opened: is it plugged in / is "
                              f"/dev/video{s} readable (group video)?")
        cap.set(cv2.CAP_PROP_BUFFERSIZE, 1)  # V4L2: hand over fresh frames, not a backlog
    elif kind == "pipeline":
        if not re.search(r"GStreamer:\s*YES", cv2.getBuildInformation()):
            raise CameraError("camera pipeline needs OpenCV built with GStreamer (this one is "
                              "not: on a Jetson, use JetPack's python3-opencv, not the pip wheel)")
        cap = _quiet_open(s, cv2.CAP_GSTREAMER)
        if not cap.isOpened():
            raise CameraError(f"GStreamer pipeline could not be started: {s!r}; check it with "
                              "gst-launch-1.0 (ending in fakesink) and that it ends in appsink")
    elif kind == "url":
        cap = _quiet_open(s)
        if not cap.isOpened():
            raise CameraError(f"camera stream {s} could not be opened: is the URL reachable?")
    else:
        if not Path(s).is_file():
            raise CameraError(f"video file {s} not found (camera.source: a device index like "
                              "0, a video file, a URL or a GStreamer pipeline)")
        cap = _quiet_open(s)
        if not cap.isOpened():
            raise CameraError(f"video file {s} could not be decoded by OpenCV")
    return cap, kind


class Camera:
    """Newest-frame camera; ``read() -> Image | None`` never blocks. ``close()`` when done."""

    def __init__(self, source: str | int, *, width: int | None = None, height: int | None = None,
                 fps: float | None = None, capture_size: tuple[int, int] | None = None,
                 intrinsics: Sequence[float] | None = None,
                 distortion: Sequence[float] | None = None,
                 calibrated_size: tuple[int, int] | None = None,
                 clock: Callable[[], float] = time.monotonic) -> None:
        if (width is None) != (height is None):
            raise ValueError("give both width and height, or neither")
        self.source = str(source)
        self.process = FrameProcessor((width, height) if width else None, intrinsics, distortion,
                                      calibrated_size)
        self._cap, self.kind = open_capture(source)
        if self.kind != "file":
            if capture_size is not None:
                self._cap.set(cv2.CAP_PROP_FRAME_WIDTH, capture_size[0])
                self._cap.set(cv2.CAP_PROP_FRAME_HEIGHT, capture_size[1])
            if fps:
                self._cap.set(cv2.CAP_PROP_FPS, fps)
        file_fps = self._cap.get(cv2.CAP_PROP_FPS) if self.kind == "file" else 0.0
        self._period = 1.0 / (fps or file_fps or 30.0) if self.kind == "file" else 0.0
        self._clock = clock
        self._latest: Latest[Image] = Latest()
        self._stop = threading.Event()
        self.frames = 0  # frames captured and processed
        self.failures = 0  # grabs that returned nothing (devices retry)
        self.ended = False  # a video file reached its end
        self.error: str | None = None
        self._thread = threading.Thread(target=self._run, name=f"camera-{self.source[:20]}",
                                        daemon=True)
        self._thread.start()

    def read(self) -> Image | None:
        """The newest frame (None before the first); check its ``t`` for staleness."""
        return self._latest.get()

    def wait(self, timeout: float, after: float | None = None) -> Image | None:
        """Block up to ``timeout`` s for a frame stamped later than ``after`` (for start-up)."""
        return self._latest.wait(timeout, after, self._thread.is_alive)

    @property
    def alive(self) -> bool:
        return self._thread.is_alive()

    def _run(self) -> None:
        cap = self._cap
        due = Deadlines(self._period, time.monotonic()) if self._period else None
        while not self._stop.is_set():
            if due is not None:  # a file plays at its frame rate, like a camera would
                delay = due.next_t - time.monotonic()
                if delay > 0 and self._stop.wait(delay):
                    break
                due.advance(time.monotonic())
            try:
                ok = cap.grab()
                t = self._clock()
                ok, bgr = cap.retrieve() if ok else (False, None)
            except cv2.error as e:
                ok, bgr = False, None
                self.error = f"camera {self.source}: {e}"
            if not ok or bgr is None:
                if self.kind == "file":
                    self.ended = True
                    break
                self.failures += 1
                self.error = self.error or f"camera {self.source} delivered no frame"
                self._stop.wait(0.05)  # a device may come back; the loop sees stale frames
                continue
            try:
                image = Image(t=t, rgb=self.process(bgr))
            except cv2.error as e:  # a frame OpenCV cannot convert: skip it, say why
                self.failures += 1
                self.error = f"camera {self.source}: cannot process a frame: {e}"
                continue
            self.frames += 1
            self._latest.put(image)
        self._latest.wake()

    def close(self) -> None:
        """Stop capturing and release the device (idempotent)."""
        self._stop.set()
        if self._thread.is_alive() and self._thread is not threading.current_thread():
            self._thread.join(timeout=2.0)
        self._cap.release()

    def __enter__(self) -> Camera:
        return self

    def __exit__(self, *exc) -> None:
        self.close()


def open_camera(cfg: CameraConfig) -> Camera:
    """A ``Camera`` from a profile's ``[camera]`` section (``onboard.profile.CameraConfig``)."""
    if cfg.source == "twin":
        raise ValueError('camera.source is "twin": use the twin\'s camera adapter')
    intr = cfg.intrinsics
    calibrated = (intr.width, intr.height) if intr is not None and intr.width else None
    capture = ((cfg.capture_width, cfg.capture_height) if cfg.capture_width is not None
               else None)
    return Camera(cfg.source, width=cfg.width, height=cfg.height, fps=cfg.fps,
                  capture_size=capture, intrinsics=intr.as_tuple() if intr is not None else None,
                  distortion=cfg.distortion, calibrated_size=calibrated)
