"""Synthetic calibration images: a flat board seen through a known pinhole camera with distortion.

Each image is rendered backwards, pixel by pixel: OpenCV undistorts the pixel (to many
iterations) into a ray of the true camera, the ray meets the board plane through the plane's
homography, and the board texture is sampled there. Rendering at 2x and averaging down gives
anti-aliased edges, so corner detection behaves as on a real, sharp photograph.
"""

from __future__ import annotations

import functools
import math
from pathlib import Path

import cv2
import numpy as np

SIZE = (640, 480)
K_TRUE = np.array([[600.0, 0.0, 322.5], [0.0, 606.0, 237.0], [0.0, 0.0, 1.0]])
DIST_TRUE = np.array([-0.22, 0.06, 0.0008, -0.0006, 0.0])
BOARD = (9, 6)  # inner corners
SQUARE_M = 0.025
SUPER = 2
PX_PER_M = 4000.0  # texture resolution
MARGIN_M = 0.02

# where the board's centre appears (fractions of the image) and its tilt (degrees), one view each:
# the views reach the corners, where distortion is strongest, and tilt both ways
VIEWS = [
    ((0.5, 0.5), (0, 0, 0), 0.55), ((0.3, 0.3), (20, -15, 5), 0.45),
    ((0.7, 0.3), (20, 15, -5), 0.45), ((0.3, 0.7), (-20, -15, -5), 0.45),
    ((0.7, 0.7), (-20, 15, 5), 0.45), ((0.5, 0.25), (30, 0, 0), 0.5),
    ((0.5, 0.75), (-30, 0, 0), 0.5), ((0.25, 0.5), (0, -30, 10), 0.5),
    ((0.75, 0.5), (0, 30, -10), 0.5), ((0.5, 0.5), (10, 10, 25), 0.4),
    ((0.28, 0.27), (-10, 20, 0), 0.5), ((0.72, 0.73), (10, -20, 0), 0.5),
]


def board_texture(cols: int = BOARD[0], rows: int = BOARD[1], square_m: float = SQUARE_M
                  ) -> np.ndarray:
    """White margin around (cols+1) x (rows+1) squares; the first inner corner at the origin
    of board coordinates sits ``MARGIN_M + square_m`` into the texture."""
    sq = int(round(square_m * PX_PER_M))
    margin = int(round(MARGIN_M * PX_PER_M))
    h, w = (rows + 1) * sq + 2 * margin, (cols + 1) * sq + 2 * margin
    tex = np.full((h, w), 255, np.uint8)
    for r in range(rows + 1):
        for c in range(cols + 1):
            if (r + c) % 2 == 0:
                y0, x0 = margin + r * sq, margin + c * sq
                tex[y0:y0 + sq, x0:x0 + sq] = 0
    return tex


@functools.lru_cache(maxsize=4)
def _rays(k: tuple, dist: tuple, size: tuple[int, int]) -> np.ndarray:
    w, h = size
    xs = (np.arange(w * SUPER) + 0.5) / SUPER - 0.5
    ys = (np.arange(h * SUPER) + 0.5) / SUPER - 0.5
    grid = np.stack(np.meshgrid(xs, ys), -1).reshape(-1, 1, 2).astype(np.float64)
    crit = (cv2.TERM_CRITERIA_COUNT | cv2.TERM_CRITERIA_EPS, 50, 1e-12)
    K = np.array(k).reshape(3, 3)
    return cv2.undistortPoints(grid, K, np.array(dist), R=None, P=None,
                               criteria=crit).reshape(-1, 2)


def rays(K: np.ndarray, dist: np.ndarray, size: tuple[int, int]) -> np.ndarray:
    """Normalised undistorted coordinates of every (super-sampled) pixel; the same every pose."""
    return _rays(tuple(np.ravel(K)), tuple(np.ravel(dist)), tuple(size))


