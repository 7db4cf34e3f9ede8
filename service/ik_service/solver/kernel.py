"""Compiled (numba) Levenberg-Marquardt search for serial chains of 1-DoF joints.

This is the fast path of :class:`~ik_service.solver.IKSolver` for the default options (world-
aligned split error, task-space DLS step, adaptive damping). It works on a
:class:`~ik_service.models.chain.Chain` (joint placements and axes extracted from the Pinocchio
model) and is checked against the Pinocchio implementation (``reference.py``) in the tests. For
1-DoF joints the joint value is the tangent coordinate, so ``x + dx`` is Pinocchio's
``integrate`` (continuous joints included).

One :func:`lm_attempt` runs from one start configuration:

- error ``e = [p_d - p; Log(R_d R^T)]`` with its exact matching Jacobian
  ``[J_p; Jlog3(R_d R^T) J_omega]``, rows weighted by ``W = diag(w_p I3, w_o I3)``
  (:func:`ik_service.numerics.chain.linearize`);
- step ``dx = J^T (J J^T + rho I)^-1 e`` (:func:`ik_service.numerics.dls.dls_step`) with the
  damping schedule of :mod:`ik_service.solver.lm`;
- joint limits handled explicitly (:func:`ik_service.numerics.turns.limit_values`): a joint whose
  range spans a full turn is brought back into range by whole turns; other joints are clamped,
  and a joint that the step pushes against its bound is removed from the step (its Jacobian column
  dropped) and the step recomputed, so the other joints take up the motion instead of stalling.

:func:`solve_chain` runs attempts from given starts and then random ones until solved (or, in
distance mode, until the deadline), keeping the best. Its options and the damping schedule come
in as records (:func:`ik_service.numerics.records.record` of :class:`KernelParams` and
:class:`~ik_service.solver.lm.LMSchedule`: named fields, cheap to pass); its statistics come back
as a plain tuple in the order of :class:`SearchStats` (boxing a NamedTuple in numba costs more
than the whole call; the caller names it with ``SearchStats._make``).
"""

from __future__ import annotations

import math
import time
from typing import NamedTuple

import numpy as np
from numba import njit, objmode

from ik_service.numerics.chain import linearize
from ik_service.numerics.dls import dls_step
from ik_service.numerics.turns import limit_values, nearest_turns


class KernelParams(NamedTuple):
    """The options of a compiled search (from :class:`~ik_service.solver.types.SolveOptions`).

    Passed to the kernel as a record (``SolveOptions.kernel_record``).

    Attributes:
        position_weight, orientation_weight: ``w_p`` [1/m^2], ``w_o`` [1/rad^2] (0: ignored).
        position_tolerance, rotation_tolerance: success thresholds [m, rad] of the norms.
        lm_lambda: initial ``lambda`` of the damping schedule.
        rho_min: damping floor.
        alpha: step size, ``0 < alpha <= 1``.
        max_iterations: iterations per attempt.
        distance_mode: keep searching until the deadline and return the solution nearest the
            seed (False: return the first solution).
    """

    position_weight: float
    orientation_weight: float
    position_tolerance: float
    rotation_tolerance: float
    lm_lambda: float
    rho_min: float
    alpha: float
    max_iterations: int
    distance_mode: bool


class AttemptResult(NamedTuple):
    """Outcome of one :func:`lm_attempt` (at the configuration it returns)."""

    converged: bool
    iterations: int
    position_error: float
    rotation_error: float
    trace_rows: int
    """Rows of the trace buffer it wrote."""


class SearchStats(NamedTuple):
    """Outcome of one :func:`solve_chain` call."""

    solved: bool
    iterations: int
    attempts: int
    position_error: float
    """Position error norm of the returned configuration [m] (inf if no attempt ran)."""
    rotation_error: float
    """Rotation error norm of the returned configuration [rad] (inf if no attempt ran)."""
    timed_out: bool
    """The deadline stopped the search before a solution was found."""
    trace_end: int
    """First row of the trace buffer not written."""


