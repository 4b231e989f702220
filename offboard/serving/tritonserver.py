"""Find and run a real ``tritonserver`` on loopback, for tests and side-by-side benchmarks.

Where a tritonserver comes from, in order:

1. ``UNILCD_TRITONSERVER=/path/to/tritonserver`` (a Triton install: its backends are looked for
   in ``../backends`` and ``/opt/tritonserver/backends``);
2. nvidia-pytriton's wheel in a virtual environment: ``UNILCD_TRITON_VENV=DIR``, else
   ``.venv-triton`` at the repository root (what ``make test-triton`` creates). The wheel bundles
   tritonserver 2.x with the python backend and one backend stub per Python version; like
   pytriton itself, the stub is copied beside the backend in a work folder, the wheel's
   libraries go on ``LD_LIBRARY_PATH`` and the venv's ``bin`` first on ``PATH`` (the stub's
   Python finds numpy and onnxruntime there);
3. ``tritonserver`` on ``PATH``.

``find_tritonserver()`` returns a TritonInstall or raises TritonNotFound saying what was tried.
"""

from __future__ import annotations

import os
import shutil
import socket
import subprocess
import tempfile
import time
from dataclasses import dataclass, field
from pathlib import Path

REPO_ROOT = Path(__file__).resolve().parents[2]
DEFAULT_VENV = REPO_ROOT / ".venv-triton"


class TritonNotFound(RuntimeError):
    pass


@dataclass
class TritonInstall:
    binary: Path
    backends: Path | None  # the --backend-directory (None: the binary's default)
    env: dict[str, str] = field(default_factory=dict)  # added to the process environment
    stub: Path | None = None  # pytriton: the python backend stub to copy beside the backend
    source: str = ""


def find_tritonserver() -> TritonInstall:
    tried = []
    explicit = os.environ.get("UNILCD_TRITONSERVER")
    if explicit:
        binary = Path(explicit)
        if binary.is_file():
            return _plain_install(binary, "UNILCD_TRITONSERVER")
        tried.append(f"UNILCD_TRITONSERVER={explicit} (no such file)")
    venv = Path(os.environ.get("UNILCD_TRITON_VENV") or DEFAULT_VENV)
    install = _pytriton_install(venv)
    if install is not None:
        return install
    tried.append(f"nvidia-pytriton in {venv} (not installed: `make test-triton` installs it)")
    on_path = shutil.which("tritonserver")
    if on_path:
        return _plain_install(Path(on_path), "PATH")
    tried.append("tritonserver on PATH (none)")
    raise TritonNotFound("no tritonserver found; tried " + "; ".join(tried))


def _plain_install(binary: Path, source: str) -> TritonInstall:
    for backends in (binary.parent.parent / "backends", Path("/opt/tritonserver/backends")):
        if backends.is_dir():
            return TritonInstall(binary, backends, source=source)
    return TritonInstall(binary, None, source=source)


def _pytriton_install(venv: Path) -> TritonInstall | None:
    for site in sorted(venv.glob("lib/python3.*/site-packages")):
        root = site / "pytriton" / "tritonserver"
        binary = root / "bin" / "tritonserver"
        version = site.parent.name.removeprefix("python")
        stub = root / "python_backend_stubs" / version / "triton_python_backend_stub"
        if binary.is_file() and stub.is_file():
            libs = site / "nvidia_pytriton.libs"
            ld = os.pathsep.join(filter(None, [str(libs), os.environ.get("LD_LIBRARY_PATH")]))
            path = os.pathsep.join([str(venv / "bin"), os.environ.get("PATH", "")])
            return TritonInstall(binary, root / "backends", {"LD_LIBRARY_PATH": ld, "PATH": path},
                                 stub, f"nvidia-pytriton in {venv}")
    return None


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


class TritonProcess:
    """``tritonserver`` on a model repository, on free 127.0.0.1 ports; ``grpc_address`` once
    ready. A context manager; its log is kept in ``log_path``."""

    def __init__(self, repo: str | Path, install: TritonInstall | None = None,
                 start_timeout_s: float = 120.0, extra_args: tuple[str, ...] = ()) -> None:
        self.install = install or find_tritonserver()
        self.work = Path(tempfile.mkdtemp(prefix="unilcd-triton-"))
        self.log_path = self.work / "tritonserver.log"
        backends = self._backends()
        self.grpc_port, self.http_port, self.metrics_port = free_port(), free_port(), free_port()
        cmd = [str(self.install.binary), f"--model-repository={Path(repo).resolve()}",
               "--grpc-address=127.0.0.1", f"--grpc-port={self.grpc_port}",
               "--http-address=127.0.0.1", f"--http-port={self.http_port}",
               "--metrics-address=127.0.0.1", f"--metrics-port={self.metrics_port}",
               "--exit-timeout-secs=5", *extra_args]
        if backends is not None:
            cmd.append(f"--backend-directory={backends}")
        env = {**os.environ, **self.install.env}
        self._log = open(self.log_path, "wb")  # noqa: SIM115 (closed in stop)
        self.proc = subprocess.Popen(cmd, stdout=self._log, stderr=subprocess.STDOUT, env=env,
                                     cwd=self.work, start_new_session=True)
        self.grpc_address = f"127.0.0.1:{self.grpc_port}"
        try:
            self._wait_ready(start_timeout_s)
        except BaseException:
            self.stop()
            raise

    def _backends(self) -> Path | None:
        if self.install.stub is None:
            return self.install.backends
        assert self.install.backends is not None
        backends = self.work / "backends"
        shutil.copytree(self.install.backends, backends)
        shutil.copy(self.install.stub, backends / "python" / self.install.stub.name)
        return backends

    def _wait_ready(self, timeout_s: float) -> None:
        import grpc

        from onboard.cloud.oip import open_inference_grpc_pb2 as pb
        from onboard.cloud.oip import open_inference_grpc_pb2_grpc as pb_grpc

        deadline = time.monotonic() + timeout_s
        with grpc.insecure_channel(self.grpc_address) as channel:
            stub = pb_grpc.GRPCInferenceServiceStub(channel)
            while time.monotonic() < deadline:
                if self.proc.poll() is not None:
                    raise RuntimeError(f"tritonserver exited with {self.proc.returncode}: "
                                       f"{self.log_tail()}")
                try:
                    if stub.ServerReady(pb.ServerReadyRequest(), timeout=1).ready:
                        return
                except grpc.RpcError:
                    pass
                time.sleep(0.2)
        raise RuntimeError(f"tritonserver not ready after {timeout_s:.0f} s: {self.log_tail()}")

    def log_tail(self, lines: int = 15) -> str:
        try:
            text = self.log_path.read_text(errors="replace")
        except OSError:
            return ""
        return " | ".join(text.strip().splitlines()[-lines:])

    def stop(self) -> None:
        if self.proc.poll() is None:
            self.proc.terminate()
            try:
                self.proc.wait(15)
            except subprocess.TimeoutExpired:
                self.proc.kill()
                self.proc.wait()
        self._log.close()

    def cleanup(self) -> None:
        self.stop()
        shutil.rmtree(self.work, ignore_errors=True)

    def __enter__(self) -> TritonProcess:
        return self

    def __exit__(self, *exc) -> None:
        self.cleanup()
