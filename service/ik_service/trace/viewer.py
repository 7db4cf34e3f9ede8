"""The hosted web viewer: the rerun CLI as a child process, supervised by the tracer.

``--rerun-serve`` needs a gRPC proxy that the trace is streamed to and a web viewer that reads
from it. The SDK's own web-viewer server binds every interface; the ``rerun`` CLI shipped with
the SDK binds where it is told, so the tracer starts it on 127.0.0.1 (:meth:`ViewerProcess.start`),
streams to its proxy URL (:attr:`ViewerProcess.grpc_url`) and stops it on close
(:meth:`ViewerProcess.stop`).
"""

from __future__ import annotations

import socket
import subprocess
import time
from pathlib import Path

HOST = "127.0.0.1"
"""The only interface the viewer process listens on."""


def rerun_executable() -> Path:
    """Return the ``rerun`` CLI that ships with the installed rerun-sdk.

    Raises:
        RuntimeError: if it is missing.

    """
    import rerun_cli

    exe = Path(rerun_cli.__file__).with_name("rerun")
    if not exe.is_file():
        raise RuntimeError(f"the rerun CLI is not installed at {exe} (it ships with rerun-sdk)")
    return exe


def _check_free(port: int) -> None:
    with socket.socket() as probe:
        try:
            probe.bind((HOST, port))
        except OSError as exc:
            raise RuntimeError(
                f"cannot serve the web viewer: port {port} on {HOST} is not free ({exc}); "
                "choose free ports with --rerun-grpc-port and --rerun-web-port"
            ) from exc


class ViewerProcess:
    """A gRPC proxy plus web viewer on 127.0.0.1 (``rerun --serve-web``).

    Args:
        grpc_port: port of the gRPC proxy that recordings stream to.
        web_port: port of the web viewer (HTTP).

    """

    def __init__(self, grpc_port: int, web_port: int) -> None:
        self.grpc_port = grpc_port
        self.web_port = web_port
        self._proc: subprocess.Popen[bytes] | None = None

    @property
    def grpc_url(self) -> str:
        """URL a ``GrpcSink`` streams to."""
        return f"rerun+http://{HOST}:{self.grpc_port}/proxy"

    @property
    def web_url(self) -> str:
        """URL to open in a browser: the web viewer, connected to the proxy."""
        return f"http://{HOST}:{self.web_port}/?url={self.grpc_url}"

    @property
    def running(self) -> bool:
        """True while the child process runs."""
        return self._proc is not None and self._proc.poll() is None

    def start(self, timeout_s: float = 20.0) -> ViewerProcess:
        """Start the process and wait until its gRPC port accepts connections.

        Raises:
            RuntimeError: if the CLI is missing, a port is taken, the process exits, or it does
                not listen within ``timeout_s`` [s].

        """
        if self._proc is not None:
            return self
        exe = rerun_executable()
        for port in (self.grpc_port, self.web_port):
            _check_free(port)
        cmd = [str(exe), "--serve-web", "--bind", HOST, "--port", str(self.grpc_port),
               "--web-viewer-port", str(self.web_port), "--hide-welcome-screen"]  # fmt: skip
        proc = subprocess.Popen(cmd, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
        deadline = time.monotonic() + timeout_s
        while time.monotonic() < deadline:
            if proc.poll() is not None:
                raise RuntimeError(
                    f"the rerun web viewer exited with code {proc.returncode}; are ports "
                    f"{self.grpc_port} and {self.web_port} free?"
                )
            try:
                with socket.create_connection((HOST, self.grpc_port), timeout=0.2):
                    self._proc = proc
                    return self
            except OSError:
                time.sleep(0.05)
        _end(proc)
        raise RuntimeError(
            f"the rerun web viewer did not listen on {HOST}:{self.grpc_port} in {timeout_s} s"
        )

    def stop(self, timeout_s: float = 5.0) -> None:
        """Terminate the process (kill it after ``timeout_s`` [s]); idempotent."""
        proc, self._proc = self._proc, None
        if proc is not None:
            _end(proc, timeout_s)


def _end(proc: subprocess.Popen[bytes], timeout_s: float = 5.0) -> None:
    proc.terminate()
    try:
        proc.wait(timeout=timeout_s)
    except subprocess.TimeoutExpired:
        proc.kill()
        proc.wait(timeout=timeout_s)
