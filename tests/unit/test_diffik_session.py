"""The session state machine with injected I/O and a fake clock."""

from __future__ import annotations

import itertools
import math

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from ik_service.diffik import Session, SessionParams, State
from ik_service.diffik.tick import warmup
from ik_service.errors import InvalidOptions
from ik_service.models import load_preset
from ik_service.solver.types import pose_to_lists
from ik_service.wire.codec import status_message

from .streams import offer_state, offer_target, wire_forms

REF_KEYS = {
    "session",
    "seq",
    "stamp_ns",
    "name",
    "position",
    "velocity",
    "pos_err",
    "rot_err",
    "state",
}


class Clock:
    def __init__(self) -> None:
        self.ns = 1_000_000_000

    def __call__(self) -> int:
        return self.ns

    def advance(self, s: float) -> None:
        self.ns += round(s * 1e9)


class Harness:
    def __init__(
        self, robot, require_liveliness=False, on_tick=None, waiting=False, **params
    ) -> None:
        self.clock = Clock()
        self.refs: list[dict] = []
        self.statuses: list[dict] = []
        self.closed: list[Session] = []
        self.params = SessionParams(**params)
        q0 = robot.mid_values()
        q0[3] = -1.6
        self.q0 = q0
        self.robot = robot
        self.s = Session(
            "s1", "panda", robot, self.params, None if waiting else q0,
            **wire_forms(self.refs, self.statuses),
            on_tick=on_tick, on_closed=self.closed.append, clock=self.clock,
            require_liveliness=require_liveliness,
        )  # fmt: skip
        self.seq = 0
        p, o = pose_to_lists(robot.fk(q0))
        self.home = (p, o)

    def target(self, dp=(0.0, 0.0, 0.0), **extra) -> bool:
        p, o = self.home
        self.seq += 1
        msg = {
            "seq": self.seq,
            "pose": {"position": [a + b for a, b in zip(p, dp, strict=False)], "orientation": o},
        }
        msg.update(extra)
        return offer_target(self.s, msg)

    def tick(self, n=1):
        for _ in range(n):
            self.clock.advance(self.s.dt)
            self.s.tick()

    def states(self):
        return [st["state"] for st in self.statuses]


@pytest.fixture(scope="module")
def panda():
    warmup()
    return load_preset("panda")


def test_idle_until_a_target_then_tracking(panda):
    h = Harness(panda)
    h.tick(5)
    assert h.s.state is State.IDLE
    assert all(r["state"] == "idle" for r in h.refs)
    assert all(r["velocity"] == [0.0] * 7 for r in h.refs)
    assert h.target((0.01, 0, 0))
    h.tick()
    assert h.s.state is State.TRACKING
    assert h.statuses[-1]["state"] == "tracking"
    ref = h.refs[-1]
    assert REF_KEYS <= set(ref)
    assert ref["target_seq"] == 1 and ref["target_age_s"] == pytest.approx(h.s.dt)
    assert ref["seq"] == 6 and ref["name"] == panda.joint_names
    assert ref["pos_err"] == pytest.approx(0.01, rel=1e-6)


def test_without_initial_nothing_is_published_until_measured_joints_then_exactly_there(panda):
    h = Harness(panda, waiting=True, rate_hz=100)
    assert h.s.state is State.WAITING_FOR_STATE
    for _ in range(20):  # targets arrive (accepted, counted) but nothing moves or is published
        assert h.target((0.05, 0, 0))
        h.tick()
    assert h.refs == [] and h.s.state is State.WAITING_FOR_STATE
    assert set(h.states()) == {"waiting_for_state"} and h.s.status().targets == 20
    measured = h.q0 + np.array([0.1, -0.05, 0.05, 0.1, 0.0, 0.05, -0.1])
    names = panda.joint_names
    assert offer_state(h.s, {"seq": 1, "joints": {"name": names, "position": measured.tolist()}})
    h.target((0.05, 0, 0))
    h.tick()
    first = h.refs[0]
    assert first["position"] == measured.tolist() and first["velocity"] == [0.0] * 7
    assert first["state"] == "idle" and h.statuses[-1]["reason"] == "state_received"
    h.target((0.05, 0, 0))
    h.tick()
    assert h.s.state is State.TRACKING  # tracking starts from the measured joints, smoothly
    step = np.abs(np.array(h.refs[-1]["position"]) - measured)
    assert np.all(step <= panda.velocity * h.s.dt)


