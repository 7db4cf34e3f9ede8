"""Task solves over the wire: several tips (baxter), free yaw, posture; client and CLI."""

from __future__ import annotations

import json
import math
import subprocess
import time
from collections.abc import Iterator

import ik_contract
import numpy as np
import pinocchio as pin
import pytest
from conftest import PY, ROOT, Raw, Service

from ik_client import IKClient, InvalidSeedError, MalformedRequestError
from ik_client.tasks import axes, task

pytestmark = pytest.mark.integration

PANDA = [f"panda_joint{i}" for i in range(1, 8)]
REST = [0.0, -0.785, 0.0, -2.356, 0.0, 1.571, 0.785]
BY_COUNT = {"timeout_ms": 2000.0, "max_restarts": 30, "rng_seed": 1, "timeout": 60.0}
"""Searches bounded by their restarts, with a big time budget; the transport waits long (the
first task solve of a worker waits for its warm-up, which takes seconds on a loaded machine)."""
GENEROUS = {"timeout_ms": 2000.0, "rng_seed": 1, "timeout": 60.0}
"""``IKClient.solve`` takes no ``max_restarts``: a big budget (a solution ends the search)."""


@pytest.fixture(scope="module")
def service(tmp_path_factory: pytest.TempPathFactory) -> Iterator[Service]:
    """panda and baxter (conftest's ``zsession`` and ``raw`` connect to this one)."""
    tmp = tmp_path_factory.mktemp("tasks")
    svc = Service(tmp, "--models", "panda,baxter", "--workers", "1", "--no-data-dir")
    try:
        yield svc.ready()
    finally:
        rc = svc.stop()
    assert rc == 0, svc.text()[-3000:]


def fk(raw: Raw, model: str, names: list[str], values: list[float], tip: str) -> dict:
    body = {"v": 1, "joints": {"name": names, "position": values}, "tip": tip}
    r = raw.ask(f"ik/v1/{model}/svc/fk", body)
    assert r["error_code"] == 1, r
    return r["pose"]


def near_middle(ik: IKClient, rng_seed: int) -> tuple[list[str], list[float]]:
    """Baxter's joint names and values near the middle of its limits."""
    joints = ik.describe("baxter").joints
    rng = np.random.default_rng(rng_seed)
    q = [0.5 * (j.lower + j.upper) + rng.uniform(-0.3, 0.3) for j in joints]
    return [j.name for j in joints], q


def test_two_tip_solve_on_baxter_over_the_wire(service: Service, raw: Raw) -> None:
    with IKClient(service.endpoint) as ik:
        names, q = near_middle(ik, 2)
        left = fk(raw, "baxter", names, q, "left_gripper")
        right = fk(raw, "baxter", names, q, "right_gripper")
        tasks = [task("left_gripper", left), task("right_gripper", right, weight=2.0)]
        r = ik.solve_tasks("baxter", tasks, **BY_COUNT)
        assert r.success, r
        assert [t.tip for t in r.tasks] == ["left_gripper", "right_gripper"]
        assert all(t.position <= 1e-5 and t.rotation <= 1e-5 for t in r.tasks)
        assert r.tip == "left_gripper"
        ik_contract.validator("solve_reply")(r.raw)
    for tip, want in (("left_gripper", left), ("right_gripper", right)):
        got = fk(raw, "baxter", list(r.joint_names), list(r.positions), tip)
        assert np.linalg.norm(np.subtract(got["position"], want["position"])) <= 1e-5


def test_free_yaw_and_posture_over_the_wire(service: Service, raw: Raw) -> None:
    target = fk(raw, "panda", PANDA, [0.3, -0.2, 0.1, -2.0, 0.2, 1.7, 0.3], "panda_hand_tcp")
    x, y, z, w = target["orientation"]
    # turn the target by 1 rad about its own z axis: the same tool pose but for the yaw
    turned = pin.Quaternion(w, x, y, z) * pin.Quaternion(math.cos(0.5), 0, 0, math.sin(0.5))
    turned_pose = (target["position"], [turned.x, turned.y, turned.z, turned.w])
    with IKClient(service.endpoint) as ik:
        r = ik.solve("panda", *turned_pose, axes=axes(free=["rz"]), posture=REST, **GENEROUS)
        assert r.success, r
        got = fk(raw, "panda", PANDA, list(r.positions), "panda_hand_tcp")
        assert np.linalg.norm(np.subtract(got["position"], target["position"])) <= 1e-5
        batch = ik.solve_batch("panda", [turned_pose] * 2, axes=axes(free=["rz"]), **GENEROUS)
        assert all(b.success for b in batch)
        with pytest.raises(InvalidSeedError, match="posture"):
            ik.solve("panda", *turned_pose, posture=[9.0] * 7, **GENEROUS)
        with pytest.raises(MalformedRequestError, match=r"posture\.weight"):
            ik.solve("panda", *turned_pose, posture=REST, posture_weight=-1.0)


