"""The wire layer without zenoh: error-code table, codec, handlers, configuration, worker state."""

from __future__ import annotations

import io
import math
import re
from pathlib import Path

import msgpack
import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from ik_service import errors
from ik_service.errors import IKError, InvalidOptions, InvalidTarget, MalformedRequest
from ik_service.solver.types import make_pose
from ik_service.wire import codec, handlers
from ik_service.wire.codes import ERROR_CODES, STATUS_CODES, Code, code_of
from ik_service.wire.config import Limits, ServiceConfig, load_toml

ROOT = Path(__file__).resolve().parents[2]


def all_error_classes() -> list[type[IKError]]:
    return [
        c
        for c in vars(errors).values()
        if isinstance(c, type) and issubclass(c, IKError) and c is not IKError
    ]


def test_every_error_class_has_its_own_code() -> None:
    classes = all_error_classes()
    assert set(classes) == set(ERROR_CODES), "an ik_service.errors class is missing from the table"
    assert len(set(ERROR_CODES.values())) == len(ERROR_CODES), "two classes share a code"


def test_moveit_numbers_and_project_range() -> None:
    moveit = {"SUCCESS": 1, "FAILURE": 99999, "TIMED_OUT": -6, "INVALID_GROUP_NAME": -15,
              "INVALID_GOAL_CONSTRAINTS": -16, "INVALID_ROBOT_STATE": -17, "INVALID_LINK_NAME": -18,
              "NO_IK_SOLUTION": -31}  # fmt: skip
    for name, value in moveit.items():
        assert Code[name] == value
    for c in Code:
        if c.name not in moveit:
            assert c <= -1001, f"{c.name} must be in the project range"
    assert code_of(ValueError("x")) is Code.FAILURE
    assert STATUS_CODES  # every status maps
    assert {s.value for s in STATUS_CODES} == {"solved", "no_solution", "timed_out"}


def test_schemas_readme_documents_every_code() -> None:
    text = (ROOT / "schemas" / "README.md").read_text()
    for c in Code:
        assert re.search(rf"\b{c.name}\b.*{int(c)}|{int(c)}.*\b{c.name}\b", text), c.name


def test_codec_round_trip_and_errors() -> None:
    raw = msgpack.packb(
        {"v": 1, "request_id": "a", "target": {"position": [0, 0, 0], "orientation": [0, 0, 0, 1]}}
    )
    msg = codec.check(codec.decode(raw, 10_000), "solve_request")
    assert codec.request_id_of(msg) == "a"
    with pytest.raises(codec.Undecodable):
        codec.decode(b"\xc1", 100)
    with pytest.raises(errors.TooLarge):
        codec.decode(raw, 10)
    with pytest.raises(errors.UnsupportedVersion):
        codec.check({"v": 3}, "solve_request")
    with pytest.raises(MalformedRequest) as info:
        codec.check({"v": 1, "target": {"position": [0, 0]}}, "solve_request")
    assert info.value.path == ["target"]
    body = codec.error_body("x", info.value)
    assert (
        body["error_name"] == "MALFORMED_REQUEST"
        and body["path"] == ["target"]
        and body["request_id"] == "x"
    )
    assert codec.error_body(None, RuntimeError("boom"))["error_code"] == Code.FAILURE
    assert codec.request_id_of({"request_id": True}) is None


quaternions = st.lists(st.floats(-1, 1, allow_nan=False), min_size=4, max_size=4).filter(
    lambda q: sum(x * x for x in q) > 1e-3
)


@settings(max_examples=200, deadline=None)
@given(q=quaternions, p=st.lists(st.floats(-2, 2, allow_nan=False), min_size=3, max_size=3))
def test_fast_target_pose_equals_make_pose(q: list[float], p: list[float]) -> None:
    n = math.sqrt(sum(x * x for x in q))
    unit = [x / n for x in q]
    fast = handlers.target_pose({"position": p, "orientation": unit})
    ref = make_pose(p, unit)
    assert np.allclose(fast.rotation, ref.rotation, atol=1e-12)
    assert np.allclose(fast.translation, ref.translation)


@pytest.mark.parametrize(
    ("position", "orientation", "needle"),
    [
        ([0, 0, float("nan")], [0, 0, 0, 1], "finite"),
        ([0, 0, float("inf")], [0, 0, 0, 1], "finite"),
        ([0, 0, 0], [0, 0, 0, 0], "zero"),
        ([0, 0, 0], [0, 0, 0, 1.1], "unit"),
        ([0, 0, 0], [float("nan"), 0, 0, 1], "finite"),
    ],
)
def test_fast_target_pose_rejects_like_make_pose(position, orientation, needle) -> None:
    with pytest.raises(InvalidTarget, match=needle) as fast:
        handlers.target_pose({"position": position, "orientation": orientation})
    with pytest.raises(InvalidTarget) as ref:
        make_pose(position, orientation)
    assert fast.value.message == ref.value.message


