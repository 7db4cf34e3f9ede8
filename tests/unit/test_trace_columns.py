"""The control-loop side of tracing: the record buffer and the tick record -> column conversion."""

from __future__ import annotations

import itertools
import math
import threading
from types import SimpleNamespace
from typing import Any

import numpy as np
import pinocchio as pin
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from ik_service.diffik.session import TraceHeader
from ik_service.diffik.tick import DiffIK
from ik_service.numerics.lie import quaternion
from ik_service.trace import TICK_FIELDS, RowBuffer, columns_from_ticks
from ik_service.trace.columns import group_ticks_by_session
from ik_service.wire import codec

from .streams import offer_state, offer_target

STATES = ["idle", "tracking", "halting", "halted"]
OPENED_NS = 5_000_000_000


def header(n: int = 3, sid: str = "s1") -> TraceHeader:
    return TraceHeader(
        sid, "m", "tip", [f"j{j}" for j in range(n)], OPENED_NS, DiffIK.condition,
        quaternion,
    )  # fmt: skip


def make_record(
    h: TraceHeader, i: int, state: str = "tracking", with_target: bool = True
) -> tuple[Any, ...]:
    """Tick ``i`` of a session, in the form ``Session(on_tick=...)`` hands over."""
    n = len(h.joint_names)
    target = SimpleNamespace(position=[i, 0.0, 1.0], orientation=[0.0, 0.0, 0.0, 1.0])
    achieved = pin.SE3(np.diag([-1.0, -1.0, 1.0]), np.array([i, 0.5, 1.0]))  # half turn about z
    return (
        h, i, OPENED_NS + 2_000_000 * i, 1_000_000_000 + 2_000_000 * i, state,
        0.1 / (i + 1) if with_target else None, 0.2 / (i + 1) if with_target else None,
        [0.01 * i + j for j in range(n)], [-0.01 * i - j for j in range(n)], 10_000 * i,
        0.001 * i if with_target else None, 10.0 + i, target if with_target else None, achieved,
        0.05 + 0.001 * i if with_target else None,
    )  # fmt: skip


def test_record_layout_is_the_session_contract() -> None:
    assert len(make_record(header(), 0)) == len(TICK_FIELDS) == 15
    assert TICK_FIELDS[0] == "header" and TICK_FIELDS[-1] == "min_distance"
    h = header()
    cols = columns_from_ticks([make_record(h, 0), make_record(h, 1, with_target=False)])
    assert cols.min_distance[0] == 0.05 and np.isnan(cols.min_distance[1])
    assert np.isnan(columns_from_ticks([make_record(h, 0)[:14]]).min_distance).all()  # older form


@settings(max_examples=60, deadline=None)
@given(
    n_joints=st.integers(1, 8),
    plan=st.lists(st.tuples(st.sampled_from(STATES), st.booleans()), min_size=1, max_size=40),
    previous=st.sampled_from([None, *STATES]),
)
def test_columns_hold_exactly_the_records(
    n_joints: int, plan: list[tuple[str, bool]], previous: str | None
) -> None:
    h = header(n_joints)
    recs = [make_record(h, i, s, tgt) for i, (s, tgt) in enumerate(plan)]
    cols = columns_from_ticks(recs, previous)
    assert len(cols) == len(recs)
    np.testing.assert_array_equal(cols.tick, [r[1] for r in recs])
    np.testing.assert_allclose(cols.t, [0.002 * i for i in range(len(recs))], rtol=1e-12)
    np.testing.assert_allclose(cols.lateness_s, [1e-5 * i for i in range(len(recs))])
    nan = math.nan
    np.testing.assert_allclose(cols.pos_err, [nan if r[5] is None else r[5] for r in recs])
    np.testing.assert_allclose(cols.rot_err, [nan if r[6] is None else r[6] for r in recs])
    np.testing.assert_allclose(cols.q, [r[7] for r in recs])
    np.testing.assert_allclose(cols.dq, [r[8] for r in recs])
    assert cols.q.shape == (len(recs), n_joints)
    with_target = [i for i, r in enumerate(recs) if r[12] is not None]
    np.testing.assert_array_equal(cols.target_rows, with_target)
    np.testing.assert_array_equal(cols.age_rows, with_target)
    np.testing.assert_allclose(
        cols.target_pos.reshape(-1, 3),
        [recs[i][12].position for i in with_target] or np.empty((0, 3)),
    )
    np.testing.assert_allclose(cols.achieved_pos, [r[13].translation for r in recs])
    np.testing.assert_allclose(cols.achieved_quat, [[0.0, 0.0, 1.0, 0.0]] * len(recs))
    # State changes: exactly the rows whose state differs from the one before (or from `previous`).
    expected = [i for i, r in enumerate(recs) if r[4] != (recs[i - 1][4] if i else previous)]
    assert cols.state_rows == expected
    assert cols.states == [recs[i][4] for i in expected]
    assert cols.last_state in (None, recs[-1][4]) and (cols.last_state or previous) == recs[-1][4]


