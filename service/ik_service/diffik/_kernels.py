"""Compiled (numba) inner loops of the tick: the DLS step with its limits, in one call.

A tick is one compiled call (:func:`track`): the linearisation and the DLS step are the shared
ones of :mod:`ik_service.numerics`; what is particular to a physical reference lives here: the
velocity, acceleration and position limits of the step, the integration, and the checks.
:mod:`ik_service.diffik.tick` documents the math; the unit tests compare these kernels with plain
numpy versions of the same formulas.
"""

from __future__ import annotations

import numpy as np
from numba import njit

from ik_service.numerics import dls
from ik_service.numerics.chain import linearize
from ik_service.numerics.turns import wrap_angle


@njit(cache=True, fastmath=False)
def braking_rate(d: float, a: float, dt: float) -> float:  # pragma: no cover - compiled
    """Fastest speed toward a bound ``d`` away that can still stop before it, decelerating at ``a``.

    In discrete time: the largest ``v`` with ``v dt + v^2 / (2 a) <= d``, i.e.
    ``v = a (sqrt(dt^2 + 2 d / a) - dt)`` (0 when ``d <= 0``). Moving at this speed leaves
    ``v^2 / (2 a)`` to the bound, where the next tick's rate is at least ``v - a dt``: following
    the bound never needs a deceleration above ``a``, and one step never crosses the bound.
    """
    if d <= 0.0:
        return 0.0
    return a * (np.sqrt(dt * dt + 2.0 * d / a) - dt)


@njit(cache=True)
def position_rates(
    q: float, lo: float, hi: float, a: float, dt: float
) -> tuple[float, float]:  # pragma: no cover - compiled
    """The velocity band ``[lo_rate, hi_rate]`` of one joint from its position band.

    A joint may move toward a bound at most at :func:`braking_rate`; a joint that starts outside
    the band (inside the margin) may stay there but never moves further out.
    """
    return -braking_rate(q - lo, a, dt), braking_rate(hi - q, a, dt)


@njit(cache=True, fastmath=False)
def dls_step(
    J: np.ndarray,
    V: np.ndarray,
    rho: float,
    inv_vmax: np.ndarray,
    amax: np.ndarray,
    lo: np.ndarray,
    hi: np.ndarray,
    q: np.ndarray,
    dt: float,
    dq: np.ndarray,
) -> tuple[float, int, int]:  # pragma: no cover - compiled
    """``dq = J^T (J J^T + rho I)^-1 V`` within the velocity, acceleration and position limits.

    1. the DLS step is scaled uniformly to the velocity limits (direction kept);
    2. its change from the previous ``dq`` is scaled uniformly so that no joint's velocity
       changes by more than ``amax_i dt`` (the acceleration limits);
    3. each joint is clamped to its :func:`position_rates` (braking before the position band).

    Args:
        J: (6, n) Jacobian.
        V: (6,) commanded twist.
        rho: damping (>= 0; a tiny floor keeps the Cholesky factorisation defined).
        inv_vmax: (n,) 1 / velocity limits.
        amax: (n,) acceleration limits [rad/s^2 or m/s^2].
        lo: (n,) lower end of the position band (limits with margin).
        hi: (n,) upper end of the position band.
        q: (n,) current reference.
        dt: tick period [s].
        dq: (n,) in: the previous joint velocity; out: the new one.

    Returns:
        (velocity scale applied, number of joints clamped by the position band, number of joints
        at their acceleration limit).

    """
    n = J.shape[1]
    ws = np.empty((13, 6))
    active = np.ones(n, dtype=np.bool_)
    prev = dq.copy()
    r = rho if rho > 1e-12 else 1e-12  # a floor keeps J J^T + rho I positive definite
    if not dls.dls_step(J, V, r, active, dq, ws):
        dq[:] = 0.0  # no step (non-finite input): command rest, reached within the limits below
    ratio = 0.0
    for k in range(n):
        a = abs(dq[k]) * inv_vmax[k]
        if a > ratio:
            ratio = a
    scale = 1.0
    if ratio > 1.0:
        scale = 1.0 / ratio
        for k in range(n):
            dq[k] *= scale
    accel = limit_acceleration(dq, prev, amax, dt)
    clamped = clamp_to_position_rates(dq, q, lo, hi, amax, dt)
    return scale, clamped, accel


