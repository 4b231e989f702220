"""Route tracking on the car: progress along a waypoint route and the goal vector for the policy.

The same code gives the twin its progress metric and the policies their goal input, so that the
car, the twin and training agree on what "the next waypoint" is.
"""

from __future__ import annotations

import json
from dataclasses import dataclass
from pathlib import Path

import numpy as np


@dataclass(frozen=True)
class Projection:
    s: float  # arclength of the closest point
    distance: float  # unsigned distance to the polyline
    offset: float  # signed lateral offset, positive to the left of the direction of travel
    index: int  # segment index


class Polyline:
    """A route: waypoints with cumulative arclength and fast windowed projection."""

    def __init__(self, points: np.ndarray) -> None:
        pts = np.asarray(points, dtype=np.float64)
        if pts.ndim != 2 or pts.shape[1] != 2 or len(pts) < 2:
            raise ValueError(f"a route needs >= 2 waypoints as (N, 2), got shape {pts.shape}")
        seg = np.diff(pts, axis=0)
        lengths = np.hypot(seg[:, 0], seg[:, 1])
        if np.any(lengths <= 1e-9):
            raise ValueError("a route has repeated consecutive waypoints")
        self.points = pts
        self.seg = seg
        self.seg_len = lengths
        self.cum = np.concatenate([[0.0], np.cumsum(lengths)])
        self.length = float(self.cum[-1])

    def project(self, p: np.ndarray, s_hint: float | None = None, window: float = 3.0
                ) -> Projection:
        """Closest point; with ``s_hint`` only segments within ``window`` metres are searched,
        so a route that folds back on itself cannot make progress jump."""
        lo, hi = 0, len(self.seg)
        if s_hint is not None:
            lo = max(int(np.searchsorted(self.cum, s_hint - window)) - 1, 0)
            hi = min(int(np.searchsorted(self.cum, s_hint + window)) + 1, len(self.seg))
        a = self.points[lo:hi]
        d = self.seg[lo:hi]
        rel = np.asarray(p, dtype=np.float64)[None, :] - a
        u = np.clip(np.einsum("ij,ij->i", rel, d) / self.seg_len[lo:hi] ** 2, 0.0, 1.0)
        closest = a + u[:, None] * d
        dist = np.hypot(*(closest - p).T)
        k = int(np.argmin(dist))
        cross = d[k, 0] * rel[k, 1] - d[k, 1] * rel[k, 0]
        return Projection(s=float(self.cum[lo + k] + u[k] * self.seg_len[lo + k]),
                          distance=float(dist[k]),
                          offset=float(np.copysign(dist[k], cross)),
                          index=lo + k)

    def point_at(self, s: float) -> np.ndarray:
        s = min(max(s, 0.0), self.length)
        i = min(int(np.searchsorted(self.cum, s, side="right")) - 1, len(self.seg) - 1)
        return self.points[i] + (s - self.cum[i]) / self.seg_len[i] * self.seg[i]

    def heading_at(self, s: float) -> float:
        s = min(max(s, 0.0), self.length)
        i = min(int(np.searchsorted(self.cum, s, side="right")) - 1, len(self.seg) - 1)
        return float(np.arctan2(self.seg[i, 1], self.seg[i, 0]))

    def min_distance(self, p: np.ndarray) -> float:
        return self.project(p).distance


def to_frame(points: np.ndarray, x: float, y: float, yaw: float) -> np.ndarray:
    """World points (N, 2) into a frame at (x, y, yaw)."""
    c, s = np.cos(yaw), np.sin(yaw)
    rel = np.asarray(points, dtype=np.float64) - (x, y)
    return np.stack([c * rel[..., 0] + s * rel[..., 1], -s * rel[..., 0] + c * rel[..., 1]], -1)


def wrap_angle(a: float) -> float:
    return float((a + np.pi) % (2 * np.pi) - np.pi)


class RouteTracker:
    """Follows a car along a route: windowed projection (progress cannot jump across a fold)
    and the goal vector, the route point ``lookahead_m`` ahead of the progress point."""

    def __init__(self, line: Polyline, lookahead_m: float = 2.0) -> None:
        self.line = line
        self.lookahead_m = lookahead_m
        self.s = 0.0

    def reset(self) -> None:
        self.s = 0.0

    def update(self, x: float, y: float) -> Projection:
        proj = self.line.project(np.array([x, y]), self.s)
        self.s = proj.s
        return proj

    def goal(self, x: float, y: float, yaw: float) -> np.ndarray:
        target = self.line.point_at(self.s + self.lookahead_m)
        return to_frame(target[None], x, y, yaw)[0].astype(np.float32)

    def arrived(self, tolerance_m: float) -> bool:
        """Is the progress point within ``tolerance_m`` of the route's end?"""
        return self.s >= self.line.length - tolerance_m

    def follow(self, pose, tolerance_m: float) -> tuple[np.ndarray, bool]:
        """The goal vector from ``pose`` (x, y, yaw) after following it, and whether the route
        is done: what a car knows of its route from its own pose estimate."""
        self.update(pose.x, pose.y)
        return self.goal(pose.x, pose.y, pose.yaw), self.arrived(tolerance_m)


def load_route_line(route: str | Path) -> Polyline:
    """The first route of a unilcd-routes/1 file (waypoints in the odometry frame)."""
    path = Path(route)
    try:
        doc = json.loads(path.read_text())
        return Polyline(np.asarray(doc["routes"][0]["waypoints"], dtype=np.float64))
    except FileNotFoundError:
        raise ValueError(f"route file {path} not found ([control] route in the profile)") from None
    except (KeyError, IndexError, TypeError, ValueError) as e:
        raise ValueError(f"route file {path} is not a unilcd-routes/1 file: {e}") from None
