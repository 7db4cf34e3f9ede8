"""The worker pool under pressure: work limits, deadlines, fairness, cancellation, watchdog.

Real ``ik-service`` processes with two workers on loopback. Slow work is made slow on purpose, not
hoped for: an unreachable target (3 m away from panda) always spends its whole ``timeout_ms``, so
a search of 1500 ms holds a worker for 1.5 s on any machine. The assertions are about order and
outcome (a reply arrives while another is still pending; a target was or was not started), never
about how fast the machine is.
"""

from __future__ import annotations

import os
import signal
import subprocess
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import ik_contract
import msgpack
import pytest
import zenoh
from conftest import PY, ROOT, Raw, Service, poll, zconf

pytestmark = pytest.mark.integration

FAR = {"position": [3.0, 0.0, 0.5], "orientation": [1, 0, 0, 0]}
HOME = [0.0, -0.3, 0.0, -2.0, 0.0, 1.8, 0.8]
PANDA = [f"panda_joint{i}" for i in range(1, 8)]
SOLVE = "ik/v1/panda/svc/solve"
WATCHDOG_MARGIN_MS = 1000
DEADLINE_MARGIN_MS = 500


def cpu_seconds(pid: int) -> float:
    """User + system CPU time of a process [s] (Linux /proc)."""
    fields = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()
    return (int(fields[11]) + int(fields[12])) / os.sysconf("SC_CLK_TCK")


def running(pid: int) -> bool:
    """True while the process exists and is not a zombie."""
    try:
        state = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()[0]
    except FileNotFoundError:
        return False
    return state != "Z"


def decode(reply: Any) -> dict[str, Any]:
    assert reply.ok is not None, f"reply_err: {reply.err.payload.to_bytes()!r}"
    out: dict[str, Any] = msgpack.unpackb(reply.ok.payload.to_bytes(), raw=False)
    return out


def send(z: zenoh.Session, body: dict[str, Any], timeout: float = 60.0) -> Any:
    """Send a solve query without waiting (a plain zenoh client: no source_info, no token)."""
    return z.get(
        SOLVE,
        payload=msgpack.packb({"v": 1, **body}),
        consolidation=zenoh.ConsolidationMode.NONE,
        timeout=timeout,
    )


def one(handler: Any) -> dict[str, Any]:
    """The one reply of a query (fails on none or several)."""
    replies = list(handler)
    assert len(replies) == 1, f"expected exactly one reply, got {len(replies)}"
    return decode(replies[0])


def long_search(ms: float, **extra: Any) -> dict[str, Any]:
    """Slow on purpose: more restarts than ``ms`` can run, so it spends its whole budget."""
    return {"target": FAR, "timeout_ms": ms, "max_restarts": 500_000, **extra}


@pytest.fixture(scope="module")
def svc(tmp_path_factory: pytest.TempPathFactory) -> Iterator[Service]:
    tmp = tmp_path_factory.mktemp("pool")
    s = Service(
        tmp,
        "--models", "panda",
        "--workers", "2",
        "--max-restarts", "500000",
        "--watchdog-margin-ms", str(WATCHDOG_MARGIN_MS),
        "--deadline-margin-ms", str(DEADLINE_MARGIN_MS),
    )  # fmt: skip
    try:
        yield s.ready()
    finally:
        rc = s.stop()
    assert rc == 0, f"ik-service did not stop cleanly (rc {rc}):\n{s.text()[-3000:]}"


@pytest.fixture(scope="module")
def z(svc: Service) -> Iterator[zenoh.Session]:
    with zenoh.open(zconf(svc.endpoint)) as session:
        poll(
            lambda: list(session.liveliness().get("ik/v1/alive/service/*", timeout=1.0)),
            10,
            "the service liveliness token",
        )
        yield session


def worker_pids(svc: Service) -> list[int]:
    """The current worker pids: from ``service up``, updated by every ``worker restarted``."""
    pids = list(svc.up["worker_pids"])
    for r in svc.records():
        if r.get("msg") == "worker restarted":
            pids = list(r["worker_pids"])
    return pids


def easy_target(raw: Raw) -> dict[str, Any]:
    r = raw.ask("ik/v1/panda/svc/fk", {"v": 1, "joints": {"name": PANDA, "position": HOME}})
    assert r["error_code"] == 1, r
    pose: dict[str, Any] = r["pose"]
    return pose


def idle(z: zenoh.Session) -> None:
    """Wait until earlier work is done: two searches of two requests, both answered."""
    a, b = send(z, long_search(50)), send(z, long_search(50))
    assert one(a)["error_name"] == one(b)["error_name"] == "TIMED_OUT"


