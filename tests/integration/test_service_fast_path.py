"""The in-process fast path of single solves, against the worker path, over real zenoh.

Two real ``ik-service`` subprocesses with one worker each: one with the fast path (the default),
one with ``--no-fast-path``. Which path answered is told apart by behaviour, not by timing: with
the only worker kept busy by a long search, an easy solve that is answered before that search
ends cannot have gone through the worker queue.
"""

from __future__ import annotations

import os
import threading
import time
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import msgpack
import numpy as np
import pinocchio as pin
import pytest
import zenoh
from conftest import Raw, Service, free_port, poll, zconf

from ik_service.models import Registry
from ik_service.solver.types import make_pose
from ik_service.wire.config import ServiceConfig
from ik_service.wire.service import Hooks, IKService
from ik_service.wire.solves import FAST_RESTARTS, SolveTrace

pytestmark = pytest.mark.integration

FAR = {"position": [3.0, 0.0, 0.5], "orientation": [1, 0, 0, 0]}
TWO_LINK = (
    '<robot name="t"><link name="base"/><link name="l1"/><link name="tool"/>'
    '<joint name="j1" type="revolute"><parent link="base"/><child link="l1"/><axis xyz="0 0 1"/>'
    '<limit lower="-3" upper="3" effort="1" velocity="2"/></joint>'
    '<joint name="j2" type="revolute"><parent link="l1"/><child link="tool"/>'
    '<origin xyz="0.5 0 0"/>'
    '<axis xyz="0 0 1"/><limit lower="-3" upper="3" effort="1" velocity="2"/></joint></robot>'
)
TOL = 1e-5  # the default tolerances [m], [rad]


def _start(tmp: Path, name: str, *args: str) -> Service:
    return Service(tmp, "--models", "panda", "--workers", "1", *args, name=name).ready()


@pytest.fixture(scope="module")
def procs(tmp_path_factory: pytest.TempPathFactory) -> Iterator[dict[str, Service]]:
    tmp = tmp_path_factory.mktemp("fast")
    procs = {"fast": _start(tmp, "fast"), "workers": _start(tmp, "workers", "--no-fast-path")}
    try:
        yield procs
    finally:
        for name, p in procs.items():
            assert p.stop() == 0, f"{name} did not stop cleanly:\n{p.text()[-3000:]}"


@pytest.fixture(scope="module")
def services(procs: dict[str, Service]) -> Iterator[dict[str, Raw]]:
    sessions = {k: zenoh.open(zconf(p.endpoint)) for k, p in procs.items()}
    try:
        for z in sessions.values():
            poll(
                lambda z=z: list(z.liveliness().get("ik/v1/alive/service/*", timeout=1.0)),
                10,
                "the service liveliness token",
            )
        yield {k: Raw(z) for k, z in sessions.items()}
    finally:
        for z in sessions.values():
            z.close()


def cpu_seconds(pid: int) -> float:
    """User + system CPU time of a process [s] (Linux /proc)."""
    fields = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()
    return (int(fields[11]) + int(fields[12])) / os.sysconf("SC_CLK_TCK")


def _pose_error(robot: Any, values: list[float], target: dict[str, Any]) -> tuple[float, float]:
    want = make_pose(target["position"], target["orientation"])
    got = robot.fk(np.asarray(values))
    return (
        float(np.linalg.norm(want.translation - got.translation)),
        float(np.linalg.norm(pin.log3(want.rotation @ got.rotation.T))),
    )


def _random_targets(robot: Any, n: int, seed: int) -> list[dict[str, Any]]:
    rng = np.random.default_rng(seed)
    out = []
    for _ in range(n):
        pose = robot.fk(robot.random_values(rng))
        quat = pin.Quaternion(pose.rotation).coeffs()
        out.append({"position": pose.translation.tolist(), "orientation": quat.tolist()})
    return out


def _slow_query(raw: Raw, ms: int) -> Any:
    """Occupy the only worker: a far target with unbounded restarts and ``ms`` of budget."""
    return raw.z.get(
        "ik/v1/panda/svc/solve",
        payload=msgpack.packb(
            {"v": 1, "request_id": "slow", "target": FAR, "timeout_ms": ms, "max_restarts": 10**6}
        ),
        consolidation=zenoh.ConsolidationMode.NONE,
        timeout=30,
    )


def test_fast_path_and_workers_give_equally_valid_answers(services: dict[str, Raw]) -> None:
    robot = Registry.with_presets(["panda"]).get("panda")
    targets = _random_targets(robot, 40, seed=5)
    solved = {}
    for name, raw in services.items():
        ok = 0
        for i, t in enumerate(targets):
            r = raw.ask("ik/v1/panda/svc/solve", {"v": 1, "request_id": i, "target": t})
            assert r["request_id"] == i and r["solution"]["name"] == robot.joint_names
            values = r["solution"]["position"]
            assert robot.within_limits(np.asarray(values)), (name, i, values)
            pe, re = _pose_error(robot, values, t)
            # the residuals reported are the real ones, whichever process solved
            assert abs(pe - r["residual"]["position"]) < 1e-9, (name, i)
            assert abs(re - r["residual"]["rotation"]) < 1e-9, (name, i)
            if r["status"] == "solved":
                assert pe <= TOL and re <= TOL, (name, i, pe, re)
                ok += 1
            else:
                assert r["error_name"] in ("NO_IK_SOLUTION", "TIMED_OUT"), r
        solved[name] = ok
    assert solved["fast"] >= 38 and solved["workers"] >= 38, solved


