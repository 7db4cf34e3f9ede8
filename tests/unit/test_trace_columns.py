"""The control-loop side of tracing: the row buffer and the row -> column conversion."""

from __future__ import annotations

import itertools
import math
import threading
from typing import Any

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from ik_service.trace import ROW_KEYS, RowBuffer, columns_from_rows
from ik_service.trace.columns import group_by_session

STATES = ["idle", "tracking", "halting", "halted"]


def make_row(
    i: int, n: int = 3, sid: str = "s1", state: str = "tracking", with_target: bool = True
) -> dict[str, Any]:
    return {
        "session": sid,
        "model": "m",
        "tick": i,
        "t": 0.002 * i,
        "stamp_ns": 1_000_000_000 + 2_000_000 * i,
        "state": state,
        "pos_err": 0.1 / (i + 1),
        "rot_err": 0.2 / (i + 1),
        "q": [0.01 * i + j for j in range(n)],
        "dq": [-0.01 * i - j for j in range(n)],
        "joint_names": [f"j{j}" for j in range(n)],
        "lateness_s": 1e-5 * i,
        "target_age_s": 0.001 * i if with_target else None,
        "cond": 10.0 + i,
        "target": {"position": [i, 0.0, 1.0], "orientation": [0.0, 0.0, 0.0, 1.0]}
        if with_target
        else None,
        "achieved": {"position": [i, 0.5, 1.0], "orientation": [0.0, 0.0, 1.0, 0.0]},
        "tip": "tip",
    }


def test_row_keys_match_the_session_contract() -> None:
    assert set(make_row(0)) == set(ROW_KEYS)


@settings(max_examples=60, deadline=None)
@given(
    n_joints=st.integers(1, 8),
    plan=st.lists(st.tuples(st.sampled_from(STATES), st.booleans()), min_size=1, max_size=40),
    previous=st.sampled_from([None, *STATES]),
)
def test_columns_hold_exactly_the_rows(
    n_joints: int, plan: list[tuple[str, bool]], previous: str | None
) -> None:
    rows = [make_row(i, n_joints, state=s, with_target=tgt) for i, (s, tgt) in enumerate(plan)]
    cols = columns_from_rows(rows, previous)
    assert len(cols) == len(rows)
    np.testing.assert_array_equal(cols.tick, [r["tick"] for r in rows])
    np.testing.assert_allclose(cols.pos_err, [r["pos_err"] for r in rows])
    np.testing.assert_allclose(cols.rot_err, [r["rot_err"] for r in rows])
    np.testing.assert_allclose(cols.q, [r["q"] for r in rows])
    np.testing.assert_allclose(cols.dq, [r["dq"] for r in rows])
    assert cols.q.shape == (len(rows), n_joints)
    with_target = [i for i, r in enumerate(rows) if r["target"] is not None]
    np.testing.assert_array_equal(cols.target_rows, with_target)
    np.testing.assert_array_equal(cols.age_rows, with_target)
    np.testing.assert_allclose(
        cols.target_pos.reshape(-1, 3),
        [rows[i]["target"]["position"] for i in with_target] or np.empty((0, 3)),
    )
    np.testing.assert_allclose(cols.achieved_quat, [r["achieved"]["orientation"] for r in rows])
    # State changes: exactly the rows whose state differs from the one before (or from `previous`).
    expected = [
        i for i, r in enumerate(rows) if r["state"] != (rows[i - 1]["state"] if i else previous)
    ]
    assert cols.state_rows == expected
    assert cols.states == [rows[i]["state"] for i in expected]
    assert (
        cols.last_state in (None, rows[-1]["state"])
        and (cols.last_state or previous) == rows[-1]["state"]
    )


def test_malformed_rows_are_rejected_with_the_key_named() -> None:
    with pytest.raises(ValueError, match="at least one row"):
        columns_from_rows([])
    bad = make_row(0)
    del bad["cond"]
    with pytest.raises(ValueError, match="cond"):
        columns_from_rows([bad])
    short = make_row(1)
    short["q"] = [0.0]
    with pytest.raises(ValueError, match=r"'q' must .*3"):
        columns_from_rows([make_row(0), short])
    nan_tick = make_row(1)
    nan_tick["pos_err"] = "x"
    with pytest.raises(ValueError, match="pos_err"):
        columns_from_rows([nan_tick])
    with pytest.raises(ValueError, match="more than one session"):
        columns_from_rows([make_row(0, sid="a"), make_row(1, sid="b")])


def test_nan_errors_pass_through() -> None:
    row = make_row(0)
    row["pos_err"] = math.nan
    assert math.isnan(columns_from_rows([row]).pos_err[0])


def test_group_by_session_keeps_order() -> None:
    rows = [make_row(i, sid="ab"[i % 2]) for i in range(10)]
    groups = group_by_session(rows)
    assert [r["tick"] for r in groups["a"]] == [0, 2, 4, 6, 8]
    assert [r["tick"] for r in groups["b"]] == [1, 3, 5, 7, 9]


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


