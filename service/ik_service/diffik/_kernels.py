"""Compiled (numba) inner loops of the tick: the DLS step with its limits, in one call.

Plain numpy costs ~20 us per 6x6 solve on this machine (call overhead); the whole step here costs
~1 us. :mod:`ik_service.diffik.tick` documents the math; the unit tests compare this kernel with a
plain numpy version of the same formulas.
"""

from __future__ import annotations

import numpy as np
from numba import njit


@njit(cache=True, fastmath=False)
def dls_step(
    J: np.ndarray,
    V: np.ndarray,
    rho: float,
    inv_vmax: np.ndarray,
    lo: np.ndarray,
    hi: np.ndarray,
    q: np.ndarray,
    dt: float,
    dq: np.ndarray,
) -> tuple[float, int]:  # pragma: no cover - compiled
    """``dq = J^T (J J^T + rho I)^-1 V``, scaled to the velocity limits, clamped to the band.

    Args:
        J: (6, n) Jacobian.
        V: (6,) commanded twist.
        rho: damping (>= 0; a tiny floor keeps the Cholesky factorisation defined).
        inv_vmax: (n,) 1 / velocity limits.
        lo: (n,) lower end of the position band (limits with margin).
        hi: (n,) upper end of the position band.
        q: (n,) current reference.
        dt: tick period [s].
        dq: (n,) output joint velocity.

    Returns:
        (velocity scale applied, number of joints clamped by the position band).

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
    clamped = 0
    for k in range(n):
        lo_rate = (lo[k] - q[k]) / dt
        if lo_rate > 0.0:
            lo_rate = 0.0
        hi_rate = (hi[k] - q[k]) / dt
        if hi_rate < 0.0:
            hi_rate = 0.0
        if dq[k] < lo_rate:
            dq[k] = lo_rate
            clamped += 1
        elif dq[k] > hi_rate:
            dq[k] = hi_rate
            clamped += 1
    return scale, clamped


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
