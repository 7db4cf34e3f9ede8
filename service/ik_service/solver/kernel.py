"""Compiled (numba) Levenberg-Marquardt kernel for serial chains of 1-DoF joints.

This is the fast path of :class:`~ik_service.solver.IKSolver` for the default options (world-
aligned split error, task-space DLS step). It works on a :class:`~ik_service.models.robot.Chain`
(joint placements and axes extracted from the Pinocchio model) and is checked against the
Pinocchio implementation in the tests. For 1-DoF joints the joint value is the tangent
coordinate, so ``x + dx`` is Pinocchio's ``integrate`` (continuous joints included).

One call runs one attempt from one start configuration:

- error ``e = [p_d - p; Log(R_d R^T)]`` with its exact matching Jacobian
  ``[J_p; Jlog3(R_d R^T) J_omega]``, rows weighted by ``W = diag(w_p I3, w_o I3)``;
- step ``dx = J^T (J J^T + rho I)^-1 e`` (task-space form, a 6x6 Cholesky solve) with adaptive
  damping ``rho = lam * E + rho_min``, ``E = e^T W e / 2`` (Sugihara 2011), where ``lam`` grows on a
  step that fails to reduce ``E`` (the step is then rejected) and shrinks on success;
- joint limits handled explicitly: a joint whose range spans a full turn is wrapped by 2 pi back
  into range; other joints are clamped, and a joint that the step pushes against its bound is
  removed from the step (its Jacobian column zeroed) and the step recomputed, so the other joints
  take up the motion instead of stalling against the bound.
"""

from __future__ import annotations

import math
import time

import numpy as np
from numba import njit, objmode

TWO_PI = 2.0 * math.pi


@njit(cache=True, fastmath=False)
def _log3(R: np.ndarray, out: np.ndarray) -> float:  # pragma: no cover - compiled
    """Rotation vector of ``R`` written into ``out``; returns its norm (angle)."""
    tr = R[0, 0] + R[1, 1] + R[2, 2]
    c = 0.5 * (tr - 1.0)
    c = min(1.0, max(-1.0, c))
    vx = R[2, 1] - R[1, 2]
    vy = R[0, 2] - R[2, 0]
    vz = R[1, 0] - R[0, 1]
    # atan2(sin, cos) is accurate at every angle (acos loses half the digits near 0).
    theta = math.atan2(0.5 * math.sqrt(vx * vx + vy * vy + vz * vz), c)
    if theta < 1e-6:
        f = 0.5 * (1.0 + theta * theta / 6.0)
        out[0] = f * vx
        out[1] = f * vy
        out[2] = f * vz
    elif theta > math.pi - 1e-4:
        # R ~ 2 a a^T - I: take the largest diagonal column of (R + I) / 2.
        k = 0
        if R[1, 1] > R[k, k]:
            k = 1
        if R[2, 2] > R[k, k]:
            k = 2
        d = math.sqrt(max(1e-300, 0.5 * (R[k, k] + 1.0)))
        a0 = 0.5 * (R[0, k] + R[k, 0]) / (2.0 * d) if k != 0 else d
        a1 = 0.5 * (R[1, k] + R[k, 1]) / (2.0 * d) if k != 1 else d
        a2 = 0.5 * (R[2, k] + R[k, 2]) / (2.0 * d) if k != 2 else d
        n = math.sqrt(a0 * a0 + a1 * a1 + a2 * a2)
        a0 /= n
        a1 /= n
        a2 /= n
        if a0 * vx + a1 * vy + a2 * vz < 0.0:
            a0, a1, a2 = -a0, -a1, -a2
        out[0] = theta * a0
        out[1] = theta * a1
        out[2] = theta * a2
    else:
        f = theta / (2.0 * math.sin(theta))
        out[0] = f * vx
        out[1] = f * vy
        out[2] = f * vz
    return theta


@njit(cache=True)
def _jlog3(w: np.ndarray, theta: float, out: np.ndarray) -> None:  # pragma: no cover - compiled
    """Right Jacobian inverse of SO(3) at rotation vector ``w`` (Pinocchio's ``Jlog3``)."""
    if theta < 1e-5:
        coef = 1.0 / 12.0
    else:
        coef = 1.0 / (theta * theta) - 1.0 / (2.0 * theta * math.tan(0.5 * theta))
    x, y, z = w[0], w[1], w[2]
    # [w]x and [w]x^2
    out[0, 0] = 1.0 + coef * (-(y * y) - z * z)
    out[0, 1] = -0.5 * z + coef * (x * y)
    out[0, 2] = 0.5 * y + coef * (x * z)
    out[1, 0] = 0.5 * z + coef * (x * y)
    out[1, 1] = 1.0 + coef * (-(x * x) - z * z)
    out[1, 2] = -0.5 * x + coef * (y * z)
    out[2, 0] = -0.5 * y + coef * (x * z)
    out[2, 1] = 0.5 * x + coef * (y * z)
    out[2, 2] = 1.0 + coef * (-(x * x) - y * y)