def two_workers_serve(z: zenoh.Session) -> bool:
    """Two searches of 1 s, each started within the deadline margin: two workers took them."""
    replies = [one(h) for h in [send(z, long_search(1000)), send(z, long_search(1000))]]
    assert [r["error_name"] for r in replies] == ["TIMED_OUT"] * 2
    return all("solution" in r for r in replies)  # else one waited for the other


# -- work limits ------------------------------------------------------------------------------


def test_work_over_the_limit_is_refused_before_it_is_queued(z: zenoh.Session) -> None:
    raw = Raw(z)
    big = raw.ask(SOLVE, {"v": 1, "request_id": 1, "targets": [FAR] * 50, "timeout_ms": 1500})
    ik_contract.validator("error_reply")(big)
    assert big["error_name"] == "TOO_LARGE" and big["request_id"] == 1
    # names the limit, and how to split: 60 000 ms / 1500 ms = 40 targets per request
    assert "max_work_ms" in big["message"] and "at most 40 targets" in big["message"], big
    restarts = raw.ask(SOLVE, {"v": 1, "target": FAR, "max_restarts": 500_001})
    assert restarts["error_name"] == "INVALID_OPTIONS" and "500000" in restarts["message"]
    short = raw.ask(SOLVE, {"v": 1, "target": FAR, "timeout_ms": 50, "deadline_ms": 10})
    assert short["error_name"] == "INVALID_OPTIONS" and "deadline_ms" in short["message"]
    # the largest batch at the default budget is within the limits and is solved
    target = easy_target(raw)
    many = raw.ask(SOLVE, {"v": 1, "targets": [target] * 10_000}, timeout=120)
    assert many["error_name"] == "SUCCESS" and len(many["results"]) == 10_000
    assert many["solved"] == 10_000, many["message"]


# -- fairness and deadlines -------------------------------------------------------------------


def test_a_long_batch_does_not_starve_another_clients_solves(svc: Service) -> None:
    # The batch of the attack: 32 unreachable targets of 1500 ms each with a huge max_restarts,
    # 48 s of solver time, from a client that says who it is (source_info, liveliness token) as
    # IKClient does. Another client's solves (distance mode: always a worker, never the fast
    # path) must be answered while it runs. Then the batch's client withdraws its token: the
    # batch stops and is answered with what it finished.
    with zenoh.open(zconf(svc.endpoint)) as za, zenoh.open(zconf(svc.endpoint)) as zb:
        poll(lambda: list(zb.liveliness().get("ik/v1/alive/service/*", timeout=1.0)), 10, "up")
        idle(zb)
        target = easy_target(Raw(zb))
        token = za.liveliness().declare_token(f"ik/v1/alive/client/{za.zid()}")
        querier = za.declare_querier(SOLVE, timeout=120)
        attack = {"targets": [FAR] * 32, "timeout_ms": 1500, "max_restarts": 500_000}
        batch = querier.get(
            payload=msgpack.packb({"v": 1, "request_id": "batch", **attack}),
            source_info=zenoh.SourceInfo(querier.id, 1),
        )
        for i in range(6):
            r = Raw(zb).ask(
                SOLVE,
                {"v": 1, "request_id": i, "target": target, "mode": "distance", "timeout_ms": 20},
            )
            assert r["request_id"] == i and r["error_name"] == "SUCCESS", r
            assert batch.try_recv() is None, f"solve {i} was answered only after the batch"
        token.undeclare()
        b = one(batch)
        querier.undeclare()
    ik_contract.validator("solve_reply")(b)
    assert b["request_id"] == "batch" and b["error_name"] == "SUCCESS" and len(b["results"]) == 32
    started = [x for x in b["results"] if "solution" in x]
    cancelled = [x for x in b["results"] if "solution" not in x]
    assert len(started) >= 1 and len(cancelled) >= 20, (len(started), len(cancelled))
    assert all(x["error_name"] == "TIMED_OUT" and x["status"] == "timed_out" for x in started)
    assert all(
        x["error_name"] == "TIMED_OUT" and x["message"].startswith("cancelled") for x in cancelled
    )
    assert f"{len(cancelled)} of 32 targets not started" in b["message"]


def test_a_batch_stops_starting_targets_at_its_deadline(z: zenoh.Session) -> None:
    idle(z)
    attack = {"targets": [FAR] * 32, "timeout_ms": 1500, "max_restarts": 500_000}
    b = one(send(z, {"request_id": "b", **attack, "deadline_ms": 4000}))
    ik_contract.validator("solve_reply")(b)
    assert b["error_name"] == "SUCCESS" and len(b["results"]) == 32
    started = [x for x in b["results"] if "solution" in x]
    dropped = [x for x in b["results"] if "solution" not in x]
    # one worker at a time (long jobs of one client), 1.5 s each, and a last one with the time
    # left before 4 s: at most 3 ran
    assert 1 <= len(started) <= 3 and len(dropped) == 32 - len(started), len(started)
    assert all(x["status"] == "timed_out" and x["residual"]["position"] > 1 for x in started)
    assert all(
        x["error_name"] == "TIMED_OUT" and x["message"].startswith("not started") for x in dropped
    )
    assert f"{len(dropped)} of 32 targets not started" in b["message"]


