"""``calib camera``: intrinsics and distortion from views of a chessboard (or ChArUco) board.

    python -m calib camera --images DIR --board 9x6 --square-mm 25 --profile cars/red/car.toml
    python -m calib camera --device 0 --board 9x6 --square-mm 25 --profile ... --frames 20

OpenCV's pinhole model with 4, 5 (default) or 8 distortion coefficients, fitted by
``cv2.calibrateCamera`` to the board corners found in every image; images where the board is not
found, and files that cannot be read (empty, truncated, not an image), are skipped and listed
with the reason: ``12 used, 1 skipped: bad.jpg (empty file)``. Written to the profile: ``camera.intrinsics`` (fx, fy, cx, cy and
the width/height they hold at) and ``camera.distortion``, which the agent's camera uses to
undistort every frame (``cv2.initUndistortRectifyMap`` with K as the new camera matrix).

Decisions, documented:
- ``--board COLSxROWS`` counts inner corners, as OpenCV does (a board of 10x7 squares is 9x6).
  For ChArUco the same count is given (the board then has COLS+1 x ROWS+1 squares).
- Chessboard corners come from ``cv2.findChessboardCornersSB`` (sector-based, sub-pixel, robust
  to blur and lighting), falling back to ``findChessboardCorners`` + ``cornerSubPix``. Its
  ``ACCURACY`` and ``EXHAUSTIVE`` flags are not used: on the synthetic test views they changed
  fx by < 0.2 % and made a miss (a view without the board) three times slower.
- The check of the undistortion the car applies: every used view's corners are undistorted
  exactly as the agent's frames are (new camera matrix = K) and fitted with a homography to the
  flat board; the residual (``straightness_px``) is what distortion is left after correction.
- ``--device`` keeps a frame only when the board is found, at least ``--interval`` seconds after
  the last kept one and moved by more than 5 % of the image diagonal, so the views differ. For a
  video file the seconds are the video's own (frame index / its frame rate): a file is read far
  faster than real time, and on the wall clock the default 0.5 s would keep one view of it.
- The views must be at the size the car captures (``camera.capture_width`` x
  ``capture_height``, when the profile sets it): the car scales intrinsics calibrated at another
  size to the captured one, which is right only for a sensor mode that scales the same image
  (binning), and wrong for one that crops. So another size is refused; ``--rescale`` accepts it
  when the aspect ratio is the same (the car then scales), and a different aspect ratio (a crop)
  is refused even then.
"""

from __future__ import annotations

import argparse
import re
import sys
import time
from collections.abc import Callable, Iterable, Iterator
from dataclasses import dataclass, field
from pathlib import Path

import cv2
import numpy as np

from calib.common import CalibError, iterate, print_json, progress, progress_enabled, rounded

IMAGE_SUFFIXES = {".png", ".jpg", ".jpeg", ".bmp", ".tif", ".tiff", ".pgm", ".ppm"}
MIN_VIEWS = 3
DIST_FLAGS = {4: cv2.CALIB_FIX_K3, 5: 0, 8: cv2.CALIB_RATIONAL_MODEL}
JSON_KEYS = ("fx", "fy", "cx", "cy", "dist", "rms_px", "images_used", "images_skipped",
             "images_skipped_why")
NO_BOARD = "no board found"
ASPECT_TOLERANCE = 0.01  # relative: 640x480 vs 1280x960 is the same image, 1280x720 is not


@dataclass(frozen=True)
class Unreadable:
    """A file that is not a usable image, and why (it is listed as skipped, never dropped)."""

    reason: str


