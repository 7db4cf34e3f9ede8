"""The session state machine of streaming differential IK (pure: I/O arrives as callables).

States (DESIGN.md): ``idle`` (no fresh target, holding; measured joints re-synchronise the
reference) -> ``tracking`` (a fresh target: one :class:`~ik_service.diffik.tick.DiffIK` step per
tick) -> ``halting`` (stale target, pause or close: a smooth ramp to zero velocity) -> ``halted``
(holding) -> ``closed``. A fresh target moves ``idle`` or ``halted`` back to ``tracking``.

Threads: :meth:`Session.offer_target`, :meth:`Session.offer_state` and the commands
(:meth:`Session.pause`, :meth:`Session.resume`, :meth:`Session.update`,
:meth:`Session.request_close`, :meth:`Session.client_alive`) may be called from any thread (zenoh
callbacks, query handlers); they only fill latest-value slots or a command queue.
:meth:`Session.tick` is called by one scheduler thread; it alone changes the reference and the
state.
"""

from __future__ import annotations

import dataclasses
import enum
import math
import threading
import time
from collections.abc import Callable, Mapping
from dataclasses import dataclass
from typing import Any

import numpy as np

from ik_service.diffik.params import SessionParams
from ik_service.diffik.tick import FAULTS, DiffIK, StepInfo, acceleration_limits
from ik_service.errors import IKError, InvalidOptions, InvalidSeed, InvalidTarget
from ik_service.models.robot import RobotModel
from ik_service.numerics.lie import quaternion
from ik_service.solver.types import parse_pose

Publish = Callable[[dict[str, Any]], None]

TickSink = Callable[[tuple[Any, ...]], None]
"""The tracer's per-tick hook: takes one tick record (see :class:`TraceHeader`)."""

COND_EVERY = 10
"""The condition number in traces is refreshed every 10 ticks (an eigenvalue solve)."""

STATUS_PERIOD_NS = 50_000_000
"""Status messages are published on every state change and at least every 50 ms (20 Hz)."""


class State(enum.Enum):
    """Session states."""

    IDLE = "idle"
    TRACKING = "tracking"
    HALTING = "halting"
    HALTED = "halted"
    CLOSED = "closed"


@dataclass(frozen=True)
class Target:
    """A parsed target in the latest-value slot.

    Attributes:
        seq: sender's sequence number.
        pose: desired tip pose as ``(R (3, 3), p (3,))`` arrays.
        twist: feed-forward twist (6,) or None.
        arrival_ns: service clock (monotonic) at arrival [ns].
        position: the position as sent [m] (for traces).
        orientation: the quaternion as sent, ``[x, y, z, w]`` (for traces).

    """

    seq: int
    pose: tuple[np.ndarray, np.ndarray]
    twist: np.ndarray | None
    arrival_ns: int
    position: list[float]
    orientation: list[float]


@dataclass(frozen=True, eq=False)
class TraceHeader:
    """What every tick record of one session shares (one object per session, by reference).

    A tick record is a plain tuple of values the tick already has, in the order of
    ``ik_service.trace.columns.TICK_FIELDS``; its first item is this header. The tracer's logger
    thread turns records into columns, using the two functions below so that the logged numbers
    are exactly what the session would have computed itself.

    Attributes:
        session: session id.
        model: model id.
        tip: tip frame.
        joint_names: joint names (the order of ``q`` and ``dq``).
        opened_ns: service clock at open [ns] (a record's ``now_ns`` minus this is session time).
        condition: ``J (6, n) -> float``: the condition number of a Jacobian
            (:meth:`DiffIK.condition <ik_service.diffik.tick.DiffIK.condition>`).
        quaternion: ``R (3, 3) -> (x, y, z, w)``: the unit quaternion of a rotation, ``w >= 0``.

    """

    session: str
    model: str
    tip: str
    joint_names: list[str]
    opened_ns: int
    condition: Callable[[np.ndarray], float]
    quaternion: Callable[[np.ndarray], tuple[float, float, float, float]]


@dataclass(frozen=True)
class Measured:
    """Measured joints in the latest-value slot."""

    seq: int
    values: np.ndarray
    arrival_ns: int