def test_unreachable_target_still_gets_the_full_search(services: dict[str, Raw]) -> None:
    raw = services["fast"]
    # past the first pass's seed and 6 neighbours: the workers run the random restarts
    r = raw.ask(
        "ik/v1/panda/svc/solve", {"v": 1, "target": FAR, "max_restarts": 50, "timeout_ms": 2000}
    )
    assert r["error_name"] == "NO_IK_SOLUTION" and r["status"] == "no_solution"
    assert r["restarts"] == 50 > FAST_RESTARTS
    assert r["residual"]["position"] > 1.0 and len(r["solution"]["position"]) == 7
    # the default search spends the whole budget
    t = raw.ask("ik/v1/panda/svc/solve", {"v": 1, "target": FAR, "timeout_ms": 30})
    assert t["error_name"] == "TIMED_OUT" and t["restarts"] > FAST_RESTARTS
    assert t["residual"]["position"] > 1.0 and len(t["solution"]["position"]) == 7
    # a search no longer than the first pass is the first pass; the same answer as the workers'
    small = {"v": 1, "target": FAR, "max_restarts": 3, "timeout_ms": 1000}
    a = raw.ask("ik/v1/panda/svc/solve", small)
    b = services["workers"].ask("ik/v1/panda/svc/solve", small)
    assert a["error_name"] == b["error_name"] == "NO_IK_SOLUTION"
    assert a["restarts"] == b["restarts"] == 3
    assert a["solution"] == b["solution"] and a["residual"] == b["residual"]
    # no budget left after the first pass: its best approximation, TIMED_OUT
    tiny = raw.ask("ik/v1/panda/svc/solve", {"v": 1, "target": FAR, "timeout_ms": 0.05})
    assert tiny["error_name"] == "TIMED_OUT" and len(tiny["solution"]["position"]) == 7


def test_easy_solves_do_not_wait_for_a_busy_worker(
    procs: dict[str, Service], services: dict[str, Raw]
) -> None:
    raw = services["fast"]
    (worker,) = procs["fast"].up["worker_pids"]
    robot = Registry.with_presets(["panda"]).get("panda")
    reg = raw.ask("ik/v1/tl/svc/register", {"v": 1, "urdf": TWO_LINK, "tip": "tool"})
    assert reg["error_code"] == 1, reg
    fk = raw.ask(
        "ik/v1/tl/svc/fk", {"v": 1, "joints": {"name": ["j1", "j2"], "position": [0.4, 0.9]}}
    )
    planar = {"v": 1, "target": fk["pose"], "weights": {"orientation": 0.0}}
    busy_since = cpu_seconds(worker)
    sent = time.monotonic()
    slow = _slow_query(raw, 4000)
    # the slow query reaches the only worker after its own first pass: wait until it computes
    poll(lambda: cpu_seconds(worker) > busy_since + 0.05, 10, "the worker to be searching")
    for name, model, body in (
        ("registered model", "tl", planar),
        ("preset", "panda", {"v": 1, "target": _random_targets(robot, 1, seed=2)[0]}),
    ):
        r = raw.ask(f"ik/v1/{model}/svc/solve", body)
        assert r["error_name"] == "SUCCESS", (name, r)
        assert r["restarts"] <= FAST_RESTARTS, (name, r)
        # through the worker queue it would come after the slow search (>= 4 s after `sent`)
        assert slow.try_recv() is None, f"{name}: answered only after the busy worker finished"
        assert time.monotonic() - sent < 3.0, f"{name}: waited for the busy worker"
    replies = list(slow)
    assert [msgpack.unpackb(x.ok.payload.to_bytes())["error_name"] for x in replies] == [
        "TIMED_OUT"
    ]


def test_tracer_sees_both_paths() -> None:
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    zc = zenoh.Config()
    zc.insert_json5("mode", '"peer"')
    zc.insert_json5("listen/endpoints", f'["{endpoint}"]')
    zc.insert_json5("scouting/multicast/enabled", "false")
    svc = IKService(ServiceConfig(models=["panda"], workers=1, data_dir=None), zc)
    seen: list[SolveTrace] = []
    got = threading.Event()

    def tracer(ev: SolveTrace) -> None:
        seen.append(ev)
        got.set()

    svc.attach(Hooks(solve=tracer))
    svc.start()
    try:
        with zenoh.open(zconf(endpoint)) as z:
            raw = Raw(z)
            poll(lambda: list(z.liveliness().get("ik/v1/alive/service/*", timeout=1.0)), 10, "up")
            robot = svc.registry.get("panda")
            easy = _random_targets(robot, 1, seed=4)[0]
            a = raw.ask("ik/v1/panda/svc/solve", {"v": 1, "request_id": "a", "target": easy})
            b = raw.ask(
                "ik/v1/panda/svc/solve",
                {
                    "v": 1,
                    "request_id": "b",
                    "target": FAR,
                    "max_restarts": 20,
                    "timeout_ms": 10_000,
                },
            )
            poll(lambda: len(seen) >= 2, 10, "two traces")
    finally:
        svc.close()
    by_id = {ev.request_id: ev for ev in seen}
    for reply, path in ((a, "fast"), (b, "workers")):
        ev = by_id[reply["request_id"]]
        res = ev.to_result()
        assert res.trace, f"{path}: empty trace"
        assert res.iterations == reply["iterations"] and res.restarts == reply["restarts"], path
        assert [float(x) for x in res.values] == reply["solution"]["position"], path
        assert len(res.trace) >= res.iterations, path  # a row per iteration at least
    assert by_id["a"].result["status"] == "solved" and by_id["b"].result["restarts"] == 20
