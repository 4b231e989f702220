"""The twin's camera (TinyRenderer, CPU) and 2-D LiDAR (batched ray casts) at their mounts."""

from __future__ import annotations

import numpy as np

from sim.bullet import p
from sim.config import CameraConfig, LidarConfig, MountPose
from sim.types import LaserScan

X2_QUANTUM_M = 0.00025  # YDLIDAR X2 reports distance in quarter millimetres


def mount_frame(pos, orn, mount: MountPose) -> tuple[np.ndarray, np.ndarray]:
    """World position and rotation matrix of a sensor mounted on the car body."""
    r_body = np.asarray(p.getMatrixFromQuaternion(orn)).reshape(3, 3)
    cy, sy = np.cos(mount.yaw), np.sin(mount.yaw)
    cp, sp = np.cos(mount.pitch), np.sin(mount.pitch)
    r_mount = np.array([[cy, -sy, 0], [sy, cy, 0], [0, 0, 1]]) @ np.array(
        [[cp, 0, sp], [0, 1, 0], [-sp, 0, cp]])
    origin = np.asarray(pos) + r_body @ np.array([mount.x, mount.y, mount.z])
    return origin, r_body @ r_mount


class Camera:
    """RGB camera looking along the mount's +x axis; pitch > 0 tilts it down."""

    def __init__(self, client, cfg: CameraConfig) -> None:
        self._p = client
        self.cfg = cfg
        self.proj = client.computeProjectionMatrixFOV(cfg.fov_deg, cfg.width / cfg.height,
                                                      cfg.near_m, cfg.far_m)
        self.light: dict = {}

    def randomize(self, rng: np.random.Generator | None) -> None:
        """Per-episode lighting: sun direction, colour and ambient/diffuse balance."""
        if rng is None:
            self.light = {}
            return
        az, el = rng.uniform(0, 2 * np.pi), rng.uniform(0.3, 1.4)
        self.light = dict(
            lightDirection=[np.cos(az) * np.cos(el), np.sin(az) * np.cos(el), np.sin(el)],
            lightColor=rng.uniform(0.75, 1.0, 3).tolist(),
            lightAmbientCoeff=float(rng.uniform(0.35, 0.75)),
            lightDiffuseCoeff=float(rng.uniform(0.25, 0.65)),
            lightSpecularCoeff=float(rng.uniform(0.0, 0.2)),
        )

    def render(self, pos, orn) -> np.ndarray:
        origin, rot = mount_frame(pos, orn, self.cfg.mount)
        view = self._p.computeViewMatrix(origin.tolist(), (origin + rot[:, 0]).tolist(),
                                         rot[:, 2].tolist())
        _, _, rgba, _, _ = self._p.getCameraImage(
            self.cfg.width, self.cfg.height, view, self.proj, shadow=0,
            renderer=p.ER_TINY_RENDERER, flags=p.ER_NO_SEGMENTATION_MASK, **self.light)
        return np.asarray(rgba, dtype=np.uint8).reshape(self.cfg.height, self.cfg.width, 4)[
            ..., :3].copy()


class Lidar:
    """A planar scanner: beams counter-clockwise from -pi in the mount frame."""

    def __init__(self, client, cfg: LidarConfig) -> None:
        self._p = client
        self.cfg = cfg
        self.angles = -np.pi + np.arange(cfg.beams) * (2 * np.pi / cfg.beams)
        self._dirs = np.stack([np.cos(self.angles), np.sin(self.angles),
                               np.zeros(cfg.beams)], 1)

    def true_ranges(self, pos, orn) -> np.ndarray:
        """Exact distances to the first hit (inf for no hit within range_max)."""
        origin, rot = mount_frame(pos, orn, self.cfg.mount)
        ends = origin + (self._dirs @ rot.T) * self.cfg.range_max_m
        starts = np.broadcast_to(origin, ends.shape)
        hits = self._p.rayTestBatch(starts.tolist(), ends.tolist())
        frac = np.array([h[2] if h[0] >= 0 else np.inf for h in hits])
        return frac * self.cfg.range_max_m

    def scan(self, t: float, pos, orn, rng: np.random.Generator) -> LaserScan:
        cfg = self.cfg
        r = self.true_ranges(pos, orn)
        valid = np.isfinite(r)
        noisy = np.where(valid, r, 0.0)
        noisy = noisy + rng.normal(0, 1, cfg.beams) * (cfg.noise_floor_m + cfg.noise_frac * noisy)
        noisy = np.round(noisy / X2_QUANTUM_M) * X2_QUANTUM_M
        valid &= (noisy >= cfg.range_min_m) & (noisy <= cfg.range_max_m)
        valid &= rng.random(cfg.beams) >= cfg.dropout
        ranges = np.where(valid, noisy, 0.0).astype(np.float32)
        return LaserScan(t=t, angle_min=float(self.angles[0]),
                         angle_increment=float(2 * np.pi / cfg.beams),
                         range_min=cfg.range_min_m, range_max=cfg.range_max_m, ranges=ranges)