def test_options_mapping_and_limits() -> None:
    limits = Limits(max_timeout_ms=100, max_iterations=50)
    o = handlers.options(
        {"tolerance": {"position": 1e-3, "rotation": 2e-3},
         "weights": {"position": 2, "orientation": 0}, "timeout_ms": 20, "mode": "distance",
         "rng_seed": 5, "max_iterations": 10, "max_restarts": 3},
        limits,
    )  # fmt: skip
    assert (o.position_tolerance, o.rotation_tolerance) == (1e-3, 2e-3)
    assert (o.position_weight, o.orientation_weight) == (2.0, 0.0)
    assert (o.timeout_ms, o.mode, o.rng_seed, o.max_iterations, o.max_restarts) == (
        20,
        "distance",
        5,
        10,
        3,
    )
    assert handlers.options({}, limits) is handlers.options({}, limits)  # cached
    with pytest.raises(InvalidOptions, match="100"):
        handlers.options({"timeout_ms": 500}, limits)
    with pytest.raises(InvalidOptions, match="50"):
        handlers.options({"max_iterations": 51}, limits)
    with pytest.raises(InvalidOptions):
        handlers.options({"weights": {"position": 0, "orientation": 0}}, limits)


def test_config_from_toml(tmp_path: Path) -> None:
    f = tmp_path / "svc.toml"
    f.write_text(
        '[service]\nmodels = ["panda"]\nworkers = 3\nlog_level = "debug"\n'
        "[limits]\nmax_batch = 7\n"
        '[zenoh]\nmode = "client"\nconnect = ["tcp/127.0.0.1:9"]\n'
    )
    cfg = load_toml(f)
    assert cfg.models == ["panda"] and cfg.workers == 3 and cfg.limits.max_batch == 7
    assert cfg.zenoh["mode"] == "client"
    f.write_text("[service]\nworkerz = 3\n")
    with pytest.raises(InvalidOptions, match="workerz"):
        load_toml(f)
    with pytest.raises(InvalidOptions, match="workers"):
        ServiceConfig(workers=0).validate()


def test_worker_state_solves_and_reports_per_target_errors() -> None:
    from ik_service.solver.types import pose_to_lists
    from ik_service.wire import jobs
    from ik_service.wire.worker import SolverState

    state = SolverState(["ur5"], Limits())
    robot = state.registry.get("ur5")
    p, q = pose_to_lists(robot.fk(robot.mid_values() + 0.1))
    good = {"position": p, "orientation": q}
    bad = {"position": [0, 0, float("nan")], "orientation": [0, 0, 0, 1]}
    single = state.handle(
        jobs.SolveJob("ur5", False, msgpack.packb({"v": 1, "request_id": 9, "target": good}))
    )
    assert isinstance(single, jobs.SolveAnswer) and single.traces is None
    reply = msgpack.unpackb(single.reply)
    assert reply["request_id"] == 9 and reply["error_code"] == 1
    malformed = {"position": [0, 0], "orientation": [0, 0, 0, 1]}
    sub = msgpack.packb({"v": 1, "targets": [good, bad, good, malformed]})
    chunk = state.handle(jobs.ChunkJob("ur5", False, sub, 40, 1e6))
    assert isinstance(chunk, jobs.ChunkAnswer)
    results = list(msgpack.Unpacker(io.BytesIO(chunk.results)))
    assert (chunk.answered, chunk.solved) == (4, 2)
    assert [r["error_code"] for r in results] == [1, -16, 1, -1001]
    assert (
        results[3]["path"] == ["targets", 43, "position"] and "targets[43]" in results[3]["message"]
    )
    traced = state.handle(jobs.SolveJob("ur5", True, msgpack.packb({"v": 1, "target": good})))
    assert isinstance(traced, jobs.SolveAnswer) and traced.traces
    assert traced.traces[0]["trace"] and traced.traces[0]["model"] == "ur5"


def test_worker_messages_round_trip_and_unknown_ops_are_refused() -> None:
    """Every job and answer survives the pipe encoding; a bad op or field count is a ValueError."""
    from ik_service.wire import jobs

    messages = [
        jobs.SolveJob("ur5", True, b"\x80", 12.5, 3),
        jobs.ChunkJob("ur5", False, b"\x80", 40, 2.0),
        jobs.RegisterJob("m", "<robot/>", "tool", ["j1"], ["a", "b"], "d", ["h1"]),
        jobs.UnregisterJob("m"),
        jobs.SolveAnswer(b"\x80", [{"model": "ur5"}]),
        jobs.ChunkAnswer(2, 1, b"\x80\x80", None),
        jobs.Ack(),
        jobs.Failed(-1, "why"),
    ]
    for message in messages:
        assert jobs.decode(jobs.encode(message)) == message
    with pytest.raises(ValueError, match="unknown worker message op"):
        jobs.decode(b"Z" + msgpack.packb([]))
    with pytest.raises(ValueError, match="SolveJob"):
        jobs.decode(b"S" + msgpack.packb([1, 2, 3, 4, 5, 6, 7]))