@dataclass(frozen=True)
class Board:
    """The calibration target; ``cols`` x ``rows`` inner corners, ``square_m`` apart."""

    cols: int
    rows: int
    square_m: float
    kind: str = "chessboard"
    marker_m: float | None = None
    dictionary: str = "DICT_4X4_50"

    def object_points(self) -> np.ndarray:
        """Inner corners in the board plane (z = 0), row by row, metres."""
        grid = np.mgrid[0:self.cols, 0:self.rows].T.reshape(-1, 2)
        pts = np.zeros((self.cols * self.rows, 3), np.float32)
        pts[:, :2] = grid * self.square_m
        return pts

    def charuco(self) -> cv2.aruco.CharucoBoard:
        name = self.dictionary.upper()
        if not hasattr(cv2.aruco, name):
            raise CalibError(f"unknown ArUco dictionary {self.dictionary!r} (e.g. DICT_4X4_50, "
                             "DICT_5X5_100, DICT_6X6_250)")
        dictionary = cv2.aruco.getPredefinedDictionary(getattr(cv2.aruco, name))
        marker = self.marker_m if self.marker_m is not None else 0.75 * self.square_m
        return cv2.aruco.CharucoBoard((self.cols + 1, self.rows + 1), self.square_m, marker,
                                      dictionary)


@dataclass(frozen=True)
class View:
    name: str
    image_points: np.ndarray  # (N, 1, 2) float32
    object_points: np.ndarray  # (N, 3) float32


@dataclass
class Calibration:
    size: tuple[int, int]  # (width, height)
    K: np.ndarray
    dist: np.ndarray
    rms_px: float
    residuals: dict[str, float]  # per used image, RMS reprojection error, pixels
    skipped: list[str]
    skip_reasons: dict[str, str] = field(default_factory=dict)  # skipped name -> why
    straightness_px: float = 0.0
    views: list[View] = field(default_factory=list, repr=False)

    @property
    def intrinsics(self) -> dict[str, float]:
        return {"fx": float(self.K[0, 0]), "fy": float(self.K[1, 1]),
                "cx": float(self.K[0, 2]), "cy": float(self.K[1, 2])}

    def to_json(self) -> dict:
        return {**{k: rounded(v, 8) for k, v in self.intrinsics.items()},
                "dist": [rounded(float(d), 8) for d in self.dist],
                "rms_px": rounded(self.rms_px, 6),
                "images_used": [{"image": n, "rms_px": rounded(r, 6)}
                                for n, r in self.residuals.items()],
                "images_skipped": list(self.skipped),
                "images_skipped_why": {n: self.skip_reasons.get(n, NO_BOARD)
                                       for n in self.skipped}}

    def skipped_text(self) -> str:
        """``NAME (why), ...`` of every skipped image."""
        return ", ".join(f"{n} ({self.skip_reasons.get(n, NO_BOARD)})" for n in self.skipped)

    def profile_updates(self) -> dict[str, dict]:
        w, h = self.size
        intr = {k: rounded(v, 8) for k, v in self.intrinsics.items()}
        return {"camera": {"distortion": [rounded(float(d), 8) for d in self.dist]},
                "camera.intrinsics": {**intr, "width": int(w), "height": int(h)}}


# -- detection ------------------------------------------------------------------------------

def detect(gray: np.ndarray, board: Board) -> tuple[np.ndarray, np.ndarray] | None:
    """(image points, object points) of the board in a grey image, or None when not found."""
    if board.kind == "charuco":
        return _detect_charuco(gray, board)
    size = (board.cols, board.rows)
    if hasattr(cv2, "findChessboardCornersSB"):
        flags = cv2.CALIB_CB_NORMALIZE_IMAGE
        found, corners = cv2.findChessboardCornersSB(gray, size, flags=flags)
    else:  # pragma: no cover - OpenCV < 4
        found, corners = cv2.findChessboardCorners(
            gray, size, flags=cv2.CALIB_CB_ADAPTIVE_THRESH | cv2.CALIB_CB_NORMALIZE_IMAGE)
        if found:
            crit = (cv2.TERM_CRITERIA_EPS + cv2.TERM_CRITERIA_MAX_ITER, 50, 1e-4)
            corners = cv2.cornerSubPix(gray, corners, (5, 5), (-1, -1), crit)
    if not found:
        return None
    return corners.astype(np.float32).reshape(-1, 1, 2), board.object_points()