@njit(cache=True)
def lm_attempt(
    placement: np.ndarray,
    axis: np.ndarray,
    kind: np.ndarray,
    tip: np.ndarray,
    lower: np.ndarray,
    upper: np.ndarray,
    wrap: np.ndarray,
    p_d: np.ndarray,
    R_d: np.ndarray,
    params_rec: np.ndarray,
    lm_rec: np.ndarray,
    x_io: np.ndarray,
    trace: np.ndarray,
    trace_pos: int,
    attempt: int,
) -> AttemptResult:  # pragma: no cover - compiled
    """One LM attempt from ``x_io`` (updated in place to the best point found).

    Args:
        placement, axis, kind, tip, lower, upper, wrap: the chain (see ``Chain``); ``wrap`` marks
            the joints whose range spans a full turn.
        p_d, R_d: target position (3,) [m] and rotation (3, 3).
        params_rec: record of :class:`KernelParams`; a tolerance is ignored where its weight is 0.
        lm_rec: record of :class:`~ik_service.solver.lm.LMSchedule`.
        x_io: (m,) start configuration within limits; overwritten with the returned one.
        trace: (k, 4) buffer for (attempt, |e_p|, |e_R|, rho) per iteration, or a (0, 4) array;
            rows from ``trace_pos`` on are written while they last.
        trace_pos: first free row of ``trace``.
        attempt: attempt index written to the trace.
    """
    params = params_rec[0]
    lm = lm_rec[0]
    alpha, rho_min, max_iter = params.alpha, params.rho_min, params.max_iterations
    stall_ratio, max_stalls = lm.stall_ratio, lm.max_stalls
    n = x_io.shape[0]
    index = np.arange(n)
    x = x_io.copy()
    sw = np.empty(2)
    sw[0] = math.sqrt(params.position_weight)
    sw[1] = math.sqrt(params.orientation_weight)
    e = np.empty(6)
    J = np.empty((6, n))  # linearize writes every entry (a prismatic column's rotation rows: 0)
    e_new = np.empty(6)
    J_new = np.empty((6, n))
    ws = np.empty((2 * n + 18, 3))  # linearize's workspace, then the tip pose
    R = ws[2 * n + 14 : 2 * n + 17]
    p = ws[2 * n + 17]
    ws_step = np.empty((13, 6))
    dx = np.empty(n)
    x_new = np.empty(n)
    active = np.ones(n, dtype=np.bool_)
    blocked = np.zeros(n, dtype=np.bool_)
    cap = trace.shape[0]
    check_p = params.position_weight > 0.0
    check_r = params.orientation_weight > 0.0
    tol_p, tol_r = params.position_tolerance, params.rotation_tolerance

    E, pe, re = linearize(placement, axis, kind, tip, x, index, p_d, R_d, sw, True, e, J, R, p, ws)
    lam = params.lm_lambda
    it = 0
    stall = 0
    rows = 0
    while True:
        rho = lam * E + rho_min
        if trace_pos + rows < cap:
            trace[trace_pos + rows, 0] = attempt
            trace[trace_pos + rows, 1] = pe
            trace[trace_pos + rows, 2] = re
            trace[trace_pos + rows, 3] = rho
            rows += 1
        if (not check_p or pe <= tol_p) and (not check_r or re <= tol_r):
            x_io[:] = x
            return AttemptResult(True, it, pe, re, rows)
        if it >= max_iter:
            x_io[:] = x
            return AttemptResult(False, it, pe, re, rows)
        it += 1
        active[:] = True
        if not dls_step(J, e, rho, active, dx, ws_step):
            x_io[:] = x
            return AttemptResult(False, it, pe, re, rows)
        for k in range(n):
            x_new[k] = x[k] + alpha * dx[k]
        if limit_values(x_new, lower, upper, wrap, blocked) > 0:
            # Remove the joints pushed against a bound and recompute the step without them.
            for k in range(n):
                active[k] = not blocked[k]
            dls_step(J, e, rho, active, dx, ws_step)
            for k in range(n):
                x_new[k] = x[k] + alpha * dx[k]
            limit_values(x_new, lower, upper, wrap, blocked)
        E_new, pe_new, re_new = linearize(
            placement, axis, kind, tip, x_new, index, p_d, R_d, sw, True, e_new, J_new, R, p, ws
        )
        if E_new < E:
            if E_new > stall_ratio * E:
                stall += 1
            else:
                stall = 0
            x, x_new = x_new, x
            e, e_new = e_new, e
            J, J_new = J_new, J
            E, pe, re = E_new, pe_new, re_new
            lam = max(lam * lm.lambda_down, lm.lambda_floor)
        else:
            lam = lam * lm.lambda_up + lm.lambda_bump
            stall += 1
        if stall >= max_stalls or lam > lm.lambda_max:
            x_io[:] = x
            return AttemptResult(False, it, pe, re, rows)