def test_a_solve_that_cannot_start_before_its_deadline_is_answered_at_once(
    z: zenoh.Session,
) -> None:
    idle(z)
    # two requests of a plain client are two queues: they hold both workers for 3 s
    holders = [send(z, long_search(3000, request_id=f"hold-{i}")) for i in range(2)]
    # waits for a worker; its deadline is 100 ms + the margin, long before one is free
    late = send(z, long_search(100, request_id="late"))
    r = one(late)
    assert all(h.try_recv() is None for h in holders), "answered only after a worker was free"
    ik_contract.validator("solve_reply")(r)
    assert r["request_id"] == "late" and r["error_name"] == "TIMED_OUT"
    assert r["message"].startswith("not started") and "solution" not in r, r
    for h in holders:
        assert one(h)["error_name"] == "TIMED_OUT"


CLIENT_SCRIPT = """
import sys
from ik_client import IKClient
ik = IKClient(sys.argv[1]).open()
print("open", flush=True)
body = {"targets": [{"position": [3.0, 0.0, 0.5], "orientation": [1, 0, 0, 0]}] * 32,
        "timeout_ms": 1500, "max_restarts": 500000}
ik.request_raw("ik/v1/panda/svc/solve", body, timeout=120)
"""


def test_the_waiting_work_of_a_client_that_is_gone_is_cancelled(
    svc: Service, z: zenoh.Session
) -> None:
    idle(z)
    pids = worker_pids(svc)
    before = sum(cpu_seconds(p) for p in pids)
    client = subprocess.Popen(
        [PY, "-c", CLIENT_SCRIPT, svc.endpoint], cwd=ROOT, stdout=subprocess.PIPE, text=True
    )
    try:
        assert client.stdout is not None and client.stdout.readline().strip() == "open"
        poll(lambda: sum(cpu_seconds(p) for p in pids) > before + 0.1, 20, "the batch to run")
        client.kill()  # its zenoh session and liveliness token go with it
        client.wait(timeout=10)
    finally:
        if client.poll() is None:
            client.kill()
    gone = poll(
        lambda: [r for r in svc.records() if r.get("msg", "").startswith("client gone")],
        10,
        "the service to cancel the work of the client that is gone",
    )
    # one or two of the 32 targets had started (a worker each, at most 1.5 s), the rest never will
    assert gone[-1]["targets"] >= 28, gone[-1]
    # both workers are free again once the target that was running has ended (<= 1.5 s)
    poll(lambda: two_workers_serve(z), 10, "both workers to be free")


# -- watchdog ---------------------------------------------------------------------------------


@pytest.mark.parametrize("sig", [signal.SIGSTOP, signal.SIGKILL], ids=["stopped", "killed"])
def test_a_stopped_or_killed_worker_is_replaced_and_its_query_answered(
    svc: Service, z: zenoh.Session, sig: signal.Signals
) -> None:
    idle(z)
    pids = worker_pids(svc)
    assert len(pids) == 2
    base = {p: cpu_seconds(p) for p in pids}
    restarts = sum(1 for r in svc.records() if r.get("msg") == "worker restarted")
    pending = send(z, long_search(2000, request_id="victim"))
    victim = poll(
        lambda: next((p for p in pids if cpu_seconds(p) > base[p] + 0.05), None),
        10,
        "a worker to be searching",
    )
    os.kill(victim, sig)
    try:
        r = one(pending)  # exactly one reply, and it says what happened
        ik_contract.validator("solve_reply")(r)
        assert r["request_id"] == "victim" and r["error_name"] == "FAILURE", r
        if sig == signal.SIGSTOP:
            assert "stopped responding" in r["message"] and "replaced" in r["message"], r
        else:
            assert "died" in r["message"], r
        record = poll(
            lambda: [x for x in svc.records() if x.get("msg") == "worker restarted"][restarts:],
            60,
            "the replacement worker",
        )[0]
    finally:
        if sig == signal.SIGSTOP and running(victim):
            os.kill(victim, signal.SIGCONT)
    assert record["old_pid"] == victim and record["pid"] != victim
    assert len(record["worker_pids"]) == 2 and victim not in record["worker_pids"]
    assert running(record["pid"])
    poll(lambda: not running(victim), 10, "the old worker to be gone")
    # full strength again: two long searches run side by side, an easy solve goes through
    assert two_workers_serve(z)
    target = easy_target(Raw(z))
    ok = Raw(z).ask(SOLVE, {"v": 1, "target": target, "mode": "distance", "timeout_ms": 20})
    assert ok["error_name"] == "SUCCESS"
