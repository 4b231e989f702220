"""calib camera: synthetic views of a board through a known camera recover it, and the
undistortion the agent's camera then applies makes the board flat again."""

from __future__ import annotations

import shutil
from pathlib import Path

import cv2
import numpy as np
import pytest

from calib.camera import Board, calibrate, images_in
from calib.profile_edit import update_profile
from onboard.profile import load_profile
from tests.calib import synthetic as syn
from tests.calib.conftest import one_line_error, run_cli


@pytest.fixture(scope="module")
def views(tmp_path_factory) -> Path:
    return syn.write_views(tmp_path_factory.mktemp("views"))


def flatness_px(gray: np.ndarray) -> float:
    """RMS distance of the board's corners from the best homography of the flat board."""
    board = Board(*syn.BOARD, syn.SQUARE_M)
    found = cv2.findChessboardCornersSB(gray, syn.BOARD, flags=cv2.CALIB_CB_ACCURACY)[1]
    plane = board.object_points()[:, :2].astype(np.float64)
    img = found.reshape(-1, 2).astype(np.float64)
    H, _ = cv2.findHomography(plane, img, 0)
    mapped = cv2.perspectiveTransform(plane.reshape(-1, 1, 2), H).reshape(-1, 2)
    return float(np.sqrt(np.mean(np.sum((mapped - img) ** 2, axis=1))))


def test_known_camera_is_recovered_written_and_undistorted_by_the_agent(views, can_profile,
                                                                       capsys):
    code, out, _ = run_cli(capsys, "camera", "--images", views, "--board", "9x6",
                           "--square-mm", 25, "--profile", can_profile, "--json")
    assert code == 0
    assert set(out) == {"fx", "fy", "cx", "cy", "dist", "rms_px", "images_used",
                        "images_skipped", "images_skipped_why"}
    truth = {"fx": syn.K_TRUE[0, 0], "fy": syn.K_TRUE[1, 1], "cx": syn.K_TRUE[0, 2],
             "cy": syn.K_TRUE[1, 2]}
    for k, v in truth.items():
        assert abs(out[k] - v) <= 0.01 * v, (k, out[k], v)
    assert out["rms_px"] < 0.5
    assert np.allclose(out["dist"][:2], syn.DIST_TRUE[:2], atol=0.02)
    assert out["images_skipped"] == ["empty0.png"]
    assert len(out["images_used"]) == len(syn.VIEWS)
    assert all(v["rms_px"] < 0.5 for v in out["images_used"])
    cam = load_profile(can_profile).camera
    assert cam.intrinsics.fx == pytest.approx(out["fx"]) and cam.intrinsics.width == 640
    assert cam.distortion == pytest.approx(tuple(out["dist"]))
    assert "# focal length along x, pixels" in can_profile.read_text()

    # the agent's own undistortion with the written values straightens the board again
    from onboard.sensors.camera import FrameProcessor

    i = cam.intrinsics
    proc = FrameProcessor(None, (i.fx, i.fy, i.cx, i.cy), cam.distortion, (i.width, i.height))
    raw = cv2.imread(str(views / "view01.png"))  # a view near a corner, strongly distorted
    fixed = cv2.cvtColor(proc(raw), cv2.COLOR_RGB2GRAY)
    before, after = flatness_px(cv2.cvtColor(raw, cv2.COLOR_BGR2GRAY)), flatness_px(fixed)
    assert before > 0.5  # the lens bends the straight rows of corners
    assert after < 0.1 and after < before / 5, (before, after)


def test_a_folder_without_a_usable_image_is_an_error(tmp_path, can_profile, capsys):
    before = can_profile.read_text()
    syn.write_views(tmp_path / "none", poses=[], blank=3)
    line = one_line_error(capsys, "camera", "--images", tmp_path / "none", "--board", "9x6",
                          "--square-mm", 25, "--profile", can_profile)
    assert "found in 0 of 3 images" in line and "inner corners" in line
    (tmp_path / "empty").mkdir()
    assert "no image in" in one_line_error(capsys, "camera", "--images", tmp_path / "empty",
                                           "--board", "9x6", "--square-mm", 25, "--profile",
                                           can_profile)
    assert can_profile.read_text() == before