def test_missing_errors_are_nan_and_nan_passes_through() -> None:
    h = header()
    no_target = make_record(h, 0, "idle", with_target=False)
    nan_error = (*make_record(h, 1)[:5], math.nan, *make_record(h, 1)[6:])
    cols = columns_from_ticks([no_target, nan_error])
    assert np.isnan(cols.pos_err).all() and np.isnan(cols.rot_err[0]) and cols.rot_err[1] > 0


def test_group_by_session_keeps_order() -> None:
    a, b = header(sid="a"), header(sid="b")
    recs = [make_record(a if i % 2 == 0 else b, i) for i in range(10)]
    groups, bad = group_ticks_by_session(recs)
    assert bad == 0 and list(groups) == ["a", "b"]
    assert [r[1] for r in groups["a"]] == [0, 2, 4, 6, 8]
    assert [r[1] for r in groups["b"]] == [1, 3, 5, 7, 9]


def test_buffer_drops_and_counts_beyond_capacity() -> None:
    buf = RowBuffer(16)
    for i in range(20):
        buf.append(i)
    assert buf.received == 20 and buf.dropped == 4
    assert buf.drain() == list(range(16))
    assert buf.drain() == []
    buf.append(99)
    assert buf.drain() == [99]


def test_buffer_loses_nothing_under_a_concurrent_drain() -> None:
    buf = RowBuffer(1_000_000)
    total = 20_000
    got: list[int] = []
    done = threading.Event()

    def consumer() -> None:
        while not done.is_set():
            got.extend(buf.drain())
        got.extend(buf.drain())

    th = threading.Thread(target=consumer)
    th.start()
    for i in range(total):
        buf.append(i)
    done.set()
    th.join(timeout=10)
    assert not th.is_alive()
    assert got == list(range(total))
    assert buf.dropped == 0


def test_raw_values_are_converted_by_the_logger_side() -> None:
    """cond may be the Jacobian's bytes, poses (R bytes, p bytes) or a pin.SE3: one conversion."""
    rng = np.random.default_rng(5)
    h = header(7)
    recs, jacobians, poses = [], [], []
    for i in range(20):
        J = rng.normal(size=(6, 7))
        pose = pin.SE3.Random()
        raw = (np.ascontiguousarray(pose.rotation).tobytes(), pose.translation.tobytes())
        cond: Any = J.tobytes() if i % 3 == 0 else None  # None: unchanged since the last one
        recs.append((*make_record(h, i)[:11], cond, None, raw if i % 2 else pose.copy()))
        jacobians.append(J)
        poses.append(pose)
    recs[4] = (*recs[4][:11], math.nan, *recs[4][12:])  # no Jacobian at this tick
    recs[5] = (*recs[5][:11], 7.0, *recs[5][12:])  # a number
    cols = columns_from_ticks(recs)
    expected, last = [], math.nan
    for i, J in enumerate(jacobians):
        last = {4: math.nan, 5: 7.0}.get(i, float(np.linalg.cond(J)) if i % 3 == 0 else last)
        expected.append(last)
    np.testing.assert_allclose(cols.cond, expected, rtol=1e-8, equal_nan=True)
    np.testing.assert_allclose(cols.achieved_pos, [p.translation for p in poses], rtol=0, atol=0)
    for got, pose in zip(cols.achieved_quat, poses, strict=True):
        ref = pin.Quaternion(pose.rotation).coeffs()  # x, y, z, w; q and -q: one rotation
        assert min(np.abs(got - ref).max(), np.abs(got + ref).max()) < 1e-12 and got[3] >= 0
    bad = (*recs[0][:11], np.zeros((6, 3)).tobytes(), *recs[0][12:])
    with pytest.raises(ValueError, match="cond"):
        columns_from_ticks([bad])


# -- tick records (the session loop's fast path) ---------------------------------------------------


class _Clock:
    def __init__(self) -> None:
        self.ns = 5_000_000_000

    def __call__(self) -> int:
        return self.ns


