"""The OpenCV camera adapter: video file source, newest frame, colour, resize, undistortion."""

from __future__ import annotations

import re
import time

import cv2
import numpy as np
import pytest

from onboard.profile.schema import CameraConfig
from onboard.sensors.camera import (
    Camera,
    CameraError,
    FrameProcessor,
    open_camera,
    reference_process,
)

K = (200.0, 200.0, 160.0, 120.0)  # fx, fy, cx, cy of a 320x240 frame
D = (-0.3, 0.1, 0.0, 0.0, 0.0)  # barrel distortion


def write_video(path, frames: list[np.ndarray], fps: float = 100.0) -> None:
    h, w = frames[0].shape[:2]
    out = cv2.VideoWriter(str(path), cv2.VideoWriter_fourcc(*"MJPG"), fps, (w, h))
    assert out.isOpened()
    for f in frames:
        out.write(f)
    out.release()


def coloured_frames(n: int = 12, w: int = 64, h: int = 48) -> list[np.ndarray]:
    """BGR frames: red everywhere (BGR 0,0,255), green channel = 20 * frame index."""
    frames = []
    for i in range(n):
        f = np.zeros((h, w, 3), np.uint8)
        f[..., 2] = 255
        f[..., 1] = 20 * i
        frames.append(f)
    return frames


def distort(ideal: np.ndarray, k=K, d=D) -> np.ndarray:
    """The image a camera with distortion ``d`` takes of the ideal (pinhole) scene."""
    h, w = ideal.shape[:2]
    kmat = np.array([[k[0], 0, k[2]], [0, k[1], k[3]], [0, 0, 1]])
    u, v = np.meshgrid(np.arange(w, dtype=np.float64), np.arange(h, dtype=np.float64))
    pts = np.stack([u.ravel(), v.ravel()], 1).reshape(-1, 1, 2)
    und = cv2.undistortPoints(pts, kmat, np.array(d), P=kmat).reshape(h, w, 2)
    return cv2.remap(ideal, und[..., 0].astype(np.float32), und[..., 1].astype(np.float32),
                     cv2.INTER_LINEAR, borderValue=(255, 255, 255))


def line_rows(gray: np.ndarray, cols: range) -> np.ndarray:
    """Row of the dark line's centroid in each column."""
    dark = 255.0 - gray[:, list(cols)].astype(np.float64)
    dark[dark < 60] = 0
    rows = np.arange(gray.shape[0])[:, None]
    return (dark * rows).sum(0) / dark.sum(0)


def test_video_file_frames_are_rgb_resized_stamped_and_newest(tmp_path):
    path = tmp_path / "clip.avi"
    write_video(path, coloured_frames())
    before = time.monotonic()
    with Camera(str(path), width=32, height=24) as cam:
        assert cam.kind == "file"
        img = cam.wait(5.0)
        assert img is not None
        assert img.rgb.shape == (24, 32, 3) and img.rgb.dtype == np.uint8
        assert before <= img.t <= time.monotonic()
        r, g, b = (float(img.rgb[..., c].mean()) for c in range(3))
        assert r > 220 and b < 40  # BGR red became RGB red
        deadline = time.monotonic() + 5.0
        while not cam.ended and time.monotonic() < deadline:
            time.sleep(0.01)
        assert cam.ended and cam.frames == 12
        last = cam.read()
        assert last.t >= img.t
        assert float(last.rgb[..., 1].mean()) == pytest.approx(220, abs=12)  # the 12th frame
        assert cam.read() is last  # read() hands over the newest frame, without blocking


def test_video_file_plays_at_its_frame_rate(tmp_path):
    path = tmp_path / "clip.avi"
    write_video(path, coloured_frames(6), fps=20.0)
    with Camera(str(path)) as cam:
        first = cam.wait(5.0)
        assert first.rgb.shape == (48, 64, 3)  # no size given: as captured
        t0 = time.monotonic()
        while not cam.ended and time.monotonic() - t0 < 5.0:
            time.sleep(0.01)
        assert cam.frames == 6
        assert 0.2 <= cam.read().t - first.t < 0.6  # 5 periods of 1/20 s, not decode speed


def test_undistortion_straightens_a_line():
    ideal = np.full((240, 320, 3), 255, np.uint8)
    ideal[38:43, :] = 0  # a straight line 80 px above the centre
    distorted = distort(ideal)
    cols = range(40, 280)
    bent = line_rows(cv2.cvtColor(distorted, cv2.COLOR_BGR2GRAY), cols)
    assert bent.max() - bent.min() > 4.0  # the camera bends it
    out = FrameProcessor(intrinsics=K, distortion=D)(distorted)
    assert out.shape == (240, 320, 3)
    straight = line_rows(cv2.cvtColor(out, cv2.COLOR_RGB2GRAY), cols)
    np.testing.assert_allclose(straight, 40.0, atol=0.6)


def test_undistortion_maps_a_pixel_to_where_the_pinhole_model_puts_it():
    fx, fy, cx, cy = K
    k1, k2 = D[:2]
    u_ideal, v_ideal = 270.0, 50.0
    x, y = (u_ideal - cx) / fx, (v_ideal - cy) / fy  # Brown's radial model, by hand
    r2 = x * x + y * y
    f = 1 + k1 * r2 + k2 * r2 * r2
    u_dist, v_dist = fx * x * f + cx, fy * y * f + cy
    img = np.zeros((240, 320, 3), np.uint8)
    cv2.circle(img, (int(round(u_dist)), int(round(v_dist))), 2, (255, 255, 255), -1)
    out = cv2.cvtColor(FrameProcessor(intrinsics=K, distortion=D)(img), cv2.COLOR_RGB2GRAY)
    ys, xs = np.nonzero(out > 100)
    assert abs(xs.mean() - u_ideal) < 1.0 and abs(ys.mean() - v_ideal) < 1.0


