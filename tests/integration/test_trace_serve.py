"""--rerun-serve: the gRPC proxy and web viewer run on 127.0.0.1 only, and stop with the tracer."""

from __future__ import annotations

import socket
import subprocess
import urllib.request

import pytest
from conftest import free_port

from ik_service.trace import TraceConfig
from ik_service.trace.tracer import Tracer

pytestmark = pytest.mark.integration


def listeners(port: int) -> list[str]:
    out = subprocess.run(["ss", "-ltnH"], capture_output=True, text=True, timeout=10).stdout
    return [line.split()[3] for line in out.splitlines() if line.split()[3].endswith(f":{port}")]


def test_serve_binds_loopback_and_stops_with_the_tracer() -> None:
    grpc_port, web_port = free_port(), free_port()
    tracer = Tracer(TraceConfig(serve=True, serve_grpc_port=grpc_port, serve_web_port=web_port))
    tracer.start()
    try:
        assert tracer.web_url == (
            f"http://127.0.0.1:{web_port}/?url=rerun+http://127.0.0.1:{grpc_port}/proxy"
        )
        with urllib.request.urlopen(f"http://127.0.0.1:{web_port}/", timeout=10) as reply:
            assert reply.status == 200
            assert b"<html" in reply.read(4096).lower()
        assert listeners(grpc_port) == [f"127.0.0.1:{grpc_port}"]
        assert listeners(web_port) == [f"127.0.0.1:{web_port}"]
    finally:
        tracer.close()
    assert listeners(grpc_port) == [] and listeners(web_port) == []


def test_serve_on_a_taken_port_fails_clearly() -> None:
    with socket.socket() as busy:
        busy.bind(("127.0.0.1", 0))
        busy.listen()
        port = busy.getsockname()[1]
        tracer = Tracer(TraceConfig(serve=True, serve_grpc_port=port, serve_web_port=free_port()))
        with pytest.raises(RuntimeError, match="free"):
            tracer.start()
