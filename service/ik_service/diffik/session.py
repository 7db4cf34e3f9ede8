"""The session state machine of streaming differential IK (pure: typed inputs, typed outputs).

States: ``waiting_for_state`` (opened without initial joints: nothing is published until the
first measured joints arrive, which become the reference exactly; no measured joints within
``idle_timeout`` close the session with reason ``no_state``) -> ``idle`` (no fresh target,
holding; measured joints re-synchronise the reference) ->
``tracking`` (a fresh target: one :class:`~ik_service.diffik.tick.DiffIK` step per tick) ->
``halting`` (stale target, pause, close or a withheld step: a ramp to zero velocity within the
acceleration limits) -> ``halted`` (holding) -> ``closed``. A fresh target moves ``idle`` or
``halted`` back to ``tracking``.

Inputs are :class:`~ik_service.diffik.records.TargetCommand` and measured joint values (the wire
layer parses messages into them); outputs are a :class:`~ik_service.diffik.records.Reference`
per tick, :class:`~ik_service.diffik.records.StatusReport` on every change and at least every
:data:`STATUS_PERIOD_NS`, and optionally a :class:`~ik_service.diffik.records.TickRecord` per
tick for a tracer. They arrive and leave as plain callables, so this module knows neither zenoh
nor the tracer.

Threads: :meth:`Session.offer_target`, :meth:`Session.offer_state` and the commands
(:meth:`Session.pause`, :meth:`Session.resume`, :meth:`Session.update`,
:meth:`Session.request_close`, :meth:`Session.client_alive`) may be called from any thread (zenoh
callbacks, query handlers); they only fill latest-value slots or a command queue.
:meth:`Session.tick` is called by one scheduler thread; it alone changes the reference and the
state.
"""

from __future__ import annotations

import dataclasses
import math
import threading
import time
from collections.abc import Callable, Mapping
from typing import Any

import numpy as np

from ik_service.diffik.limits import acceleration_limits
from ik_service.diffik.params import SessionParams
from ik_service.diffik.recorder import TickRecorder
from ik_service.diffik.records import (
    Counters,
    Reference,
    State,
    StatusReport,
    Target,
    TargetCommand,
    TickRecord,
    TraceHeader,
)
from ik_service.diffik.tick import FAULTS, DiffIK, StepInfo
from ik_service.errors import IKError, InvalidOptions, InvalidTarget
from ik_service.models.robot import RobotModel
from ik_service.numerics.lie import quaternion

STATUS_PERIOD_NS = 50_000_000
"""Status reports go out on every state change and at least every 50 ms (20 Hz)."""

_IDLE_STATES = (State.IDLE, State.HALTED)


