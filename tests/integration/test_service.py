"""Every endpoint and every error code of ``ik-service``, over real zenoh on loopback."""

from __future__ import annotations

import json
import math
import subprocess

import ik_contract
import msgpack
import numpy as np
import pytest
import zenoh
from conftest import PY, ROOT, Raw, Service

from ik_client import (
    CODES,
    IKClient,
    InvalidJointError,
    InvalidLinkError,
    InvalidSeedError,
    InvalidTargetError,
    ModelNotFoundError,
)

pytestmark = pytest.mark.integration

PANDA = [f"panda_joint{i}" for i in range(1, 8)]
HOME = [0.0, -0.3, 0.0, -2.0, 0.0, 1.8, 0.8]
FAR_TARGET = {"position": [3.0, 0.0, 0.5], "orientation": [1, 0, 0, 0]}
TWO_LINK = """<robot name="two_link">
  <link name="base"/><link name="l1"/><link name="tool"/>
  <joint name="j1" type="revolute"><parent link="base"/><child link="l1"/>
    <axis xyz="0 0 1"/><limit lower="-3" upper="3" effort="1" velocity="2"/></joint>
  <joint name="j2" type="revolute"><parent link="l1"/><child link="tool"/><origin xyz="0.5 0 0"/>
    <axis xyz="0 0 1"/><limit lower="-3" upper="3" effort="1" velocity="2"/></joint>
</robot>"""


def pose_of(raw: Raw, model: str, names: list[str], values: list[float]) -> dict:
    r = raw.ask(f"ik/v1/{model}/svc/fk", {"v": 1, "joints": {"name": names, "position": values}})
    assert r["error_code"] == 1, r
    return r["pose"]


def check_reply(schema: str, reply: dict) -> None:
    ik_contract.validator(schema)(reply)


# -- endpoints --------------------------------------------------------------------------------


def test_info_lists_every_model_and_describes_one(raw: Raw) -> None:
    replies = raw.replies("ik/v1/*/svc/info")
    models = sorted(msgpack.unpackb(r.ok.payload.to_bytes())["model"] for r in replies)
    assert models == ["panda", "ur5"]
    r = raw.ask("ik/v1/panda/svc/info", {"v": 1, "request_id": "i-1"})
    check_reply("info_reply", r)
    assert r["request_id"] == "i-1" and r["error_code"] == 1 and r["error_name"] == "SUCCESS"
    assert [j["name"] for j in r["joints"]] == PANDA
    assert r["default_tip"] == "panda_hand_tcp" and "panda_link8" in r["frames"]
    assert raw.ask("ik/v1/panda/svc/info")["model"] == "panda"  # empty payload is fine


def test_fk_matches_a_solve_round_trip(raw: Raw) -> None:
    target = pose_of(raw, "panda", PANDA, HOME)
    r = raw.ask(
        "ik/v1/panda/svc/solve", {"v": 1, "request_id": 42, "target": target, "rng_seed": 1}
    )
    check_reply("solve_reply", r)
    assert r["request_id"] == 42 and r["error_code"] == 1 and r["status"] == "solved"
    assert r["solution"]["name"] == PANDA
    assert r["residual"]["position"] < 1e-4 and r["residual"]["rotation"] < 1e-3
    assert r["iterations"] >= 1 and r["solve_us"] > 0
    back = pose_of(raw, "panda", r["solution"]["name"], r["solution"]["position"])
    assert np.allclose(back["position"], target["position"], atol=1e-4)
    assert abs(abs(np.dot(back["orientation"], target["orientation"])) - 1) < 1e-6


def test_solve_options_and_seed_are_honoured(raw: Raw) -> None:
    target = pose_of(raw, "panda", PANDA, HOME)
    seed = {"name": list(reversed(PANDA)), "position": list(reversed(HOME))}  # any order by name
    r = raw.ask(
        "ik/v1/panda/svc/solve",
        {
            "v": 1,
            "target": target,
            "seed": seed,
            "tolerance": {"position": 1e-3, "rotation": 1e-2},
            "weights": {"position": 1.0, "orientation": 1.0},
            "timeout_ms": 50,
            "mode": "distance",
            "max_iterations": 80,
        },
    )
    assert r["error_code"] == 1
    # distance mode returns the solution nearest the seed: the seed itself solves it
    assert np.allclose(r["solution"]["position"], HOME, atol=1e-2)


