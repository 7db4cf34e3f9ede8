"""A router that dies and comes back: service and clients reconnect by themselves."""

from __future__ import annotations

import signal
import threading
from pathlib import Path

import msgpack
import pytest
import zenoh
from conftest import PY, Proc, Raw, Service, free_port, poll, zconf

from ik_client.errors import UnknownSessionError
from ik_client.session import mid_limit_initial, open_session

pytestmark = pytest.mark.integration

TARGET = {"position": [0.4, 0.1, 0.5], "orientation": [1, 0, 0, 0]}


def start_router(ep: str, log: Path) -> Proc:
    router = Proc([PY, "-m", "ik_client.router", "--listen", ep], log)
    assert router.proc.stdout is not None
    if b"listening" not in router.proc.stdout.readline():  # printed once the session is open
        router.stop()
        raise AssertionError(f"the router did not start:\n{router.text()}")
    return router


def solves(raw: Raw) -> bool:
    try:
        replies = raw.replies("ik/v1/panda/svc/solve", {"v": 1, "target": TARGET}, timeout=2.0)
    except Exception:
        return False
    oks = [r for r in replies if r.ok is not None]
    return bool(oks) and msgpack.unpackb(oks[0].ok.payload.to_bytes())["error_code"] == 1


def test_service_and_clients_come_back_after_a_router_restart(tmp_path: Path) -> None:
    router_ep = f"tcp/127.0.0.1:{free_port()}"
    router = start_router(router_ep, tmp_path / "router1.log")
    svc = Service(tmp_path, "--models", "panda", "--workers", "1", "--connect", router_ep)
    try:
        svc.ready()
        with zenoh.open(zconf(router_ep, mode="client")) as z:
            raw = Raw(z)
            poll(lambda: solves(raw), 15, "a solve through the router")
            with open_session(z, "panda", rate_hz=200, stale_timeout=60, idle_timeout=600,
                              initial=mid_limit_initial(z, "panda")) as s:  # fmt: skip
                poll(lambda: s.last_ref is not None, 5, "references")
                router.proc.send_signal(signal.SIGKILL)
                router.proc.wait(5)
                router.stop()
                router = start_router(router_ep, tmp_path / "router2.log")
                poll(lambda: solves(raw), 30, "a solve after the router came back")

                # the service lost sight of the client's liveliness token: the session halted
                # and closed (a client it cannot see must not keep a robot moving); its final
                # status went out while the router was down, so ask for the session instead
                def closed(s=s) -> bool:
                    try:
                        s.update({"tau": 0.1})
                    except UnknownSessionError:
                        return True
                    return False

                poll(closed, 10, "the session to be closed")
            with open_session(
                z, "panda", rate_hz=200, initial=mid_limit_initial(z, "panda")
            ) as s:  # streams again
                pause = threading.Event()
                for _ in range(100):
                    s.send_target(s.pose)
                    if s.last_ref is not None and s.last_ref["state"] == "tracking":
                        break
                    pause.wait(0.01)
                assert s.last_ref is not None and s.last_ref["state"] == "tracking"
        assert svc.proc.poll() is None
    finally:
        assert svc.stop() == 0, svc.text()[-2000:]
        router.stop()