def test_wrong_corner_count_finds_no_board(views, can_profile, capsys):
    line = one_line_error(capsys, "camera", "--images", views, "--board", "10x7", "--square-mm",
                          25, "--profile", can_profile)
    assert "10x7 board was found in 0 of 13" in line


def test_device_source_keeps_distinct_views_of_a_video(views, tmp_path, can_profile, capsys):
    video = tmp_path / "calib.avi"
    writer = cv2.VideoWriter(str(video), cv2.VideoWriter_fourcc(*"MJPG"), 10, syn.SIZE)
    shots = sorted(views.glob("view*.png"))[:7] + [views / "empty0.png"]
    for path in shots:
        frame = cv2.imread(str(path))
        for _ in range(2):  # each view twice: the repeat is not a new view
            writer.write(frame)
    writer.release()
    code, out, _ = run_cli(capsys, "camera", "--device", video, "--board", "9x6", "--square-mm",
                           25, "--profile", can_profile, "--interval", 0, "--frames", 20,
                           "--save", tmp_path / "kept", "--json")
    assert code == 0
    assert len(out["images_used"]) == 7  # the repeats and the empty frame dropped
    assert len(list((tmp_path / "kept").glob("*.png"))) == 7
    assert abs(out["fx"] - syn.K_TRUE[0, 0]) <= 0.01 * syn.K_TRUE[0, 0]
    assert "could not be opened" in one_line_error(
        capsys, "camera", "--device", tmp_path / "missing.avi", "--board", "9x6",
        "--square-mm", 25, "--profile", can_profile)


def test_charuco_board(tmp_path):
    board = Board(7, 5, 0.03, "charuco", 0.022, "DICT_4X4_50")
    tex, origin = syn.charuco_texture(board.charuco())
    size = (6 * 0.03, 4 * 0.03)
    frames = []
    for k, (where, tilt, z) in enumerate(syn.VIEWS[:7]):
        pose = syn.pose_for(where, tilt, z * 0.9, size)
        # ChArUco's object points start at the first inner corner, one square into the board
        frames.append((f"v{k}", syn.render(pose, tex, origin + 0.03)))
    cal = calibrate(frames, board)
    assert syn.focal_error(cal.K) < 0.01 and cal.rms_px < 0.5


def test_bad_board_argument_is_one_line(capsys, can_profile, views):
    line = one_line_error(capsys, "camera", "--images", views, "--board", "9by6",
                          "--square-mm", 25, "--profile", can_profile)
    assert "COLSxROWS" in line


def test_images_are_read_sorted_and_unreadable_files_skipped(views):
    names = [n for n, _ in images_in(views)]
    assert names == sorted(names) and "empty0.png" in names


# -- what would corrupt a profile: unreadable images, another size, one view of a video ------


def test_unreadable_and_empty_images_are_reported_not_dropped(views, tmp_path, can_profile,
                                                              capsys):
    folder = tmp_path / "views"
    shutil.copytree(views, folder)
    (folder / "bad.jpg").write_bytes(b"")
    (folder / "cut.png").write_bytes((views / "view00.png").read_bytes()[:200])
    code, out, err = run_cli(capsys, "camera", "--images", folder, "--board", "9x6",
                             "--square-mm", 25, "--profile", can_profile, "--json")
    assert code == 0
    assert out["images_skipped"] == ["bad.jpg", "cut.png", "empty0.png"]
    assert out["images_skipped_why"] == {
        "bad.jpg": "empty file", "cut.png": "not a decodable image: truncated or another format",
        "empty0.png": "no board found"}
    assert f"3 of {len(syn.VIEWS) + 3} images skipped: bad.jpg (empty file)" in err