@njit(cache=True)
def limit_acceleration(
    dq: np.ndarray, prev: np.ndarray, amax: np.ndarray, dt: float
) -> int:  # pragma: no cover - compiled
    """Scale the change ``dq - prev`` uniformly so that ``|dq_i - prev_i| <= amax_i dt``.

    Returns:
        The number of joints at their acceleration limit after scaling (0 when none was needed).
    """
    n = dq.shape[0]
    ratio = 0.0
    for k in range(n):
        r = abs(dq[k] - prev[k]) / (amax[k] * dt)
        if r > ratio:
            ratio = r
    if ratio <= 1.0:
        return 0
    at = 0
    for k in range(n):
        dq[k] = prev[k] + (dq[k] - prev[k]) / ratio
        if abs(dq[k] - prev[k]) >= amax[k] * dt * (1.0 - 1e-12):
            at += 1
    return at


@njit(cache=True)
def integrate(
    q: np.ndarray, dq: np.ndarray, dt: float, lo: np.ndarray, hi: np.ndarray, wrap: np.ndarray
) -> None:  # pragma: no cover - compiled
    """``q <- q + dt dq`` in place, kept in its band; ``wrap`` joints into ``(-pi, pi]``."""
    for k in range(q.shape[0]):
        old = q[k]
        new = old + dt * dq[k]
        low = lo[k] if lo[k] < old else old
        high = hi[k] if hi[k] > old else old
        if new < low:
            new = low
        elif new > high:
            new = high
        q[k] = wrap_angle(new) if wrap[k] else new


@njit(cache=True)
def condition(J: np.ndarray) -> float:  # pragma: no cover - compiled
    """Condition number of ``J`` (6, n): ``sqrt(lambda_max / lambda_min)`` of ``J J^T``."""
    w = np.linalg.eigvalsh(J @ J.T)
    if w[0] <= 1e-300:
        return np.inf
    return np.sqrt(w[-1] / w[0])


@njit(cache=True)
def linearize_chain(
    placement: np.ndarray,
    axis: np.ndarray,
    kind: np.ndarray,
    tip: np.ndarray,
    index: np.ndarray,
    q: np.ndarray,
    p_d: np.ndarray,
    R_d: np.ndarray,
    exact: bool,
    e: np.ndarray,
    J: np.ndarray,
    R: np.ndarray,
    p: np.ndarray,
) -> None:  # pragma: no cover - compiled
    """Unweighted :func:`ik_service.numerics.chain.linearize` at the reference ``q`` (n,).

    ``e`` (6,) ``[p_d - p; Log(R_d R^T)]``, ``J`` (6, n) its matching Jacobian (``Jlog3`` in the
    rotation rows when ``exact``; columns off the chain and a prismatic joint's rotation rows
    zero: every entry written), ``R``, ``p`` the tip pose.
    """
    m = index.shape[0]
    x = np.empty(m)
    for k in range(m):
        x[k] = q[index[k]]
    sw = np.ones(2)
    ws = np.empty((2 * m + 14, 3))
    linearize(placement, axis, kind, tip, x, index, p_d, R_d, sw, exact, e, J, R, p, ws)


@njit(cache=True)
def track(
    placement: np.ndarray,
    axis: np.ndarray,
    kind: np.ndarray,
    tip: np.ndarray,
    index: np.ndarray,
    q: np.ndarray,
    p_d: np.ndarray,
    R_d: np.ndarray,
    twist: np.ndarray,
    has_twist: bool,
    gain: np.ndarray,
    rho: float,
    inv_vmax: np.ndarray,
    amax: np.ndarray,
    lo: np.ndarray,
    hi: np.ndarray,
    wrap: np.ndarray,
    dt: float,
    exact: bool,
    e: np.ndarray,
    J: np.ndarray,
    R: np.ndarray,
    p: np.ndarray,
    dq: np.ndarray,
) -> tuple[float, int, int]:  # pragma: no cover - compiled
    """One whole DLS tick: linearise, ``V = gain e (+ twist)``, :func:`dls_step`, :func:`integrate`.

    Arguments as in :func:`linearize_chain` and :func:`dls_step`; ``q`` and ``dq`` (the previous
    velocity on entry) are updated in place and ``e``, ``J``, ``R``, ``p`` describe the reference
    *before* the step.

    Returns:
        As :func:`dls_step`.

    """
    linearize_chain(placement, axis, kind, tip, index, q, p_d, R_d, exact, e, J, R, p)
    V = np.empty(6)
    for i in range(6):
        V[i] = gain[i] * e[i]
        if has_twist:
            V[i] += twist[i]
    scale, clamped, accel = dls_step(J, V, rho, inv_vmax, amax, lo, hi, q, dt, dq)
    integrate(q, dq, dt, lo, hi, wrap)
    return scale, clamped, accel


