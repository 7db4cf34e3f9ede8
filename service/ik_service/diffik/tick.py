"""One differential-IK tick (pure: numpy and Pinocchio, no I/O, no threads).

Per tick (seed, "Numerical IK versus Differential IK"), with the world-aligned split error
``e = [p_d - p; Log(R_d R^T)]`` at the current reference ``q_ref`` and its matching Jacobian ``J``:

1. ``V_cmd = V_d + K e`` with ``K = diag(1/tau_p I3, 1/tau_o I3)`` (``V_d``: optional feed-forward
   twist, world-aligned, ``[v; w]``);
2. ``dq = J^T (J J^T + rho I)^-1 V_cmd`` (DLS, task-space form: a 6x6 solve);
3. joint velocity limits on that physical command: if some ``|dq_i| > v_i`` the whole vector is
   scaled by ``1 / max_i(|dq_i| / v_i)`` (the direction is kept);
4. joint position limits with a margin: per joint ``dq_i`` is clamped so that
   ``q_i + dt dq_i`` stays in ``[lower_i + margin, upper_i - margin]`` (a joint that starts inside
   the margin band may stay there but never moves further out); this only shrinks ``|dq_i|``, so
   the velocity limits still hold;
5. ``q_ref <- integrate(q_ref, dt dq)``: joint values are one per degree of freedom, every joint
   is 1-DoF, so this is ``q_ref + dt dq`` (continuous joints are wrapped into ``(-pi, pi]``, which
   is what ``pinocchio.integrate`` on their ``(cos, sin)`` pair amounts to).

With ``solver="qp"`` steps 2-4 are one velocity-level QP:
``min_dq |J dq - V_cmd|^2 + rho |dq|^2`` subject to the velocity and position bounds of 3-4 as
box constraints, solved by ``daqp`` (called directly, without the ``qpsolvers`` wrapper's
per-call overhead; the tests check it against ``qpsolvers.solve_qp``); its solution need not keep
the direction of the unconstrained step (that is the point: it is the best feasible step).

With the exact Jacobian (``Jlog3`` in the rotation rows, the default) and no active limit, the
error obeys ``de/dt = -K e`` to first order: it decays at the time constants ``tau``.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from typing import NamedTuple, TypeAlias

import numpy as np
import pinocchio as pin

from ik_service.diffik import _kernels
from ik_service.diffik.collisions import CollisionGuard
from ik_service.diffik.limits import acceleration_limits, input_bounds, velocity_limits
from ik_service.diffik.params import SessionParams
from ik_service.diffik.records import TipTarget
from ik_service.diffik.tasks import SessionTasks, TaskStepper
from ik_service.errors import InvalidOptions, InvalidTarget
from ik_service.models.robot import RobotModel
from ik_service.numerics.lie import quaternion


def warmup() -> None:
    """Load (or compile) the numba kernels now, so that no session's first tick pays for it."""
    J = np.eye(6, 7)
    z7 = np.zeros(7)
    ones = np.ones(7)
    _kernels.dls_step(J, np.zeros(6), 1e-4, ones, ones, -ones, ones, z7, 1e-3, np.zeros(7))
    _kernels.clamp_to_position_rates(np.zeros(7), z7, -ones, ones, ones, 1e-3)
    _kernels.limit_acceleration(np.zeros(7), z7, ones, 1e-3)
    _kernels.reference_fault(z7, z7, -ones, ones, ones)
    _kernels.integrate(z7.copy(), z7, 1e-3, -ones, ones, np.zeros(7, dtype=np.bool_))
    _kernels.condition(J)
    _kernels.clip_active(np.zeros(7), -ones, ones)
    _kernels.qp_problem(J, np.zeros(6), 1e-4, ones, ones, -ones, ones, z7, z7, 1e-3, np.eye(7),
                        z7.copy(), z7.copy(), z7.copy())  # fmt: skip
    quaternion(np.eye(3))
    quaternion(np.asfortranarray(np.eye(3)))
    robot_free = np.zeros((1, 4, 4))
    robot_free[0] = np.eye(4)
    args = (robot_free, np.array([[0.0, 0.0, 1.0]]), np.zeros(1, dtype=np.int64), np.eye(4))
    index = np.zeros(1, dtype=np.int64)
    e, J6, R, p = np.zeros(6), np.zeros((6, 7)), np.eye(3), np.zeros(3)
    _kernels.linearize_chain(*args, index, z7, np.zeros(3), np.eye(3), True, e, J6, R, p)
    _kernels.track(*args, index, z7.copy(), np.zeros(3), np.eye(3), np.zeros(6), False,
                   np.ones(6), 1e-4, ones, ones, -ones, ones, np.zeros(7, dtype=np.bool_), 1e-3,
                   True, e, J6, R, p, np.zeros(7))  # fmt: skip


