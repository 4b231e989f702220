"""Sensor faults a timestamp cannot show: a camera that re-publishes one frame with fresh
timestamps (a wedged driver or capture buffer) and a LiDAR scan without a single valid return
(a blocked or failed sensor, which would otherwise read as "nothing anywhere": all clear).

``CarPorts`` runs these on a car's real drivers and hands the verdicts to ``Staleness`` in the
snapshot (``extra["faults"]``), so the loop stops the car and says why. The twin is left out:
its renders have no sensor noise (a still scene repeats its bytes) and runs without ray casts
hand over empty scans on purpose.
"""

from __future__ import annotations

import zlib

import numpy as np

from onboard.types import Image, LaserScan


class FrozenFrame:
    """The age of a frame's content: the time since these exact bytes first came."""

    def __init__(self) -> None:
        self._digest: int | None = None
        self._since: float | None = None

    def content_age(self, image: Image) -> float:
        digest = zlib.crc32(np.ascontiguousarray(image.rgb).data)
        if digest != self._digest:
            self._digest, self._since = digest, image.t
        return image.t - self._since


def blind(scan: LaserScan) -> bool:
    """No valid return in the whole scan (``LaserScan.valid``: invalid beams are 0, NaN from a
    bad driver, or the car's own parts inside the blind zone)."""
    return not bool(scan.valid().any())


def sensor_faults(frozen: FrozenFrame, image: Image | None, scan: LaserScan | None,
                  frozen_after_s: float) -> dict[str, str]:
    """What is wrong with the camera and the LiDAR beyond their timestamps, by input name."""
    faults = {}
    if image is not None:
        age = frozen.content_age(image)
        if age > frozen_after_s:
            faults["camera"] = (f"frozen: the same frame for {age:.2f} s with fresh "
                                f"timestamps (limit {frozen_after_s:g} s)")
    if scan is not None and blind(scan):
        faults["lidar"] = f"blind: no valid return in any of its {len(scan.ranges)} beams"
    return faults
