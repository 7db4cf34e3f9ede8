"""Safety of streamed sessions against hostile or careless inputs: what reaches the robot."""

from __future__ import annotations

import math

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from ik_service.diffik import Session, SessionParams, State
from ik_service.diffik.records import Target, TargetCommand
from ik_service.diffik.tick import DiffIK, warmup
from ik_service.models import load_preset
from ik_service.solver.types import parse_pose, pose_to_lists
from ik_service.wire.codec import status_message

from .streams import offer_target, wire_forms


class Clock:
    def __init__(self) -> None:
        self.ns = 1_000_000_000

    def __call__(self) -> int:
        return self.ns


@pytest.fixture(scope="module")
def panda():
    warmup()
    return load_preset("panda")


def make(robot, **params):
    clock = Clock()
    refs: list[dict] = []
    statuses: list[dict] = []
    q0 = robot.mid_values()
    q0[3] = -1.6
    s = Session(
        "s1", "panda", robot, SessionParams(**params), q0,
        **wire_forms(refs, statuses), clock=clock,
    )  # fmt: skip
    return s, clock, refs, statuses


def run(s, clock, n):
    for _ in range(n):
        clock.ns += s.period_ns
        s.tick()


def legal(robot, refs, vmax):
    for r in refs:
        q, dq = np.array(r["position"]), np.array(r["velocity"])
        assert np.all(np.isfinite(q)) and np.all(np.isfinite(dq)), r
        assert robot.within_limits(q, tol=1e-9)
        assert np.all(np.abs(dq) <= vmax * (1 + 1e-9) + 1e-12)


def test_huge_finite_target_or_twist_is_rejected_and_never_reaches_the_reference(panda):
    s, clock, refs, _ = make(panda)
    p, o = pose_to_lists(panda.fk(s.core.q))
    assert offer_target(s, {"seq": 1, "pose": {"position": p, "orientation": o}})
    run(s, clock, 5)
    hostile = [
        {"seq": 2, "pose": {"position": [1e308, 0.0, 0.0], "orientation": o}},
        {"seq": 3, "pose": {"position": [0.0, -1e300, 1e300], "orientation": o}},
        {"seq": 4, "pose": {"position": [60.0, 0.0, 0.0], "orientation": o}},  # far beyond reach
        {"seq": 5, "pose": {"position": p, "orientation": o}, "twist": [1e308, 0, 0, 0, 0, 0]},
        {"seq": 6, "pose": {"position": p, "orientation": o}, "twist": [0, 0, 0, 0, 0, 1e5]},
    ]
    for msg in hostile:
        assert not offer_target(s, msg)
        run(s, clock, 2)
    assert s.count.rejected == len(hostile)
    assert (
        "m from the base" in status_message(s.status())["last_error"]
        or "twist" in s.count.last_error
    )
    assert s.state is State.TRACKING
    # valid targets are still followed, and every reference is finite and within limits
    near = {"position": [p[0] + 0.02, p[1], p[2]], "orientation": o}
    for seq in range(7, 47):  # a 100 Hz stream for 0.4 s
        assert offer_target(s, {"seq": seq, "pose": near})
        run(s, clock, 5)
    assert s.state is State.TRACKING and refs[-1]["pos_err"] < 1e-3
    legal(panda, refs, s.core.vmax)


def test_a_target_within_reach_bounds_is_accepted(panda):
    core = DiffIK(panda, SessionParams(), panda.mid_values())
    reach = panda.reach(core.tip)
    assert 0.8 < reach < 2.0  # a Panda reaches about 0.85 m: the bound is an upper bound
    for q in np.random.default_rng(0).uniform(panda.lower, panda.upper, (200, 7)):
        p = panda.fk(q, core.tip).translation
        assert np.linalg.norm(p) <= reach + 1e-9
        core.check_target(p, None)