FAULTS = {
    1: "non_finite_reference",
    2: "reference_out_of_limits",
    3: "reference_over_velocity_limit",
    4: "collision_margin",
    5: "collision_halt",
}
"""Why a computed reference was withheld (:attr:`StepInfo.fault`)."""


class StepInfo(NamedTuple):
    """What one tracking step computed (at the reference before the step).

    The arrays are the core's buffers: valid until its next step.

    Attributes:
        R: tip rotation (3, 3) before the step.
        p: tip position (3,) [m] before the step.
        e: world-aligned split error (6,) [m, rad] before the step.
        J: its matching Jacobian (6, n).
        scale: velocity-limit scale applied (1.0 when no limit was active).
        clamped: number of joints whose velocity was clamped by a position limit (or, for the QP,
            whose bound is active).
        accel_limited: number of joints at their acceleration limit (DLS; 0 for the QP, whose
            acceleration bounds count in ``clamped``).
        fault: 0, or the :data:`FAULTS` code of a step that would have produced a non-finite or
            out-of-limit reference: the step was undone (:attr:`DiffIK.q` and :attr:`DiffIK.dq`
            are those before it).

    """

    R: np.ndarray
    p: np.ndarray
    e: np.ndarray
    J: np.ndarray
    scale: float
    clamped: int
    accel_limited: int = 0
    fault: int = 0

    @property
    def pose(self) -> pin.SE3:
        """Tip pose before the step (a copy)."""
        return pin.SE3(self.R.copy(), self.p.copy())


Target: TypeAlias = pin.SE3 | tuple[np.ndarray, np.ndarray]
"""A desired tip pose: a ``pin.SE3`` or ``(R (3, 3), p (3,))`` contiguous float arrays."""


def target_arrays(target: Target) -> tuple[np.ndarray, np.ndarray]:
    """``(R, p)`` of a target as contiguous float arrays."""
    if isinstance(target, pin.SE3):
        return np.ascontiguousarray(target.rotation), np.ascontiguousarray(target.translation)
    return target


