"""Planar geometry for routes and collisions: polylines, oriented boxes, circles.

Collision is decided analytically in 2-D (car footprint vs pedestrian discs and obstacle boxes):
the racecar URDF has no chassis collision shape, and teleported kinematic bodies give no reliable
contact response (notes/simrl.md), so contact points would miss real hits.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from onboard.route import Polyline, Projection, to_frame, wrap_angle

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
    """Gap between a box and discs (negative or zero when they touch)."""
    local = to_frame(np.atleast_2d(centers), box.x, box.y, box.yaw)
    dx = np.maximum(np.abs(local[:, 0]) - box.hx, 0.0)
    dy = np.maximum(np.abs(local[:, 1]) - box.hy, 0.0)
    inside = (np.abs(local[:, 0]) <= box.hx) & (np.abs(local[:, 1]) <= box.hy)
    gap = np.hypot(dx, dy) - radius
    return np.where(inside, -np.asarray(radius, dtype=np.float64) * np.ones(len(local)), gap)


def boxes_overlap(a: Box2D, b: Box2D) -> bool:
    """Separating-axis test for two oriented rectangles."""
    ca, cb = a.corners(), b.corners()
    for yaw in (a.yaw, a.yaw + np.pi / 2, b.yaw, b.yaw + np.pi / 2):
        axis = np.array([np.cos(yaw), np.sin(yaw)])
        pa, pb = ca @ axis, cb @ axis
        if pa.max() < pb.min() or pb.max() < pa.min():
            return False
    return True