def test_waiting_for_state_times_out_or_closes_without_publishing(panda):
    h = Harness(panda, waiting=True, rate_hz=100, idle_timeout=0.5)
    for _ in range(45):  # streaming targets does not extend the wait for measured joints
        h.target()
        h.tick()
    assert h.s.state is State.WAITING_FOR_STATE
    h.tick(10)
    assert h.s.state is State.CLOSED and h.statuses[-1]["reason"] == "no_state"
    assert h.refs == [] and h.closed == [h.s]
    for close in ("request_close", "client_lost"):
        g = Harness(panda, waiting=True, require_liveliness=True)
        g.s.client_alive(True)
        g.tick(3)
        if close == "request_close":
            g.s.request_close("closed_by_client")
        else:
            g.s.client_alive(False)
        g.tick()
        assert g.s.state is State.CLOSED and g.refs == []
        assert g.statuses[-1]["reason"] in ("closed_by_client", "client_lost")
    g = Harness(panda, waiting=True, require_liveliness=True, rate_hz=100, liveliness_grace=0.3)
    g.tick(32)
    assert g.s.state is State.CLOSED and g.statuses[-1]["reason"] == "no_liveliness"
    assert g.refs == []


def test_stale_target_halts_within_timeout_plus_halt_time(panda):
    h = Harness(panda, rate_hz=500, stale_timeout=0.1, halt_time=0.2, tau_position=0.02)
    for _ in range(50):  # stream at 100 Hz toward a far target: moving at the limits
        h.target((0.2, 0.0, 0.0))
        h.tick(5)
    assert h.s.state is State.TRACKING
    assert np.max(np.abs(h.s.core.dq)) > 0.5
    last_arrival = h.clock.ns
    while h.s.state is not State.HALTED:
        h.tick()
        assert h.clock.ns - last_arrival < 1e9
    elapsed = (h.clock.ns - last_arrival) / 1e9
    assert elapsed <= 0.1 + 0.2 + 2 * h.s.dt
    assert elapsed >= 0.1
    assert h.states()[-3:] == ["tracking", "halting", "halted"][-3:] or "halting" in h.states()
    # velocity ramps down monotonically while halting
    halting = [np.linalg.norm(r["velocity"]) for r in h.refs if r["state"] == "halting"]
    assert halting and all(a >= b for a, b in itertools.pairwise(halting))
    assert h.refs[-1]["velocity"] == [0.0] * 7
    q_hold = h.refs[-1]["position"]
    h.tick(20)
    assert h.refs[-1]["position"] == q_hold and h.s.state is State.HALTED
    # a fresh target resumes tracking
    h.target((0.0, 0.0, 0.0))
    h.tick()
    assert h.s.state is State.TRACKING


def test_bad_targets_counted_and_ignored(panda):
    h = Harness(panda)
    h.target((0.01, 0, 0))
    h.tick()
    p, o = h.home
    bad = [
        {"seq": 100},
        {"seq": 101, "pose": {"position": [0, 0], "orientation": o}},
        {"seq": 102, "pose": {"position": [math.nan, 0, 0], "orientation": o}},
        {"seq": 103, "pose": {"position": p, "orientation": [0, 0, 0, 0]}},
        {"seq": 104, "pose": {"position": p, "orientation": [0, 0, 0, 2]}},
        {"seq": 105, "pose": {"position": p, "orientation": o}, "twist": [1, 2]},
        {"seq": "x", "pose": {"position": p, "orientation": o}},
        {"seq": 1, "pose": {"position": p, "orientation": o}},  # not newer
        "not a map",
    ]
    for msg in bad:
        assert not offer_target(h.s, msg)
        h.tick()
    assert h.s.count.rejected == len(bad)
    assert h.s.state is State.TRACKING
    assert h.refs[-1]["target_seq"] == 1
    assert status_message(h.s.status())["rejected"] == len(bad)
    assert h.s.count.last_error


def test_status_on_every_change_and_at_least_10_hz(panda):
    h = Harness(panda, rate_hz=500)
    h.tick(500)  # 1 s idle
    stamps = [st["ticks"] for st in h.statuses]
    assert len(h.statuses) >= 10
    gaps = np.diff(stamps) * h.s.dt
    assert np.all(gaps <= 0.1 + 1e-9)
    n = len(h.statuses)
    h.target()
    h.tick()
    assert len(h.statuses) == n + 1 and h.statuses[-1]["state"] == "tracking"
    for key in ("ticks", "overruns", "rejected", "target_age_s", "targets"):
        assert key in h.statuses[-1]


def test_idle_timeout_closes(panda):
    h = Harness(panda, rate_hz=100, idle_timeout=0.5)
    h.tick(45)
    assert h.s.state is State.IDLE
    h.tick(10)
    assert h.s.state is State.CLOSED
    assert h.statuses[-1] == {**h.statuses[-1], "state": "closed", "reason": "idle_timeout"}
    assert h.closed == [h.s]
    n = len(h.refs)
    h.tick(3)
    assert len(h.refs) == n and h.closed == [h.s]


