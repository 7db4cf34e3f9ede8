"""Stopping and tracing without a viewer: real ``ik-service`` and ``ik trace`` processes.

No Rerun viewer runs in these tests: ``--rerun-connect`` and ``ik trace --viewer`` point at a
free port (nothing listens) or at a TCP listener that accepts connections and never answers (a
viewer that hangs or went away). SIGTERM must stop the service promptly with exit code 0 and no
traceback; the client must say at once that no viewer is there.
"""

from __future__ import annotations

import socket
import subprocess
import threading
import time
from collections.abc import Iterator

import pytest
from conftest import PY, ROOT, Service, free_port

pytestmark = pytest.mark.integration

STOP_BOUND_S = 3.0
"""The service stops within 2 s by construction (the trace sinks get 1 s); slack for load."""


@pytest.fixture()
def mute_listener() -> Iterator[int]:
    """A port where something accepts TCP connections and never says a word."""
    srv = socket.socket()
    srv.bind(("127.0.0.1", 0))
    srv.listen(16)
    srv.settimeout(0.2)
    conns: list[socket.socket] = []
    done = threading.Event()

    def accept() -> None:
        while not done.is_set():
            try:
                conns.append(srv.accept()[0])
            except OSError:
                continue

    thread = threading.Thread(target=accept, daemon=True)
    thread.start()
    try:
        yield int(srv.getsockname()[1])
    finally:
        done.set()
        thread.join(2)
        for c in conns:
            c.close()
        srv.close()


def stop_and_time(svc: Service) -> tuple[float, int]:
    t0 = time.monotonic()
    rc = svc.stop(timeout=30)
    return time.monotonic() - t0, rc


def test_sigterm_with_no_viewer_listening_stops_at_once(tmp_path):
    url = f"rerun+http://127.0.0.1:{free_port()}/proxy"
    svc = Service(tmp_path, "--models", "panda", "--workers", "1", "--no-data-dir",
                  "--rerun-connect", url).ready()  # fmt: skip
    warning = next(r for r in svc.records() if "no Rerun viewer" in r.get("msg", ""))
    assert warning["level"] == "warning" and url in warning["msg"]
    assert "tracing is off" in warning["msg"] and "--rerun-save" in warning["msg"]
    elapsed, rc = stop_and_time(svc)
    print(f"stopped in {elapsed:.2f} s")
    assert rc == 0 and "Traceback" not in svc.text()
    assert elapsed < STOP_BOUND_S


def test_sigterm_with_a_viewer_that_never_answers_stops_and_keeps_the_file(tmp_path, mute_listener):
    url = f"rerun+http://127.0.0.1:{mute_listener}/proxy"
    out = tmp_path / "rrd"
    svc = Service(tmp_path, "--models", "panda", "--workers", "1", "--no-data-dir",
                  "--rerun-connect", url, "--rerun-save", str(out)).ready()  # fmt: skip
    assert not any("no Rerun viewer" in r.get("msg", "") for r in svc.records())
    elapsed, rc = stop_and_time(svc)
    print(f"stopped in {elapsed:.2f} s")
    assert rc == 0 and "Traceback" not in svc.text()
    assert elapsed < STOP_BOUND_S
    assert list(out.glob("*.rrd"))  # the run file was written (its footer may be missing)


def test_ik_trace_with_no_viewer_says_so_and_exits(tmp_path):
    url = f"rerun+http://127.0.0.1:{free_port()}/proxy"
    t0 = time.monotonic()
    run = subprocess.run(
        [PY, "-m", "ik_client.cli", "trace", "panda", "*", "--viewer", url,
         "--connect", f"tcp/127.0.0.1:{free_port()}"],
        capture_output=True, text=True, timeout=60, cwd=ROOT,
    )  # fmt: skip
    print(f"ik trace answered in {time.monotonic() - t0:.2f} s")
    assert run.returncode == 3
    assert "no Rerun viewer at " + url in run.stderr and "--save FILE" in run.stderr
    assert "Traceback" not in run.stderr and run.stdout == ""