def _detect_charuco(gray: np.ndarray, board: Board) -> tuple[np.ndarray, np.ndarray] | None:
    cb = board.charuco()
    corners, ids, _, _ = cv2.aruco.CharucoDetector(cb).detectBoard(gray)
    if ids is None or len(ids) < 6:
        return None
    obj, img = cb.matchImagePoints(corners, ids)
    if obj is None or len(obj) < 6:
        return None
    return img.astype(np.float32).reshape(-1, 1, 2), obj.astype(np.float32).reshape(-1, 3)


def _gray(image: np.ndarray) -> np.ndarray:
    return image if image.ndim == 2 else cv2.cvtColor(image, cv2.COLOR_BGR2GRAY)


# -- calibration ----------------------------------------------------------------------------

Frame = tuple[str, "np.ndarray | Unreadable"]


def find_views(frames: Iterable[Frame], board: Board, show: bool = False,
               check_size: Callable[[str, tuple[int, int]], None] | None = None
               ) -> tuple[list[View], dict[str, str], tuple[int, int] | None]:
    """The views where the board is found, the others (name -> why skipped), the image size.

    ``check_size(name, (w, h))`` is called with the first readable image (it raises to refuse).
    """
    views, skipped, size = [], {}, None
    for name, image in iterate(frames, "detecting the board", show):
        if isinstance(image, Unreadable):
            skipped[name] = image.reason
            continue
        h, w = image.shape[:2]
        if size is None:
            size = (w, h)
            if check_size is not None:
                check_size(name, size)
        elif size != (w, h):
            raise CalibError(f"{name} is {w}x{h} but the first image is {size[0]}x{size[1]}: "
                             "calibrate one resolution at a time")
        found = detect(_gray(image), board)
        if found is None:
            skipped[name] = NO_BOARD
        else:
            views.append(View(name, *found))
    return views, skipped, size


def capture_size_check(capture: tuple[int, int] | None, rescale: bool, where: str
                       ) -> Callable[[str, tuple[int, int]], None]:
    """``check_size`` for find_views: the views must be at the profile's capture size (see the
    module docstring; ``--rescale`` accepts the same aspect ratio)."""

    def check(name: str, size: tuple[int, int]) -> None:
        if capture is None or size == capture:
            return
        (w, h), (cw, ch) = size, capture
        same_aspect = abs((w / h) / (cw / ch) - 1.0) <= ASPECT_TOLERANCE
        if not same_aspect:
            raise CalibError(f"{name} is {w}x{h} but {where} captures {cw}x{ch} "
                             "(camera.capture_width/height), another aspect ratio: a different "
                             "crop of the sensor, whose intrinsics cannot be scaled; calibrate "
                             f"with views captured at {cw}x{ch}")
        if not rescale:
            raise CalibError(f"{name} is {w}x{h} but {where} captures {cw}x{ch} "
                             "(camera.capture_width/height): the car would scale these "
                             f"intrinsics to {cw}x{ch}; calibrate with views captured at "
                             f"{cw}x{ch}, or pass --rescale if that mode scales the same image")

    return check


