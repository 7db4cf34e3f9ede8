"""Compiled (numba) attempt of a task solve: the math of :mod:`ik_service.solver.task_search`.

:class:`~ik_service.solver.task_search.TaskProblem` documents the residual, its Jacobian and the
two phases; its Python methods (``evaluate``, ``_lm``) are the readable reference that the tests
hold this kernel to. Here every tip's chain comes padded into one array per field (``k`` tips,
at most ``m`` joints each, ``count[i]`` used), each tip is linearised by
:func:`ik_service.numerics.chain.linearize`, and the joint-space LM step
``(J^T J + rho I) dx = J^T r`` is one Cholesky solve of size ``n`` (blocked joints are removed by
replacing their rows and columns with the identity).
"""

from __future__ import annotations

import math
from typing import NamedTuple

import numpy as np
from numba import njit

from ik_service.numerics.chain import linearize
from ik_service.numerics.turns import limit_values


class TaskArrays(NamedTuple):
    """The padded problem arrays a kernel call takes (built once per solve).

    Attributes:
        placement: (k, m, 4, 4); axis: (k, m, 3); kind: (k, m); tip: (k, 4, 4);
            joint_index: (k, m) ``Chain.index``; joint_count: (k,) joints of each tip's chain
            (the rest is padding).
        target_R: (k, 3, 3); target_p: (k, 3) [m].
        scale: (k, 6) row scales ``sqrt(w_i w_p)`` (x3), ``sqrt(w_i w_o)`` (x3).
        tip_frame: bounds in the target's axes (True) or the base's.
        bounds: (6,) per-axis bounds (``inf``: free); has_bounds: whether to apply them.
        posture: (n,) posture values; posture_sw: ``sqrt(w_q)`` (0: no posture).
        tolerances: (2,) position [m], rotation [rad]; checks: (2,) bool, whether each counts.
    """

    placement: np.ndarray
    axis: np.ndarray
    kind: np.ndarray
    tip: np.ndarray
    joint_index: np.ndarray
    joint_count: np.ndarray
    target_R: np.ndarray
    target_p: np.ndarray
    scale: np.ndarray
    tip_frame: bool
    bounds: np.ndarray
    has_bounds: bool
    posture: np.ndarray
    posture_sw: float
    tolerances: np.ndarray
    checks: np.ndarray


@njit(cache=True)
def evaluate(
    placement: np.ndarray,
    axis: np.ndarray,
    kind: np.ndarray,
    tip: np.ndarray,
    index: np.ndarray,
    count: np.ndarray,
    target_R: np.ndarray,
    target_p: np.ndarray,
    scale: np.ndarray,
    tip_frame: bool,
    bounds: np.ndarray,
    has_bounds: bool,
    posture: np.ndarray,
    posture_sw: float,
    x: np.ndarray,
    with_posture: bool,
    r: np.ndarray,
    J: np.ndarray,
    pos: np.ndarray,
    rot: np.ndarray,
) -> float:  # pragma: no cover - compiled
    """Stacked residual ``r`` and Jacobian ``J`` at ``x`` (n,); per-tip norms; returns ``E``.

    ``r`` has ``6 k`` rows, plus ``n`` posture rows when ``with_posture`` (``J`` likewise).
    """
    k_tips, m_max = count.shape[0], placement.shape[1]
    n = x.shape[0]
    xc = np.empty(m_max)
    e = np.empty(6)
    Ji = np.empty((6, n))  # linearize writes every entry (a prismatic column's rotation rows: 0)
    R = np.empty((3, 3))
    p = np.empty(3)
    ws = np.empty((2 * m_max + 14, 3))
    sw = np.ones(2)
    tmp = np.empty(3)
    for i in range(k_tips):
        m = count[i]
        for j in range(m):
            xc[j] = x[index[i, j]]
        R_d = target_R[i]
        linearize(placement[i, :m], axis[i, :m], kind[i, :m], tip[i], xc[:m], index[i, :m],
                  target_p[i], R_d, sw, True, e, Ji, R, p, ws)  # fmt: skip
        if tip_frame:  # e <- diag(R_d^T, R_d^T) e, and the Jacobian's rows alike
            for b in range(2):
                for a in range(3):
                    tmp[a] = (
                        R_d[0, a] * e[3 * b] + R_d[1, a] * e[3 * b + 1] + R_d[2, a] * e[3 * b + 2]
                    )
                for a in range(3):
                    e[3 * b + a] = tmp[a]
                for c in range(n):
                    for a in range(3):
                        tmp[a] = (R_d[0, a] * Ji[3 * b, c] + R_d[1, a] * Ji[3 * b + 1, c]
                                  + R_d[2, a] * Ji[3 * b + 2, c])  # fmt: skip
                    for a in range(3):
                        Ji[3 * b + a, c] = tmp[a]
        for a in range(6):
            v = e[a]
            if has_bounds:
                if abs(v) <= bounds[a]:
                    v = 0.0
                    for c in range(n):
                        Ji[a, c] = 0.0
                elif v > 0.0:
                    v -= bounds[a]
                else:
                    v += bounds[a]
            e[a] = v
            r[6 * i + a] = scale[i, a] * v
            for c in range(n):
                J[6 * i + a, c] = scale[i, a] * Ji[a, c]
        pos[i] = math.sqrt(e[0] * e[0] + e[1] * e[1] + e[2] * e[2])
        rot[i] = math.sqrt(e[3] * e[3] + e[4] * e[4] + e[5] * e[5])
    if with_posture:
        base = 6 * k_tips
        for j in range(n):
            r[base + j] = posture_sw * (posture[j] - x[j])
            for c in range(n):
                J[base + j, c] = posture_sw if c == j else 0.0
    rows = 6 * k_tips + (n if with_posture else 0)
    E = 0.0
    for a in range(rows):
        E += r[a] * r[a]
    return 0.5 * E