def test_bad_task_requests_are_refused_by_the_schema(raw: Raw) -> None:
    pose = {"position": [0.4, 0.1, 0.5], "orientation": [1, 0, 0, 0]}
    both = {"v": 1, "target": pose, "tasks": [{"tip": "left_gripper", "target": pose}]}
    r = raw.ask("ik/v1/baxter/svc/solve", both)
    assert r["error_name"] == "MALFORMED_REQUEST", r
    axis = {"v": 1, "target": pose, "tolerance": {"axes": {"free": ["yaw"]}}}
    assert raw.ask("ik/v1/panda/svc/solve", axis)["error_name"] == "MALFORMED_REQUEST"
    unknown = {"v": 1, "tasks": [{"tip": "nose", "target": pose}]}
    assert raw.ask("ik/v1/baxter/svc/solve", unknown)["error_name"] == "INVALID_LINK_NAME"


def test_cli_solves_several_tips_and_a_free_axis(service: Service, raw: Raw) -> None:
    names = [
        f"{side}_{j}"
        for side in ("left", "right")
        for j in ("s0", "s1", "e0", "e1", "w0", "w1", "w2")
    ]
    q = [0.1] * 14
    args = [PY, "-m", "ik_client.cli", "--connect", service.endpoint, "--timeout", "60", "solve"]
    tasks = []
    for tip in ("left_gripper", "right_gripper"):
        p = fk(raw, "baxter", names, q, tip)
        tasks += ["--task", tip, *map(str, p["position"] + p["orientation"])]
    run = dict(cwd=ROOT, capture_output=True, text=True, timeout=120)
    out = subprocess.run([*args, "baxter", *tasks, "--timeout-ms", "2000", "--json"], **run)
    assert out.returncode == 0, out.stderr
    r = json.loads(out.stdout)
    assert r["error_name"] == "SUCCESS" and len(r["tasks"]) == 2
    free = subprocess.run(
        [*args, "panda", "--pos", "0.4", "0.1", "0.5", "--quat", "1", "0", "0", "0",
         "--free-axis", "rz", "--bound", "z", "0.01", "--timeout-ms", "2000"],
        **run,
    )  # fmt: skip
    assert free.returncode == 0 and "SUCCESS" in free.stdout, free.stderr
    bad = subprocess.run([*args, "baxter", "--task", "left_gripper", "1", "2"], **run)
    assert bad.returncode == 2 and "--task takes" in bad.stderr


def test_a_session_steers_both_grippers_of_baxter_with_a_posture(service: Service, raw: Raw):
    with IKClient(service.endpoint) as ik:
        names, q0 = near_middle(ik, 4)
        initial = {"name": names, "position": q0}
        posture = {"joints": initial, "gain": 1.0}
        goals = {}
        for tip, dp in (("left_gripper", [0.04, 0.0, 0.03]), ("right_gripper", [0.0, -0.04, 0.03])):
            p = fk(raw, "baxter", names, q0, tip)
            goals[tip] = {
                "position": list(np.add(p["position"], dp)),
                "orientation": p["orientation"],
            }
        with ik.open_session(
            "baxter", tip="left_gripper", rate_hz=100, initial=initial,
            tips=[{"tip": "right_gripper"}], posture=posture,
        ) as sess:  # fmt: skip
            last = None
            for _ in range(300):  # 3 s of targets at 100 Hz (stale after 0.1 s without one)
                sess.send_target(
                    goals["left_gripper"], tips={"right_gripper": goals["right_gripper"]}
                )
                refs = sess.drain()
                last = refs[-1] if refs else last
                st = sess.status
                if last is not None and st is not None and (st.get("pos_err") or 1) < 1e-4:
                    break
                time.sleep(0.01)
            assert last is not None
            q = list(last["position"])
            sess.send_target(goals["left_gripper"], tips={"nose": goals["right_gripper"]})
            st = sess.wait_status(lambda s: s.get("rejected", 0) >= 1, timeout=10.0)
            assert st is not None and "not steered" in st.get("last_error", "")
    for tip, goal in goals.items():
        got = fk(raw, "baxter", names, q, tip)
        assert np.linalg.norm(np.subtract(got["position"], goal["position"])) < 1e-3, tip
