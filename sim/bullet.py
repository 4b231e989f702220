"""The one place PyBullet is imported: quietly, because its C code prints banners ("argv[0]=",
the build time) straight to file descriptors 1 and 2, which would corrupt ``--json`` output."""

from __future__ import annotations

import contextlib
import functools
import os
from collections.abc import Callable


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


def bind(client: BulletClient, name: str) -> Callable:
    """``client.<name>`` resolved once: ``BulletClient.__getattr__`` runs ``inspect.isbuiltin`` and
    builds a ``functools.partial`` on every call, and the twin calls PyBullet ~60 times a tick."""
    return functools.partial(getattr(p, name), physicsClientId=client._client)


__all__ = ["BulletClient", "bind", "p", "pybullet_data", "quiet_fds"]