def test_a_step_that_would_publish_nan_is_withheld_halts_and_recovers(panda):
    """The last line of defence: a target that slipped past the input checks."""
    s, clock, refs, statuses = make(panda)
    p, o = pose_to_lists(panda.fk(s.core.q))
    far = {"position": [p[0] + 0.1, p[1], p[2]], "orientation": o}
    assert offer_target(s, {"seq": 1, "pose": far})
    run(s, clock, 20)
    moving = np.abs(np.array(refs[-1]["velocity"])).max()
    assert moving > 0
    # put a poisonous target straight into the slot, bypassing offer_target's checks
    bad = parse_pose([1e308, 0.0, 0.0], o)
    s._target = Target(TargetCommand(2, *bad, None, [1e308, 0.0, 0.0], o), clock.ns)
    run(s, clock, 1)
    assert s.count.faults == 1
    assert s.state is State.HALTING and s.reason == "non_finite_reference"
    assert statuses[-1]["reason"] == "non_finite_reference" and statuses[-1]["faults"] == 1
    run(s, clock, 200)  # it halts from the last good reference, and does not track that target
    assert s.state is State.HALTED
    assert refs[-1]["velocity"] == [0.0] * 7
    legal(panda, refs, s.core.vmax)
    steps = np.abs(np.diff([r["position"] for r in refs], axis=0))
    assert np.all(steps <= s.core.vmax * s.dt * (1 + 1e-9))
    # the next valid target resumes tracking
    for seq in range(3, 63):  # a 100 Hz stream for 0.6 s
        assert offer_target(s, {"seq": seq, "pose": {"position": p, "orientation": o}})
        run(s, clock, 5)
    assert s.state is State.TRACKING and refs[-1]["pos_err"] < 1e-3
    legal(panda, refs, s.core.vmax)


def test_core_undoes_a_non_finite_step(panda):
    core = DiffIK(panda, SessionParams(), panda.mid_values())
    q0, dq0 = core.q.copy(), core.dq.copy()
    info = core.track(parse_pose([1e308, 0.0, 0.0], [0, 0, 0, 1]), None, 0.002)
    assert info.fault == 1
    np.testing.assert_array_equal(core.q, q0)
    np.testing.assert_array_equal(core.dq, dq0)


def test_state_values_of_unbounded_joints_are_bounded():
    from ik_service.errors import InvalidSeed
    from ik_service.models import model_from_urdf

    from .urdfs import MIXED

    wrist = model_from_urdf("mixed", MIXED, "tool")
    cont = [j.index for j in wrist.joints if j.type == "continuous"]
    assert cont
    values = wrist.mid_values()
    values[cont[0]] = 1e308
    with pytest.raises(InvalidSeed, match="without limits"):
        wrist.check_values(values)
    values[cont[0]] = 1000.0 * math.pi  # a multi-turn encoder reading is fine
    wrist.check_values(values)


def test_one_message_cannot_lock_a_session_with_its_seq(panda):
    s, clock, refs, _ = make(panda, stale_timeout=0.1)
    p, o = pose_to_lists(panda.fk(s.core.q))
    pose = {"position": [p[0] + 0.01, p[1], p[2]], "orientation": o}
    assert offer_target(s, {"seq": 2**64 - 1, "pose": pose})
    run(s, clock, 1)
    # while that stream is fresh, older seqs are refused (no replays, no reordering)
    assert not offer_target(s, {"seq": 5, "pose": pose})
    assert "not newer" in s.count.last_error
    # a publisher that keeps sending is followed again once the locking target went stale
    accepted_at = None
    for seq in range(6, 60):  # 100 Hz for 0.54 s
        if offer_target(s, {"seq": seq, "pose": pose}):
            accepted_at = accepted_at or seq
        run(s, clock, 5)
    assert accepted_at is not None and accepted_at <= 6 + 11  # within stale_timeout plus a period
    assert refs[-1]["target_seq"] == 59 and s.state is State.TRACKING
    assert refs[-1]["pos_err"] < 1e-3
    # within a fresh stream the rule is unchanged: not newer is rejected
    assert not offer_target(s, {"seq": 59, "pose": pose})


def velocity_changes(refs):
    """|dq_k - dq_{k-1}| per tick (n,) for consecutive references."""
    dq = np.array([r["velocity"] for r in refs])
    return np.abs(np.diff(dq, axis=0))