@njit(cache=True)
def fk_chain(
    placement: np.ndarray,
    axis: np.ndarray,
    kind: np.ndarray,
    tip: np.ndarray,
    x: np.ndarray,
    R: np.ndarray,
    p: np.ndarray,
    origins: np.ndarray,
    axes_w: np.ndarray,
    ws: np.ndarray,
) -> None:  # pragma: no cover - compiled
    """Forward kinematics of a chain: tip rotation ``R`` (3x3), position ``p`` (3).

    Also writes each joint's world origin ``origins[k]`` and world axis ``axes_w[k]``;
    ``ws`` is a (7, 3) workspace.
    """
    n = x.shape[0]
    Rc = ws[0:3]
    pc = ws[3]
    tmp = ws[4:7]
    for i in range(3):
        pc[i] = 0.0
        for j in range(3):
            Rc[i, j] = 1.0 if i == j else 0.0
    for k in range(n):
        M = placement[k]
        # pc += Rc @ M_p ; Rc = Rc @ M_R
        for i in range(3):
            pc[i] += Rc[i, 0] * M[0, 3] + Rc[i, 1] * M[1, 3] + Rc[i, 2] * M[2, 3]
        for i in range(3):
            for j in range(3):
                tmp[i, j] = Rc[i, 0] * M[0, j] + Rc[i, 1] * M[1, j] + Rc[i, 2] * M[2, j]
        a0, a1, a2 = axis[k, 0], axis[k, 1], axis[k, 2]
        for i in range(3):
            origins[k, i] = pc[i]
            axes_w[k, i] = tmp[i, 0] * a0 + tmp[i, 1] * a1 + tmp[i, 2] * a2
        if kind[k] == 1:  # prismatic
            for i in range(3):
                pc[i] += axes_w[k, i] * x[k]
            for i in range(3):
                for j in range(3):
                    Rc[i, j] = tmp[i, j]
        else:  # revolute: Rc = tmp @ Rodrigues(a, x)
            s = math.sin(x[k])
            c = math.cos(x[k])
            v = 1.0 - c
            r00 = c + a0 * a0 * v
            r01 = a0 * a1 * v - a2 * s
            r02 = a0 * a2 * v + a1 * s
            r10 = a1 * a0 * v + a2 * s
            r11 = c + a1 * a1 * v
            r12 = a1 * a2 * v - a0 * s
            r20 = a2 * a0 * v - a1 * s
            r21 = a2 * a1 * v + a0 * s
            r22 = c + a2 * a2 * v
            for i in range(3):
                t0, t1, t2 = tmp[i, 0], tmp[i, 1], tmp[i, 2]
                Rc[i, 0] = t0 * r00 + t1 * r10 + t2 * r20
                Rc[i, 1] = t0 * r01 + t1 * r11 + t2 * r21
                Rc[i, 2] = t0 * r02 + t1 * r12 + t2 * r22
    for i in range(3):
        p[i] = pc[i] + Rc[i, 0] * tip[0, 3] + Rc[i, 1] * tip[1, 3] + Rc[i, 2] * tip[2, 3]
    for i in range(3):
        for j in range(3):
            R[i, j] = Rc[i, 0] * tip[0, j] + Rc[i, 1] * tip[1, j] + Rc[i, 2] * tip[2, j]


@njit(cache=True)
def fk_batch(
    placement: np.ndarray, axis: np.ndarray, kind: np.ndarray, tip: np.ndarray, X: np.ndarray
) -> tuple[np.ndarray, np.ndarray]:  # pragma: no cover - compiled
    """Tip positions (m, 3) and rotations (m, 3, 3) of m configurations (m, n)."""
    m, n = X.shape
    P = np.empty((m, 3))
    Rs = np.empty((m, 3, 3))
    origins = np.empty((n, 3))
    axes_w = np.empty((n, 3))
    R = np.empty((3, 3))
    p = np.empty(3)
    ws = np.empty((7, 3))
    for r in range(m):
        fk_chain(placement, axis, kind, tip, X[r], R, p, origins, axes_w, ws)
        P[r] = p
        Rs[r] = R
    return P, Rs


