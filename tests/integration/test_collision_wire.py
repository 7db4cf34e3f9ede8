"""Scenes over the wire and collision-free solves: a real service, real zenoh, real geometry.

One ``ik-service`` (panda) with a data directory: obstacles are added, listed, refused when bad;
solves and batches with ``avoid_collisions`` keep the margin (checked here again with the core's
checker) or are answered NO_IK_SOLUTION naming the closest pair; the scene survives a restart.
"""

from __future__ import annotations

import time
from collections.abc import Iterator
from pathlib import Path

import numpy as np
import pytest
import zenoh
from conftest import Raw, Service, poll, zconf
from ik_contract import keys
from ik_contract.codes import Code

from ik_client.errors import ServiceError
from ik_client.session import open_session
from ik_service.collision import CollisionChecker, Scene, for_preset
from ik_service.models import load_preset

pytestmark = pytest.mark.integration

TABLE = {"name": "table", "shape": "box", "size": [1.6, 1.6, 0.05],
         "pose": {"position": [0.0, 0.0, -0.045], "orientation": [0, 0, 0, 1]}}  # fmt: skip
BLOCK = {"name": "block", "shape": "box", "size": [0.3, 0.3, 0.3],
         "pose": {"position": [0.5, 0.0, 0.3], "orientation": [0, 0, 0, 1]}}  # fmt: skip
POST = {"name": "post", "shape": "capsule", "size": [0.04, 0.3],
        "pose": {"position": [0.0, -0.5, 0.5], "orientation": [0, 0, 0, 1]}}  # fmt: skip


def start(tmp: Path, data: Path) -> Service:
    return Service(tmp, "--models", "panda", "--workers", "1", "--data-dir", str(data)).ready()


@pytest.fixture(scope="module")
def svc(tmp_path_factory: pytest.TempPathFactory) -> Iterator[tuple[Service, Path]]:
    tmp = tmp_path_factory.mktemp("collide")
    data = tmp / "data"
    s = start(tmp, data)
    try:
        yield s, tmp
    finally:
        s.stop()


def connect(s: Service) -> zenoh.Session:
    z = zenoh.open(zconf(s.endpoint))
    poll(lambda: list(z.liveliness().get(keys.service_alive(), timeout=1.0)), 10, "the service")
    return z


def scene(raw: Raw, op: str, **fields) -> dict:  # type: ignore[no-untyped-def]
    return raw.ask(keys.svc("panda", keys.SCENE), {"v": 1, "op": op, **fields})


def stream_towards_the_block(z: zenoh.Session, checker: CollisionChecker) -> None:
    """A QP session streamed into the block keeps the margin on every reference it publishes."""
    q0 = load_preset("panda").mid_values()
    q0[3] = -1.6
    names = load_preset("panda").joint_names
    initial = {"name": names, "position": q0.tolist()}
    with open_session(z, "panda", rate_hz=100, solver="qp", avoid_collisions=True,
                      collision_margin=0.02, initial=initial) as sess:  # fmt: skip
        assert sess.params["avoid_collisions"] is True
        for k in range(150):  # 1.5 s at 100 Hz: a target at the block's centre
            sess.send_target({"position": [0.5, 0.0, 0.3], "orientation": [1.0, 0, 0, 0]})
            if k % 10 == 0:
                poll(lambda: sess.status is not None, 10, "a status")
            time.sleep(0.01)
        refs = list(sess.refs(timeout=2.0, max_count=100_000))
        assert len(refs) > 50
        for r in refs:
            assert checker.proximity(np.array(r["position"])).distance >= 0.02
        status = poll(lambda: sess.status if sess.status.get("min_distance") else None, 10,
                      "a status with min_distance")  # fmt: skip
        assert status["min_distance"] >= 0.02
    with pytest.raises(ServiceError, match="collision margin"):  # starts inside the block
        bad = {"name": names, "position": solve_inside(z)}
        open_session(z, "panda", avoid_collisions=True, initial=bad)


def solve_inside(z: zenoh.Session) -> list[float]:
    inside = {"position": [0.5, 0.0, 0.3], "orientation": [1.0, 0.0, 0.0, 0.0]}
    out = Raw(z).ask(keys.svc("panda", "solve"), {"v": 1, "target": inside})
    return list(out["solution"]["position"])


def test_scene_ops_solves_and_restart(svc: tuple[Service, Path]) -> None:
    s, tmp = svc
    robot = load_preset("panda")
    with connect(s) as z:
        raw = Raw(z)
        out = scene(raw, "add", obstacles=[TABLE, BLOCK, POST])
        assert out["error_code"] == Code.SUCCESS, out
        assert [o["name"] for o in out["obstacles"]] == ["table", "block", "post"]
        version = out["version"]
        bad = dict(BLOCK, name="bad", size=[0.1, float("nan"), 0.1])
        out = scene(raw, "add", obstacles=[bad])
        assert out["error_code"] == Code.INVALID_OPTIONS and "size value" in out["message"]
        out = scene(raw, "remove", names=["nothing"])
        assert out["error_code"] == Code.INVALID_OPTIONS and "block" in out["message"]
        assert scene(raw, "list")["version"] == version  # refused edits change nothing

        checker = CollisionChecker(for_preset(robot), Scene.from_wire([TABLE, BLOCK, POST]))
        rng = np.random.default_rng(3)
        targets = []
        while len(targets) < 4:  # reachable, collision-free targets
            q = robot.random_values(rng)
            if checker.clear_of(q, 0.02):
                p = robot.fk(q)
                quat = __import__("pinocchio").Quaternion(p.rotation).coeffs()
                targets.append({"position": p.translation.tolist(), "orientation": quat.tolist()})
        request = {"v": 1, "avoid_collisions": True, "collision_margin": 0.01,
                   "timeout_ms": 2000, "max_restarts": 400, "rng_seed": 1}  # fmt: skip
        for t in targets[:2]:
            out = raw.ask(keys.svc("panda", "solve"), {**request, "target": t})
            assert out["error_code"] == Code.SUCCESS, out
            assert out["collision"]["min_distance"] >= 0.01
            assert checker.proximity(np.array(out["solution"]["position"])).distance >= 0.01
        out = raw.ask(keys.svc("panda", "solve"), {**request, "targets": targets})
        assert out["solved"] == len(targets), out
        for r in out["results"]:
            assert checker.proximity(np.array(r["solution"]["position"])).distance >= 0.01

        inside = {"position": [0.5, 0.0, 0.3], "orientation": [1.0, 0.0, 0.0, 0.0]}
        small = {**request, "max_restarts": 20, "target": inside}
        out = raw.ask(keys.svc("panda", "solve"), small)
        assert out["error_code"] == Code.NO_IK_SOLUTION, out
        assert "scene:block" in out["message"] and "scene:block" in out["collision"]["pair"]

        plain = raw.ask(keys.svc("panda", "solve"), {"v": 1, "target": inside})
        assert plain["error_code"] == Code.SUCCESS and "collision" not in plain
        stream_towards_the_block(z, checker)
    assert s.stop() == 0
    again = start(tmp, tmp / "data")
    try:
        with connect(again) as z:
            out = scene(Raw(z), "list")
            assert out["version"] == version
            assert [o["name"] for o in out["obstacles"]] == ["table", "block", "post"]
            assert scene(Raw(z), "clear")["obstacles"] == []
    finally:
        again.stop()
