"""Planar geometry for routes and collisions: polylines, oriented boxes, circles.

Collision is decided analytically in 2-D (car footprint vs pedestrian discs and obstacle boxes):
the racecar URDF has no chassis collision shape, and teleported kinematic bodies give no reliable
contact response (notes/simrl.md), so contact points would miss real hits.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from onboard.loop.route import Polyline, Projection, to_frame, wrap_angle

__all__ = ["Box2D", "Polyline", "Projection", "box_circle_distance", "boxes_overlap", "to_frame",
           "wrap_angle"]


@dataclass(frozen=True)
class Box2D:
    """An oriented rectangle: centre, yaw and half extents."""

    x: float
    y: float
    yaw: float
    hx: float
    hy: float

    def corners(self) -> np.ndarray:
        c, s = np.cos(self.yaw), np.sin(self.yaw)
        local = np.array([[1, 1], [-1, 1], [-1, -1], [1, -1]]) * (self.hx, self.hy)
        return local @ np.array([[c, s], [-s, c]]) + (self.x, self.y)


def box_circle_distance(box: Box2D, centers: np.ndarray, radius: np.ndarray | float
                        ) -> np.ndarray:
    """Gap between a box and discs (negative or zero when they touch).

    On the twin's hot path (pedestrians waiting for the car, collisions), so ``to_frame``'s
    arithmetic is inlined (the same operations, so the same bits) and each term computed once."""
    rel = np.atleast_2d(np.asarray(centers, dtype=np.float64)) - (box.x, box.y)
    c, s = np.cos(box.yaw), np.sin(box.yaw)
    ax = np.abs(c * rel[:, 0] + s * rel[:, 1])
    ay = np.abs(-s * rel[:, 0] + c * rel[:, 1])
    gap = np.hypot(np.maximum(ax - box.hx, 0.0), np.maximum(ay - box.hy, 0.0)) - radius
    inside = (ax <= box.hx) & (ay <= box.hy)
    return np.where(inside, -np.asarray(radius, dtype=np.float64), gap)


def boxes_overlap(a: Box2D, b: Box2D) -> bool:
    """Separating-axis test for two oriented rectangles."""
    ca, cb = a.corners(), b.corners()
    for yaw in (a.yaw, a.yaw + np.pi / 2, b.yaw, b.yaw + np.pi / 2):
        axis = np.array([np.cos(yaw), np.sin(yaw)])
        pa, pb = ca @ axis, cb @ axis
        if pa.max() < pb.min() or pb.max() < pa.min():
            return False
    return True




def box_push_out(box: Box2D, centers: np.ndarray, radius: float, clearance: np.ndarray
                 ) -> np.ndarray:
    """The shortest shifts (n, 2) that leave each disc at least ``clearance`` from the box
    (zero for discs already that far): a person who keeps their distance as a car goes by."""
    rel = np.atleast_2d(np.asarray(centers, dtype=np.float64)) - (box.x, box.y)
    c, s = np.cos(box.yaw), np.sin(box.yaw)
    lx, ly = c * rel[:, 0] + s * rel[:, 1], -s * rel[:, 0] + c * rel[:, 1]
    nx, ny = np.clip(lx, -box.hx, box.hx), np.clip(ly, -box.hy, box.hy)
    dx, dy = lx - nx, ly - ny
    dist = np.hypot(dx, dy)
    want = radius + np.asarray(clearance, dtype=np.float64)
    inside = dist < 1e-9  # the centre on or in the box: out sideways, on its own side
    side = np.where(ly >= 0, 1.0, -1.0)
    tx = np.where(inside, lx, nx + dx / np.maximum(dist, 1e-9) * want)
    ty = np.where(inside, side * (box.hy + want), ny + dy / np.maximum(dist, 1e-9) * want)
    move = (dist < want) & (want > radius)
    sx, sy = np.where(move, tx - lx, 0.0), np.where(move, ty - ly, 0.0)
    return np.stack([c * sx - s * sy, s * sx + c * sy], 1)