@njit(cache=True)
def _linearize(
    placement: np.ndarray,
    axis: np.ndarray,
    kind: np.ndarray,
    tip: np.ndarray,
    x: np.ndarray,
    p_d: np.ndarray,
    R_d: np.ndarray,
    sw: np.ndarray,
    e: np.ndarray,
    J: np.ndarray,
    ws: np.ndarray,
    want_jacobian: bool,
) -> tuple[float, float, float]:  # pragma: no cover - compiled
    """Error ``e`` (weighted), Jacobian ``J`` (weighted, if wanted); returns (E, |e_p|, |e_R|).

    ``ws`` is a (2 n + 18, 3) workspace.
    """
    n = x.shape[0]
    origins = ws[0:n]
    axes_w = ws[n : 2 * n]
    R = ws[2 * n : 2 * n + 3]
    Rerr = ws[2 * n + 3 : 2 * n + 6]
    Jl = ws[2 * n + 6 : 2 * n + 9]
    p = ws[2 * n + 9]
    w = ws[2 * n + 10]
    fk_chain(placement, axis, kind, tip, x, R, p, origins, axes_w, ws[2 * n + 11 : 2 * n + 18])
    for i in range(3):
        for j in range(3):
            Rerr[i, j] = R_d[i, 0] * R[j, 0] + R_d[i, 1] * R[j, 1] + R_d[i, 2] * R[j, 2]
    theta = _log3(Rerr, w)
    ep0, ep1, ep2 = p_d[0] - p[0], p_d[1] - p[1], p_d[2] - p[2]
    pos_err = math.sqrt(ep0 * ep0 + ep1 * ep1 + ep2 * ep2)
    e[0] = sw[0] * ep0
    e[1] = sw[0] * ep1
    e[2] = sw[0] * ep2
    e[3] = sw[1] * w[0]
    e[4] = sw[1] * w[1]
    e[5] = sw[1] * w[2]
    E = 0.0
    for i in range(6):
        E += e[i] * e[i]
    E *= 0.5
    if want_jacobian:
        _jlog3(w, theta, Jl)
        for k in range(n):
            a0, a1, a2 = axes_w[k, 0], axes_w[k, 1], axes_w[k, 2]
            if kind[k] == 1:
                jp0, jp1, jp2 = a0, a1, a2
                jw0 = jw1 = jw2 = 0.0
            else:
                d0 = p[0] - origins[k, 0]
                d1 = p[1] - origins[k, 1]
                d2 = p[2] - origins[k, 2]
                jp0 = a1 * d2 - a2 * d1
                jp1 = a2 * d0 - a0 * d2
                jp2 = a0 * d1 - a1 * d0
                jw0, jw1, jw2 = a0, a1, a2
            J[0, k] = sw[0] * jp0
            J[1, k] = sw[0] * jp1
            J[2, k] = sw[0] * jp2
            for i in range(3):
                J[3 + i, k] = sw[1] * (Jl[i, 0] * jw0 + Jl[i, 1] * jw1 + Jl[i, 2] * jw2)
    return E, pos_err, theta


@njit(cache=True)
def _dls_step(
    J: np.ndarray, e: np.ndarray, rho: float, active: np.ndarray, dx: np.ndarray, ws: np.ndarray
) -> bool:  # pragma: no cover - compiled
    """``dx = J_a^T (J_a J_a^T + rho I)^-1 e`` over the active columns; False if not SPD.

    ``ws`` is a (13, 6) workspace.
    """
    n = J.shape[1]
    A = ws[0:6]
    L = ws[6:12]
    y = ws[12]
    for i in range(6):
        for j in range(i + 1):
            s = 0.0
            for k in range(n):
                if active[k]:
                    s += J[i, k] * J[j, k]
            A[i, j] = s
    for i in range(6):
        A[i, i] += rho
    # Cholesky (lower); only the lower triangle of L is read.
    for j in range(6):
        s = A[j, j]
        for k in range(j):
            s -= L[j, k] * L[j, k]
        if s <= 0.0:
            return False
        L[j, j] = math.sqrt(s)
        for i in range(j + 1, 6):
            t = A[i, j]
            for k in range(j):
                t -= L[i, k] * L[j, k]
            L[i, j] = t / L[j, j]
    for i in range(6):
        t = e[i]
        for k in range(i):
            t -= L[i, k] * y[k]
        y[i] = t / L[i, i]
    for i in range(5, -1, -1):
        t = y[i]
        for k in range(i + 1, 6):
            t -= L[k, i] * y[k]
        y[i] = t / L[i, i]
    for k in range(n):
        if active[k]:
            s = 0.0
            for i in range(6):
                s += J[i, k] * y[i]
            dx[k] = s
        else:
            dx[k] = 0.0
    return True