def calibrate(frames: Iterable[Frame], board: Board, dist_coeffs: int = 5,
              show: bool = False, what: str = "the images",
              check_size: Callable[[str, tuple[int, int]], None] | None = None) -> Calibration:
    """Fit K and distortion to every view of the board (see the module docstring)."""
    if dist_coeffs not in DIST_FLAGS:
        raise CalibError(f"--dist-coeffs must be one of {sorted(DIST_FLAGS)}, got {dist_coeffs}")
    views, skipped, size = find_views(frames, board, show, check_size)
    tried = len(views) + len(skipped)
    if tried == 0:
        raise CalibError(f"no image in {what}")
    unreadable = {n: why for n, why in skipped.items() if why != NO_BOARD}
    if len(views) < MIN_VIEWS:
        also = ("; unreadable: " + ", ".join(f"{n} ({why})" for n, why in unreadable.items())
                if unreadable else "")
        raise CalibError(f"the {board.cols}x{board.rows} board was found in {len(views)} of "
                         f"{tried} images of {what}; need at least {MIN_VIEWS} (10-20 advised): "
                         "check that --board counts inner corners, and the lighting" + also)
    obj = [v.object_points for v in views]
    img = [v.image_points for v in views]
    flags = DIST_FLAGS[dist_coeffs]
    crit = (cv2.TERM_CRITERIA_EPS + cv2.TERM_CRITERIA_COUNT, 100, 1e-10)
    rms, K, dist, rvecs, tvecs = cv2.calibrateCamera(obj, img, size, None, None, flags=flags,
                                                     criteria=crit)
    dist = np.asarray(dist, np.float64).ravel()[: dist_coeffs]
    residuals = {}
    for v, r, t in zip(views, rvecs, tvecs, strict=True):
        proj, _ = cv2.projectPoints(v.object_points, r, t, K, dist)
        err = proj.reshape(-1, 2) - v.image_points.reshape(-1, 2)
        residuals[v.name] = float(np.sqrt(np.mean(np.sum(err ** 2, axis=1))))
    cal = Calibration(size, K, dist, float(rms), residuals, list(skipped), dict(skipped),
                      views=views)
    cal.straightness_px = straightness(cal)
    return cal


def straightness(cal: Calibration) -> float:
    """RMS distance of the undistorted corners (new K = K, as the car does it) from the best
    plane-to-image homography of each view: 0 for a perfect pinhole after correction."""
    sq = []
    for v in cal.views:
        und = cv2.undistortPoints(v.image_points, cal.K, cal.dist, P=cal.K).reshape(-1, 2)
        plane = v.object_points[:, :2].astype(np.float64)
        H, _ = cv2.findHomography(plane, und, 0)
        if H is None:
            continue
        mapped = cv2.perspectiveTransform(plane.reshape(-1, 1, 2), H).reshape(-1, 2)
        sq.extend(np.sum((mapped - und) ** 2, axis=1))
    return float(np.sqrt(np.mean(sq))) if sq else float("nan")


# -- sources --------------------------------------------------------------------------------

def images_in(folder: Path) -> Iterator[Frame]:
    """Every image file in ``folder`` (sorted by name); one that cannot be read comes as
    ``Unreadable(why)``, so it is listed, not silently dropped."""
    if not folder.is_dir():
        raise CalibError(f"--images {folder}: not a folder")
    for path in sorted(p for p in folder.iterdir() if p.suffix.lower() in IMAGE_SUFFIXES):
        yield path.name, read_image(path)


def read_image(path: Path) -> np.ndarray | Unreadable:
    """The BGR image in ``path``, or why there is none."""
    try:
        data = path.read_bytes()
    except OSError as e:
        return Unreadable(f"cannot be read: {e.strerror or e}")
    if not data:
        return Unreadable("empty file")
    image = cv2.imdecode(np.frombuffer(data, np.uint8), cv2.IMREAD_COLOR)
    if image is None:
        return Unreadable("not a decodable image: truncated or another format")
    return image