@pytest.mark.parametrize("solver", ["dls", "qp"])
def test_resume_after_a_halt_ramps_the_velocity(panda, solver):
    s, clock, refs, _ = make(panda, rate_hz=200, solver=solver)
    p, o = pose_to_lists(panda.fk(s.core.q))
    far = {"position": [p[0] + 0.3, p[1], p[2]], "orientation": o}
    seq = 0

    def stream(ticks):
        nonlocal seq
        for _ in range(ticks // 2):
            seq += 1
            offer_target(s, {"seq": seq, "pose": far})
            run(s, clock, 2)

    stream(100)  # start: up to speed toward a far target
    assert np.abs(np.array(refs[-1]["velocity"])).max() > 0.5 * s.core.vmax.min()
    s.pause()
    stream(100)
    assert s.state is State.HALTED
    s.resume()
    stream(100)  # resume: a far target again, from rest
    assert s.state is State.TRACKING
    limit = s.core.amax * s.dt * (1 + 1e-9) + 1e-12
    steps = velocity_changes(refs)
    worst = np.max(steps / limit)
    assert np.all(steps <= limit), f"velocity step {worst:.3g} x the acceleration limit"
    # the limits are those of the model where it has them (Franka's), else v_max / halt_time
    assert np.all(s.core.amax <= panda.acceleration)
    default = s.core.vmax / s.params.halt_time
    assert np.allclose(s.core.amax, np.minimum(default, panda.acceleration))


def test_max_acceleration_parameter(panda):
    s, *_ = make(panda, max_acceleration=2.0)
    assert np.all(s.core.amax == 2.0)
    s, *_ = make(panda, max_acceleration={"panda_joint1": 1.0, "panda_joint7": 1e4})
    assert s.core.amax[0] == 1.0 and s.core.amax[6] == panda.acceleration[6]  # model caps it
    from ik_service.errors import InvalidOptions, JointNotFound

    with pytest.raises(InvalidOptions, match="max_acceleration"):
        SessionParams(max_acceleration=-1)
    with pytest.raises(JointNotFound):
        make(panda, max_acceleration={"nope": 1.0})
    s, *_ = make(panda)
    with pytest.raises(JointNotFound):
        s.update({"max_acceleration": {"nope": 1.0}})


EVENTS = st.lists(
    st.one_of(
        st.tuples(st.just("target"), st.floats(-0.5, 0.5), st.floats(-0.5, 0.5)),
        st.tuples(st.just("gap"), st.floats(0.0, 0.4), st.just(0.0)),
        st.tuples(st.sampled_from(["pause", "resume"]), st.just(0.0), st.just(0.0)),
    ),
    min_size=1,
    max_size=30,
)


@settings(
    max_examples=40, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture]
)
@given(events=EVENTS, rate=st.sampled_from([100.0, 500.0]), solver=st.sampled_from(["dls", "qp"]),
       close=st.booleans())  # fmt: skip
def test_no_reference_ever_steps_its_velocity(panda, events, rate, solver, close):
    """Start, jumps, pauses, resumes, stale gaps and close: every velocity change is bounded."""
    s, clock, refs, _ = make(panda, rate_hz=rate, solver=solver, halt_time=0.1)
    p, o = pose_to_lists(panda.fk(s.core.q))
    seq = 0
    for kind, a, b in events:
        if kind == "target":
            seq += 1
            offer_target(s, {"seq": seq, "pose": {"position": [p[0] + a, p[1] + b, p[2]],
                                                  "orientation": o}})  # fmt: skip
            run(s, clock, 3)
        elif kind == "gap":
            run(s, clock, max(1, round(a / s.dt)))
        elif kind == "pause":
            s.pause()
            run(s, clock, 1)
        else:
            s.resume()
            run(s, clock, 1)
    if close:
        s.request_close("closed_by_client")
        run(s, clock, round(0.5 / s.dt))
        assert s.state is State.CLOSED and refs[-1]["velocity"] == [0.0] * 7
    legal(panda, refs, s.core.vmax)
    limit = s.core.amax * s.dt * (1 + 1e-9) + 1e-12
    if len(refs) > 1:
        steps = velocity_changes(refs)
        assert np.all(steps <= limit), np.max(steps / limit)
