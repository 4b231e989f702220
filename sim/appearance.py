"""The camera's side of the twin's appearance: exposure, blur and noise on each rendered frame,
and the intrinsics (fov) and mount offsets, drawn per episode from ``AppearanceRanges``.

These draws come from a stream of their own (``camera_rng``), not the episode's, so that a
frame's noise or a wider fov never moves the crowd or the LiDAR noise of the same seed: one seed
is one episode under every appearance, and only the looks differ.
"""

from __future__ import annotations

from dataclasses import dataclass, replace

import cv2
import numpy as np

from sim.config import AppearanceRanges, CameraConfig


def camera_rng(seed: int) -> np.random.Generator:
    """The camera's own stream of an episode (``sim.world.episode_rng`` is the scene's)."""
    return np.random.default_rng([int(seed), 11])


@dataclass(frozen=True)
class FrameLook:
    """What is done to each rendered frame of an episode."""

    exposure: float = 1.0
    blur_sigma_px: float = 0.0
    noise_std: float = 0.0

    @property
    def changes_frames(self) -> bool:
        return self.exposure != 1.0 or self.blur_sigma_px > 0 or self.noise_std > 0

    def apply(self, rgb: np.ndarray, rng: np.random.Generator) -> np.ndarray:
        """Exposure gain, then blur, then sensor noise (the order a camera applies them)."""
        if not self.changes_frames:
            return rgb
        out = rgb.astype(np.float32) * self.exposure
        if self.blur_sigma_px > 0:
            out = cv2.GaussianBlur(out, (0, 0), self.blur_sigma_px)
        if self.noise_std > 0:
            out += rng.normal(0.0, 255.0 * self.noise_std, out.shape).astype(np.float32)
        return np.clip(out + 0.5, 0, 255).astype(np.uint8)


def _draw(rng: np.random.Generator, span: tuple[float, float]) -> float:
    return float(rng.uniform(*span))


def draw_camera(ranges: AppearanceRanges, base: CameraConfig,
                rng: np.random.Generator) -> tuple[CameraConfig, FrameLook]:
    """An episode's camera (fov and mount offset from ``base``) and frame look."""
    look = FrameLook(_draw(rng, ranges.exposure), _draw(rng, ranges.blur_sigma_px),
                     _draw(rng, ranges.noise_std))
    fov = float(np.clip(base.fov_deg + _draw(rng, ranges.fov_offset_deg), 10.0, 170.0))
    m = base.mount
    mount = m.model_copy(update={
        "pitch": float(np.clip(m.pitch + _draw(rng, ranges.pitch_offset_rad), -1.5, 1.5)),
        "z": max(0.0, m.z + _draw(rng, ranges.height_offset_m))})
    return replace(base, fov_deg=fov, mount=mount), look


def fov_of_intrinsics(fy: float, height: float) -> float:
    """Vertical field of view (deg) of a pinhole camera: 2 atan(h / 2 fy)."""
    return float(np.degrees(2 * np.arctan(height / (2 * fy))))


def twin_of_profile(cfg, profile):
    """The twin ``cfg`` (a ``TwinConfig``) with the camera of a calibrated car ``profile``: the
    vertical fov of its intrinsics and the mounts of its ``[car]``; randomization's fov and
    mount offsets then spread around them."""
    intr = profile.camera.intrinsics
    height = (intr.height if intr is not None and intr.height else profile.camera.capture_height)
    if intr is None or height is None:
        raise ValueError(f"{profile.path}: [camera.intrinsics] with a height (or "
                         "camera.capture_height) is needed for the twin's camera: run calib camera")
    cfg = cfg.with_geometry(profile.car)
    return replace(cfg, camera=replace(cfg.camera, fov_deg=fov_of_intrinsics(intr.fy, height)))
