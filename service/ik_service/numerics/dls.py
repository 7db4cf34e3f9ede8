"""The damped least-squares step in task space, in numba.

``dx = J_a^T (J_a J_a^T + rho I)^-1 e`` over the active columns ``a`` of a (6, n) Jacobian: a 6x6
Cholesky factorisation and two triangular solves (the seed's task-space form; for scalar damping
it equals ``(J^T J + rho I)^-1 J^T e``). One decision when ``J_a J_a^T + rho I`` is not
numerically positive definite (a pivot <= 0: only with ``rho = 0`` and a rank-deficient ``J``,
or non-finite input): no step is returned, and the caller decides what that means (the solver ends
the attempt; the differential-IK tick commands zero velocity).
"""

from __future__ import annotations

import math

import numpy as np
from numba import njit


def workspace() -> np.ndarray:
    """The scratch array :func:`dls_step` needs: (13, 6)."""
    return np.empty((13, 6))


@njit(cache=True)
def dls_step(
    J: np.ndarray, e: np.ndarray, rho: float, active: np.ndarray, dx: np.ndarray, ws: np.ndarray
) -> bool:  # pragma: no cover - compiled
    """``dx = J_a^T (J_a J_a^T + rho I)^-1 e`` over the columns where ``active``; inactive are 0.

    Args:
        J: (6, n) Jacobian; e: (6,) error or commanded twist; rho: damping (>= 0).
        active: (n,) bool mask of the columns used.
        dx: (n,) output step.
        ws: (13, 6) workspace (:func:`workspace`).

    Returns:
        False (and ``dx`` untouched) when the 6x6 matrix is not positive definite.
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
        if not s > 0.0:  # also catches NaN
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