@njit(cache=True)
def _apply_limits(
    x: np.ndarray,
    dx: np.ndarray,
    alpha: float,
    lower: np.ndarray,
    upper: np.ndarray,
    wrap: np.ndarray,
    out: np.ndarray,
    blocked: np.ndarray,
) -> int:  # pragma: no cover - compiled
    """``out = limits(x + alpha dx)``; marks joints clamped by the step; returns their count."""
    count = 0
    for k in range(x.shape[0]):
        v = x[k] + alpha * dx[k]
        blocked[k] = False
        if wrap[k]:
            if v > upper[k] or v < lower[k]:
                v = v - TWO_PI * math.floor((v - lower[k]) / TWO_PI)
            if v > upper[k]:
                v = upper[k]
        elif v > upper[k]:
            v = upper[k]
            blocked[k] = True
            count += 1
        elif v < lower[k]:
            v = lower[k]
            blocked[k] = True
            count += 1
        out[k] = v
    return count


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
    weights: np.ndarray,
    tol: np.ndarray,
    x_io: np.ndarray,
    max_iter: int,
    lam0: float,
    rho_min: float,
    alpha: float,
    trace: np.ndarray,
    trace_pos: int,
    attempt: int,
) -> tuple[int, int, float, float, int]:  # pragma: no cover - compiled
    """One LM attempt from ``x`` (updated in place to the best point found).

    Args:
        placement, axis, kind, tip, lower, upper, wrap: the chain (see ``Chain``).
        p_d, R_d: target position (3) and rotation (3x3).
        weights: (w_p, w_o).
        tol: (position tolerance [m], rotation tolerance [rad]); a tolerance is ignored where its
            weight is 0.
        x_io: start configuration within limits; overwritten with the returned configuration.
        max_iter: iteration cap.
        lam0: initial scale of the error-dependent damping.
        rho_min: damping floor.
        alpha: step size.
        trace: (m, 4) buffer for (attempt, |e_p|, |e_R|, rho) per iteration, or a (0, 4) array;
            rows from ``trace_pos`` on are written while they last.
        trace_pos: first free row of ``trace``.
        attempt: attempt index written to the trace.

    Returns:
        (converged 1/0, iterations, |e_p|, |e_R|, trace rows written) at the returned ``x``.

    """
    n = x_io.shape[0]
    x = x_io.copy()
    sw = np.empty(2)
    sw[0] = math.sqrt(weights[0])
    sw[1] = math.sqrt(weights[1])
    e = np.empty(6)
    J = np.empty((6, n))
    e_new = np.empty(6)
    J_new = np.empty((6, n))
    ws = np.empty((2 * n + 18, 3))
    ws_step = np.empty((13, 6))
    dx = np.empty(n)
    x_new = np.empty(n)
    active = np.ones(n, dtype=np.bool_)
    blocked = np.zeros(n, dtype=np.bool_)
    cap = trace.shape[0]
    check_p = weights[0] > 0.0
    check_r = weights[1] > 0.0

    E, pe, re = _linearize(placement, axis, kind, tip, x, p_d, R_d, sw, e, J, ws, True)
    lam = lam0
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
        if (not check_p or pe <= tol[0]) and (not check_r or re <= tol[1]):
            x_io[:] = x
            return 1, it, pe, re, rows
        if it >= max_iter:
            x_io[:] = x
            return 0, it, pe, re, rows
        it += 1
        for k in range(n):
            active[k] = True
        ok = _dls_step(J, e, rho, active, dx, ws_step)
        if not ok:
            x_io[:] = x
            return 0, it, pe, re, rows
        nb = _apply_limits(x, dx, alpha, lower, upper, wrap, x_new, blocked)
        if nb > 0:
            # Remove the joints pushed against a bound and recompute the step without them.
            for k in range(n):
                active[k] = not blocked[k]
            _dls_step(J, e, rho, active, dx, ws_step)
            _apply_limits(x, dx, alpha, lower, upper, wrap, x_new, blocked)
        E_new, pe_new, re_new = _linearize(
            placement, axis, kind, tip, x_new, p_d, R_d, sw, e_new, J_new, ws, True
        )
        if E_new < E:
            if E_new > 0.999 * E:
                stall += 1
            else:
                stall = 0
            x, x_new = x_new, x
            e, e_new = e_new, e
            J, J_new = J_new, J
            E, pe, re = E_new, pe_new, re_new
            lam = max(lam * 0.5, 1e-12)
        else:
            lam = lam * 8.0 + 1e-6
            stall += 1
        if stall >= 8 or lam > 1e8:
            x_io[:] = x
            return 0, it, pe, re, rows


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
    params: np.ndarray,
    starts: np.ndarray,
    seed: np.ndarray,
    n_random: int,
    rng_seed: int,
    deadline: float,
    out: np.ndarray,
    stats: np.ndarray,
    trace: np.ndarray,
) -> None:  # pragma: no cover - compiled
    """Attempts from each row of ``starts``, then ``n_random`` random starts, within a deadline.

    Args:
        placement, axis, kind, tip: the chain (see ``Chain``).
        lim: (n, 3) lower, upper, wrap (1.0 where a joint spans a full turn).
        target: (3, 4) ``[R_d | p_d]``.
        params: (w_p, w_o, tol_p, tol_r, lam, rho_min, alpha, max_iter, mode, trace_pos,
            first attempt index for the trace);
            mode 0 returns the first solution, 1 the solution nearest ``seed`` found by the
            deadline.
        starts: (k, n) start configurations within limits.
        seed: (n,) reference for distance mode and for the 2 pi shifts of full-turn joints.
        n_random: number of random starts after ``starts``.
        rng_seed: seed of the random starts (numba's generator).
        deadline: ``time.perf_counter()`` value after which no attempt starts (the first attempt
            always runs).
        out: (n,) the returned configuration (solution, or best approximation).
        stats: (8,) written: solved, iterations, attempts, |e_p|, |e_R|, timed_out, trace rows.
        trace: (m, 4) per-iteration trace buffer (see ``lm_attempt``), or a (0, 4) array.

    """
    n = seed.shape[0]
    R_d = np.ascontiguousarray(target[:, :3])
    p_d = np.ascontiguousarray(target[:, 3])
    lower = np.ascontiguousarray(lim[:, 0])
    upper = np.ascontiguousarray(lim[:, 1])
    wrap = lim[:, 2] > 0.5
    weights = params[0:2].copy()
    tol = params[2:4].copy()
    lam0, rho_min, alpha = params[4], params[5], params[6]
    max_iter = int(params[7])
    distance_mode = params[8] > 0.5
    trace_pos = int(params[9])
    attempt0 = int(params[10])
    if n_random > 0:
        np.random.seed(rng_seed)  # noqa: NPY002 - numba supports the legacy API only
    x = np.empty(n)
    best_score = np.inf
    best_dist = np.inf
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
        conv, its, pe, re, rows = lm_attempt(
            placement,
            axis,
            kind,
            tip,
            lower,
            upper,
            wrap,
            p_d,
            R_d,
            weights,
            tol,
            x,
            max_iter,
            lam0,
            rho_min,
            alpha,
            trace,
            trace_pos,
            attempt0 + attempts,
        )
        trace_pos += rows
        attempts += 1
        total_it += its
        if conv:
            # Shift full-turn joints by 2 pi, within limits, towards the seed.
            for j in range(n):
                if wrap[j]:
                    for _ in range(4):
                        if x[j] - seed[j] > math.pi and x[j] - TWO_PI >= lower[j]:
                            x[j] -= TWO_PI
                        elif seed[j] - x[j] > math.pi and x[j] + TWO_PI <= upper[j]:
                            x[j] += TWO_PI
            d = 0.0
            for j in range(n):
                d += (x[j] - seed[j]) ** 2
            if not solved or d < best_dist:
                best_dist = d
                for j in range(n):
                    out[j] = x[j]
                stats[3] = pe
                stats[4] = re
            solved = True
            if not distance_mode:
                break
        elif not solved:
            score = 0.0
            if weights[0] > 0.0:
                score += (pe / tol[0]) ** 2
            if weights[1] > 0.0:
                score += (re / tol[1]) ** 2
            if score < best_score:
                best_score = score
                for j in range(n):
                    out[j] = x[j]
                stats[3] = pe
                stats[4] = re
    stats[0] = 1.0 if solved else 0.0
    stats[1] = total_it
    stats[2] = attempts
    stats[5] = 1.0 if (timed_out and not solved) else 0.0
    stats[6] = trace_pos
