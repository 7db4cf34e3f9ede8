"""What goes into and comes out of a streaming session, as named types (no wire forms here).

Inputs, parsed by the wire layer (``ik_service.wire.codec``) from the messages clients publish:
:class:`TargetCommand` (a target pose) and measured joint values. Outputs, turned back into
messages by the wire layer: one :class:`Reference` per tick, a :class:`StatusReport` on every
change and periodically, and (for the tracer) one :class:`TickRecord` per tick.
"""

from __future__ import annotations

import dataclasses
import enum
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any, NamedTuple

import numpy as np


class State(enum.Enum):
    """Session states (see :mod:`ik_service.diffik.session`)."""

    WAITING_FOR_STATE = "waiting_for_state"
    IDLE = "idle"
    TRACKING = "tracking"
    HALTING = "halting"
    HALTED = "halted"
    CLOSED = "closed"


class TargetCommand(NamedTuple):
    """A target as a client sent it, parsed.

    Attributes:
        seq: the sender's sequence number (>= 0).
        R: desired tip rotation (3, 3), world frame.
        p: desired tip position (3,) [m], world frame.
        twist: feed-forward twist ``[vx, vy, vz, wx, wy, wz]`` (6,) [m/s, rad/s], world-aligned,
            or None.
        position: the position as sent [m] (for traces).
        orientation: the quaternion as sent, ``[x, y, z, w]`` (for traces).
        others: targets of the session's further tips (``diffik.tasks``), possibly none.
    """

    seq: int
    R: np.ndarray
    p: np.ndarray
    twist: np.ndarray | None
    position: list[float]
    orientation: list[float]
    others: tuple[TipTarget, ...] = ()


class TipTarget(NamedTuple):
    """The target of one further tip of a session: rotation (3, 3), position (3,) [m], world."""

    tip: str
    R: np.ndarray
    p: np.ndarray


@dataclass(frozen=True)
class Target:
    """An accepted target in the session's latest-value slot: the command and its arrival.

    Attributes:
        command: what the client sent.
        arrival_ns: service clock (monotonic) at arrival [ns].
    """

    command: TargetCommand
    arrival_ns: int

    @property
    def seq(self) -> int:
        """The sender's sequence number."""
        return self.command.seq

    @property
    def position(self) -> list[float]:
        """The position as sent [m]."""
        return self.command.position

    @property
    def orientation(self) -> list[float]:
        """The quaternion as sent, ``[x, y, z, w]``."""
        return self.command.orientation


class Reference(NamedTuple):
    """One joint reference: what a tick publishes for the robot.

    Attributes:
        session: session id.
        tick: tick number (1, 2, ...; one reference per tick, none skipped).
        stamp_ns: service wall clock [ns since the epoch].
        names: joint names, in the order of ``q`` and ``dq``.
        q: joint position reference [rad or m].
        dq: joint velocity reference [rad/s or m/s].
        pos_err: position error norm to the target [m] (None before the first target).
        rot_err: rotation error norm to the target [rad] (None before the first target).
        state: the session state's value (``idle``, ``tracking``, ...).
        target_seq: ``seq`` of the target used (None before the first).
        target_age_s: its age on the service clock [s] (None before the first).
    """

    session: str
    tick: int
    stamp_ns: int
    names: list[str]
    q: list[float]
    dq: list[float]
    pos_err: float | None
    rot_err: float | None
    state: str
    target_seq: int | None
    target_age_s: float | None


class StatusReport(NamedTuple):
    """A session's state and counters (published on every change and periodically).

    Counters: ``ticks`` run, ``overruns`` (deadlines missed and skipped), ``rejected`` (inbound
    messages refused), ``targets`` and ``states`` accepted, ``halts``, ``faults`` (steps withheld
    because their reference would have been non-finite or out of limits).
    """

    session: str
    model: str
    state: str
    reason: str
    paused: bool
    stamp_ns: int
    ticks: int
    overruns: int
    rejected: int
    targets: int
    states: int
    halts: int
    faults: int
    target_seq: int | None
    target_age_s: float | None
    pos_err: float | None
    rot_err: float | None
    lateness_s: float
    max_lateness_s: float
    last_error: str
    min_distance: float | None = None
    """With collision avoidance: the closest active pair's distance at the latest reference [m]."""
    min_distance_pair: tuple[str, ...] = ()
    """That pair's geometry names."""


@dataclass(frozen=True, eq=False)
class TraceHeader:
    """What every tick record of one session shares (one object per session, by reference).

    The tracer's logger thread turns records into columns, using the two functions below so that
    the logged numbers are exactly what the session would have computed itself.

    Attributes:
        session: session id.
        model: model id.
        tip: tip frame.
        joint_names: joint names (the order of ``q`` and ``dq``).
        opened_ns: service clock at open [ns] (a record's ``now_ns`` minus this is session time).
        condition: ``J (6, n) -> float``: the condition number of a Jacobian.
        quaternion: ``R (3, 3) -> (x, y, z, w)``: the unit quaternion of a rotation, ``w >= 0``.
    """

    session: str
    model: str
    tip: str
    joint_names: list[str]
    opened_ns: int
    condition: Callable[[np.ndarray], float]
    quaternion: Callable[[np.ndarray], tuple[float, float, float, float]]


class TickRecord(NamedTuple):
    """What a tick hands the tracer: values it already has, converted later, off the loop.

    Attributes:
        header: the session's :class:`TraceHeader`.
        tick: tick number.
        now_ns: service clock (monotonic) [ns].
        stamp_ns: wall clock [ns].
        state: the state's value.
        pos_err, rot_err: error norms [m, rad] or None.
        q, dq: the reference published (lists; owned by the record).
        lateness_ns: how late the tick started after its deadline [ns].
        target_age_s: age of the target used [s] or None.
        cond: the bytes of the Jacobian (6, n) float64 when the condition number is due, None when
            unchanged since the previous record, NaN when the tick had no Jacobian.
        target: the :class:`Target` used, or None.
        achieved: the tip pose at the reference, as the bytes of ``(R (3, 3), p (3,))`` float64
            or a ``pin.SE3``.
    """

    header: TraceHeader
    tick: int
    now_ns: int
    stamp_ns: int
    state: str
    pos_err: float | None
    rot_err: float | None
    q: list[float]
    dq: list[float]
    lateness_ns: int
    target_age_s: float | None
    cond: Any
    target: Target | None
    achieved: Any
    min_distance: float | None = None
    """With collision avoidance: the closest pair's distance at the reference [m]."""


@dataclasses.dataclass
class Counters:
    """What a session counts (see :class:`~ik_service.diffik.records.StatusReport`)."""

    ticks: int = 0
    overruns: int = 0
    rejected: int = 0
    targets: int = 0
    states: int = 0
    halts: int = 0
    faults: int = 0
    last_lateness_ns: int = 0
    max_lateness_ns: int = 0
    last_error: str = ""