def test_batch_results_come_back_in_request_order(raw: Raw) -> None:
    rng = np.random.default_rng(7)
    lo = np.array([-2.8, -1.7, -2.8, -3.0, -2.8, 0.0, -2.8])
    hi = np.array([2.8, 1.7, 2.8, -0.1, 2.8, 3.7, 2.8])
    configs = [rng.uniform(lo, hi).tolist() for _ in range(40)]
    targets = [pose_of(raw, "panda", PANDA, q) for q in configs]
    bad = {"position": [0.4, 0.0, float("nan")], "orientation": [0, 0, 0, 1]}
    targets.insert(17, bad)
    targets.insert(3, {"position": [0.4, 0.0], "orientation": [0, 0, 0, 1]})  # schema violation
    r = raw.ask(
        "ik/v1/panda/svc/solve", {"v": 1, "request_id": "b", "targets": targets, "timeout_ms": 50}
    )
    check_reply("solve_reply", r)
    assert r["request_id"] == "b" and r["error_code"] == 1
    assert len(r["results"]) == len(targets)
    assert r["results"][18]["error_name"] == "INVALID_GOAL_CONSTRAINTS"
    assert r["results"][3]["error_name"] == "MALFORMED_REQUEST"
    assert r["results"][3]["path"] == ["targets", 3, "position"]
    solved = 0
    for i, (t, res) in enumerate(zip(targets, r["results"], strict=True)):
        if i in (3, 18) or res["error_code"] != 1:
            continue
        solved += 1
        back = pose_of(raw, "panda", res["solution"]["name"], res["solution"]["position"])
        assert np.allclose(back["position"], t["position"], atol=1e-4), (
            f"result {i} is out of order"
        )
    assert solved >= 35 and r["solved"] == solved


def test_register_serves_the_new_model_at_once(raw: Raw) -> None:
    # keep one worker busy while the model is registered: it must get the model before its next job
    slow = raw.z.get(
        "ik/v1/panda/svc/solve",
        payload=msgpack.packb(
            {"v": 1, "target": FAR_TARGET, "timeout_ms": 1500, "max_restarts": 10**6}
        ),
        consolidation=zenoh.ConsolidationMode.NONE,
        timeout=30,
    )  # fmt: skip
    r = raw.ask(
        "ik/v1/two_link/svc/register", {"v": 1, "request_id": "r", "urdf": TWO_LINK, "tip": "tool"}
    )
    check_reply("register_reply", r)
    assert (
        r["error_code"] == 1
        and r["model"] == "two_link"
        and [j["name"] for j in r["joints"]] == ["j1", "j2"]
    )
    target = pose_of(raw, "two_link", ["j1", "j2"], [0.3, 0.7])
    assert math.isclose(target["position"][0], 0.5 * math.cos(0.3), rel_tol=1e-9)
    # a batch spread over both workers: each must hold the new model
    targets = [pose_of(raw, "two_link", ["j1", "j2"], [0.1 * k, 0.5]) for k in range(1, 9)]
    b = raw.ask(
        "ik/v1/two_link/svc/solve", {"v": 1, "targets": targets, "weights": {"orientation": 0.0}}
    )
    assert [x["error_code"] for x in b["results"]] == [1] * 8
    assert [msgpack.unpackb(x.ok.payload.to_bytes())["error_name"] for x in slow] == ["TIMED_OUT"]
    assert "two_link" in [
        msgpack.unpackb(x.ok.payload.to_bytes())["model"] for x in raw.replies("ik/v1/*/svc/info")
    ]
    again = raw.ask("ik/v1/two_link/svc/register", {"v": 1, "urdf": TWO_LINK, "tip": "tool"})
    assert again["error_name"] == "SUCCESS"  # the same content again: idempotent
    assert {k: v for k, v in again.items() if k != "request_id"} == {
        k: v for k, v in r.items() if k != "request_id"
    }
    other = raw.ask(
        "ik/v1/two_link/svc/register",
        {"v": 1, "urdf": TWO_LINK, "tip": "tool", "description": "other content"},
    )
    assert other["error_name"] == "MODEL_EXISTS" and "replace" in other["message"]
    over = raw.ask("ik/v1/three_link/svc/register", {"v": 1, "urdf": TWO_LINK, "tip": "tool"})
    assert over["error_name"] == "TOO_LARGE" and "model count" in over["message"]