@njit(cache=True)
def qp_problem(
    J: np.ndarray,
    V: np.ndarray,
    rho: float,
    vmax: np.ndarray,
    amax: np.ndarray,
    lo: np.ndarray,
    hi: np.ndarray,
    q: np.ndarray,
    dq_prev: np.ndarray,
    dt: float,
    P: np.ndarray,
    c: np.ndarray,
    lb: np.ndarray,
    ub: np.ndarray,
) -> None:  # pragma: no cover - compiled
    """The velocity-level QP ``min 1/2 dq^T P dq + c^T dq``, ``lb <= dq <= ub``.

    ``P = J^T J + rho I``, ``c = -J^T V`` (i.e. ``|J dq - V|^2 + rho |dq|^2``, halved); the bounds
    are the velocity limits, ``dq_prev +- amax dt`` (the acceleration limits) and the
    :func:`position_rates` of the position band, intersected. Where the acceleration and position
    bounds conflict (a joint that must brake harder than ``amax`` to stay in its band), the
    position bound wins.
    """
    n = J.shape[1]
    r = rho if rho > 1e-9 else 1e-9
    for i in range(n):
        for j in range(n):
            s = 0.0
            for k in range(6):
                s += J[k, i] * J[k, j]
            P[i, j] = s
        P[i, i] += r
        s = 0.0
        for k in range(6):
            s += J[k, i] * V[k]
        c[i] = -s
        lo_rate, hi_rate = position_rates(q[i], lo[i], hi[i], amax[i], dt)
        pl = lo_rate if lo_rate > -vmax[i] else -vmax[i]
        pu = hi_rate if hi_rate < vmax[i] else vmax[i]
        al = dq_prev[i] - amax[i] * dt
        au = dq_prev[i] + amax[i] * dt
        lb[i] = pl if pl > al else al
        ub[i] = pu if pu < au else au
        if lb[i] > ub[i]:  # braking beats the acceleration limit: stay in the band
            if al > pu:
                lb[i] = pu
                ub[i] = pu
            else:
                lb[i] = pl
                ub[i] = pl


@njit(cache=True)
def clip_active(dq: np.ndarray, lb: np.ndarray, ub: np.ndarray) -> int:  # pragma: no cover
    """Clip ``dq`` into ``[lb, ub]`` in place; the number of active bounds, or -1 if not finite."""
    active = 0
    for i in range(dq.shape[0]):
        v = dq[i]
        if not np.isfinite(v):
            return -1
        if v <= lb[i] + 1e-12:
            dq[i] = lb[i]
            active += 1
        elif v >= ub[i] - 1e-12:
            dq[i] = ub[i]
            active += 1
    return active


@njit(cache=True)
def reference_fault(
    q: np.ndarray, dq: np.ndarray, lower: np.ndarray, upper: np.ndarray, vmax: np.ndarray
) -> int:  # pragma: no cover - compiled
    """Check a reference before it is published.

    Args:
        q: (n,) joint values [rad or m].
        dq: (n,) joint velocities [rad/s or m/s].
        lower, upper: (n,) hard position limits (``+-inf`` where unbounded).
        vmax: (n,) velocity limits.

    Returns:
        0 when every value is finite, within its position limits (1e-9 tolerance) and its velocity
        limit (relative 1e-9); else 1 (not finite), 2 (out of position limits) or 3 (over a
        velocity limit), the first failing test in that order.
    """
    code = 0
    for k in range(q.shape[0]):
        if not (np.isfinite(q[k]) and np.isfinite(dq[k])):
            return 1
        if q[k] < lower[k] - 1e-9 or q[k] > upper[k] + 1e-9:
            code = 2
        elif code == 0 and abs(dq[k]) > vmax[k] * (1.0 + 1e-9) + 1e-12:
            code = 3
    return code


@njit(cache=True)
def clamp_to_position_rates(
    dq: np.ndarray, q: np.ndarray, lo: np.ndarray, hi: np.ndarray, amax: np.ndarray, dt: float
) -> int:  # pragma: no cover - compiled
    """Clamp ``dq`` in place to each joint's :func:`position_rates`; the number clamped."""
    clamped = 0
    for k in range(dq.shape[0]):
        lo_rate, hi_rate = position_rates(q[k], lo[k], hi[k], amax[k], dt)
        if dq[k] < lo_rate:
            dq[k] = lo_rate
            clamped += 1
        elif dq[k] > hi_rate:
            dq[k] = hi_rate
            clamped += 1
    return clamped