def test_intrinsics_calibrated_at_another_size_are_scaled():
    proc = FrameProcessor(intrinsics=(400.0, 400.0, 320.0, 240.0), distortion=D,
                          calibrated_size=(640, 480))
    np.testing.assert_allclose(proc.camera_matrix((320, 240)),
                               [[200, 0, 160], [0, 200, 120], [0, 0, 1]])
    with pytest.raises(ValueError, match="intrinsics"):
        FrameProcessor(distortion=D)


def textured_frame(w: int = 640, h: int = 480) -> np.ndarray:
    """Gradients, filled shapes, thin dark lines and noise: a hard case for resampling."""
    y, x = np.mgrid[0:h, 0:w]
    img = np.stack([(x * 0.4) % 256, (y * 0.5) % 256, ((x + y) * 0.3) % 256], -1).astype(np.uint8)
    cv2.rectangle(img, (100, 100), (300, 250), (255, 255, 255), -1)
    cv2.circle(img, (450, 300), 80, (0, 0, 255), -1)
    for i in range(0, w, 37):
        cv2.line(img, (i, 0), (w - 1 - i, h - 1), (0, 0, 0), 2)
    return cv2.add(img, np.random.default_rng(0).integers(0, 41, img.shape, dtype=np.uint8))


def raw_processor(w: int = 640, h: int = 480) -> FrameProcessor:
    return FrameProcessor((96, 96), (0.8 * w, 0.8 * w, w / 2, h / 2), (-0.25, 0.06, 0, 0, 0),
                          (w, h))


def test_prescaled_undistortion_matches_undistorting_the_full_frame():
    """640x480 -> 96x96 undistorts at 320x240; the output stays within a few grey levels."""
    proc, img = raw_processor(), textured_frame()
    assert proc.prescale((640, 480)) == 2
    new, old = proc(img).astype(int), reference_process(proc, img).astype(int)
    diff = np.abs(new - old)
    assert diff.mean() < 2.0 and np.percentile(diff, 99.9) <= 20 and diff.max() <= 32


def test_prescale_keeps_twice_the_output_and_divides_the_frame():
    proc = raw_processor()
    assert proc.prescale((1280, 720)) == 2  # 3 keeps 2x the output but does not divide 1280
    assert proc.prescale((1920, 1080)) == 5
    assert proc.prescale((160, 120)) == 1
    assert FrameProcessor((96, 96))(textured_frame()).shape == (96, 96, 3)  # no undistortion
    assert FrameProcessor((96, 96)).prescale((640, 480)) == 1


def test_prescaled_undistortion_puts_a_pixel_where_the_pinhole_model_does():
    w, h = 640, 480
    proc = raw_processor(w, h)
    fx, fy, cx, cy = proc.intrinsics
    k1, k2 = proc.distortion[:2]
    u_ideal, v_ideal = 520.0, 90.0
    x, y = (u_ideal - cx) / fx, (v_ideal - cy) / fy
    r2 = x * x + y * y
    f = 1 + k1 * r2 + k2 * r2 * r2
    img = np.zeros((h, w, 3), np.uint8)
    cv2.circle(img, (int(round(fx * x * f + cx)), int(round(fy * y * f + cy))), 6,
               (255, 255, 255), -1)
    out = cv2.cvtColor(proc(img), cv2.COLOR_RGB2GRAY).astype(float)
    ys, xs = np.mgrid[0:96, 0:96]
    u, v = (out * xs).sum() / out.sum(), (out * ys).sum() / out.sum()
    # the output pixel centre of ideal (u, v): c' = (c + 0.5) * 96 / size - 0.5
    assert abs(u - ((u_ideal + 0.5) * 96 / w - 0.5)) < 0.15
    assert abs(v - ((v_ideal + 0.5) * 96 / h - 0.5)) < 0.15


def test_open_camera_from_a_profile_section_undistorts(tmp_path):
    ideal = np.full((240, 320, 3), 255, np.uint8)
    ideal[36:45, :] = 0
    path = tmp_path / "bent.avi"
    write_video(path, [distort(ideal)] * 3)
    cfg = CameraConfig(source=str(path), width=320, height=240, fps=100,
                       intrinsics={"fx": 400, "fy": 400, "cx": 320, "cy": 240, "width": 640,
                                   "height": 480}, distortion=D)
    with open_camera(cfg) as cam:
        img = cam.wait(5.0)
        assert img is not None and img.rgb.shape == (240, 320, 3)
        rows = line_rows(cv2.cvtColor(img.rgb, cv2.COLOR_RGB2GRAY), range(40, 280))
        np.testing.assert_allclose(rows, 40.0, atol=1.0)
    with pytest.raises(ValueError, match="twin"):
        open_camera(CameraConfig(source="twin"))


def test_missing_device_is_a_clear_camera_error():
    with pytest.raises(CameraError) as e:
        Camera(97)
    assert isinstance(e.value, OSError)
    assert re.match(r"camera 97 could not be opened: is it plugged in / is /dev/video97 "
                    r"readable", str(e.value))


def test_missing_file_and_pipeline_without_gstreamer(tmp_path):
    with pytest.raises(CameraError, match=r"video file .*nope.avi not found"):
        Camera(str(tmp_path / "nope.avi"))
    if "GStreamer:                   NO" in cv2.getBuildInformation():
        with pytest.raises(CameraError, match="GStreamer"):
            Camera("videotestsrc ! videoconvert ! appsink")