# -- every error code from a bad request ------------------------------------------------------

GOOD_TARGET = {"position": [0.4, 0.1, 0.5], "orientation": [1, 0, 0, 0]}


@pytest.mark.parametrize(
    ("key", "body", "name", "needle"),
    [
        ("ik/v1/pand/svc/solve", {"v": 1, "target": GOOD_TARGET}, "INVALID_GROUP_NAME", "panda"),
        ("ik/v1/pand/svc/info", {"v": 1}, "INVALID_GROUP_NAME", "available models"),
        (
            "ik/v1/panda/svc/solve",
            {"v": 2, "target": GOOD_TARGET},
            "UNSUPPORTED_VERSION",
            "supported",
        ),
        ("ik/v1/panda/svc/solve", {"v": 1}, "MALFORMED_REQUEST", "target"),
        ("ik/v1/panda/svc/solve", [1, 2, 3], "MALFORMED_REQUEST", "map"),
        (
            "ik/v1/panda/svc/solve",
            {"v": 1, "target": {"position": [1, 2]}},
            "MALFORMED_REQUEST",
            "target",
        ),
        (
            "ik/v1/panda/svc/solve",
            {"v": 1, "target": GOOD_TARGET, "bogus": 1},
            "MALFORMED_REQUEST",
            "bogus",
        ),
        (
            "ik/v1/panda/svc/solve",
            {"v": 1, "target": GOOD_TARGET, "targets": [GOOD_TARGET]},
            "MALFORMED_REQUEST",
            "targets",
        ),
        ("ik/v1/panda/svc/bogus", {"v": 1}, "MALFORMED_REQUEST", "unknown endpoint"),
        (
            "ik/v1/panda/svc/solve",
            {"v": 1, "target": {"position": [0.4, 0.1, float("nan")], "orientation": [0, 0, 0, 1]}},
            "INVALID_GOAL_CONSTRAINTS",
            "finite",
        ),
        (
            "ik/v1/panda/svc/solve",
            {"v": 1, "target": {"position": [0.4, 0.1, 0.5], "orientation": [0, 0, 0, 2]}},
            "INVALID_GOAL_CONSTRAINTS",
            "unit",
        ),
        (
            "ik/v1/panda/svc/solve",
            {"v": 1, "target": GOOD_TARGET, "seed": {"name": PANDA, "position": [9.0] * 7}},
            "INVALID_ROBOT_STATE",
            "limits",
        ),
        (
            "ik/v1/panda/svc/solve",
            {"v": 1, "target": GOOD_TARGET, "seed": {"name": PANDA[:3], "position": [0.0] * 3}},
            "INVALID_ROBOT_STATE",
            "missing",
        ),
        (
            "ik/v1/panda/svc/fk",
            {"v": 1, "joints": {"name": [*PANDA[:6], "elbow"], "position": HOME}},
            "INVALID_JOINT_NAME",
            "elbow",
        ),
        (
            "ik/v1/panda/svc/solve",
            {"v": 1, "target": GOOD_TARGET, "tip": "nose"},
            "INVALID_LINK_NAME",
            "nose",
        ),
        (
            "ik/v1/panda/svc/solve",
            {"v": 1, "target": GOOD_TARGET, "timeout_ms": 5000},
            "INVALID_OPTIONS",
            "3000",
        ),
        (
            "ik/v1/panda/svc/solve",
            {"v": 1, "target": GOOD_TARGET, "weights": {"position": 0, "orientation": 0}},
            "INVALID_OPTIONS",
            "both",
        ),
        ("ik/v1/panda/svc/solve", {"v": 1, "targets": [GOOD_TARGET] * 301}, "TOO_LARGE", "300"),
        (
            "ik/v1/big/svc/register",
            {"v": 1, "urdf": "<robot>" + " " * 30000 + "</robot>", "tip": "x"},
            "TOO_LARGE",
            "URDF",
        ),
        (
            "ik/v1/bad/svc/register",
            {"v": 1, "urdf": "<robot><link", "tip": "x"},
            "INVALID_MODEL",
            "XML",
        ),
        (
            "ik/v1/Bad Id/svc/register",
            {"v": 1, "urdf": TWO_LINK, "tip": "tool"},
            "INVALID_MODEL",
            "must match",
        ),
        (
            "ik/v1/panda/svc/register",
            {"v": 1, "urdf": TWO_LINK, "tip": "tool"},
            "MODEL_EXISTS",
            "panda",
        ),
        ("ik/v1/panda/svc/session/close", {"v": 1, "session": "nope"}, "UNKNOWN_SESSION", "nope"),
    ],
)
def test_bad_request_gets_its_error_code(
    raw: Raw, key: str, body: object, name: str, needle: str
) -> None:
    r = raw.ask(key, {**body, "request_id": "e"} if isinstance(body, dict) else body)
    check_reply("error_reply", r)
    assert r["error_name"] == name, r
    assert r["error_code"] == CODES[name]
    assert needle.lower() in r["message"].lower(), r["message"]
    if isinstance(body, dict) and name not in ("INVALID_GROUP_NAME",):
        assert r["request_id"] == "e"


