"""TLS helpers: reading PEM files with clear errors, and a self-signed certificate for development.

Production servers should use a certificate from the fleet's CA; ``make_self_signed`` (the
``openssl`` command line tool) is for tests and for a workstation on a private network, where the
car is given the certificate itself as its root (``--tls-ca server.crt``).
"""

from __future__ import annotations

import shutil
import subprocess
from collections.abc import Sequence
from pathlib import Path


class TLSConfigError(ValueError):
    pass


def read_pem(path: str | Path, what: str) -> bytes:
    path = Path(path)
    try:
        data = path.read_bytes()
    except OSError as e:
        raise TLSConfigError(f"cannot read {what} {path}: {e.strerror or e}") from None
    if b"-----BEGIN " not in data:
        raise TLSConfigError(f"{what} {path} is not a PEM file (expected '-----BEGIN ...')")
    return data


def make_self_signed(out_dir: str | Path, hosts: Sequence[str] = ("localhost", "127.0.0.1"),
                     days: int = 30) -> tuple[Path, Path]:
    """Write server.crt and server.key (EC P-256) valid for ``hosts``; returns their paths."""
    openssl = shutil.which("openssl")
    if openssl is None:
        raise TLSConfigError("the openssl command is needed to make a certificate; install it "
                             "(apt-get install openssl) or bring your own --tls-cert/--tls-key")
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    cert, key = out / "server.crt", out / "server.key"
    san = ",".join(f"IP:{h}" if h.replace(".", "").isdigit() or ":" in h else f"DNS:{h}"
                   for h in hosts)
    cmd = [openssl, "req", "-x509", "-newkey", "ec", "-pkeyopt", "ec_paramgen_curve:prime256v1",
           "-nodes", "-keyout", str(key), "-out", str(cert), "-days", str(days),
           "-subj", f"/CN={hosts[0]}", "-addext", f"subjectAltName={san}"]
    done = subprocess.run(cmd, capture_output=True, text=True, check=False)
    if done.returncode != 0:
        raise TLSConfigError(f"openssl failed: {done.stderr.strip().splitlines()[-1:]}")
    key.chmod(0o600)
    return cert, key