def _traced_session_run() -> tuple[list[dict[str, Any]], list[tuple[Any, ...]], Any, list[int]]:
    """A real panda session through every state.

    Returns:
        The published references, the tick records, the robot, the lateness of each tick [ns].

    """
    from ik_service.diffik import Session, SessionParams
    from ik_service.diffik.tick import warmup
    from ik_service.models import load_preset
    from ik_service.solver.types import pose_to_lists

    warmup()
    robot = load_preset("panda")
    clock = _Clock()
    wall = iter(range(10**18, 10**18 + 10**9, 1_000_003))
    refs: list[dict[str, Any]] = []
    ticks: list[tuple[Any, ...]] = []
    lateness: list[int] = []
    params = SessionParams(rate_hz=500, stale_timeout=0.05, halt_time=0.02, idle_timeout=60)
    s = Session(
        "s1", "panda", robot, params, robot.mid_values(),
        publish_ref=lambda r: refs.append(codec.ref_message(r)), publish_status=lambda m: None,
        on_tick=ticks.append, clock=clock, wall_clock=lambda: next(wall),
    )  # fmt: skip
    p, o = pose_to_lists(robot.fk(robot.mid_values()))
    seq = [0]

    def step(n: int, target: bool = False, late_ns: int = 0) -> None:
        for k in range(n):
            if target:
                seq[0] += 1
                dy = 0.05 * math.sin(0.01 * seq[0])
                offer_target(s,
                    {"seq": seq[0], "pose": {"position": [p[0], p[1] + dy, p[2]],
                     "orientation": o}, "twist": [0.0, 0.01, 0.0, 0.0, 0.0, 0.0]}
                )  # fmt: skip
            clock.ns += s.period_ns
            lateness.append(late_ns + 1_000 * k)
            s.tick(lateness_ns=lateness[-1])

    step(3)  # idle, no target yet: no error, no Jacobian
    offer_state(s, {"seq": 1, "joints": {"name": robot.joint_names,
                   "position": (robot.mid_values() + 0.05).tolist()}})  # fmt: skip
    step(3)  # resynchronised while idle: the achieved pose moves
    step(37, target=True, late_ns=20_000)  # tracking (cond refreshed every 10 ticks)
    step(40)  # the target goes stale: halting, halted (evaluated against the old target)
    step(15, target=True)  # tracking again
    s.pause()
    step(20, target=True)  # paused: halting, halted while targets still arrive
    s.resume()
    step(12, target=True)
    s.request_close("done")
    step(30)  # halting, halted, then the close record without a Jacobian
    assert s.closed
    return refs, ticks, robot, lateness


def test_tick_records_make_the_columns_of_what_the_session_published() -> None:
    from ik_service.diffik import _kernels

    refs, ticks, robot, lateness = _RUN
    compiled = (list(quaternion.signatures), list(_kernels.condition.signatures))
    b = columns_from_ticks(ticks)
    # The logger thread must hit the kernels' compiled types: a compile would hold the GIL for
    # seconds and stall the tick thread.
    assert compiled == (list(quaternion.signatures), list(_kernels.condition.signatures))
    assert len(refs) == len(ticks) == ticks[-1][1] and all(
        len(r) == len(TICK_FIELDS) for r in ticks
    )
    # The plots hold exactly what the references carried, tick by tick.
    np.testing.assert_array_equal(b.tick, [r["seq"] for r in refs])
    np.testing.assert_array_equal(b.stamp_ns, [r["stamp_ns"] for r in refs])
    np.testing.assert_array_equal(b.q, [r["position"] for r in refs])
    np.testing.assert_array_equal(b.dq, [r["velocity"] for r in refs])
    nan = math.nan
    np.testing.assert_array_equal(
        b.pos_err, [nan if r["pos_err"] is None else r["pos_err"] for r in refs]
    )
    np.testing.assert_array_equal(
        b.rot_err, [nan if r["rot_err"] is None else r["rot_err"] for r in refs]
    )
    aged = [i for i, r in enumerate(refs) if r["target_age_s"] is not None]
    np.testing.assert_array_equal(b.age_rows, aged)
    np.testing.assert_array_equal(b.target_age_s, [refs[i]["target_age_s"] for i in aged])
    changes = [i for i, r in enumerate(refs) if i == 0 or r["state"] != refs[i - 1]["state"]]
    assert b.state_rows == changes and b.states == [refs[i]["state"] for i in changes]
    np.testing.assert_allclose(np.diff(b.t), 0.002, rtol=1e-9)  # the fake clock: one period a tick
    # every tick publishes until the close (the last steps after it tick a closed session)
    np.testing.assert_array_equal(b.lateness_s, np.asarray(lateness[: len(b)]) / 1e9)
    # The tip pose: Pinocchio's FK at the joints the tick linearised at (a tracking tick before its
    # step, the previous reference; any other tick at its own reference).
    for i, r in enumerate(refs):
        if r["state"] == "tracking":
            q_at = np.asarray(refs[i - 1]["position"])
        else:
            q_at = np.asarray(r["position"])
        pose = robot.fk(q_at)
        np.testing.assert_allclose(b.achieved_pos[i], pose.translation, atol=1e-9, err_msg=str(i))
        ref_quat = pin.Quaternion(pose.rotation).coeffs()
        assert min(np.abs(b.achieved_quat[i] - ref_quat).max(),
                   np.abs(b.achieved_quat[i] + ref_quat).max()) < 1e-9  # fmt: skip
    # The run covered what the fast path defers: NaN errors, states, missing targets, cond carry.
    assert {"idle", "tracking", "halting", "halted"} <= set(b.states)
    assert np.isnan(b.pos_err[:6]).all() and np.isnan(b.cond[:6]).all()
    assert len(b.target_rows) == len(b) - 6 and np.isfinite(b.cond[6:-1]).all()
    assert math.isnan(b.cond[-1])  # the close record: no Jacobian
    assert len(set(b.cond[6:-1].tolist())) > 3  # refreshed, not constant
    assert b.joint_names == robot.joint_names and b.tip == "panda_hand_tcp"
    assert not np.array_equal(b.achieved_pos[2], b.achieved_pos[3 + 1])  # resync moved the tip