def test_no_solution_and_timeout_return_the_best_approximation(raw: Raw) -> None:
    far = {"position": [3.0, 0.0, 0.5], "orientation": [1, 0, 0, 0]}
    r = raw.ask(
        "ik/v1/panda/svc/solve", {"v": 1, "target": far, "max_restarts": 0, "timeout_ms": 1000}
    )
    check_reply("solve_reply", r)
    assert r["error_name"] == "NO_IK_SOLUTION" and r["status"] == "no_solution"
    assert len(r["solution"]["position"]) == 7 and r["residual"]["position"] > 1.0
    t = raw.ask("ik/v1/panda/svc/solve", {"v": 1, "target": far, "timeout_ms": 20})
    assert t["error_name"] == "TIMED_OUT" and t["status"] == "timed_out"
    assert t["residual"]["position"] > 1.0 and len(t["solution"]["name"]) == 7


def test_undecodable_bytes_get_reply_err_and_the_service_keeps_serving(raw: Raw) -> None:
    for junk in (b"\xc1", b"\x92\x01", b"\xff" * 10):
        replies = raw.replies("ik/v1/panda/svc/solve", raw=junk)
        assert len(replies) == 1 and replies[0].ok is None
        err = msgpack.unpackb(replies[0].err.payload.to_bytes())
        assert err["error_name"] == "MALFORMED_REQUEST"
    assert raw.ask("ik/v1/panda/svc/info")["error_code"] == 1


def test_too_large_payload_is_refused(service: Service, raw: Raw) -> None:
    # max_payload_bytes defaults to 16 MB; a batch that large is refused before decoding
    blob = msgpack.packb({"v": 1, "targets": [GOOD_TARGET] * 10, "pad": "x" * 17_000_000})
    r = raw.ask("ik/v1/panda/svc/solve", raw=blob, timeout=30)
    assert r["error_name"] == "TOO_LARGE" and "payload" in r["message"]


# -- client library and command line ----------------------------------------------------------