class DiffIK:
    """The differential-IK core of one session: the reference ``q_ref`` and the tick.

    Its state (``q``, ``dq``, the tick's buffers and its own writable copies of the chain arrays
    and limits it hands to the compiled kernels) belongs to the session. The
    :class:`RobotModel` is immutable and shared with every other session and query handler; the
    tick itself writes no ``pin.Data`` (:meth:`pose` uses the calling thread's).
    """

    def __init__(self, robot: RobotModel, params: SessionParams, initial: np.ndarray) -> None:
        """Create the core.

        Args:
            robot: the model (shared, immutable).
            params: session parameters (``tip`` resolved or ``None`` for the default tip).
            initial: initial joint values [rad] or [m]; must be within the hard limits.

        """
        self.robot = robot
        self.tip = robot.check_tip(params.tip)
        self.frame_id = robot.frame_id(self.tip)
        self.n = robot.n
        self.q = np.array(initial, dtype=float)
        self.dq = np.zeros(self.n)
        self._wrap = np.array([j.type == "continuous" for j in robot.joints], dtype=np.bool_)
        _wrap_angles(self.q, self._wrap)
        self._e = np.zeros(6)
        self._V = np.zeros(6)
        self._J = np.zeros((6, self.n))
        self._R = np.eye(3)
        self._p = np.zeros(3)
        self._no_twist = np.zeros(6)
        n = self.n
        self._qp_buf = (np.zeros((n, n)), np.zeros(n), np.zeros(n), np.zeros(n))
        self._qp_A = np.zeros((0, n))
        chain = robot.chain(self.tip).copy()
        self._chain = (chain.placement, chain.axis, chain.kind, chain.tip_placement, chain.index)
        self._eye6 = np.eye(6)
        self._qp_failures = 0
        self._q_prev = np.empty(n)
        self._dq_prev = np.empty(n)
        self._hard_lo = robot.lower.copy()
        self._hard_hi = robot.upper.copy()
        self.max_distance, self.max_linear_speed, self.max_angular_speed = input_bounds(
            robot, self.tip
        )
        self.params = params
        self.collisions: CollisionGuard | None = None
        """Collision constraints of the reference (``diffik/collisions.py``), or None."""
        self._collision_halt = False
        self.set_params(params)
        self._tasks: TaskStepper | None = None

    def set_tasks(self, tasks: SessionTasks | None) -> None:
        """Steer further tips and/or keep a posture (:mod:`.tasks`); None: the plain tick.

        Raises:
            FrameNotFound: an unknown tip. InvalidOptions: a tip given twice.
            InvalidSeed: a posture of the wrong size or outside the limits.
        """
        self._tasks = None if tasks is None else TaskStepper(self, tasks)

    def set_tip_targets(self, targets: Sequence[TipTarget]) -> None:
        """Targets of further tips (see :meth:`set_tasks`); each must be one this core steers.

        Raises:
            InvalidOptions: a tip this core does not steer.
        """
        if not targets:
            return
        if self._tasks is None:
            raise InvalidOptions(f"this session steers only its tip '{self.tip}'")
        for t in targets:
            self._tasks.set_target(t.tip, t.R, t.p)

    @property
    def tasks(self) -> TaskStepper | None:
        """The stacked-task step in use, or None (the plain tick)."""
        return self._tasks

    # -- parameters ------------------------------------------------------------------------------

    def set_params(self, params: SessionParams) -> None:
        """Apply new parameters (the tip cannot change)."""
        robot = self.robot
        margin = params.limit_margin
        lo = robot.lower + margin
        hi = robot.upper - margin
        narrow = lo > hi  # a range narrower than twice the margin: keep its middle
        mid = np.where(
            narrow, 0.5 * (np.where(narrow, robot.lower, 0) + np.where(narrow, robot.upper, 0)), 0
        )
        self.lo = np.where(narrow, mid, lo)
        self.hi = np.where(narrow, mid, hi)
        v = velocity_limits(robot)
        self.vmax = v * params.velocity_scale
        self.inv_vmax = 1.0 / self.vmax
        self._vmax_hw = v
        self.amax = acceleration_limits(robot, params, self.vmax)
        self.gain = np.array([1.0 / params.tau_position] * 3 + [1.0 / params.tau_orientation] * 3)
        self.rho = params.damping
        self.exact = params.exact_jacobian
        self.use_qp = params.solver == "qp"
        self.params = params

    # -- input bounds ----------------------------------------------------------------------------

    def check_target(self, position: np.ndarray, twist: np.ndarray | None) -> None:
        """Refuse a target no motion of this arm could follow (see :func:`.limits.input_bounds`).

        Args:
            position: desired tip position (3,) [m], world frame.
            twist: optional feed-forward twist (6,) ``[v; w]`` [m/s, rad/s].

        Raises:
            InvalidTarget: naming the bound that the target exceeds.
        """
        d = math.hypot(*position)  # no overflow on huge finite values
        if not d <= self.max_distance:
            raise InvalidTarget(
                f"target position is {d:.6g} m from the base; at most {self.max_distance:.4g} m "
                f"(twice the reach of tip '{self.tip}' plus 1 m) is accepted"
            )
        if twist is not None:
            v, w = math.hypot(*twist[:3]), math.hypot(*twist[3:])
            if not (v <= self.max_linear_speed and w <= self.max_angular_speed):
                raise InvalidTarget(
                    f"twist [{v:.6g} m/s, {w:.6g} rad/s] is faster than this arm can move its tip; "
                    f"at most {self.max_linear_speed:.4g} m/s and {self.max_angular_speed:.4g} "
                    "rad/s are accepted"
                )

    # -- ticks -----------------------------------------------------------------------------------

    def evaluate(self, target: Target) -> StepInfo:
        """Tip pose, error and Jacobian at :attr:`q` (compiled; no step).

        What :func:`ik_service.solver.pose_error.linearize_world` computes with Pinocchio at
        ``(q, frame_id, target, exact)``; the tests hold the two equal.
        """
        R_d, p_d = target_arrays(target)
        e, J, R, p = self._e, self._J, self._R, self._p
        _kernels.linearize_chain(*self._chain, self.q, p_d, R_d, self.exact, e, J, R, p)
        return StepInfo(R, p, e, J, 1.0, 0)

    def track(
        self, target: Target, twist: np.ndarray | None, dt: float, advance: float = 0.0
    ) -> StepInfo:
        """One tracking step toward ``target``: updates :attr:`q` and :attr:`dq`.

        Args:
            target: desired tip pose (world frame).
            twist: optional feed-forward twist ``[vx, vy, vz, wx, wy, wz]``, world-aligned
                [m/s, rad/s].
            dt: tick period [s].
            advance: with a twist, the target is first moved along it for this long [s]
                (``p_d + v t``, ``exp(w t) R_d``): a target that carries its velocity is where
                it was sent plus its motion since (the session passes the target's age).

        Returns:
            The pose, error and Jacobian *before* the step (the error the step reduces).

        """
        R_d, p_d = target_arrays(target)
        if twist is not None and advance > 0.0:
            p_d = p_d + advance * twist[:3]
            R_d = np.ascontiguousarray(pin.exp3(advance * twist[3:]) @ R_d)
        np.copyto(self._q_prev, self.q)
        np.copyto(self._dq_prev, self.dq)
        if self._tasks is None:
            scale, clamped, accel = self._step(R_d, p_d, twist, dt)
        else:
            scale, clamped, accel = self._tasks.step(self, R_d, p_d, twist, dt)
        fault = self._check()
        return StepInfo(self._R, self._p, self._e, self._J, scale, clamped, accel, fault)

    def _step(
        self, R_d: np.ndarray, p_d: np.ndarray, twist: np.ndarray | None, dt: float
    ) -> tuple[float, int, int]:
        """The step of :meth:`track` (DLS or QP): (velocity scale, clamped, accel-limited)."""
        e, J, R, p = self._e, self._J, self._R, self._p
        if self.use_qp:
            _kernels.linearize_chain(*self._chain, self.q, p_d, R_d, self.exact, e, J, R, p)
            V = self._V
            np.multiply(self.gain, e, out=V)
            if twist is not None:
                V += twist
            dq, clamped = self._qp(J, V, dt)
            self.dq[:] = dq
            if self.collisions is not None:  # the DLS fallback of a failed QP has no rows
                self._collision_scale(self.q)
            _kernels.integrate(self.q, self.dq, dt, self.lo, self.hi, self._wrap)
            return 1.0, clamped, 0
        has_twist = twist is not None
        scale, clamped, accel = _kernels.track(
            *self._chain,
            self.q,
            p_d,
            R_d,
            twist if twist is not None else self._no_twist,
            has_twist,
            self.gain,
            self.rho,
            self.inv_vmax,
            self.amax,
            self.lo,
            self.hi,
            self._wrap,
            dt,
            self.exact,
            e,
            J,
            R,
            p,
            self.dq,
        )
        if self.collisions is not None and self._collision_scale(self._q_prev) < 1.0:
            np.copyto(self.q, self._q_prev)  # the step again, scaled for the dampers
            _kernels.integrate(self.q, self.dq, dt, self.lo, self.hi, self._wrap)
        return scale, clamped, accel

    def _collision_scale(self, q: np.ndarray) -> float:
        """Scale :attr:`dq` (at ``q``) so that every collision damper holds; the scale."""
        assert self.collisions is not None
        s, halt = self.collisions.scale_in_place(q, self.dq)
        self._collision_halt = halt and not self.use_qp
        return s

    def _check(self) -> int:
        """Undo the last step if its reference is not publishable; its fault code (0: fine)."""
        fault = int(
            _kernels.reference_fault(self.q, self.dq, self._hard_lo, self._hard_hi, self._vmax_hw)
        )
        if not fault and self.collisions is not None:
            if not self.collisions.clear(self.q):
                fault = 4
            elif self._collision_halt:
                fault = 5
            self._collision_halt = False
        if fault:
            np.copyto(self.q, self._q_prev)
            np.copyto(self.dq, self._dq_prev)
        return fault

    def halt(self, dt: float) -> bool:
        """One step of the smooth halt: a linear ramp of :attr:`dq` to zero, direction kept.

        The ramp's deceleration is bounded per joint by its acceleration limit :attr:`amax` (by
        default ``v_max_i / halt_time``, so a halt from the velocity limits takes ``halt_time``),
        and each joint brakes before its position band.

        Returns:
            True when the reference is at rest.

        """
        dq = self.dq
        t_stop = float(np.max(np.abs(dq) / self.amax))
        if t_stop <= dt:
            dq[:] = 0.0
            return True
        dq *= 1.0 - dt / t_stop
        _kernels.clamp_to_position_rates(dq, self.q, self.lo, self.hi, self.amax, dt)
        if self.collisions is not None:
            return self._halt_clear(dt)
        _kernels.integrate(self.q, dq, dt, self.lo, self.hi, self._wrap)
        return False

    def _halt_clear(self, dt: float) -> bool:
        """A halt step that keeps the collision dampers (it may brake harder than ``amax``)."""
        assert self.collisions is not None
        np.copyto(self._q_prev, self.q)
        self._collision_scale(self.q)
        _kernels.integrate(self.q, self.dq, dt, self.lo, self.hi, self._wrap)
        if not self.collisions.clear(self.q):
            np.copyto(self.q, self._q_prev)
            self.dq[:] = 0.0
        return not self.dq.any()

    def hold(self) -> None:
        """Hold the reference (zero velocity)."""
        self.dq[:] = 0.0

    def resync(self, values: np.ndarray) -> None:
        """Move the reference to measured joint values (while holding).

        Continuous joints are wrapped into ``(-pi, pi]`` (a multi-turn reading is one angle).
        """
        self.q[:] = values
        self.dq[:] = 0.0
        _wrap_angles(self.q, self._wrap)

    def error(self, target: Target) -> tuple[pin.SE3, np.ndarray]:
        """Tip pose at :attr:`q` and its world-aligned split error to ``target`` (copies)."""
        info = self.evaluate(target)
        return info.pose, info.e.copy()

    def pose(self) -> pin.SE3:
        """Tip pose at :attr:`q`."""
        return self.robot.fk(self.q, self.tip)

    @staticmethod
    def condition(J: np.ndarray) -> float:
        """Condition number of ``J`` (from the eigenvalues of ``J J^T``; inf when singular)."""
        return float(_kernels.condition(np.ascontiguousarray(J)))

    @property
    def qp_failures(self) -> int:
        """Ticks where the QP solver failed and the DLS step was used instead."""
        return self._qp_failures

    # -- internals -------------------------------------------------------------------------------

    def _qp(self, J: np.ndarray, V: np.ndarray, dt: float) -> tuple[np.ndarray, int]:
        P, c, lb, ub = self._qp_buf
        _kernels.qp_problem(
            J, V, self.rho, self.vmax, self.amax, self.lo, self.hi, self.q, self.dq, dt,
            P, c, lb, ub,
        )  # fmt: skip
        return self._solve_qp(P, c, lb, ub, J, V, dt)

    def _solve_qp(
        self,
        P: np.ndarray,
        c: np.ndarray,
        lb: np.ndarray,
        ub: np.ndarray,
        J: np.ndarray,
        V: np.ndarray,
        dt: float,
    ) -> tuple[np.ndarray, int]:
        """Solve the QP; if the solver fails, the DLS step of ``J``, ``V`` within the limits."""
        import daqp  # imported lazily: only QP sessions pay for it

        if self.collisions is not None:
            dq, _, flag, _ = daqp.solve(
                P, c, *self.collisions.qp_bounds(self.q, self._qp_A, lb, ub)
            )
        else:
            dq, _, flag, _ = daqp.solve(P, c, self._qp_A, ub, lb)
        active = _kernels.clip_active(dq, lb, ub) if flag >= 1 else -1
        if active < 0:
            self._qp_failures += 1
            eye = self._eye6 if J.shape[0] == 6 else np.eye(J.shape[0])
            dq = J.T @ np.linalg.solve(J @ J.T + max(self.rho, 1e-9) * eye, V)
            ratio = float(np.max(np.abs(dq) * self.inv_vmax))
            if ratio > 1.0:
                dq /= ratio
            _kernels.limit_acceleration(dq, self.dq, self.amax, dt)
            return dq, _kernels.clamp_to_position_rates(dq, self.q, self.lo, self.hi, self.amax, dt)
        return dq, active  # clipped: the solver's tolerance must not leak past the limits


def _wrap_angles(q: np.ndarray, wrap: np.ndarray) -> None:
    """Wrap ``q[wrap]`` into ``(-pi, pi]`` in place."""
    if wrap.any():
        q[wrap] = math.pi - np.mod(math.pi - q[wrap], 2.0 * math.pi)
