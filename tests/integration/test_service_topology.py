"""Several instances behind a zenoh router, back-pressure, worker crashes, timeouts, signals."""

from __future__ import annotations

import os
import signal
import time
from pathlib import Path

import msgpack
import pytest
import zenoh
from conftest import PY, Proc, Raw, Service, free_port, poll, zconf

from ik_client import IKClient, NoServiceError, ServiceTimeoutError

pytestmark = pytest.mark.integration

FAR = {"position": [3.0, 0.0, 0.5], "orientation": [1, 0, 0, 0]}
TARGET = {"position": [0.4, 0.1, 0.5], "orientation": [1, 0, 0, 0]}
TWO_LINK = (
    '<robot name="t"><link name="base"/><link name="l1"/><link name="tool"/>'
    '<joint name="j1" type="revolute"><parent link="base"/><child link="l1"/><axis xyz="0 0 1"/>'
    '<limit lower="-3" upper="3" effort="1" velocity="2"/></joint>'
    '<joint name="j2" type="revolute"><parent link="l1"/><child link="tool"/>'
    '<origin xyz="0.5 0 0"/>'
    '<axis xyz="0 0 1"/><limit lower="-3" upper="3" effort="1" velocity="2"/></joint></robot>'
)


def cpu_seconds(pid: int) -> float:
    """User + system CPU time of a process [s] (Linux /proc)."""
    fields = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()
    return (int(fields[11]) + int(fields[12])) / os.sysconf("SC_CLK_TCK")


def alive(z: zenoh.Session) -> set[str]:
    replies = z.liveliness().get("ik/v1/alive/service/*", timeout=1.0)
    return {str(r.ok.key_expr).rsplit("/", 1)[-1] for r in replies if r.ok is not None}


def test_two_instances_behind_a_router_give_one_answer_per_query(tmp_path: Path) -> None:
    router_ep = f"tcp/127.0.0.1:{free_port()}"
    router = Proc([PY, "-m", "ik_client.router", "--listen", router_ep], tmp_path / "router.log")
    services: list[Service] = []
    try:
        poll(lambda: router.proc.stdout is not None and router.proc.poll() is None, 5, "router")
        for name in ("a", "b"):
            services.append(
                Service(
                    tmp_path,
                    "--models",
                    "panda",
                    "--workers",
                    "1",
                    "--connect",
                    router_ep,
                    name=name,
                )
            )
        for s in services:
            s.ready()
        zids = {s.up["zid"] for s in services}
        with zenoh.open(zconf(router_ep, mode="client")) as z:
            raw = Raw(z)
            poll(lambda: alive(z) == zids, 15, "both services' liveliness tokens via the router")
            for i in range(20):
                replies = raw.replies(
                    "ik/v1/panda/svc/solve", {"v": 1, "request_id": i, "target": TARGET}
                )
                assert len(replies) == 1, f"query {i}: {len(replies)} answers"
                r = msgpack.unpackb(replies[0].ok.payload.to_bytes())
                assert r["request_id"] == i and r["error_code"] == 1
            # listing reaches both instances; the client library reports each model once
            listing = raw.replies("ik/v1/*/svc/info")
            assert sorted(
                msgpack.unpackb(x.ok.payload.to_bytes())["service"] for x in listing
            ) == sorted(zids)
            # an unknown model still gets a clear answer, and the client raises exactly one error
            assert raw.replies("ik/v1/nope/svc/solve", {"v": 1, "target": TARGET})
        with IKClient(router_ep, mode="client") as ik:
            assert [m.model for m in ik.models()] == ["panda"]
            answering = ik.describe("panda").service
            # stop the instance that answers: the other one takes over
            victim = next(s for s in services if s.up["zid"] == answering)
            assert victim.stop() == 0
            poll(lambda: len(ik.services(timeout=0.5)) == 1, 15, "the stopped instance to vanish")
            assert ik.describe("panda").service != answering
            assert ik.solve("panda", TARGET["position"], TARGET["orientation"]).success
    finally:
        for s in services:
            assert s.stop() == 0, s.text()[-2000:]
        router.stop()