@njit(cache=True)
def _clock() -> float:  # pragma: no cover - compiled
    with objmode(t="float64"):
        t = time.perf_counter()
    return t


@njit(cache=True)
def solve_chain(
    placement: np.ndarray,
    axis: np.ndarray,
    kind: np.ndarray,
    tip: np.ndarray,
    lim: np.ndarray,
    target: np.ndarray,
    params_rec: np.ndarray,
    lm_rec: np.ndarray,
    starts: np.ndarray,
    seed: np.ndarray,
    n_random: int,
    rng_seed: int,
    deadline: float,
    out: np.ndarray,
    trace: np.ndarray,
    trace_pos: int,
    attempt0: int,
) -> tuple[bool, int, int, float, float, bool, int]:  # pragma: no cover - compiled
    """Attempts from each row of ``starts``, then ``n_random`` random starts, within a deadline.

    Returns the fields of :class:`SearchStats`, in order.

    Args:
        placement, axis, kind, tip: the chain (see ``Chain``).
        lim: (m, 3) lower, upper, wrap (1.0 where a joint spans a full turn).
        target: (3, 4) ``[R_d | p_d]``.
        params_rec: record of :class:`KernelParams`; lm_rec: record of the damping schedule.
        starts: (k, m) start configurations within limits.
        seed: (m,) reference for distance mode and for the 2 pi shifts of full-turn joints.
        n_random: number of random starts after ``starts``.
        rng_seed: seed of the random starts (numba's generator).
        deadline: ``time.perf_counter()`` value after which no attempt starts (the first attempt
            always runs).
        out: (m,) the returned configuration (solution, or best approximation).
        trace: (k, 4) per-iteration trace buffer (see :func:`lm_attempt`), or a (0, 4) array.
        trace_pos: first free row of ``trace``.
        attempt0: index of the first attempt in the trace.
    """
    params = params_rec[0]
    n = seed.shape[0]
    R_d = np.ascontiguousarray(target[:, :3])
    p_d = np.ascontiguousarray(target[:, 3])
    lower = np.ascontiguousarray(lim[:, 0])
    upper = np.ascontiguousarray(lim[:, 1])
    wrap = lim[:, 2] > 0.5
    if n_random > 0:
        np.random.seed(rng_seed)  # noqa: NPY002 - numba supports the legacy API only
    x = np.empty(n)
    best_score = np.inf
    best_dist = np.inf
    pos_err = rot_err = np.inf
    solved = False
    total_it = 0
    attempts = 0
    timed_out = False
    k_starts = starts.shape[0]
    for a in range(k_starts + n_random):
        if a > 0 and _clock() >= deadline:
            timed_out = True
            break
        if a < k_starts:
            for j in range(n):
                x[j] = starts[a, j]
        else:
            for j in range(n):
                lo = lower[j] if math.isfinite(lower[j]) else -math.pi
                hi = upper[j] if math.isfinite(upper[j]) else math.pi
                x[j] = lo + (hi - lo) * np.random.random()  # noqa: NPY002
        res = lm_attempt(placement, axis, kind, tip, lower, upper, wrap, p_d, R_d, params_rec,
                         lm_rec, x, trace, trace_pos, attempt0 + attempts)  # fmt: skip
        trace_pos += res.trace_rows
        attempts += 1
        total_it += res.iterations
        if res.converged:
            nearest_turns(x, seed, lower, upper, wrap)
            d = 0.0
            for j in range(n):
                d += (x[j] - seed[j]) ** 2
            if not solved or d < best_dist:
                best_dist = d
                out[:] = x
                pos_err, rot_err = res.position_error, res.rotation_error
            solved = True
            if not params.distance_mode:
                break
        elif not solved:
            score = 0.0
            if params.position_weight > 0.0:
                score += (res.position_error / params.position_tolerance) ** 2
            if params.orientation_weight > 0.0:
                score += (res.rotation_error / params.rotation_tolerance) ** 2
            if score < best_score:
                best_score = score
                out[:] = x
                pos_err, rot_err = res.position_error, res.rotation_error
    return solved, total_it, attempts, pos_err, rot_err, timed_out and not solved, trace_pos
