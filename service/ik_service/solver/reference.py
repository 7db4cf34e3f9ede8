"""Pinocchio implementation of one LM/DLS attempt, for every option combination.

This path covers both error conventions (world-aligned split, body frame), both step forms
(task space ``J^T (J J^T + rho I)^-1 e`` and joint space ``(J^T J + rho I)^-1 J^T e``), fixed and
adaptive damping, and updates the configuration with ``pinocchio.integrate`` on the configuration
manifold. The compiled kernel (``kernel.py``) implements the default combination faster; the
tests check that both take the same iterates.
"""

from __future__ import annotations

import math
from typing import NamedTuple

import numpy as np
import pinocchio as pin
from scipy.linalg import cho_factor, cho_solve

from ik_service.models.robot import RobotModel
from ik_service.numerics.turns import limit_values, wrap_angle
from ik_service.solver.lm import LM
from ik_service.solver.pose_error import Linearization, linearize_body, linearize_world
from ik_service.solver.types import SolveOptions


def dls_step_task(J: np.ndarray, e: np.ndarray, rho: float) -> np.ndarray:
    """Task-space DLS step ``J^T (J J^T + rho I)^-1 e`` (an m x m solve, m = rows of J)."""
    A = J @ J.T + rho * np.eye(J.shape[0])
    return np.asarray(J.T @ cho_solve(cho_factor(A), e))


def dls_step_joint(J: np.ndarray, e: np.ndarray, rho: float) -> np.ndarray:
    """Joint-space DLS step ``(J^T J + rho I)^-1 J^T e`` (an n x n solve)."""
    A = J.T @ J + rho * np.eye(J.shape[1])
    return np.asarray(cho_solve(cho_factor(A), J.T @ e))


def apply_limits(
    values: np.ndarray, lower: np.ndarray, upper: np.ndarray, wrap: np.ndarray
) -> tuple[np.ndarray, np.ndarray]:
    """Values brought within limits (:func:`ik_service.numerics.turns.limit_values`).

    Args:
        values: (n,) joint values.
        lower, upper, wrap: (n,) limits and full-turn mask (writable arrays: the compiled rule
            is compiled for those).

    Returns:
        (values within limits, mask of joints that were clamped).

    """
    out = np.array(values, dtype=float)
    blocked = np.zeros(out.shape, dtype=np.bool_)
    limit_values(out, lower, upper, wrap, blocked)
    return out, blocked


def _continuous(x_new: np.ndarray, x: np.ndarray, cont: np.ndarray) -> None:
    """Continuous joints come back in ``(-pi, pi]``: keep their values continuous with ``x``."""
    for k in np.flatnonzero(cont):
        x_new[k] = x[k] + wrap_angle(x_new[k] - x[k])


class AttemptResult(NamedTuple):
    """Outcome of one attempt."""

    converged: bool
    iterations: int
    values: np.ndarray
    position_error: float
    rotation_error: float
    trace: list[tuple[float, float, float]]


def _errors(lin: Linearization, target: pin.SE3) -> tuple[float, float]:
    """World-frame error norms (whatever convention the solver uses)."""
    pe = float(np.linalg.norm(target.translation - lin.pose.translation))
    re = float(np.linalg.norm(pin.log3(target.rotation @ lin.pose.rotation.T)))
    return pe, re


def lm_attempt(
    robot: RobotModel,
    frame_id: int,
    target: pin.SE3,
    start: np.ndarray,
    options: SolveOptions,
    wrap: np.ndarray,
) -> AttemptResult:
    """One attempt from ``start`` with the algorithm of the kernel, for any options.

    The damping schedule (:data:`ik_service.solver.lm.LM`) and the limit rule
    (:func:`apply_limits`) are the kernel's own; the linearisation, the step and the update are
    Pinocchio's (``integrate`` on the configuration manifold).
    """
    model = robot.model
    w = np.array([options.position_weight] * 3 + [options.orientation_weight] * 3)
    sw = np.sqrt(w)
    check_p, check_r = options.position_weight > 0, options.orientation_weight > 0
    adaptive = options.damping == "adaptive"
    step = dls_step_task if options.step == "task" else dls_step_joint

    def linearize(values: np.ndarray) -> Linearization:
        if options.error == "world":
            return linearize_world(robot, values, frame_id, target)
        return linearize_body(robot, values, frame_id, target)

    cont = np.array([j.type == "continuous" for j in robot.joints])
    lower, upper = robot.lower.copy(), robot.upper.copy()  # the model's are read-only
    x = start.copy()
    lin = linearize(x)
    E = 0.5 * float(np.sum((sw * lin.e) ** 2))
    lam = options.lm_lambda
    trace: list[tuple[float, float, float]] = []
    it = stall = 0
    while True:
        pe, re = _errors(lin, target)
        rho = lam * E + options.rho if adaptive else options.rho
        trace.append((pe, re, rho))
        if (not check_p or pe <= options.position_tolerance) and (
            not check_r or re <= options.rotation_tolerance
        ):
            return AttemptResult(True, it, x, pe, re, trace)
        if it >= options.max_iterations:
            return AttemptResult(False, it, x, pe, re, trace)
        it += 1
        Jw, ew = sw[:, None] * lin.J, sw * lin.e
        dx = step(Jw, ew, rho)
        q_new = pin.integrate(model, robot.to_q(x), options.alpha * dx)
        x_new, blocked = apply_limits(robot.to_values(q_new), lower, upper, wrap)
        _continuous(x_new, x, cont)
        if blocked.any():
            J_free = Jw.copy()
            J_free[:, blocked] = 0.0
            dx = step(J_free, ew, rho)
            dx[blocked] = 0.0
            q_new = pin.integrate(model, robot.to_q(x), options.alpha * dx)
            x_new, _ = apply_limits(robot.to_values(q_new), lower, upper, wrap)
            _continuous(x_new, x, cont)
        lin_new = linearize(x_new)
        E_new = 0.5 * float(np.sum((sw * lin_new.e) ** 2))
        if E_new < E or not adaptive:
            # Fixed damping is plain DLS: every step is taken.
            stall = stall + 1 if E_new > LM.stall_ratio * E else 0
            x, lin, E = x_new, lin_new, E_new
            lam = max(lam * LM.lambda_down, LM.lambda_floor)
        else:
            lam = lam * LM.lambda_up + LM.lambda_bump
            stall += 1
        if stall >= LM.max_stalls or lam > LM.lambda_max or not math.isfinite(E):
            pe, re = _errors(lin, target)
            return AttemptResult(False, it, x, pe, re, trace)