@settings(max_examples=40, deadline=None)
@given(cuts=st.lists(st.integers(1, 10_000), max_size=8))
def test_tick_records_split_into_flushes_give_the_same_columns(cuts: list[int]) -> None:
    """The logger drains at arbitrary ticks: state and cond carry over between batches."""
    ticks = _RUN[1]
    whole = columns_from_ticks(ticks)
    bounds = [0, *sorted({c % (len(ticks) - 1) + 1 for c in cuts}), len(ticks)]
    state: str | None = None
    cond = math.nan
    parts = []
    for lo, hi in itertools.pairwise(bounds):
        part = columns_from_ticks(ticks[lo:hi], state, cond)
        state, cond = part.last_state or state, float(part.cond[-1])
        parts.append(part)
    np.testing.assert_array_equal(np.concatenate([p.cond for p in parts]), whole.cond)
    np.testing.assert_array_equal(np.concatenate([p.tick for p in parts]), whole.tick)
    np.testing.assert_array_equal(np.concatenate([p.q for p in parts]), whole.q)
    offsets = np.cumsum([0] + [len(p) for p in parts])
    changes = [int(o + i) for o, p in zip(offsets, parts, strict=False) for i in p.state_rows]
    assert changes == whole.state_rows
    assert [s for p in parts for s in p.states] == whole.states


def test_malformed_tick_records_are_rejected_with_the_field_named() -> None:
    ticks = _RUN[1]
    with pytest.raises(ValueError, match="at least one record"):
        columns_from_ticks([])
    with pytest.raises(ValueError, match="tuple of 15"):
        columns_from_ticks([ticks[0][:-2]])
    with pytest.raises(ValueError, match="'q'"):
        columns_from_ticks([(*ticks[0][:7], [0.0], *ticks[0][8:])])
    with pytest.raises(ValueError, match="'pos_err'"):
        columns_from_ticks([(*ticks[10][:5], "x", *ticks[10][6:])])
    with pytest.raises(ValueError, match="'achieved'"):
        columns_from_ticks([(*ticks[0][:-2], "nope", None)])
    with pytest.raises(ValueError, match="'target'"):
        columns_from_ticks([(*ticks[10][:12], {"position": [0, 0, 0]}, *ticks[10][13:])])
    other = type(ticks[0][0])(**{**vars(ticks[0][0]), "session": "s2"})
    with pytest.raises(ValueError, match="more than one session"):
        columns_from_ticks([ticks[0], (other, *ticks[1][1:])])
    groups, bad = group_ticks_by_session([ticks[0], (other, *ticks[1][1:]), ("x",), ticks[2]])
    assert bad == 1 and [len(g) for g in groups.values()] == [2, 1] and list(groups) == ["s1", "s2"]


_RUN = _traced_session_run()
