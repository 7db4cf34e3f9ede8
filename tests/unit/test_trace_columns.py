"""The control-loop side of tracing: the row buffer and the row -> column conversion."""

from __future__ import annotations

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