@njit(cache=True)
def _solve_masked(
    J: np.ndarray, r: np.ndarray, rows: int, rho: float, free: np.ndarray, dx: np.ndarray
) -> bool:  # pragma: no cover - compiled
    """``(J^T J + rho I) dx = J^T r`` by Cholesky, over the first ``rows`` rows of ``J``.

    Only the ``free`` columns take part (``dx`` of the others is 0). False when the matrix is not
    positive definite.
    """
    n = J.shape[1]
    A = np.empty((n, n))
    g = np.empty(n)
    for i in range(n):
        s = 0.0
        for a in range(rows):
            s += J[a, i] * r[a]
        g[i] = s if free[i] else 0.0
        for j in range(i + 1):
            if free[i] and free[j]:
                s = 0.0
                for a in range(rows):
                    s += J[a, i] * J[a, j]
                A[i, j] = s + (rho if i == j else 0.0)
            else:
                A[i, j] = 1.0 if i == j else 0.0
    for j in range(n):  # in place: the lower triangle of A becomes L
        s = A[j, j]
        for q in range(j):
            s -= A[j, q] * A[j, q]
        if not s > 0.0:
            return False
        A[j, j] = math.sqrt(s)
        for i in range(j + 1, n):
            t = A[i, j]
            for q in range(j):
                t -= A[i, q] * A[j, q]
            A[i, j] = t / A[j, j]
    for i in range(n):
        t = g[i]
        for q in range(i):
            t -= A[i, q] * dx[q]
        dx[i] = t / A[i, i]
    for i in range(n - 1, -1, -1):
        t = dx[i]
        for q in range(i + 1, n):
            t -= A[q, i] * dx[q]
        dx[i] = t / A[i, i]
    return True


@njit(cache=True)
def lm_phase(
    placement: np.ndarray,
    axis: np.ndarray,
    kind: np.ndarray,
    tip: np.ndarray,
    index: np.ndarray,
    count: np.ndarray,
    target_R: np.ndarray,
    target_p: np.ndarray,
    scale: np.ndarray,
    tip_frame: bool,
    bounds: np.ndarray,
    has_bounds: bool,
    posture: np.ndarray,
    posture_sw: float,
    tolerances: np.ndarray,
    checks: np.ndarray,
    with_posture: bool,
    params_rec: np.ndarray,
    lm_rec: np.ndarray,
    lower: np.ndarray,
    upper: np.ndarray,
    wrap: np.ndarray,
    x_io: np.ndarray,
    pos: np.ndarray,
    rot: np.ndarray,
) -> tuple[bool, int]:  # pragma: no cover - compiled
    """One LM phase from ``x_io`` (updated in place): ``(solved, iterations)``.

    The task phase (``with_posture`` False) stops once every tip meets the tolerances; the posture
    phase runs until the schedule stalls. ``pos`` and ``rot`` (k,) end as the per-tip norms at
    ``x_io`` (task rows).
    """
    params, lm = params_rec[0], lm_rec[0]
    n, k_tips = x_io.shape[0], count.shape[0]
    rows = 6 * k_tips + (n if with_posture else 0)
    r = np.empty(rows)
    J = np.empty((rows, n))
    r_new = np.empty(rows)
    J_new = np.empty((rows, n))
    pos_new = np.empty(k_tips)
    rot_new = np.empty(k_tips)
    x = x_io.copy()
    x_new = np.empty(n)
    dx = np.empty(n)
    blocked = np.zeros(n, dtype=np.bool_)
    free = np.ones(n, dtype=np.bool_)
    args = (placement, axis, kind, tip, index, count, target_R, target_p, scale, tip_frame,
            bounds, has_bounds, posture, posture_sw)  # fmt: skip
    E = evaluate(*args, x, with_posture, r, J, pos, rot)
    lam = params.lm_lambda
    stall = 0
    it = 0
    solved = False
    while True:
        solved = True
        for i in range(k_tips):
            if (checks[0] and pos[i] > tolerances[0]) or (checks[1] and rot[i] > tolerances[1]):
                solved = False
        if (solved and not with_posture) or it >= params.max_iterations:
            break
        it += 1
        rho = lam * E + params.rho_min
        free[:] = True
        if not _solve_masked(J, r, rows, rho, free, dx):
            break
        for j in range(n):
            x_new[j] = x[j] + params.alpha * dx[j]
        if limit_values(x_new, lower, upper, wrap, blocked) > 0:
            for j in range(n):
                free[j] = not blocked[j]
            _solve_masked(J, r, rows, rho, free, dx)
            for j in range(n):
                x_new[j] = x[j] + params.alpha * dx[j]
            limit_values(x_new, lower, upper, wrap, blocked)
        E_new = evaluate(*args, x_new, with_posture, r_new, J_new, pos_new, rot_new)
        if E_new < E:
            stall = stall + 1 if E_new > lm.stall_ratio * E else 0
            x, x_new = x_new, x
            r, r_new = r_new, r
            J, J_new = J_new, J
            pos[:] = pos_new
            rot[:] = rot_new
            E = E_new
            lam = max(lam * lm.lambda_down, lm.lambda_floor)
        else:
            lam = lam * lm.lambda_up + lm.lambda_bump
            stall += 1
        if stall >= lm.max_stalls or lam > lm.lambda_max:
            break
    x_io[:] = x
    if with_posture:
        return False, it
    solved = True
    for i in range(k_tips):
        if (checks[0] and pos[i] > tolerances[0]) or (checks[1] and rot[i] > tolerances[1]):
            solved = False
    return solved, it
