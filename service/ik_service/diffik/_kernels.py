"""Compiled (numba) inner loops of the tick: the DLS step with its limits, in one call.

Plain numpy costs ~20 us per 6x6 solve on this machine (call overhead); the whole step here costs
~1 us. :mod:`ik_service.diffik.tick` documents the math; the unit tests compare this kernel with a
plain numpy version of the same formulas.
"""

from __future__ import annotations

import numpy as np
from numba import njit

from ik_service.solver.kernel import _jlog3, _log3, fk_chain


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
    A = np.empty((6, 6))
    for i in range(6):
        for j in range(i + 1):
            s = 0.0
            for k in range(n):
                s += J[i, k] * J[j, k]
            A[i, j] = s
    r = rho if rho > 1e-12 else 1e-12
    for i in range(6):
        A[i, i] += r
    # Cholesky A = L L^T (lower triangle in place)
    for j in range(6):
        s = A[j, j]
        for k in range(j):
            s -= A[j, k] * A[j, k]
        if s <= 0.0:
            s = 1e-300
        d = np.sqrt(s)
        A[j, j] = d
        for i in range(j + 1, 6):
            s = A[i, j]
            for k in range(j):
                s -= A[i, k] * A[j, k]
            A[i, j] = s / d
    y = np.empty(6)
    for i in range(6):
        s = V[i]
        for k in range(i):
            s -= A[i, k] * y[k]
        y[i] = s / A[i, i]
    for i in range(5, -1, -1):
        s = y[i]
        for k in range(i + 1, 6):
            s -= A[k, i] * y[k]
        y[i] = s / A[i, i]
    prev = dq.copy()
    ratio = 0.0
    for k in range(n):
        s = 0.0
        for i in range(6):
            s += J[i, k] * y[i]
        dq[k] = s
        a = abs(s) * inv_vmax[k]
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
    two_pi = 2.0 * np.pi
    for k in range(q.shape[0]):
        old = q[k]
        new = old + dt * dq[k]
        low = lo[k] if lo[k] < old else old
        high = hi[k] if hi[k] > old else old
        if new < low:
            new = low
        elif new > high:
            new = high
        if wrap[k]:
            new = new - two_pi * np.floor((new + np.pi) / two_pi)
            if new <= -np.pi:
                new += two_pi
        q[k] = new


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
    """World-aligned split error, its Jacobian and the tip pose of a chain at joint values ``q``.

    Args:
        placement: (m, 4, 4) chain joint placements (``Chain.placement``).
        axis: (m, 3) joint axes.
        kind: (m,) joint kinds.
        tip: (4, 4) tip placement.
        index: (m,) index of each chain joint in ``q``.
        q: (n,) joint values.
        p_d: (3,) desired position.
        R_d: (3, 3) desired rotation.
        exact: multiply the rotation rows by ``Jlog3(R_d R^T)``.
        e: (6,) output error ``[p_d - p; Log(R_d R^T)]``.
        J: (6, n) output Jacobian (columns of joints off the chain are zero).
        R: (3, 3) output tip rotation.
        p: (3,) output tip position.

    """
    m = index.shape[0]
    x = np.empty(m)
    for k in range(m):
        x[k] = q[index[k]]
    origins = np.empty((m, 3))
    axes_w = np.empty((m, 3))
    ws = np.empty((7, 3))
    fk_chain(placement, axis, kind, tip, x, R, p, origins, axes_w, ws)
    Rerr = np.empty((3, 3))
    for i in range(3):
        for j in range(3):
            Rerr[i, j] = R_d[i, 0] * R[j, 0] + R_d[i, 1] * R[j, 1] + R_d[i, 2] * R[j, 2]
    w = np.empty(3)
    theta = _log3(Rerr, w)
    for i in range(3):
        e[i] = p_d[i] - p[i]
        e[3 + i] = w[i]
    Jl = np.eye(3)
    if exact:
        _jlog3(w, theta, Jl)
    J[:, :] = 0.0
    for k in range(m):
        c = index[k]
        a0, a1, a2 = axes_w[k, 0], axes_w[k, 1], axes_w[k, 2]
        if kind[k] == 1:
            J[0, c] = a0
            J[1, c] = a1
            J[2, c] = a2
        else:
            d0 = p[0] - origins[k, 0]
            d1 = p[1] - origins[k, 1]
            d2 = p[2] - origins[k, 2]
            J[0, c] = a1 * d2 - a2 * d1
            J[1, c] = a2 * d0 - a0 * d2
            J[2, c] = a0 * d1 - a1 * d0
            for i in range(3):
                J[3 + i, c] = Jl[i, 0] * a0 + Jl[i, 1] * a1 + Jl[i, 2] * a2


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
def quaternion(R: np.ndarray) -> tuple[float, float, float, float]:  # pragma: no cover
    """Unit quaternion ``(x, y, z, w)`` of a rotation matrix, ``w >= 0``."""
    tr = R[0, 0] + R[1, 1] + R[2, 2]
    if tr > 0.0:
        s = np.sqrt(tr + 1.0) * 2.0
        w = 0.25 * s
        x = (R[2, 1] - R[1, 2]) / s
        y = (R[0, 2] - R[2, 0]) / s
        z = (R[1, 0] - R[0, 1]) / s
    elif R[0, 0] > R[1, 1] and R[0, 0] > R[2, 2]:
        s = np.sqrt(1.0 + R[0, 0] - R[1, 1] - R[2, 2]) * 2.0
        w = (R[2, 1] - R[1, 2]) / s
        x = 0.25 * s
        y = (R[0, 1] + R[1, 0]) / s
        z = (R[0, 2] + R[2, 0]) / s
    elif R[1, 1] > R[2, 2]:
        s = np.sqrt(1.0 + R[1, 1] - R[0, 0] - R[2, 2]) * 2.0
        w = (R[0, 2] - R[2, 0]) / s
        x = (R[0, 1] + R[1, 0]) / s
        y = 0.25 * s
        z = (R[1, 2] + R[2, 1]) / s
    else:
        s = np.sqrt(1.0 + R[2, 2] - R[0, 0] - R[1, 1]) * 2.0
        w = (R[1, 0] - R[0, 1]) / s
        x = (R[0, 2] + R[2, 0]) / s
        y = (R[1, 2] + R[2, 1]) / s
        z = 0.25 * s
    if w < 0.0:
        x, y, z, w = -x, -y, -z, -w
    return x, y, z, w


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