def render(pose, texture: np.ndarray, origin_m: float, K=K_TRUE, dist=DIST_TRUE, size=SIZE,
           background: int = 150) -> np.ndarray:
    """One grey image of the textured plane; ``origin_m``: texture offset of board (0, 0)."""
    rx, ry, rz, tx, ty, tz = pose
    R, _ = cv2.Rodrigues(np.radians([rx, ry, rz]).astype(np.float64))
    w, h = size
    norm = rays(K, dist, size)
    H = np.column_stack([R[:, 0], R[:, 1], [tx, ty, tz]])  # board (u, v, 1) -> camera ray
    uvw = np.linalg.solve(H, np.column_stack([norm, np.ones(len(norm))]).T).T
    u, v = uvw[:, 0] / uvw[:, 2], uvw[:, 1] / uvw[:, 2]
    behind = uvw[:, 2] <= 0
    mapx = ((u + origin_m) * PX_PER_M - 0.5).astype(np.float32)
    mapy = ((v + origin_m) * PX_PER_M - 0.5).astype(np.float32)
    mapx[behind] = -1e6
    shape = (h * SUPER, w * SUPER)
    big = cv2.remap(texture, mapx.reshape(shape), mapy.reshape(shape), cv2.INTER_LINEAR,
                    borderMode=cv2.BORDER_CONSTANT, borderValue=background)
    return cv2.resize(big, size, interpolation=cv2.INTER_AREA)


def pose_for(where: tuple[float, float], tilt_deg: tuple[float, float, float], z: float,
             board_size_m: tuple[float, float]) -> tuple[float, ...]:
    """The pose (rx, ry, rz, tx, ty, tz) that shows the board's centre at ``where``."""
    R, _ = cv2.Rodrigues(np.radians(tilt_deg).astype(np.float64))
    pixel = np.array([[[where[0] * SIZE[0], where[1] * SIZE[1]]]], np.float64)
    ray = cv2.undistortPoints(pixel, K_TRUE, DIST_TRUE).reshape(2)
    centre = np.array([board_size_m[0] / 2, board_size_m[1] / 2, 0.0])
    t = z * np.array([ray[0], ray[1], 1.0]) - R @ centre
    return (*tilt_deg, *t)


def poses() -> list[tuple[float, ...]]:
    size = ((BOARD[0] - 1) * SQUARE_M, (BOARD[1] - 1) * SQUARE_M)
    return [pose_for(w, tilt, z, size) for w, tilt, z in VIEWS]


def write_views(folder: Path, poses=None, blank: int = 1, seed: int = 0) -> Path:
    """The posed board images plus ``blank`` images without a board, as PNG files."""
    folder.mkdir(parents=True, exist_ok=True)
    tex = board_texture()
    origin = MARGIN_M + SQUARE_M
    rng = np.random.default_rng(seed)
    for i, pose in enumerate(poses if poses is not None else globals()["poses"]()):
        img = render(pose, tex, origin)
        noise = rng.normal(0, 1.5, img.shape)
        cv2.imwrite(str(folder / f"view{i:02d}.png"),
                    np.clip(img + noise, 0, 255).astype(np.uint8))
    for j in range(blank):
        img = rng.integers(90, 170, (SIZE[1], SIZE[0]), dtype=np.uint8)
        cv2.imwrite(str(folder / f"empty{j}.png"), cv2.GaussianBlur(img, (9, 9), 3))
    return folder


def charuco_texture(board) -> tuple[np.ndarray, float]:
    """A ChArUco board image at texture resolution, and the texture offset of its origin."""
    cols, rows = board.getChessboardSize()
    sq = board.getSquareLength()
    margin = int(round(MARGIN_M * PX_PER_M))
    size = (int(round(cols * sq * PX_PER_M)) + 2 * margin, int(round(rows * sq * PX_PER_M))
            + 2 * margin)
    return board.generateImage(size, marginSize=margin), MARGIN_M


def focal_error(k: np.ndarray) -> float:
    """Largest relative error of fx, fy, cx, cy against the truth."""
    truth = [K_TRUE[0, 0], K_TRUE[1, 1], K_TRUE[0, 2], K_TRUE[1, 2]]
    got = [k[0, 0], k[1, 1], k[0, 2], k[1, 2]]
    return max(abs(g - t) / t for g, t in zip(got, truth, strict=True))


__all__ = ["BOARD", "DIST_TRUE", "K_TRUE", "VIEWS", "SIZE", "SQUARE_M", "board_texture",
           "charuco_texture", "focal_error", "math", "render", "write_views"]
