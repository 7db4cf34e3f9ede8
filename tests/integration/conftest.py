"""Fixtures for the service integration tests: real ``ik-service`` processes on loopback.

Every process listens on a free 127.0.0.1 port with multicast scouting off; start-up waits poll
the service's stderr for its ``ready`` log line with a deadline (never a bare sleep). Every
:class:`Service` gets its own data directory under the test's tmp dir, and ``XDG_STATE_HOME``
points at a temporary directory for this test run and every process it starts, so no test ever
writes into the user's own state directory.
"""

from __future__ import annotations

import atexit
import json
import os
import shutil
import signal
import socket
import subprocess
import sys
import tempfile
import threading
import time
from collections.abc import Callable, Iterator
from pathlib import Path
from typing import Any

import msgpack
import pytest
import zenoh

ROOT = Path(__file__).resolve().parents[2]
PY = sys.executable

_STATE = tempfile.mkdtemp(prefix="ik-test-state-")
os.environ["XDG_STATE_HOME"] = _STATE  # the default data dir of any service a test starts
atexit.register(shutil.rmtree, _STATE, True)


def free_port() -> int:
    """A TCP port that is free on 127.0.0.1 right now."""
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


def poll(cond: Callable[[], Any], timeout: float, what: str, interval: float = 0.02) -> Any:
    """Return ``cond()`` once truthy; fail after ``timeout`` seconds."""
    deadline = time.monotonic() + timeout
    ev = threading.Event()
    while True:
        value = cond()
        if value:
            return value
        if time.monotonic() > deadline:
            raise AssertionError(f"timed out after {timeout} s waiting for {what}")
        ev.wait(interval)


class Proc:
    """A child process whose stderr goes to a file we can poll."""

    def __init__(self, args: list[str], log: Path, env: dict[str, str] | None = None) -> None:
        self.args = args
        self.log = log
        self._file = open(log, "wb")
        env = dict(os.environ, PYTHONUNBUFFERED="1", **(env or {}))
        self.proc = subprocess.Popen(
            args, cwd=ROOT, stdout=subprocess.PIPE, stderr=self._file, env=env
        )

    def text(self) -> str:
        return self.log.read_text(errors="replace")

    def records(self) -> list[dict[str, Any]]:
        out = []
        for line in self.text().splitlines():
            try:
                out.append(json.loads(line))
            except json.JSONDecodeError:
                continue
        return out

    def wait_for(self, needle: str, timeout: float) -> None:
        def seen() -> bool:
            if self.proc.poll() is not None:
                raise AssertionError(
                    f"{self.args} exited with {self.proc.returncode}:\n{self.text()}"
                )
            return needle in self.text()

        poll(seen, timeout, f"{needle!r} in the log of {self.args[:4]}")

    def stop(self, timeout: float = 30.0) -> int:
        if self.proc.poll() is None:
            self.proc.send_signal(signal.SIGTERM)
            try:
                self.proc.wait(timeout=timeout)
            except subprocess.TimeoutExpired:
                self.proc.kill()
                self.proc.wait(timeout=10)
        self._file.close()
        return int(self.proc.returncode)


class Service(Proc):
    """An ``ik-service`` subprocess with its own data dir ``tmp/<name>-data`` (unless ``args``
    name one, or ``--no-data-dir``)."""

    def __init__(
        self,
        tmp: Path,
        *args: str,
        listen: str | None = None,
        name: str = "svc",
        env: dict[str, str] | None = None,
    ) -> None:
        self.endpoint = listen or f"tcp/127.0.0.1:{free_port()}"
        self.data_dir: Path | None = None
        if "--data-dir" in args:
            self.data_dir = Path(args[args.index("--data-dir") + 1])
        elif "--no-data-dir" not in args:
            self.data_dir = tmp / f"{name}-data"
            args = ("--data-dir", str(self.data_dir), *args)
        log = tmp / f"{name}.log"
        n = 1
        while log.exists():  # a restarted service keeps the log of the one before
            n += 1
            log = tmp / f"{name}.{n}.log"
        super().__init__(
            [PY, "-m", "ik_service.wire.main", "--listen", self.endpoint, *args], log, env
        )

    def ready(self, timeout: float = 120.0) -> Service:
        self.wait_for('"msg": "ready"', timeout)
        return self

    @property
    def up(self) -> dict[str, Any]:
        return next(r for r in self.records() if r.get("msg") == "service up")


def zconf(connect: str, mode: str = "peer") -> zenoh.Config:
    conf = zenoh.Config()
    conf.insert_json5("mode", json.dumps(mode))
    conf.insert_json5("scouting/multicast/enabled", "false")
    conf.insert_json5("connect/endpoints", json.dumps([connect]))
    conf.insert_json5("listen/endpoints", "[]")
    return conf


class Raw:
    """Plain zenoh + msgpack access, to send anything (also bytes no client library would send)."""

    def __init__(self, session: zenoh.Session) -> None:
        self.z = session

    def replies(
        self, key: str, payload: Any = None, raw: bytes | None = None, timeout: float = 10.0
    ) -> list[Any]:
        data = raw if raw is not None else (b"" if payload is None else msgpack.packb(payload))
        return list(
            self.z.get(
                key, payload=data, consolidation=zenoh.ConsolidationMode.NONE, timeout=timeout
            )
        )

    def ask(
        self, key: str, payload: Any = None, raw: bytes | None = None, timeout: float = 10.0
    ) -> dict[str, Any]:
        replies = self.replies(key, payload, raw, timeout)
        assert len(replies) == 1, f"expected exactly one reply on {key}, got {len(replies)}"
        assert replies[0].ok is not None, (
            f"reply_err on {key}: {replies[0].err.payload.to_bytes()!r}"
        )
        out: dict[str, Any] = msgpack.unpackb(replies[0].ok.payload.to_bytes(), raw=False)
        return out


@pytest.fixture(scope="module")
def service(tmp_path_factory: pytest.TempPathFactory) -> Iterator[Service]:
    """One service shared by a test module: panda and ur5, 2 workers, small limits to test them."""
    tmp = tmp_path_factory.mktemp("service")
    svc = Service(
        tmp,
        "--models", "panda,ur5",
        "--workers", "2",
        "--max-batch", "300",
        "--max-models", "3",
        "--max-urdf-bytes", "20000",
        "--max-timeout-ms", "3000",
    )  # fmt: skip
    try:
        yield svc.ready()
    finally:
        rc = svc.stop()
    assert rc == 0, f"ik-service did not stop cleanly (rc {rc}):\n{svc.text()[-3000:]}"


@pytest.fixture(scope="module")
def zsession(service: Service) -> Iterator[zenoh.Session]:
    with zenoh.open(zconf(service.endpoint)) as z:
        poll(
            lambda: list(z.liveliness().get("ik/v1/alive/service/*", timeout=1.0)),
            10,
            "the service liveliness token",
        )
        yield z


@pytest.fixture(scope="module")
def raw(zsession: zenoh.Session) -> Raw:
    return Raw(zsession)
