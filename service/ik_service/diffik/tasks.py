"""Stacked tasks of a session tick: several tips at once and a posture in the null space.

A plain tick steers one tip (:mod:`ik_service.diffik.tick`, one compiled call). With
:class:`SessionTasks` the tick (:class:`TaskStepper`, numpy over the shared kernels) steers the
session's tip and further tips at once, and can keep a redundant arm near a rest posture:

1. per tip ``i`` the world-aligned split error ``e_i`` and its matching Jacobian ``J_i``
   (:func:`ik_service.diffik._kernels.linearize_chain`), the commanded twist
   ``V_i = K e_i (+ V_d for the session's tip)``, rows scaled by ``sqrt(w_i)``; stacked:
   ``J`` (6k, n), ``V`` (6k,);
2. DLS: ``dq_1 = J^T (J J^T + rho I)^-1 V`` (a 6k x 6k solve);
3. posture in the null space: ``dq = dq_1 + N k_q (q_post - q)`` with
   ``N = I - J^T (J J^T + rho I)^-1 J`` (to first order no tip moves; with ``rho > 0`` the
   projection is damped too), ``k_q`` [1/s] the posture gain;
4. the limits of a plain tick: uniform scaling to the velocity limits, the acceleration limits,
   braking before the position band, then the integration (shared kernels).

With ``solver="qp"`` the same stack enters the QP's objective,
``|J dq - V|^2 + rho |dq|^2 + w_q |dq - k_q (q_post - q)|^2``, under the QP's box bounds (the
posture is then a weighted task, not a strict null-space one, since the QP has no projector).
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass
from typing import TYPE_CHECKING

import numpy as np

from ik_service.diffik import _kernels
from ik_service.diffik.limits import input_bounds
from ik_service.diffik.records import TipTarget
from ik_service.errors import InvalidOptions, InvalidTarget

if TYPE_CHECKING:
    from ik_service.diffik.tick import DiffIK


@dataclass(frozen=True)
class SessionTasks:
    """What a session steers besides its tip.

    Attributes:
        tips: further tips and their weights ``w_i > 0`` (the session's own tip has weight 1);
            each holds its pose at :meth:`DiffIK.set_tasks` until given a target.
        posture: (n,) rest joint values [rad or m] within limits, or None.
        posture_gain: ``k_q`` [1/s] of the null-space pull toward the posture, in [0, 100].
        posture_weight: ``w_q`` of the posture term in the QP objective, in [0, 1e3].
    """

    tips: tuple[tuple[str, float], ...] = ()
    posture: np.ndarray | None = None
    posture_gain: float = 1.0
    posture_weight: float = 1e-2

    def __post_init__(self) -> None:
        for tip, w in self.tips:
            if not (math.isfinite(w) and 0 < w <= 1e6):
                raise InvalidOptions(f"tip '{tip}': weight must be in (0, 1e6], got {w!r}")
        if not (math.isfinite(self.posture_gain) and 0 <= self.posture_gain <= 100):
            raise InvalidOptions(f"posture_gain must be in [0, 100] 1/s, got {self.posture_gain!r}")
        if not (math.isfinite(self.posture_weight) and 0 <= self.posture_weight <= 1e3):
            raise InvalidOptions(
                f"posture_weight must be in [0, 1000], got {self.posture_weight!r}"
            )


class _Tip:
    """One steered tip: its chain arrays, target and scratch."""

    def __init__(self, core: DiffIK, tip: str, weight: float) -> None:
        chain = core.robot.chain(tip).copy()
        self.tip = tip
        self.chain = (chain.placement, chain.axis, chain.kind, chain.tip_placement, chain.index)
        self.sw = math.sqrt(weight)
        self.max_distance = input_bounds(core.robot, tip)[0]
        pose = core.robot.fk(core.q, tip)
        self.R_d = np.ascontiguousarray(pose.rotation)
        self.p_d = np.ascontiguousarray(pose.translation)
        self.e = np.zeros(6)
        self.J = np.zeros((6, core.n))
        self.R = np.eye(3)
        self.p = np.zeros(3)


class TaskStepper:
    """The stacked step of one session core (its scratch; see the module docstring)."""

    def __init__(self, core: DiffIK, tasks: SessionTasks) -> None:
        robot = core.robot
        names = [core.tip, *(t for t, _ in tasks.tips)]
        for tip in names:
            robot.check_tip(tip)
        if len(set(names)) != len(names):
            raise InvalidOptions(f"each tip may be steered once; got {names}")
        self.tasks = tasks
        self.others = [_Tip(core, tip, w) for tip, w in tasks.tips]
        self.posture = (
            None if tasks.posture is None else robot.check_values(tasks.posture, "posture")
        )
        rows = 6 * (1 + len(self.others))
        self.J = np.zeros((rows, core.n))
        self.V = np.zeros(rows)
        self.eye_rows = np.eye(rows)
        self.eye_n = np.eye(core.n)

    def set_target(self, tip: str, R_d: np.ndarray, p_d: np.ndarray) -> None:
        """The target of a further tip (rotation (3, 3), position (3,) [m], world frame).

        Raises:
            InvalidOptions: a tip this session does not steer.
        """
        for t in self.others:
            if t.tip == tip:
                t.R_d[:] = R_d
                t.p_d[:] = p_d
                return
        raise InvalidOptions(
            f"tip '{tip}' is not steered by this session; it steers {[t.tip for t in self.others]}"
        )

    def step(
        self,
        core: DiffIK,
        R_d: np.ndarray,
        p_d: np.ndarray,
        twist: np.ndarray | None,
        dt: float,
    ) -> tuple[float, int, int]:
        """One stacked step: updates ``core.q`` and ``core.dq``; (velocity scale, clamped, accel).

        ``core``'s ``_e``, ``_J``, ``_R``, ``_p`` describe its own tip before the step.
        """
        J, V = self.J, self.V
        _kernels.linearize_chain(
            *core._chain, core.q, p_d, R_d, core.exact, core._e, core._J, core._R, core._p
        )
        J[:6] = core._J
        np.multiply(core.gain, core._e, out=V[:6])
        if twist is not None:
            V[:6] += twist
        for i, t in enumerate(self.others, start=1):
            _kernels.linearize_chain(*t.chain, core.q, t.p_d, t.R_d, core.exact, t.e, t.J, t.R, t.p)
            J[6 * i : 6 * i + 6] = t.sw * t.J
            V[6 * i : 6 * i + 6] = t.sw * core.gain * t.e
        pull = None
        if self.posture is not None:
            pull = self.tasks.posture_gain * (self.posture - core.q)
        if core.use_qp:
            dq, clamped = self._qp(core, pull, dt)
            core.dq[:] = dq
            _kernels.integrate(core.q, core.dq, dt, core.lo, core.hi, core._wrap)
            return 1.0, clamped, 0
        rho = max(core.rho, 1e-12)
        JJ = J @ J.T + rho * self.eye_rows
        dq = J.T @ np.linalg.solve(JJ, V)
        if pull is not None:
            dq += pull - J.T @ np.linalg.solve(JJ, J @ pull)
        if not np.all(np.isfinite(dq)):
            dq[:] = 0.0
        ratio = float(np.max(np.abs(dq) * core.inv_vmax))
        scale = 1.0
        if ratio > 1.0:
            scale = 1.0 / ratio
            dq *= scale
        accel = _kernels.limit_acceleration(dq, core.dq, core.amax, dt)
        clamped = _kernels.clamp_to_position_rates(dq, core.q, core.lo, core.hi, core.amax, dt)
        core.dq[:] = dq
        _kernels.integrate(core.q, core.dq, dt, core.lo, core.hi, core._wrap)
        return scale, clamped, accel

    def _qp(self, core: DiffIK, pull: np.ndarray | None, dt: float) -> tuple[np.ndarray, int]:
        """The stacked QP: the plain QP's problem for the session's tip, plus the other rows."""
        P, c, lb, ub = core._qp_buf
        J, V = self.J, self.V
        _kernels.qp_problem(
            J[:6], V[:6], core.rho, core.vmax, core.amax, core.lo, core.hi, core.q, core.dq, dt,
            P, c, lb, ub,
        )  # fmt: skip
        rest_J, rest_V = J[6:], V[6:]
        if rest_J.shape[0]:
            P += rest_J.T @ rest_J
            c -= rest_J.T @ rest_V
        if pull is not None:
            w = self.tasks.posture_weight
            P += w * self.eye_n
            c -= w * pull
        return core._solve_qp(P, c, lb, ub, J, V, dt)

    def check(self, targets: Sequence[TipTarget]) -> None:
        """Refuse targets of tips this core does not steer, or farther than the tip can follow.

        Called where a target message arrives (before it reaches the tick); the bound is the
        session tip's (:func:`.limits.input_bounds`), per tip.

        Raises:
            InvalidTarget: naming the tip and what is valid.
        """
        by_tip = {t.tip: t for t in self.others}
        for target in targets:
            t = by_tip.get(target.tip)
            if t is None:
                raise InvalidTarget(
                    f"tip '{target.tip}' is not steered by this session; it steers {list(by_tip)}"
                )
            d = math.hypot(*target.p)
            if not d <= t.max_distance:
                raise InvalidTarget(
                    f"target of tip '{t.tip}' is {d:.6g} m from the base; at most "
                    f"{t.max_distance:.4g} m (twice its reach plus 1 m) is accepted"
                )

    @property
    def tips(self) -> Sequence[str]:
        """The further tips, in order."""
        return [t.tip for t in self.others]