def capture(source: str, board: Board, frames: int, seconds: float, interval_s: float,
            save: Path | None = None, show: bool = False) -> list[tuple[str, np.ndarray]]:
    """Grab distinct views of the board from a camera (index, video file, URL or pipeline).

    ``interval_s`` is on the video's own clock for a file, on the wall clock for a live source
    (see the module docstring)."""
    cap = _open(source)
    clock = video_clock(cap) if Path(source).is_file() else time.monotonic
    kept: list[tuple[str, np.ndarray]] = []
    last_t, last_pts = -1e9, None
    end = time.monotonic() + seconds
    bar = progress(total=frames, desc="views of the board", enabled=show, unit="view")
    try:
        while len(kept) < frames and time.monotonic() < end:
            ok, image = cap.read()
            if not ok or image is None:
                break  # a video file ended, or the device went away
            now = clock()
            if now - last_t < interval_s:
                continue
            found = detect(_gray(image), board)
            if found is None or not _moved(found[0], last_pts, image.shape):
                continue
            last_t, last_pts = now, found[0]
            name = f"frame{len(kept):03d}.png"
            kept.append((name, image))
            bar.update(1)
            if save is not None:
                save.mkdir(parents=True, exist_ok=True)
                cv2.imwrite(str(save / name), image)
    finally:
        bar.close()
        cap.release()
    return kept


def video_clock(cap: cv2.VideoCapture) -> Callable[[], float]:
    """Seconds into a video file of the frame just read: its index over the file's frame rate
    (its position in milliseconds when the file gives no rate)."""
    fps = float(cap.get(cv2.CAP_PROP_FPS) or 0.0)
    frames = {"read": -1}

    def now() -> float:
        frames["read"] += 1
        if fps > 0:
            return frames["read"] / fps
        return float(cap.get(cv2.CAP_PROP_POS_MSEC)) / 1000.0

    return now


def _open(source: str) -> cv2.VideoCapture:
    target: int | str = int(source) if source.isdigit() else source
    if isinstance(target, str) and "!" in target:
        cap = cv2.VideoCapture(target, cv2.CAP_GSTREAMER)
    else:
        cap = cv2.VideoCapture(target)
    if not cap.isOpened():
        hint = f"is /dev/video{source} there and readable?" if source.isdigit() else \
            "check the path, URL or pipeline"
        raise CalibError(f"camera {source} could not be opened: {hint}")
    return cap


def _moved(points: np.ndarray, last: np.ndarray | None, shape: tuple[int, ...]) -> bool:
    if last is None or last.shape != points.shape:
        return True
    diag = float(np.hypot(shape[0], shape[1]))
    return float(np.mean(np.linalg.norm(points - last, axis=-1))) > 0.05 * diag


# -- command --------------------------------------------------------------------------------

def parse_board(text: str) -> tuple[int, int]:
    m = re.fullmatch(r"\s*(\d+)\s*[xX]\s*(\d+)\s*", text)
    if not m or min(int(m.group(1)), int(m.group(2))) < 2:
        raise argparse.ArgumentTypeError(f"--board wants COLSxROWS inner corners, e.g. 9x6; "
                                         f"got {text!r}")
    return int(m.group(1)), int(m.group(2))