def test_client_lost_halts_then_closes(panda):
    h = Harness(panda, require_liveliness=True, rate_hz=500, tau_position=0.02, halt_time=0.1)
    h.s.client_alive(True)
    for _ in range(20):
        h.target((0.2, 0, 0))
        h.tick(2)
    assert h.s.state is State.TRACKING
    h.s.client_alive(False)
    ticks = 0
    while h.s.state is not State.CLOSED:
        h.tick()
        ticks += 1
        assert ticks < 200
    assert ticks * h.s.dt <= 0.1 + 3 * h.s.dt
    assert "halting" in h.states() and h.statuses[-1]["reason"] == "client_lost"
    assert h.refs[-1]["velocity"] == [0.0] * 7


def test_no_liveliness_token_closes_after_grace(panda):
    h = Harness(panda, require_liveliness=True, rate_hz=100, liveliness_grace=0.3)
    h.tick(29)
    assert h.s.state is State.IDLE
    h.tick(3)
    assert h.s.state is State.CLOSED and h.statuses[-1]["reason"] == "no_liveliness"


def test_measured_joints_resync_only_while_idle(panda):
    h = Harness(panda)
    measured = h.q0 + 0.05
    names = panda.joint_names
    assert offer_state(h.s, {"seq": 1, "joints": {"name": names, "position": measured.tolist()}})
    h.tick()
    np.testing.assert_allclose(h.refs[-1]["position"], measured)
    assert not offer_state(h.s, {"seq": 2, "joints": {"name": names[:3], "position": [0, 0, 0]}})
    assert not offer_state(h.s, {"seq": 3, "joints": {"name": ["nope"] * 7, "position": [0] * 7}})
    assert h.s.count.rejected == 2
    h.target()
    h.tick()
    assert h.s.state is State.TRACKING
    q = np.array(h.refs[-1]["position"])
    offer_state(h.s, {"seq": 4, "joints": {"name": names, "position": h.q0.tolist()}})
    h.tick()
    assert np.linalg.norm(np.array(h.refs[-1]["position"]) - q) < 0.01  # not snapped to measured


def test_pause_resume_and_update(panda):
    h = Harness(panda, rate_hz=200, halt_time=0.05)
    h.target((0.05, 0, 0))
    h.tick()
    h.s.pause()
    for _ in range(30):
        h.target((0.05, 0, 0))
        h.tick()
    assert h.s.state is State.HALTED and h.statuses[-1]["paused"] is True
    h.s.resume()
    h.target((0.05, 0, 0))
    h.tick()
    assert h.s.state is State.TRACKING
    assert "idle" in h.states()[-3:]
    eff = h.s.update({"rate_hz": 100, "tau": {"position": 0.2}})
    assert eff.rate_hz == 100 and eff.tau_position == 0.2
    h.tick()
    assert h.s.period_ns == 10_000_000
    with pytest.raises(InvalidOptions, match="rate_hz"):
        h.s.update({"rate_hz": 5000})
    with pytest.raises(InvalidOptions, match="unknown session parameters"):
        h.s.update({"rate": 100})
    with pytest.raises(InvalidOptions, match="tip"):
        h.s.update({"tip": "panda_link8"})


def test_explicit_close_from_idle_is_immediate(panda):
    h = Harness(panda)
    h.tick()
    h.s.request_close("closed_by_client")
    h.tick()
    assert h.s.state is State.CLOSED and h.statuses[-1]["reason"] == "closed_by_client"


def test_tick_records_carry_what_the_tracer_logs(panda):
    from ik_service.trace.columns import TICK_FIELDS, columns_from_ticks

    records: list[tuple] = []
    h = Harness(panda, on_tick=records.append)
    h.tick(2)
    h.target((0.01, 0, 0))
    h.tick(3)
    assert len(records) == 5 and all(len(r) == len(TICK_FIELDS) for r in records)
    assert all(r[0] is h.s.trace_header for r in records)
    assert all(isinstance(r[1], int) and isinstance(r[3], int) for r in records)  # tick, stamp
    cols = columns_from_ticks(records)
    # idle first (no target, no target age), then tracking the target offered
    assert cols.state_rows == [0, 2] and cols.states == ["idle", "tracking"]
    assert cols.target_rows.tolist() == cols.age_rows.tolist() == [2, 3, 4]
    assert cols.tip == "panda_hand_tcp" and len(cols.joint_names) == 7
    assert cols.target_pos[-1, 0] == pytest.approx(h.home[0][0] + 0.01)
    assert cols.q.shape == cols.dq.shape == (5, 7)
    np.testing.assert_array_equal(cols.q, [r["position"] for r in h.refs])
    assert cols.tick.dtype == cols.stamp_ns.dtype == np.int64
    assert 1 < cols.cond[-1] < 1e6
    assert cols.achieved_quat.shape == (5, 4)
    np.testing.assert_allclose(np.linalg.norm(cols.achieved_quat, axis=1), 1.0)
    assert cols.t[-1] == pytest.approx(5 * h.s.dt)
    for name in ("pos_err", "rot_err", "lateness_s", "t", "cond", "target_age_s"):
        assert getattr(cols, name).dtype == np.float64, name


