"""Bearer tokens: the one reader both ends use (the car's client, the cloud server), and where
a token may travel (over TLS, or to this machine)."""

from __future__ import annotations

import ipaddress
from pathlib import Path


def read_tokens(path: str | Path) -> list[str]:
    """Tokens from a file: one per line, blank lines and '#' comments ignored."""
    path = Path(path)
    try:
        text = path.read_text()
    except (OSError, UnicodeDecodeError) as e:
        raise ValueError(f"cannot read token file {path}: {getattr(e, 'strerror', None) or e}"
                         ) from None
    tokens = [line.strip() for line in text.splitlines()
              if line.strip() and not line.lstrip().startswith("#")]
    if not tokens:
        raise ValueError(f"token file {path} holds no token (one per line)")
    bad = [t for t in tokens if any(c.isspace() for c in t) or not t.isascii()]
    if bad:
        raise ValueError(f"token file {path}: tokens must be printable ASCII without spaces")
    return tokens


def is_loopback(address: str) -> bool:
    """True for a HOST:PORT on this machine (localhost, 127.0.0.0/8, ::1)."""
    host = address.rpartition(":")[0].strip("[]") or address
    if host == "localhost":
        return True
    try:
        return ipaddress.ip_address(host).is_loopback
    except ValueError:
        return False