def test_lazy_values_are_converted_by_the_logger_side() -> None:
    """cond may be the Jacobian, poses may be pin.SE3: same columns as the processed forms."""
    import pinocchio as pin

    rng = np.random.default_rng(5)
    eager, lazy = [], []
    for i in range(20):
        J = rng.normal(size=(6, 7))
        pose = pin.SE3.Random()
        quat = pin.Quaternion(pose.rotation).coeffs().tolist()
        row = make_row(i, 7)
        row["cond"] = float(np.linalg.cond(J))
        row["achieved"] = {"position": pose.translation.tolist(), "orientation": quat}
        row["target"] = row["achieved"] if i % 3 else None
        eager.append(row)
        lazy.append(dict(row, cond=J, achieved=pose.copy(), target=pose.copy() if i % 3 else None))
    lazy[4]["cond"] = None
    eager[4]["cond"] = math.nan
    lazy[5]["cond"] = np.float32(7.0)
    eager[5]["cond"] = 7.0
    a, b = columns_from_rows(eager), columns_from_rows(lazy)
    np.testing.assert_allclose(b.cond, a.cond, rtol=1e-9, equal_nan=True)
    np.testing.assert_allclose(b.achieved_pos, a.achieved_pos)
    np.testing.assert_allclose(b.achieved_quat, a.achieved_quat, atol=1e-12)
    np.testing.assert_array_equal(b.target_rows, a.target_rows)
    np.testing.assert_allclose(b.target_quat, a.target_quat, atol=1e-12)
    bad = dict(lazy[0], cond=np.zeros(3))
    with pytest.raises(ValueError, match="cond"):
        columns_from_rows([bad])


# -- tick records (the session loop's fast path) ---------------------------------------------------


class _Clock:
    def __init__(self) -> None:
        self.ns = 5_000_000_000

    def __call__(self) -> int:
        return self.ns


def _traced_session_run() -> tuple[list[dict[str, Any]], list[tuple[Any, ...]], Any]:
    """A real panda session through every state, with both hooks: (dict rows, tick records)."""
    from ik_service.diffik import Session, SessionParams
    from ik_service.diffik.tick import warmup
    from ik_service.models import load_preset
    from ik_service.solver.types import pose_to_lists

    warmup()
    robot = load_preset("panda")
    clock = _Clock()
    wall = iter(range(10**18, 10**18 + 10**9, 1_000_003))
    rows: list[dict[str, Any]] = []
    ticks: list[tuple[Any, ...]] = []
    params = SessionParams(rate_hz=500, stale_timeout=0.05, halt_time=0.02, idle_timeout=60)
    s = Session(
        "s1", "panda", robot, params, None,
        publish_ref=lambda m: None, publish_status=lambda m: None,
        on_row=rows.append, on_tick=ticks.append, clock=clock, wall_clock=lambda: next(wall),
    )  # fmt: skip
    p, o = pose_to_lists(robot.fk(robot.mid_values()))
    seq = [0]

    def step(n: int, target: bool = False, late_ns: int = 0) -> None:
        for k in range(n):
            if target:
                seq[0] += 1
                dy = 0.05 * math.sin(0.01 * seq[0])
                s.offer_target(
                    {"seq": seq[0], "pose": {"position": [p[0], p[1] + dy, p[2]],
                     "orientation": o}, "twist": [0.0, 0.01, 0.0, 0.0, 0.0, 0.0]}
                )  # fmt: skip
            clock.ns += s.period_ns
            s.tick(lateness_ns=late_ns + 1_000 * k)

    step(3)  # idle, no target yet: no error, no Jacobian
    s.offer_state({"seq": 1, "joints": {"name": robot.joint_names,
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
    return rows, ticks, robot


def _assert_same_columns(a: Any, b: Any) -> None:
    import dataclasses

    for f in dataclasses.fields(a):
        x, y = getattr(a, f.name), getattr(b, f.name)
        if isinstance(x, np.ndarray):
            assert x.dtype == y.dtype and x.shape == y.shape, f.name
            np.testing.assert_array_equal(x, y, err_msg=f.name)  # bit for bit (NaN == NaN)
        else:
            assert x == y, f.name


def test_tick_records_make_exactly_the_columns_of_the_dict_rows() -> None:
    from ik_service.diffik import _kernels
    from ik_service.numerics.lie import quaternion
    from ik_service.trace.columns import TICK_FIELDS, columns_from_ticks

    rows, ticks, robot = _traced_session_run()
    compiled = (list(quaternion.signatures), list(_kernels.condition.signatures))
    b = columns_from_ticks(ticks)
    # The logger thread must hit the kernels' compiled types: a compile would hold the GIL for
    # seconds and stall the tick thread.
    assert compiled == (list(quaternion.signatures), list(_kernels.condition.signatures))
    assert len(rows) == len(ticks) == ticks[-1][1] and all(
        len(r) == len(TICK_FIELDS) for r in ticks
    )
    a = columns_from_rows(rows)
    _assert_same_columns(a, b)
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
    from ik_service.trace.columns import columns_from_ticks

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
    from ik_service.trace.columns import columns_from_ticks, group_ticks_by_session

    ticks = _RUN[1]
    with pytest.raises(ValueError, match="at least one record"):
        columns_from_ticks([])
    with pytest.raises(ValueError, match="tuple of 14"):
        columns_from_ticks([ticks[0][:-1]])
    with pytest.raises(ValueError, match="'q'"):
        columns_from_ticks([(*ticks[0][:7], [0.0], *ticks[0][8:])])
    with pytest.raises(ValueError, match="'achieved'"):
        columns_from_ticks([(*ticks[0][:-1], "nope")])
    with pytest.raises(ValueError, match="'target'"):
        columns_from_ticks([(*ticks[10][:12], {"position": [0, 0, 0]}, *ticks[10][13:])])
    other = type(ticks[0][0])(**{**vars(ticks[0][0]), "session": "s2"})
    with pytest.raises(ValueError, match="more than one session"):
        columns_from_ticks([ticks[0], (other, *ticks[1][1:])])
    groups, bad = group_ticks_by_session([ticks[0], (other, *ticks[1][1:]), ("x",), ticks[2]])
    assert bad == 1 and [len(g) for g in groups.values()] == [2, 1] and list(groups) == ["s1", "s2"]


_RUN = _traced_session_run()