def test_the_text_report_names_each_skipped_image_and_why(views, tmp_path, can_profile,
                                                          capsys):
    folder = tmp_path / "views"
    shutil.copytree(views, folder)
    (folder / "bad.jpg").write_bytes(b"")
    assert main_text(capsys, "camera", "--images", folder, "--board", "9x6", "--square-mm", 25,
                     "--profile", can_profile).startswith(
        f"camera: {len(syn.VIEWS)} used, 2 skipped: bad.jpg (empty file), empty0.png (no board "
        "found); 640x480")


def main_text(capsys, *argv) -> str:
    from calib.cli import main

    assert main([str(a) for a in argv]) == 0
    return capsys.readouterr().out


def with_capture_size(profile: Path, w: int, h: int) -> Path:
    update_profile(profile, {"camera": {"capture_width": w, "capture_height": h}})
    return profile


def test_views_at_another_size_than_the_capture_are_refused_unless_rescale(views, can_profile,
                                                                           capsys):
    with_capture_size(can_profile, 320, 240)
    before = can_profile.read_text()
    line = one_line_error(capsys, "camera", "--images", views, "--board", "9x6", "--square-mm",
                          25, "--profile", can_profile)
    assert "is 640x480 but the profile" in line and "captures 320x240" in line
    assert "--rescale" in line
    assert can_profile.read_text() == before
    # the same aspect ratio: --rescale lets the car scale the intrinsics, and it says so
    code, out, err = run_cli(capsys, "camera", "--images", views, "--board", "9x6",
                             "--square-mm", 25, "--profile", can_profile, "--rescale", "--json")
    assert code == 0 and "the car scales these intrinsics to its capture size 320x240" in err
    intr = load_profile(can_profile).camera.intrinsics
    assert (intr.width, intr.height) == (640, 480) and intr.fx == pytest.approx(out["fx"])


def test_another_aspect_ratio_is_a_crop_and_refused_even_with_rescale(views, can_profile,
                                                                      capsys):
    with_capture_size(can_profile, 640, 360)
    before = can_profile.read_text()
    line = one_line_error(capsys, "camera", "--images", views, "--board", "9x6", "--square-mm",
                          25, "--profile", can_profile, "--rescale")
    assert "another aspect ratio" in line and "captures 640x360" in line
    assert can_profile.read_text() == before


def board_video(views: Path, path: Path, fps: int, hold: int, n: int = 7) -> Path:
    """``n`` views of the board, each held for ``hold`` frames, then a frame without it."""
    writer = cv2.VideoWriter(str(path), cv2.VideoWriter_fourcc(*"MJPG"), fps, syn.SIZE)
    for shot in sorted(views.glob("view*.png"))[:n] + [views / "empty0.png"]:
        frame = cv2.imread(str(shot))
        for _ in range(hold):
            writer.write(frame)
    writer.release()
    return path


def test_a_video_file_is_timed_by_its_own_clock(views, tmp_path, can_profile, capsys):
    """With the default --interval (0.5 s) a video read much faster than real time still gives
    every view held for 0.6 s; --interval 1 keeps those 1 s of video apart: views 0, 1, 3, 5, 6
    (each starts 0.6 s after the last)."""
    video = board_video(views, tmp_path / "board.avi", fps=10, hold=6)
    code, out, _ = run_cli(capsys, "camera", "--device", video, "--board", "9x6", "--square-mm",
                           25, "--profile", can_profile, "--json")
    assert code == 0 and len(out["images_used"]) == 7
    code, out, _ = run_cli(capsys, "camera", "--device", video, "--board", "9x6", "--square-mm",
                           25, "--profile", can_profile, "--interval", 1, "--save",
                           tmp_path / "kept", "--json")
    assert code == 0 and len(out["images_used"]) == 5
    kept = [cv2.imread(str(p)) for p in sorted((tmp_path / "kept").glob("*.png"))]
    shots = [cv2.imread(str(p)) for p in sorted(views.glob("view*.png"))[:7]]
    nearest = [int(np.argmin([np.abs(k.astype(int) - s).mean() for s in shots])) for k in kept]
    assert nearest == [0, 1, 3, 5, 6]