def test_client_library_typed_results_and_errors(service: Service) -> None:
    with IKClient(service.endpoint) as ik:
        assert [m.model for m in ik.models()] == sorted(m.model for m in ik.models())
        info = ik.describe("panda")
        assert info.dof == 7 and info.joint_names == PANDA
        fk = ik.fk("panda", HOME)
        r = ik.solve("panda", fk.pose, seed=HOME, rng_seed=3)
        assert r.success and set(r.solution) == set(PANDA)
        assert info.joints[3].lower <= r.solution["panda_joint4"] <= info.joints[3].upper
        batch = ik.solve_batch("panda", [fk.pose, (fk.pose.position, fk.pose.orientation)] * 3)
        assert len(batch) == 6 and all(x.success for x in batch)
        with pytest.raises(ModelNotFoundError):
            ik.solve("nope", [0.4, 0, 0.5], [0, 0, 0, 1])
        with pytest.raises(InvalidTargetError):
            ik.solve("panda", [0.4, 0, 0.5], [0, 0, 0, 0])
        with pytest.raises(InvalidSeedError):
            ik.solve("panda", fk.pose, seed=[5.0] * 7)
        with pytest.raises(InvalidLinkError):
            ik.fk("panda", HOME, tip="nose")
        with pytest.raises(InvalidJointError):
            ik.fk("panda", {"nope": 0.0})
        far = ik.solve("panda", [3, 0, 0.5], [1, 0, 0, 0], timeout_ms=10)
        assert not far.success and far.name in ("TIMED_OUT", "NO_IK_SOLUTION")


def run_cli(service: Service, *args: str) -> subprocess.CompletedProcess[str]:
    return subprocess.run(
        [PY, "-m", "ik_client.cli", "--connect", service.endpoint, *args],
        cwd=ROOT,
        capture_output=True,
        text=True,
        timeout=60,
    )


def test_cli_solve_prints_a_solution_within_limits(service: Service) -> None:
    out = run_cli(
        service,
        "solve",
        "panda",
        "--pos",
        "0.4",
        "0.1",
        "0.5",
        "--quat",
        "1",
        "0",
        "0",
        "0",
        "--json",
    )
    assert out.returncode == 0, out.stderr
    r = json.loads(out.stdout)
    assert r["error_name"] == "SUCCESS" and r["solution"]["name"] == PANDA
    info = json.loads(run_cli(service, "describe", "panda", "--json").stdout)
    for j, v in zip(info["joints"], r["solution"]["position"], strict=True):
        assert j["lower"] - 1e-9 <= v <= j["upper"] + 1e-9
    table = run_cli(
        service, "solve", "panda", "--pos", "0.4", "0.1", "0.5", "--quat", "1", "0", "0", "0"
    )
    assert table.returncode == 0 and "SUCCESS" in table.stdout and "panda_joint7" in table.stdout
    models = run_cli(service, "models")
    assert models.returncode == 0 and "panda" in models.stdout and "ur5" in models.stdout
    fk = json.loads(run_cli(service, "fk", "panda", "--q", *map(str, HOME), "--json").stdout)
    assert len(fk["pose"]["position"]) == 3
    bad = run_cli(service, "solve", "nope", "--pos", "0", "0", "0", "--quat", "0", "0", "0", "1")
    assert bad.returncode == 2 and "INVALID_GROUP_NAME" in bad.stderr  # a refused request
    bench = run_cli(service, "bench", "panda", "--n", "20", "--json")
    assert bench.returncode == 0, bench.stderr
    b = json.loads(bench.stdout)
    assert b["n"] == 20 and b["success_rate"] > 0.8 and b["latency_ms"]["p50"] > 0


def test_plain_zenoh_example_solves_without_the_client_library(service: Service) -> None:
    out = subprocess.run(
        [PY, "clients/examples/plain_zenoh_solve.py", "--connect", service.endpoint],
        cwd=ROOT,
        capture_output=True,
        text=True,
        timeout=60,
    )
    assert out.returncode == 0, out.stderr
    assert "SUCCESS" in out.stdout and "panda_joint1" in out.stdout


def test_client_example_runs(service: Service) -> None:
    out = subprocess.run(
        [PY, "clients/examples/solve_with_client.py", "--connect", service.endpoint],
        cwd=ROOT,
        capture_output=True,
        text=True,
        timeout=60,
    )
    assert out.returncode == 0, out.stderr
    assert "solved" in out.stdout