def register(sub) -> None:
    from calib.args import add_progress_flags
    from calib.common import summary
    from onboard.argtypes import positive_float

    p = sub.add_parser("camera", help="intrinsics and distortion from views of a board",
                       description=summary(__doc__) + " Writes camera.intrinsics and "
                       "camera.distortion.")
    src = p.add_mutually_exclusive_group(required=True)
    src.add_argument("--images", type=Path, metavar="DIR", help="folder of board images")
    src.add_argument("--device", metavar="N", help="camera to grab views from: a device index, "
                     "a video file, a URL or a GStreamer pipeline")
    p.add_argument("--board", type=parse_board, required=True, metavar="COLSxROWS",
                   help="inner corners, as OpenCV counts them (10x7 squares -> 9x6)")
    p.add_argument("--square-mm", type=positive_float, required=True, metavar="S",
                   help="side of one square, mm")
    p.add_argument("--profile", type=Path, required=True, metavar="FILE",
                   help="the car profile (car.toml or its folder) to write")
    p.add_argument("--pattern", choices=("chessboard", "charuco"), default="chessboard",
                   help="board type (default chessboard)")
    p.add_argument("--marker-mm", type=positive_float, metavar="M",
                   help="ChArUco marker side, mm (default 0.75 x square)")
    p.add_argument("--dictionary", default="DICT_4X4_50", help="ChArUco ArUco dictionary")
    p.add_argument("--dist-coeffs", type=int, choices=sorted(DIST_FLAGS), default=5,
                   help="distortion model: 4 (k1 k2 p1 p2), 5 (+k3, default), 8 (rational)")
    p.add_argument("--frames", type=int, default=20, help="--device: views to collect")
    p.add_argument("--seconds", type=positive_float, default=120.0,
                   help="--device: give up collecting after this long")
    p.add_argument("--interval", type=float, default=0.5, metavar="S",
                   help="--device: at least this long between kept views (seconds of video "
                        "for a file, of wall clock for a live camera; default 0.5)")
    p.add_argument("--rescale", action="store_true",
                   help="accept views at another size than the profile's camera.capture_width "
                        "x capture_height with the same aspect ratio (the car scales the "
                        "intrinsics); default: refused")
    p.add_argument("--save", type=Path, metavar="DIR", help="--device: save the kept views here")
    p.add_argument("--json", action="store_true", help=f"print one JSON object {JSON_KEYS}")
    add_progress_flags(p)
    p.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    from calib.common import load, profile_file
    from calib.profile_edit import update_profile

    cam = load(args.profile).camera  # a broken profile is reported before any work
    capture_wh = ((cam.capture_width, cam.capture_height) if cam.capture_width is not None
                  else None)
    check = capture_size_check(capture_wh, args.rescale, f"the profile {args.profile}")
    show = progress_enabled(args.progress)
    cols, rows = args.board
    board = Board(cols, rows, args.square_mm / 1000.0, args.pattern,
                  None if args.marker_mm is None else args.marker_mm / 1000.0, args.dictionary)
    if args.images is not None:
        frames: Iterable[Frame] = images_in(args.images)
        what = str(args.images)
    else:
        frames = capture(args.device, board, args.frames, args.seconds, args.interval,
                         args.save, show)
        what = f"camera {args.device}"
    cal = calibrate(frames, board, args.dist_coeffs, show, what, check)
    if capture_wh is not None and cal.size != capture_wh:
        print(f"note: calibrated at {cal.size[0]}x{cal.size[1]} (--rescale): the car scales "
              f"these intrinsics to its capture size {capture_wh[0]}x{capture_wh[1]}",
              file=sys.stderr)
    if cal.skipped and args.json:  # the text report says it on stdout
        print(f"note: {len(cal.skipped)} of {len(cal.skipped) + len(cal.residuals)} images "
              f"skipped: {cal.skipped_text()}", file=sys.stderr)
    written = update_profile(args.profile, cal.profile_updates())
    if args.json:
        print_json(cal.to_json())
        return 0
    i = cal.intrinsics
    print(f"camera: {len(cal.residuals)} used, {len(cal.skipped)} skipped"
          + (f": {cal.skipped_text()}" if cal.skipped else "") + f"; {cal.size[0]}x{cal.size[1]}")
    print(f"  fx {i['fx']:.2f}  fy {i['fy']:.2f}  cx {i['cx']:.2f}  cy {i['cy']:.2f}")
    print(f"  distortion {', '.join(f'{d:.5f}' for d in cal.dist)}")
    print(f"  reprojection RMS {cal.rms_px:.3f} px; after the car's undistortion the board is "
          f"flat to {cal.straightness_px:.3f} px")
    worst = sorted(cal.residuals.items(), key=lambda kv: -kv[1])[:3]
    print("  worst views: " + ", ".join(f"{n} {r:.3f} px" for n, r in worst))
    print(f"wrote camera.intrinsics and camera.distortion to {profile_file(args.profile)} "
          f"(backup {written.backup.name})")
    return 0