class Session:
    """One streaming differential-IK session (see the module docstring)."""

    def __init__(
        self,
        sid: str,
        model_id: str,
        robot: RobotModel,
        params: SessionParams,
        initial: np.ndarray | None = None,
        *,
        publish_ref: Callable[[Reference], None],
        publish_status: Callable[[StatusReport], None],
        on_tick: Callable[[TickRecord], None] | None = None,
        on_closed: Callable[[Session], None] | None = None,
        require_liveliness: bool = False,
        clock: Callable[[], int] = time.monotonic_ns,
        wall_clock: Callable[[], int] = time.time_ns,
    ) -> None:
        """Create a session (``idle`` at ``initial``; without it ``waiting_for_state``).

        Args:
            sid: session id.
            model_id: model id.
            robot: the model.
            params: parameters (``tip`` None: the model's default tip).
            initial: initial joint values; None: publish nothing until measured joints arrive
                (:meth:`offer_state`), then start exactly there.
            publish_ref: called with each tick's reference.
            publish_status: called with each status report.
            on_tick: optional tracer hook, called with one tick record per tick.
            on_closed: called once, after the final status, when the session closes.
            require_liveliness: close the session if :meth:`client_alive` is not called with True
                within ``params.liveliness_grace``.
            clock: monotonic clock [ns] (injected in tests).
            wall_clock: wall clock [ns] for stamps.

        Raises:
            FrameNotFound: unknown tip.
            InvalidSeed: bad initial joints.
        """
        tip = robot.check_tip(params.tip)
        self.params = params if params.tip == tip else dataclasses.replace(params, tip=tip)
        waiting = initial is None  # the core's mid-limit values are then never published
        values = robot.mid_values() if waiting else robot.check_values(initial, "initial")
        self.sid, self.model_id, self.robot = sid, model_id, robot
        self.core = DiffIK(robot, self.params, values)
        self.joint_names = robot.joint_names
        self.state = State.WAITING_FOR_STATE if waiting else State.IDLE
        self.reason = "opened"
        self._publish_ref, self._publish_status = publish_ref, publish_status
        self._on_closed = on_closed
        self._clock, self._wall = clock, wall_clock
        now = clock()
        self.opened_ns = self._last_activity_ns = now
        self._last_status_ns = 0
        self._require_alive = require_liveliness
        self._alive_seen = False
        self._alive_deadline_ns = now + int(params.liveliness_grace * 1e9)
        self._target: Target | None = None
        self._measured: tuple[int, np.ndarray] | None = None  # (seq, values)
        self._last_state_seq = -1
        self._last_target_seq: int | None = None
        self._faulted_seq: int | None = None  # a target whose step was withheld: not resumed
        self._lock = threading.Lock()
        self._commands: list[tuple[str, Any]] = []
        self._paused = False
        self._closing: str | None = None
        self.count = Counters()
        self.trace_header = TraceHeader(
            sid, model_id, self.core.tip, self.joint_names, now, DiffIK.condition, quaternion
        )
        self._recorder = (
            TickRecorder(self.trace_header, on_tick, self.core) if on_tick is not None else None
        )
        self._pos_err: float | None = None
        self._rot_err: float | None = None
        self._set_params_derived(self.params)

    def _set_params_derived(self, params: SessionParams) -> None:
        self.period_ns = round(1e9 / params.rate_hz)
        self.dt = self.period_ns / 1e9
        self._stale_ns = int(params.stale_timeout * 1e9)
        self._idle_ns = int(params.idle_timeout * 1e9)

    # -- inputs (any thread) ---------------------------------------------------------------------

    def offer_target(self, cmd: TargetCommand) -> bool:
        """Put a target in the slot (True), or reject and count it (False, the previous stays).

        Checked here: ``seq`` (the rule of :meth:`_stream_interrupted`), the target's distance
        and twist against what the arm can follow (:meth:`DiffIK.check_target`).
        """
        now = self._clock()
        try:
            last = self._last_target_seq
            if cmd.seq < 0:
                raise InvalidTarget(f"seq must be an integer >= 0, got {cmd.seq}")
            if last is not None and cmd.seq <= last and not self._stream_interrupted(now):
                raise InvalidTarget(
                    f"seq {cmd.seq} is not newer than the last accepted seq {last} (a stream may "
                    "start over at any seq after a pause longer than stale_timeout)"
                )
            self.core.check_target(cmd.p, cmd.twist)
        except IKError as exc:
            self.reject(exc.message)
            return False
        self._last_target_seq = cmd.seq
        self._target = Target(cmd, now)
        self.count.targets += 1
        return True

    def _stream_interrupted(self, now: int) -> bool:
        """No target accepted for longer than ``stale_timeout``: any ``seq`` starts over.

        (So a new publisher or a restarted client resynchronises, and no message locks a session.)
        """
        target = self._target
        return target is None or now - target.arrival_ns > self._stale_ns

    def offer_state(self, seq: int, values: np.ndarray) -> bool:
        """Put measured joint values (model order, checked against the limits) in the slot."""
        if seq < 0:
            self.reject(f"state seq must be an integer >= 0, got {seq}")
            return False
        self._measured = (seq, values)
        self.count.states += 1
        return True

    def reject(self, reason: str) -> None:
        """Count a rejected inbound message (the wire layer reports its own rejections here)."""
        with self._lock:
            self.count.rejected += 1
            self.count.last_error = reason

    def pause(self) -> None:
        """Halt smoothly and hold until :meth:`resume` (targets are still received)."""
        self._command("pause", None)

    def resume(self) -> None:
        """End a pause (``idle``, then tracking the next fresh target)."""
        self._command("resume", None)

    def update(self, changes: Mapping[str, Any]) -> SessionParams:
        """Validate new parameters now (returning the effective ones); apply them next tick.

        Raises:
            InvalidOptions: an unknown name, a value out of range, or a change of ``tip``.
            JointNotFound: a ``max_acceleration`` map naming a joint the model does not have.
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
    def overruns(self) -> int:
        """Deadlines missed and skipped (the scheduler counts them here)."""
        return self.count.overruns

    @overruns.setter
    def overruns(self, value: int) -> None:
        self.count.overruns = value

    @property
    def closed(self) -> bool:
        """True once the session is closed."""
        return self.state is State.CLOSED

    def tick(self, now_ns: int | None = None, lateness_ns: int = 0) -> None:
        """Run one tick: apply commands, change state, step the reference, publish.

        ``now_ns``: service clock [ns] (default: the session's); ``lateness_ns``: how late the
        tick started after its deadline [ns] (from the scheduler).
        """
        if self.state is State.CLOSED:
            return
        now = self._clock() if now_ns is None else now_ns
        if self._commands:
            self._apply_commands(now)
        c = self.count
        c.ticks += 1
        c.last_lateness_ns = lateness_ns
        c.max_lateness_ns = max(c.max_lateness_ns, lateness_ns)
        target = self._target
        age_ns = now - target.arrival_ns if target is not None else None
        if target is not None:
            self._last_activity_ns = max(self._last_activity_ns, target.arrival_ns)
        fresh = age_ns is not None and age_ns <= self._stale_ns
        if not self._transition(now, target, fresh):
            return  # closed, or still waiting for measured joints (nothing to publish)
        info = self._step(now, target, age_ns)
        if self.state is State.CLOSED:
            return
        self._emit(now, target, age_ns, info)
        if now - self._last_status_ns >= STATUS_PERIOD_NS:
            self._send_status(now)

    def _transition(self, now: int, target: Target | None, fresh: bool) -> bool:
        """The state changes a tick starts with; False when there is nothing to publish."""
        state = self.state
        if state is State.WAITING_FOR_STATE:
            return self._wait_for_state(now)
        if state is State.TRACKING and (self._closing or self._paused or not fresh):
            reason = self._closing or ("paused" if self._paused else "stale_target")
            self._change(State.HALTING, reason, now)
            self.count.halts += 1
        elif state in _IDLE_STATES:
            why = self._why_close(now)
            if why is not None:
                self._closing = why
                self._close(now)
                return False
            resumable = target is not None and target.seq != self._faulted_seq
            if fresh and resumable and not self._paused:
                self._change(State.TRACKING, "target", now)
        return True

    def _wait_for_state(self, now: int) -> bool:
        """Waiting: the first measured joints become the reference (``idle``; True: publish it).

        That tick holds there (the first reference equals the measured joints); tracking starts
        on the next tick. Without measured joints nothing is published: False, after closing
        when the session must close (``no_state`` after ``idle_timeout`` from open).
        """
        measured = self._measured
        if measured is None:
            why = self._why_close(now, activity_ns=self.opened_ns)
            if why is not None:
                self._closing = "no_state" if why == "idle_timeout" else why
                self._close(now)
            elif now - self._last_status_ns >= STATUS_PERIOD_NS:
                self._send_status(now)
            return False
        self._last_state_seq = measured[0]
        self.core.resync(measured[1])
        if self._recorder is not None:
            self._recorder.moved()
        self._last_activity_ns = now
        self._change(State.IDLE, "state_received", now)
        return True

    def _why_close(self, now: int, activity_ns: int | None = None) -> str | None:
        """Why an idle or halted session closes now, or None."""
        if self._closing:
            return self._closing
        if self._require_alive and not self._alive_seen and now > self._alive_deadline_ns:
            return "no_liveliness"
        last = self._last_activity_ns if activity_ns is None else activity_ns
        if now - last > self._idle_ns:
            return "idle_timeout"
        return None

    def _step(self, now: int, target: Target | None, age_ns: int | None) -> StepInfo | None:
        """Move the reference for this tick; the linearisation at the target, if any."""
        core = self.core
        if self.state is State.TRACKING:
            assert target is not None
            cmd = target.command
            advance = age_ns / 1e9 if age_ns else 0.0
            core.set_tip_targets(cmd.others)
            info = core.track((cmd.R, cmd.p), cmd.twist, self.dt, advance)
            if not info.fault:
                self._errors(info.e)
                return info
            self._fault(info.fault, target, now)
        if self.state is State.HALTING:
            if core.halt(self.dt):
                self._change(State.HALTED, "halted", now)
                if self._closing:
                    self._emit(now, target, age_ns, None)
                    self._close(now)
                    return None
        else:
            core.hold()
            self._resync_if_idle()
        if target is None:
            return None
        info = core.evaluate((target.command.R, target.command.p))
        self._errors(info.e)
        return info

    def _resync_if_idle(self) -> None:
        """While idle, new measured joints become the reference."""
        measured = self._measured
        if (
            self.state is State.IDLE
            and measured is not None
            and measured[0] != self._last_state_seq
        ):
            self._last_state_seq = measured[0]
            self.core.resync(measured[1])
            if self._recorder is not None:
                self._recorder.moved()

    def _errors(self, e: np.ndarray) -> None:  # norms of [e_p; e_R] (hypot: no overflow)
        self._pos_err = math.hypot(e[0], e[1], e[2])
        self._rot_err = math.hypot(e[3], e[4], e[5])

    def _emit(self, now: int, target: Target | None, age_ns: int | None, info: Any) -> None:
        """Publish this tick's reference (and hand the tracer its record)."""
        core = self.core
        age_s = age_ns / 1e9 if age_ns is not None else None
        stamp = self._wall()
        q, dq = core.q.tolist(), core.dq.tolist()  # fresh lists: the tracer may keep them
        state = self.state.value
        target_seq = target.seq if target is not None else None
        self._publish_ref(
            Reference(self.sid, self.count.ticks, stamp, self.joint_names, q, dq, self._pos_err,
                      self._rot_err, state, target_seq, age_s)
        )  # fmt: skip
        if self._recorder is not None:
            d = None if (g := self.core.collisions) is None else g.distance
            self._recorder.record(self.count.ticks, now, stamp, state,
                                  (self._pos_err, self._rot_err), q, dq,
                                  self.count.last_lateness_ns, age_s, target, info, d)  # fmt: skip

    def _fault(self, code: int, target: Target, now: int) -> None:
        """A step that would have published a bad reference (undone by the core): halt.

        The reference halts from the last good one; the target that caused it is not tracked
        again (a newer target resumes tracking).
        """
        self.count.faults += 1
        self.count.halts += 1
        self._faulted_seq = target.seq
        self.count.last_error = f"{FAULTS[code]}: target seq {target.seq} was not followed"
        self._change(State.HALTING, FAULTS[code], now)

    def _apply_commands(self, now: int) -> None:
        with self._lock:
            commands, self._commands = self._commands, []
        for name, arg in commands:
            if name == "pause":
                self._paused = True
            elif name == "resume":
                if self._paused and self.state is State.HALTED:
                    self._change(State.IDLE, "resumed", now)
                self._paused = False
            elif name == "update":
                self.params = arg
                self.core.set_params(arg)
                self._set_params_derived(arg)
            elif name == "close" and not self._closing:
                self._closing = str(arg)

    def _change(self, state: State, reason: str, now: int) -> None:
        self.state, self.reason = state, reason
        self._send_status(now)

    def _close(self, now: int) -> None:
        self.core.hold()
        self.state = State.CLOSED
        self.reason = self._closing or "closed"
        self._send_status(now)
        if self._on_closed is not None:
            self._on_closed(self)

    def _send_status(self, now: int) -> None:
        self._last_status_ns = now
        self._publish_status(self.status(now))

    def status(self, now: int | None = None) -> StatusReport:
        """The session's current state and counters."""
        now = self._clock() if now is None else now
        target, c, guard = self._target, self.count, self.core.collisions
        return StatusReport(
            self.sid, self.model_id, self.state.value, self.reason, self._paused, self._wall(),
            c.ticks, c.overruns, c.rejected, c.targets, c.states, c.halts, c.faults,
            target.seq if target is not None else None,
            (now - target.arrival_ns) / 1e9 if target is not None else None,
            self._pos_err, self._rot_err, c.last_lateness_ns / 1e9, c.max_lateness_ns / 1e9,
            c.last_error, *(guard.proximity() if guard is not None else (None, ())),
        )  # fmt: skip
