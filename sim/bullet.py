"""The one place PyBullet is imported: quietly, because its C code prints banners ("argv[0]=",
the build time) straight to file descriptors 1 and 2, which would corrupt ``--json`` output."""

from __future__ import annotations

import contextlib
import os


@contextlib.contextmanager
def quiet_fds():
    """Send fds 1 and 2 to /dev/null for the duration (C-level prints included)."""
    saved = [os.dup(1), os.dup(2)]
    devnull = os.open(os.devnull, os.O_WRONLY)
    try:
        os.dup2(devnull, 1)
        os.dup2(devnull, 2)
        yield
    finally:
        os.dup2(saved[0], 1)
        os.dup2(saved[1], 2)
        for fd in (*saved, devnull):
            os.close(fd)


with quiet_fds():
    import pybullet as p
    import pybullet_data
    from pybullet_utils.bullet_client import BulletClient

__all__ = ["BulletClient", "p", "pybullet_data", "quiet_fds"]
