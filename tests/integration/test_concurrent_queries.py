"""Concurrent FK, solve and session-open queries from 8 clients equal the same queries asked alone.

One real ``ik-service`` (panda and ur5, 2 workers, the in-process fast path and sessions on) on a
free loopback port. First every query is asked once, one at a time, from one zenoh session: that is
the reference. Then 8 clients, each a thread with its own zenoh session, fire the whole set several
times, each in its own order, in bursts of several queries in flight. Three kinds of query run
Pinocchio or the solver on the same models at the same time in the service, each kind on its own
zenoh callback thread: fk (``RobotModel.fk``), session open (its reply carries the FK of the
initial joints) and solve (the in-process first pass, or a worker).

What must hold, for every reply:

- it answers the query that was sent (its ``request_id``), exactly once;
- fk and session-open replies equal the reference bit for bit (floats compared as bytes), except a
  new session's id, token and keys;
- a solve reply equals the reference bit for bit except its timing (``solve_us``). The search is
  deterministic here: each solve starts near a configuration whose FK is the target and may make
  one attempt only (``max_restarts: 0``) of a fixed iteration budget, and the first attempt always
  runs to its end whatever the time budget, so neither load nor the path that answered (first
  pass or worker) changes it. The reference solves are also checked to solve, within limits, with
  their FK (computed here) on the target within the default tolerances.

The service runs twice: as shipped, and with ``--switch-interval 1e-5`` (the interpreter switches
threads every 10 us instead of 1 ms). As shipped, a shared ``pin.Data`` would go unseen: zenoh
runs each queryable's callbacks one at a time on a thread of its own, and a 1 ms switch interval
almost never preempts a callback between ``forwardKinematics`` and ``updateFramePlacement``. With
10 us switches it is preempted there many times per run, so a ``pin.Data`` shared between the fk
and session-open threads gives wrong poses that this test reports (checked by reintroducing one).
"""

from __future__ import annotations

import random
import threading
from collections.abc import Iterator
from pathlib import Path
from typing import Any, NamedTuple

import msgpack
import numpy as np
import pinocchio as pin
import pytest
import zenoh
from conftest import Raw, Service, poll, zconf

from ik_service.models import load_preset
from ik_service.solver.types import pose_to_lists

pytestmark = pytest.mark.integration

CLIENTS = 8
ROUNDS = {"shipped": 2, "preemptive": 4}  # times each client fires the whole set
BURST = 6  # queries in flight per client
TOL = 1e-5  # the default tolerances [m], [rad]
TIPS = {"panda": ("panda_hand_tcp", "panda_hand", "panda_link8"), "ur5": ("tool0", "ee_link")}
PER_ROUND = {"fk": 48, "solve": 24, "open": 16}

PREEMPTIVE = ("--switch-interval", "1e-5")
"""Flags of a service whose interpreter switches threads every 10 us (the lowest it accepts)."""

_VARIES = {"solve_us", "session", "token", "keys"}
"""Reply fields that differ between two answers to one query: a solve's timing, a new session's
id, token and keys."""


def _pose(pose: pin.SE3) -> dict[str, list[float]]:
    position, orientation = pose_to_lists(pose)
    return {"position": position, "orientation": orientation}


def _queries() -> list[tuple[str, dict[str, Any]]]:
    """(key, request) pairs: fk at random joints on every tip, session opens at some of them,
    and solves near some of them (request ids ``<kind>-<k>``)."""
    rng = np.random.default_rng(7)
    out: list[tuple[str, dict[str, Any]]] = []
    for name, tips in TIPS.items():
        robot = load_preset(name)
        for i in range(24):
            values = robot.random_values(rng)
            joints = {"name": robot.joint_names, "position": values.tolist()}
            tip = tips[i % len(tips)]
            out.append((f"ik/v1/{name}/svc/fk", {"v": 1, "joints": joints, "tip": tip}))
            if i % 3 == 1:
                opened = {"v": 1, "initial": joints, "tip": tip, "liveliness_grace": 10}
                out.append((f"ik/v1/{name}/svc/session/open", opened))
            if i % 2 == 0:
                seed = np.clip(values + rng.uniform(-0.08, 0.08, robot.n), robot.lower, robot.upper)
                solve = {
                    "v": 1,
                    "target": _pose(robot.fk(values, tip)),
                    "tip": tip,
                    "seed": {"name": robot.joint_names, "position": seed.tolist()},
                    "max_restarts": 0,
                    "max_iterations": 100,
                    "timeout_ms": 2000,
                    "rng_seed": i,
                }
                out.append((f"ik/v1/{name}/svc/solve", solve))
    return [
        (key, dict(req, request_id=f"{key.rsplit('/', 1)[1]}-{k}"))
        for k, (key, req) in enumerate(out)
    ]


def _ask(z: zenoh.Session, batch: list[tuple[str, dict[str, Any]]]) -> list[dict[str, Any]]:
    """Send every query of ``batch`` before reading any reply; one decoded reply per query.

    A session that a query opened is closed before this returns.
    """
    pending = [
        z.get(key, payload=msgpack.packb(req), consolidation=zenoh.ConsolidationMode.NONE,
              timeout=20.0)
        for key, req in batch
    ]  # fmt: skip
    out = []
    for (key, req), handler in zip(batch, pending, strict=True):
        replies = list(handler)
        assert len(replies) == 1, f"{len(replies)} replies to {req['request_id']} on {key}"
        assert replies[0].ok is not None, f"reply_err to {req['request_id']} on {key}"
        out.append(msgpack.unpackb(replies[0].ok.payload.to_bytes(), raw=False))
    for (key, _), reply in zip(batch, out, strict=True):
        if key.endswith("/session/open") and "session" in reply:
            close = {"v": 1, "session": reply["session"], "token": reply["token"]}
            closed = Raw(z).ask(key.replace("/open", "/close"), close, timeout=20.0)
            assert closed.get("error_name") == "SUCCESS", closed
    return out