def test_bad_initial_or_tip_rejected(panda):
    from ik_service.errors import FrameNotFound, InvalidSeed

    with pytest.raises(InvalidSeed):
        Session("x", "panda", panda, SessionParams(), np.zeros(3),
                publish_ref=print, publish_status=print)  # fmt: skip
    with pytest.raises(FrameNotFound):
        Session("x", "panda", panda, SessionParams(tip="nope"),
                publish_ref=print, publish_status=print)  # fmt: skip


EVENTS = st.lists(
    st.one_of(
        st.tuples(st.just("target"), st.floats(-0.4, 0.4), st.floats(-0.4, 0.4)),
        st.tuples(st.just("bad"), st.just(0.0), st.just(0.0)),
        st.tuples(st.just("gap"), st.floats(0.0, 0.5), st.just(0.0)),
        st.tuples(st.sampled_from(["pause", "resume", "state"]), st.just(0.0), st.just(0.0)),
    ),
    min_size=1,
    max_size=40,
)


@settings(
    max_examples=40, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture]
)
@given(events=EVENTS, rate=st.sampled_from([100.0, 500.0]), close=st.booleans(), wait=st.booleans())
def test_any_event_sequence_keeps_the_reference_legal(panda, events, rate, close, wait):
    """Random targets, bad messages, gaps, pauses, measured joints: the reference stays legal.

    Opened without initial joints (``wait``), nothing is published before the first measured
    joints, and the first reference is exactly those.
    """
    h = Harness(panda, rate_hz=rate, tau_position=0.02, halt_time=0.05, velocity_scale=0.5,
                waiting=wait, idle_timeout=60.0)  # fmt: skip
    vmax = panda.velocity * 0.5
    lo, hi = h.s.core.lo, h.s.core.hi
    for kind, a, b in events:
        if kind == "target":
            h.target((a, b, 0.0))
            h.tick(3)
        elif kind == "bad":
            offer_target(h.s, {"seq": -1})
            h.tick()
        elif kind == "gap":
            h.tick(max(1, round(a / h.s.dt)))
        elif kind == "pause":
            h.s.pause()
            h.tick()
        elif kind == "resume":
            h.s.resume()
            h.tick()
        else:
            joints = {"name": panda.joint_names, "position": h.q0.tolist()}
            offer_state(h.s, {"seq": h.s.count.states + 1, "joints": joints})
            h.tick()
    if wait and h.s.count.states == 0:
        assert h.refs == []
    elif wait:
        assert h.refs[0]["position"] == h.q0.tolist()
    if close and h.s.state is State.WAITING_FOR_STATE:
        h.s.request_close("closed_by_client")
        h.tick()
        assert h.s.state is State.CLOSED and h.refs == []
    elif close:
        h.s.request_close("closed_by_client")
        h.tick(round(0.1 / h.s.dt) + 2)
        assert h.s.state is State.CLOSED
        assert h.refs[-1]["velocity"] == [0.0] * 7
    prev = None
    for ref in h.refs:
        q, dq = np.array(ref["position"]), np.array(ref["velocity"])
        assert np.all(np.abs(dq) <= vmax * (1 + 1e-9))
        assert np.all(q >= lo - 1e-12) and np.all(q <= hi + 1e-12)
        if prev is not None and ref["state"] != "idle" and prev["state"] != "idle":
            step = np.abs(q - np.array(prev["position"]))  # no jump, except a resync while idle
            assert np.all(step <= vmax * h.s.dt * (1 + 1e-9) + 1e-15)
        if ref["state"] in ("idle", "halted"):
            assert ref["velocity"] == [0.0] * 7
        prev = ref
    assert h.s.count.rejected == sum(1 for e in events if e[0] == "bad")
    seqs = [r["seq"] for r in h.refs]
    first = seqs[0] if seqs else 1  # ticks while waiting for measured joints publish nothing
    assert seqs == list(range(first, first + len(seqs)))  # one reference per tick, none skipped