def test_worker_that_cannot_load_a_model_answers_a_clear_error():
    """The worker side of a registration failure: a clear code, never FAILURE with a traceback."""
    from ik_service.wire import jobs
    from ik_service.wire.config import Limits
    from ik_service.wire.worker import SolverState

    from . import urdf_hostile

    state = SolverState(["panda"], Limits())
    answer = state.handle(
        jobs.RegisterJob("broken", urdf_hostile.arm(axis="0 0 0"), "tool", [], [], "", [])
    )
    assert isinstance(answer, jobs.Failed) and answer.code == Code.INVALID_MODEL
    raw_request = msgpack.packb(
        {
            "v": 1,
            "request_id": 7,
            "target": {"position": [0.4, 0.1, 0.5], "orientation": [0, 0, 0, 1]},
        }
    )
    solved = state.handle(jobs.SolveJob("broken", False, raw_request))
    assert isinstance(solved, jobs.SolveAnswer)
    reply = msgpack.unpackb(solved.reply)
    assert reply["error_name"] == "INVALID_MODEL" and "could not be loaded" in reply["message"]
    assert reply["request_id"] == 7


_TWO_LINK = (
    '<robot name="t"><link name="base"/><link name="l1"/><link name="tool"/>'
    '<joint name="j1" type="revolute"><parent link="base"/><child link="l1"/><axis xyz="0 0 1"/>'
    '<limit lower="-3" upper="3" effort="1" velocity="2"/></joint>'
    '<joint name="j2" type="revolute"><parent link="l1"/><child link="tool"/>'
    '<origin xyz="0.5 0 0"/><axis xyz="0 0 1"/>'
    '<limit lower="-3" upper="3" effort="1" velocity="2"/></joint></robot>'
)


def test_a_worker_unregisters_a_model_and_forgets_it() -> None:
    from ik_service.wire import jobs
    from ik_service.wire.worker import SolverState

    state = SolverState([], Limits())
    register = jobs.RegisterJob("tl", _TWO_LINK, "tool", [], [], "", [])
    assert state.handle(register) == jobs.Ack() and "tl" in state.registry
    assert state.handle(jobs.UnregisterJob("tl")) == jobs.Ack()
    assert "tl" not in state.registry and "tl" not in state.solvers
    assert state.handle(jobs.UnregisterJob("tl")) == jobs.Ack()  # not there: nothing to do
    target = {"position": [0.5, 0, 0], "orientation": [0, 0, 0, 1]}
    solved = state.handle(jobs.SolveJob("tl", False, msgpack.packb({"v": 1, "target": target})))
    assert isinstance(solved, jobs.SolveAnswer)
    assert msgpack.unpackb(solved.reply)["error_name"] == "INVALID_GROUP_NAME"
    assert state.handle(register) == jobs.Ack()  # and may register it again


def test_one_child_builds_many_models_and_a_crash_costs_only_its_model() -> None:
    """builder.probe_many: answers in order; the model that kills the child fails alone."""
    from ik_service.errors import InvalidModel, JointNotFound
    from ik_service.wire import builder

    from . import urdf_hostile

    loose = Limits(max_links=20000, max_joints=20000, max_depth=100000, max_urdf_bytes=4_000_000)
    good = {"urdf": _TWO_LINK, "tip": "tool"}
    items = [
        ("a", good),
        ("bad_lock", {**good, "lock": ["nope"]}),
        ("crash", {"urdf": urdf_hostile.chain(4000, "fixed"), "tip": "l3999"}),
        ("b", good),
    ]
    a, bad_lock, crash, b = builder.probe_many(items, loose)
    assert (a, b) == (2, 2)
    assert isinstance(bad_lock, JointNotFound) and "nope" in bad_lock.message
    assert isinstance(crash, InvalidModel) and "crashed" in crash.message


def test_a_better_first_pass_replaces_the_workers_answer_and_its_trace() -> None:
    """best_of keeps the better approximation; the emitted trace then shows the same solution."""
    from ik_service.solver.types import SolveOptions, SolveResult, Status
    from ik_service.wire.solves import answered, best_of

    def result(values: list[float], err: float) -> SolveResult:
        return SolveResult(
            ["a", "b"], np.array(values), Status.NO_SOLUTION, err, err, 10, 3, 0.001, "tool"
        )

    opts = SolveOptions()
    worker, first = result([0.1, 0.2], 0.05), result([0.3, 0.4], 0.01)
    reply = codec.encode({"v": 1, "request_id": 5, **handlers.result_fields(worker)})
    out, better = best_of(reply, first, opts)
    assert better is first and msgpack.unpackb(out)["solution"]["position"] == [0.3, 0.4]
    assert msgpack.unpackb(out)["iterations"] == 10 and msgpack.unpackb(out)["request_id"] == 5
    trace = {"model": "m", "result": worker.to_dict(), "trace": [[0, 1.0, 1.0, 0.1]]}
    patched = answered(first, trace)
    assert patched is not None and patched["result"]["values"] == [0.3, 0.4]
    assert patched["result"]["position_residual"] == 0.01 and trace["result"]["values"] == [
        0.1,
        0.2,
    ]
    assert best_of(reply, result([0.3, 0.4], 0.09), opts) == (reply, None)  # worse: kept as is
    assert best_of(reply, None, opts) == (reply, None) and answered(first, None) is None