def _same(a: Any, b: Any) -> bool:
    """Equal, with floats compared bit for bit (so ``0.0`` differs from ``-0.0``, NaN equals)."""
    if isinstance(a, float) and isinstance(b, float):
        return bool(np.float64(a).tobytes() == np.float64(b).tobytes())
    if isinstance(a, dict) and isinstance(b, dict):
        return a.keys() == b.keys() and all(_same(a[k], b[k]) for k in a)
    if isinstance(a, list) and isinstance(b, list):
        return len(a) == len(b) and all(_same(x, y) for x, y in zip(a, b, strict=True))
    return type(a) is type(b) and a == b


def _content(reply: dict[str, Any]) -> dict[str, Any]:
    """A reply without what may differ between two answers to one query."""
    return {k: v for k, v in reply.items() if k not in _VARIES}


def _wait_for_service(z: zenoh.Session) -> None:
    poll(
        lambda: list(z.liveliness().get("ik/v1/alive/service/*", timeout=1.0)),
        10,
        "the service liveliness token",
    )


class Run(NamedTuple):
    """The service under test and how many times each client fires the whole set at it."""

    service: Service
    rounds: int


@pytest.fixture(scope="module", params=["shipped", "preemptive"])
def run(request: pytest.FixtureRequest, tmp_path_factory: pytest.TempPathFactory) -> Iterator[Run]:
    tmp: Path = tmp_path_factory.mktemp(request.param)
    flags = PREEMPTIVE if request.param == "preemptive" else ()
    args = ("--models", "panda,ur5", "--workers", "2", "--max-timeout-ms", "3000", *flags)
    svc = Service(tmp, *args)
    try:
        yield Run(svc.ready(), ROUNDS[request.param])
    finally:
        rc = svc.stop()
    assert rc == 0, f"ik-service did not stop cleanly (rc {rc}):\n{svc.text()[-3000:]}"


@pytest.fixture(scope="module")
def reference(run: Run) -> tuple[list, dict[str, dict[str, Any]]]:
    """Every query and its answer when asked alone, one after the other."""
    queries = _queries()
    assert {k: sum(r["request_id"].startswith(k) for _, r in queries) for k in PER_ROUND} == (
        PER_ROUND
    )
    with zenoh.open(zconf(run.service.endpoint)) as z:
        _wait_for_service(z)
        answers = {req["request_id"]: _ask(z, [(key, req)])[0] for key, req in queries}
    return queries, answers


def test_reference_answers_are_right(reference):
    """Alone, every query succeeds; the solves solve, within limits, on the target."""
    queries, answers = reference
    robots = {name: load_preset(name) for name in TIPS}
    for key, req in queries:
        reply = answers[req["request_id"]]
        assert reply["error_name"] == "SUCCESS", reply
        if not key.endswith("/solve"):
            continue
        assert reply["status"] == "solved", reply
        robot = robots[key.split("/")[2]]
        values = np.array(reply["solution"]["position"])
        assert robot.within_limits(values)
        pose = robot.fk(values, req["tip"])
        target = req["target"]
        assert np.linalg.norm(pose.translation - target["position"]) <= TOL
        R_d = pin.Quaternion(np.array(target["orientation"])).toRotationMatrix()
        assert np.linalg.norm(pin.log3(R_d @ pose.rotation.T)) <= TOL


def test_eight_concurrent_clients_get_the_answers_given_alone(run: Run, reference):
    queries, answers = reference
    start = threading.Barrier(CLIENTS, timeout=60)
    got: list[list[tuple[str, dict[str, Any]]]] = [[] for _ in range(CLIENTS)]
    errors: list[BaseException] = []

    def client(k: int) -> None:
        try:
            order = [q for _ in range(run.rounds) for q in queries]
            random.Random(k).shuffle(order)
            with zenoh.open(zconf(run.service.endpoint)) as z:
                _wait_for_service(z)
                start.wait()
                for i in range(0, len(order), BURST):
                    batch = order[i : i + BURST]
                    replies = _ask(z, batch)
                    got[k].extend(
                        (req["request_id"], r) for (_, req), r in zip(batch, replies, strict=True)
                    )
        except BaseException as exc:  # reported by the test thread
            errors.append(exc)
            start.abort()

    threads = [threading.Thread(target=client, args=(k,), daemon=True) for k in range(CLIENTS)]
    for t in threads:
        t.start()
    for t in threads:
        t.join(timeout=240)
    assert not any(t.is_alive() for t in threads), "a client did not finish in 240 s"
    assert not errors, errors[0]
    kinds = dict.fromkeys(PER_ROUND, 0)
    wrong = []
    for k, replies in enumerate(got):
        assert len(replies) == run.rounds * len(queries), f"client {k}"
        for rid, reply in replies:
            assert reply.get("request_id") == rid
            kinds[rid.split("-")[0]] += 1
            if not _same(_content(reply), _content(answers[rid])):
                wrong.append((k, rid, reply))
    assert not wrong, (
        f"{len(wrong)} of {sum(kinds.values())} replies differ from the answers given alone; "
        f"first: client {wrong[0][0]}, {wrong[0][2]} instead of {answers[wrong[0][1]]}"
    )
    assert kinds == {kind: CLIENTS * run.rounds * n for kind, n in PER_ROUND.items()}