class Session:
    """One streaming differential-IK session."""

    def __init__(
        self,
        sid: str,
        model_id: str,
        robot: RobotModel,
        params: SessionParams,
        initial: np.ndarray | None = None,
        *,
        publish_ref: Publish,
        publish_status: Publish,
        on_tick: TickSink | None = None,
        on_closed: Callable[[Session], None] | None = None,
        require_liveliness: bool = False,
        clock: Callable[[], int] = time.monotonic_ns,
        wall_clock: Callable[[], int] = time.time_ns,
    ) -> None:
        """Create a session (state ``idle``).

        Args:
            sid: session id.
            model_id: model id.
            robot: the model.
            params: parameters (``tip`` None: the model's default tip).
            initial: initial joint values; default the mid-limit configuration.
            publish_ref: called with each reference message (a dict, wire form).
            publish_status: called with each status message.
            on_tick: optional tracer hook (``Tracer.row_factory``), called with one tick record
                per tick: a tuple of raw values the tick already computed, no conversion
                (:class:`TraceHeader`).
            on_closed: called once, after the final status, when the session closes.
            require_liveliness: close the session if :meth:`client_alive` is not called with True
                within ``params.liveliness_grace``.
            clock: monotonic clock [ns] (injected in tests).
            wall_clock: wall clock [ns] for message stamps.

        Raises:
            FrameNotFound: unknown tip.
            InvalidSeed: bad initial joints.

        """
        tip = robot.check_tip(params.tip)
        self.params = params if params.tip == tip else _replace(params, tip=tip)
        values = robot.mid_values() if initial is None else robot.check_values(initial, "initial")
        self.sid = sid
        self.model_id = model_id
        self.robot = robot
        self.core = DiffIK(robot, self.params, values)
        self.joint_names = robot.joint_names
        self.state = State.IDLE
        self._state_str = State.IDLE.value
        self.reason = "opened"
        self._publish_ref = publish_ref
        self._publish_status = publish_status
        self.on_tick = on_tick
        self._on_closed = on_closed
        self._clock = clock
        self._wall = wall_clock
        now = clock()
        self.opened_ns = now
        self._last_activity_ns = now
        self._last_status_ns = 0
        self._require_alive = require_liveliness
        self._alive_seen = False
        self._alive_deadline_ns = now + int(params.liveliness_grace * 1e9)
        self._target: Target | None = None
        self._measured: Measured | None = None
        self._last_state_seq = -1
        self._last_target_seq: int | None = None
        self._lock = threading.Lock()
        self._commands: list[tuple[str, Any]] = []
        self._paused = False
        self._closing: str | None = None
        # counters
        self.ticks = 0
        self.overruns = 0
        self.rejected = 0
        self.targets = 0
        self.states = 0
        self.halts = 0
        self.faults = 0
        self._faulted_seq: int | None = None  # a target whose step was withheld: not resumed
        self.last_lateness_ns = 0
        self.max_lateness_ns = 0
        self.last_error = ""
        self._cond_due = True  # the next tick record with a Jacobian carries it (for cond)
        self._idle_pose: Any = None  # tip pose while no target was ever received (for traces)
        self.trace_header = TraceHeader(
            sid, model_id, self.core.tip, self.joint_names, now, DiffIK.condition,
            quaternion,
        )  # fmt: skip
        self._pos_err: float | None = None
        self._rot_err: float | None = None
        self._set_params_derived(self.params)

    def _set_params_derived(self, params: SessionParams) -> None:
        self.period_ns = round(1e9 / params.rate_hz)
        self.dt = self.period_ns / 1e9
        self._stale_ns = int(params.stale_timeout * 1e9)
        self._idle_ns = int(params.idle_timeout * 1e9)

    # -- inputs (any thread) ---------------------------------------------------------------------

    def offer_target(self, msg: Mapping[str, Any]) -> bool:
        """Put a target message (wire form: ``seq``, ``pose``, optional ``twist``) in the slot.

        A bad message is rejected and counted; the session goes on with its previous target.

        Returns:
            True if accepted.

        """
        now = self._clock()
        try:
            seq = msg["seq"]
            if isinstance(seq, bool) or not isinstance(seq, int) or seq < 0:
                raise InvalidTarget(f"seq must be an integer >= 0, got {seq!r}")
            last = self._last_target_seq
            if last is not None and seq <= last and not self._stream_interrupted(now):
                raise InvalidTarget(
                    f"seq {seq} is not newer than the last accepted seq {last} (a stream may "
                    "start over at any seq after a pause longer than stale_timeout)"
                )
            pose = msg["pose"]
            position, orientation = pose["position"], pose["orientation"]
            se3 = parse_pose(position, orientation, "target pose")
            twist = None
            raw = msg.get("twist")
            if raw is not None:
                twist = np.asarray(raw, dtype=float).reshape(-1)
                if twist.shape != (6,) or not np.all(np.isfinite(twist)):
                    raise InvalidTarget("twist must be 6 finite numbers [vx, vy, vz, wx, wy, wz]")
            self.core.check_target(se3[1], twist)
        except (KeyError, TypeError, ValueError, IKError) as exc:
            self.reject(_describe(exc, "target"))
            return False
        self._last_target_seq = seq
        self._target = Target(seq, se3, twist, now, list(position), list(orientation))
        self.targets += 1
        return True

    def _stream_interrupted(self, now: int) -> bool:
        """True when no target was accepted for longer than ``stale_timeout``.

        The sequence rule: a target is accepted when its ``seq`` is greater than the last
        accepted one, or when the last accepted target is stale (its stream was interrupted), so
        a new publisher or a restarted client resynchronises with any ``seq`` once the session
        has stopped following the old stream, and no single message can lock a session.
        """
        target = self._target
        return target is None or now - target.arrival_ns > self._stale_ns

    def offer_state(self, msg: Mapping[str, Any]) -> bool:
        """Put a measured-joints message (``seq``, ``joints: {name, position}``) in the slot.

        Returns:
            True if accepted.

        """
        now = self._clock()
        try:
            seq = msg["seq"]
            if isinstance(seq, bool) or not isinstance(seq, int) or seq < 0:
                raise InvalidSeed(f"seq must be an integer >= 0, got {seq!r}")
            joints = msg["joints"]
            values = self.robot.values_from_named(
                list(joints["name"]), list(joints["position"]), "state joints"
            )
        except (KeyError, TypeError, ValueError, IKError) as exc:
            self.reject(_describe(exc, "state"))
            return False
        self._measured = Measured(seq, values, now)
        self.states += 1
        return True

    def reject(self, reason: str) -> None:
        """Count a rejected inbound message (also used by the wire layer for undecodable bytes)."""
        with self._lock:
            self.rejected += 1
            self.last_error = reason

    def pause(self) -> None:
        """Halt smoothly and hold until :meth:`resume` (targets are still received)."""
        self._command("pause", None)

    def resume(self) -> None:
        """End a pause (the session goes ``idle`` and tracks the next fresh target)."""
        self._command("resume", None)

    def update(self, changes: Mapping[str, Any]) -> SessionParams:
        """Validate new parameters now and apply them at the next tick.

        Raises:
            InvalidOptions: an unknown name, a value out of range, or a change of ``tip``.
            JointNotFound: a ``max_acceleration`` map naming a joint the model does not have.

        Returns:
            The effective parameters after the update.

        """
        params = SessionParams.from_dict(dict(changes), base=self.params)
        if params.tip != self.params.tip:
            raise InvalidOptions("tip cannot change during a session; open a new session")
        acceleration_limits(self.robot, params, self.core.vmax)  # joint names checked now
        self._command("update", params)
        return params

    def request_close(self, reason: str = "closed") -> None:
        """Halt smoothly (if moving) and close."""
        self._command("close", reason)

    def client_alive(self, alive: bool) -> None:
        """Report the opening client's liveliness token appearing (True) or vanishing (False)."""
        if alive:
            self._alive_seen = True
        else:
            self.request_close("client_lost")

    def abort(self, reason: str) -> None:
        """Close at once without a halt ramp (after an internal failure; scheduler thread)."""
        if self.state is not State.CLOSED:
            self._closing = reason
            self._close(self._clock())

    def _command(self, name: str, arg: Any) -> None:
        with self._lock:
            self._commands.append((name, arg))

    # -- the tick (scheduler thread) -------------------------------------------------------------

    @property
    def closed(self) -> bool:
        """True once the session is closed."""
        return self.state is State.CLOSED

    def tick(self, now_ns: int | None = None, lateness_ns: int = 0) -> None:
        """Run one tick: apply commands, update the state, step the reference, publish.

        Args:
            now_ns: service clock [ns] (default: the session's clock).
            lateness_ns: how late this tick started after its deadline [ns] (from the scheduler).

        """
        if self.state is State.CLOSED:
            return
        now = self._clock() if now_ns is None else now_ns
        if self._commands:
            self._apply_commands()
        self.ticks += 1
        self.last_lateness_ns = lateness_ns
        if lateness_ns > self.max_lateness_ns:
            self.max_lateness_ns = lateness_ns
        target = self._target
        age_ns = now - target.arrival_ns if target is not None else None
        fresh = age_ns is not None and age_ns <= self._stale_ns
        if target is not None:
            self._last_activity_ns = max(self._last_activity_ns, target.arrival_ns)
        state: State = self.state
        core = self.core
        dt = self.dt
        info: StepInfo | None = None
        e: np.ndarray | None = None

        if state is State.TRACKING and (self._closing or self._paused or not fresh):
            reason = self._closing or ("paused" if self._paused else "stale_target")
            state = self._change(State.HALTING, reason, now)
            self.halts += 1
        elif state in (State.IDLE, State.HALTED):
            if self._closing:
                self._close(now)
                return
            if self._require_alive and not self._alive_seen and now > self._alive_deadline_ns:
                self._closing = "no_liveliness"
                self._close(now)
                return
            if now - self._last_activity_ns > self._idle_ns:
                self._closing = "idle_timeout"
                self._close(now)
                return
            if (
                fresh
                and not self._paused
                and target is not None
                and target.seq != self._faulted_seq
            ):
                state = self._change(State.TRACKING, "target", now)

        if state is State.TRACKING:
            assert target is not None
            info = core.track(target.pose, target.twist, dt, age_ns / 1e9 if age_ns else 0.0)
            e = info.e
            if info.fault:
                state = self._fault(info.fault, target, now)
        if state is not State.TRACKING:
            if state is State.HALTING:
                if core.halt(dt):
                    state = self._change(State.HALTED, "halted", now)
                    if self._closing:
                        self._publish(now, target, age_ns, None)
                        self._close(now)
                        return
            else:
                core.hold()
                measured = self._measured
                if (
                    state is State.IDLE
                    and measured is not None
                    and measured.seq != self._last_state_seq
                ):
                    self._last_state_seq = measured.seq
                    core.resync(measured.values)
                    self._idle_pose = None
            e = None
            if target is not None:
                info = core.evaluate(target.pose)
                e = info.e
        if e is not None:
            self._pos_err = math.hypot(e[0], e[1], e[2])
            self._rot_err = math.hypot(e[3], e[4], e[5])
        self._publish(now, target, age_ns, info)
        if now - self._last_status_ns >= STATUS_PERIOD_NS:
            self._send_status(now)

    def _publish(self, now: int, target: Target | None, age_ns: int | None, info: Any) -> None:
        core = self.core
        age_s = age_ns / 1e9 if age_ns is not None else None
        stamp = self._wall()
        q, dq = core.q.tolist(), core.dq.tolist()  # fresh lists: the tracer may keep them
        state = self._state_str
        self._publish_ref(
            {
                "session": self.sid,
                "seq": self.ticks,
                "stamp_ns": stamp,
                "name": self.joint_names,
                "position": q,
                "velocity": dq,
                "pos_err": self._pos_err,
                "rot_err": self._rot_err,
                "state": state,
                "target_seq": target.seq if target is not None else None,
                "target_age_s": age_s,
            }
        )
        on_tick = self.on_tick
        if on_tick is not None:
            # The fast trace path: one tuple of what this tick already has (layout:
            # ik_service.trace.columns.TICK_FIELDS); the logger thread converts it. The core's
            # R, p, J are buffers reused by the next tick: their bytes are copied (~0.1 us each);
            # J only when the condition number is due.
            if info is not None:
                achieved: Any = (info.R.tobytes(), info.p.tobytes())
                if self._cond_due or self.ticks % COND_EVERY == 1:
                    cond: Any = info.J.tobytes()
                    self._cond_due = False
                else:
                    cond = None  # unchanged since the previous record
            else:
                cond = math.nan
                self._cond_due = True
                if target is None:  # no target yet: q changes only on resync
                    achieved = self._idle_pose
                    if achieved is None:
                        achieved = self._idle_pose = core.pose()
                else:  # the final record of a halted session that closes
                    achieved = core.pose()
            on_tick(
                (
                    self.trace_header,
                    self.ticks,
                    now,
                    stamp,
                    state,
                    self._pos_err,
                    self._rot_err,
                    q,
                    dq,
                    self.last_lateness_ns,
                    age_s,
                    cond,
                    target,
                    achieved,
                )
            )

    def _fault(self, code: int, target: Target, now: int) -> State:
        """A step that would have published a bad reference (undone by the core): halt.

        The reference halts from the last good one; the target that caused it is not tracked
        again (a newer target resumes tracking).
        """
        self.faults += 1
        self._faulted_seq = target.seq
        self.last_error = f"{FAULTS[code]}: target seq {target.seq} was not followed"
        self.halts += 1
        return self._change(State.HALTING, FAULTS[code], now)

    def _apply_commands(self) -> None:
        with self._lock:
            commands, self._commands = self._commands, []
        for name, arg in commands:
            if name == "pause":
                self._paused = True
            elif name == "resume":
                if self._paused and self.state is State.HALTED:
                    self._paused = False
                    self._change(State.IDLE, "resumed", self._clock())
                self._paused = False
            elif name == "update":
                self.params = arg
                self.core.set_params(arg)
                self._set_params_derived(arg)
            elif name == "close" and not self._closing:
                self._closing = str(arg)

    def _change(self, state: State, reason: str, now: int) -> State:
        self.state = state
        self._state_str = state.value
        self.reason = reason
        self._send_status(now)
        return state

    def _close(self, now: int) -> None:
        self.core.hold()
        self.state = State.CLOSED
        self._state_str = State.CLOSED.value
        self.reason = self._closing or "closed"
        self._send_status(now)
        if self._on_closed is not None:
            self._on_closed(self)

    def _send_status(self, now: int) -> None:
        self._last_status_ns = now
        self._publish_status(self.status_message(now))

    def status_message(self, now: int | None = None) -> dict[str, Any]:
        """Build the status message (wire form)."""
        now = self._clock() if now is None else now
        target = self._target
        return {
            "session": self.sid,
            "model": self.model_id,
            "state": self.state.value,
            "reason": self.reason,
            "paused": self._paused,
            "stamp_ns": self._wall(),
            "ticks": self.ticks,
            "overruns": self.overruns,
            "rejected": self.rejected,
            "targets": self.targets,
            "states": self.states,
            "halts": self.halts,
            "faults": self.faults,
            "target_seq": target.seq if target is not None else None,
            "target_age_s": (now - target.arrival_ns) / 1e9 if target is not None else None,
            "pos_err": self._pos_err,
            "rot_err": self._rot_err,
            "lateness_s": self.last_lateness_ns / 1e9,
            "max_lateness_s": self.max_lateness_ns / 1e9,
            "last_error": self.last_error,
        }


def _replace(params: SessionParams, **changes: Any) -> SessionParams:
    return dataclasses.replace(params, **changes)


def _describe(exc: BaseException, what: str) -> str:
    if isinstance(exc, IKError):
        return exc.message
    if isinstance(exc, KeyError):
        return f"{what} message lacks field {exc.args[0]!r}"
    return f"{what} message is malformed: {exc}"