def test_full_queue_answers_busy_and_never_drops(tmp_path: Path) -> None:
    svc = Service(tmp_path, "--models", "panda", "--workers", "1", "--queue-size", "1").ready()
    try:
        with zenoh.open(zconf(svc.endpoint)) as z:
            poll(lambda: alive(z), 10, "liveliness")
            slow = {"v": 1, "target": FAR, "timeout_ms": 600}
            handlers = [
                z.get(
                    "ik/v1/panda/svc/solve",
                    payload=msgpack.packb({**slow, "request_id": i}),
                    consolidation=zenoh.ConsolidationMode.NONE,
                    timeout=20,
                )
                for i in range(5)
            ]
            answers = []
            for i, h in enumerate(handlers):
                replies = list(h)
                assert len(replies) == 1, f"query {i} got {len(replies)} replies"
                answers.append(msgpack.unpackb(replies[0].ok.payload.to_bytes()))
        names = [a["error_name"] for a in answers]
        assert names.count("BUSY") >= 2, names
        assert {"TIMED_OUT", "NO_IK_SOLUTION"} & set(names), names
        busy = next(a for a in answers if a["error_name"] == "BUSY")
        assert busy["error_code"] == -1003 and "queue" in busy["message"]
    finally:
        assert svc.stop() == 0


def test_a_crashed_worker_is_replaced_with_its_registered_models(tmp_path: Path) -> None:
    svc = Service(tmp_path, "--models", "panda", "--workers", "1").ready()
    try:
        with zenoh.open(zconf(svc.endpoint)) as z:
            raw = Raw(z)
            poll(lambda: alive(z), 10, "liveliness")
            reg = raw.ask("ik/v1/tl/svc/register", {"v": 1, "urdf": TWO_LINK, "tip": "tool"})
            assert reg["error_code"] == 1
            pending = z.get(
                "ik/v1/panda/svc/solve",
                payload=msgpack.packb(
                    {
                        "v": 1,
                        "request_id": "x",
                        "target": FAR,
                        "timeout_ms": 8000,
                        "max_restarts": 10**6,
                    }
                ),
                consolidation=zenoh.ConsolidationMode.NONE,
                timeout=30,
            )
            (pid,) = svc.up["worker_pids"]
            start = cpu_seconds(pid)
            poll(lambda: cpu_seconds(pid) > start + 0.2, 10, "the worker to be solving")
            os.kill(pid, signal.SIGKILL)
            replies = list(pending)
            assert len(replies) == 1
            r = msgpack.unpackb(replies[0].ok.payload.to_bytes())
            assert r["error_name"] == "FAILURE" and "worker" in r["message"], r
            fk = raw.ask(
                "ik/v1/tl/svc/fk",
                {"v": 1, "joints": {"name": ["j1", "j2"], "position": [0.2, 0.4]}},
            )
            target = fk["pose"]
            ok = raw.ask(
                "ik/v1/tl/svc/solve", {"v": 1, "target": target, "timeout_ms": 50}, timeout=60
            )
            assert ok["error_code"] == 1, ok
            assert raw.ask("ik/v1/panda/svc/solve", {"v": 1, "target": TARGET})["error_code"] == 1
        assert "restarting it" in svc.text()
    finally:
        assert svc.stop() == 0


def test_client_tells_no_service_from_a_slow_service(tmp_path: Path) -> None:
    nobody = f"tcp/127.0.0.1:{free_port()}"
    with IKClient(nobody, timeout=1.0) as ik:
        t0 = time.monotonic()
        with pytest.raises(NoServiceError):
            ik.describe("panda")
        assert time.monotonic() - t0 < 3.0
    svc = Service(tmp_path, "--models", "panda", "--workers", "1").ready()
    try:
        with IKClient(svc.endpoint, timeout=0.3) as ik:
            with pytest.raises(NoServiceError, match="no service instance answers"):
                ik.request("ik/v1/panda/nosuch", {})  # no queryable matches this key
            # slow on purpose: an unreachable target with more restarts than 2 s can run spends
            # its whole budget, whatever the machine's speed
            slow = {"target": FAR, "timeout_ms": 2000, "max_restarts": 1_000_000}
            with pytest.raises(ServiceTimeoutError):
                ik.request("ik/v1/panda/svc/solve", slow, timeout=0.3)
    finally:
        assert svc.stop() == 0


def test_sigint_stops_the_service_cleanly(tmp_path: Path) -> None:
    svc = Service(tmp_path, "--models", "ur5", "--workers", "1").ready()
    svc.proc.send_signal(signal.SIGINT)
    assert svc.proc.wait(timeout=30) == 0
    assert "service stopped" in svc.text()
    svc.stop()
