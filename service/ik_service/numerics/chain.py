"""Forward kinematics and the world-aligned linearisation of a flat chain, in numba.

A chain (:class:`~ik_service.models.robot.Chain`) is ``m`` 1-DoF joints from the world to a tip:
the tip pose is ``prod_k (M_k exp(S_k x_k)) T_tip`` with ``M_k`` the joint placements (4, 4),
``S_k`` the unit axes (revolute about, or prismatic along, ``axis[k]`` in the joint frame) and
``x_k = q[index[k]]`` the joint values. :func:`linearize` gives the seed's world-aligned split error
``e = [p_d - p; Log(R_d R^T)]`` with its exact matching Jacobian ``[J_p; Jlog3(R_d R^T) J_w]``,
rows weighted by ``diag(sw_p I3, sw_o I3)``: the one linearisation both the solver's kernel and
the differential-IK tick use (the Pinocchio version, for tests and the other option paths, is
:func:`ik_service.solver.pose_error.linearize_world`).
"""

from __future__ import annotations

import math

import numpy as np
from numba import njit

from ik_service.numerics.lie import jlog3, log3, rotate_about

PRISMATIC = 1
"""``Chain.kind`` of a prismatic joint (every other joint is revolute)."""


def workspace(m: int) -> np.ndarray:
    """The scratch array :func:`linearize` needs for a chain of ``m`` joints: (2 m + 14, 3)."""
    return np.empty((2 * m + 14, 3))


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
    """Forward kinematics of a chain at joint values ``x`` (m,): tip rotation ``R``, position ``p``.

    Also writes each joint's world origin ``origins[k]`` (m, 3) and world axis ``axes_w[k]``
    (m, 3); ``ws`` is a (7, 3) workspace.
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
        # pc += Rc @ M_p ; tmp = Rc @ M_R
        for i in range(3):
            pc[i] += Rc[i, 0] * M[0, 3] + Rc[i, 1] * M[1, 3] + Rc[i, 2] * M[2, 3]
        for i in range(3):
            for j in range(3):
                tmp[i, j] = Rc[i, 0] * M[0, j] + Rc[i, 1] * M[1, j] + Rc[i, 2] * M[2, j]
        a0, a1, a2 = axis[k, 0], axis[k, 1], axis[k, 2]
        for i in range(3):
            origins[k, i] = pc[i]
            axes_w[k, i] = tmp[i, 0] * a0 + tmp[i, 1] * a1 + tmp[i, 2] * a2
        if kind[k] == PRISMATIC:
            for i in range(3):
                pc[i] += axes_w[k, i] * x[k]
            for i in range(3):
                for j in range(3):
                    Rc[i, j] = tmp[i, j]
        else:
            rotate_about(tmp, a0, a1, a2, x[k], Rc)
    for i in range(3):
        p[i] = pc[i] + Rc[i, 0] * tip[0, 3] + Rc[i, 1] * tip[1, 3] + Rc[i, 2] * tip[2, 3]
    for i in range(3):
        for j in range(3):
            R[i, j] = Rc[i, 0] * tip[0, j] + Rc[i, 1] * tip[1, j] + Rc[i, 2] * tip[2, j]


@njit(cache=True)
def fk_batch(
    placement: np.ndarray, axis: np.ndarray, kind: np.ndarray, tip: np.ndarray, X: np.ndarray
) -> tuple[np.ndarray, np.ndarray]:  # pragma: no cover - compiled
    """Tip positions (k, 3) [m] and rotations (k, 3, 3) of k configurations ``X`` (k, m)."""
    k_rows, m = X.shape
    P = np.empty((k_rows, 3))
    Rs = np.empty((k_rows, 3, 3))
    origins = np.empty((m, 3))
    axes_w = np.empty((m, 3))
    R = np.empty((3, 3))
    p = np.empty(3)
    ws = np.empty((7, 3))
    for r in range(k_rows):
        fk_chain(placement, axis, kind, tip, X[r], R, p, origins, axes_w, ws)
        P[r] = p
        Rs[r] = R
    return P, Rs


@njit(cache=True)
def linearize(
    placement: np.ndarray,
    axis: np.ndarray,
    kind: np.ndarray,
    tip: np.ndarray,
    x: np.ndarray,
    index: np.ndarray,
    p_d: np.ndarray,
    R_d: np.ndarray,
    sw: np.ndarray,
    exact: bool,
    e: np.ndarray,
    J: np.ndarray,
    R: np.ndarray,
    p: np.ndarray,
    ws: np.ndarray,
) -> tuple[float, float, float]:  # pragma: no cover - compiled
    """Weighted world-aligned split error and its matching Jacobian at chain values ``x``.

    Args:
        placement, axis, kind, tip: the chain (``Chain.placement`` (m, 4, 4), ``axis`` (m, 3),
            ``kind`` (m,), ``tip_placement`` (4, 4)).
        x: (m,) values of the chain's joints [rad or m].
        index: (m,) column of each chain joint in ``J`` (``Chain.index``).
        p_d: (3,) desired position [m]; R_d: (3, 3) desired rotation.
        sw: (2,) square roots of the position and orientation weights.
        exact: multiply the rotation rows by ``Jlog3(R_d R^T)`` (exact); False uses ``J_w``.
        e: (6,) output ``[sw_p (p_d - p); sw_o Log(R_d R^T)]``.
        J: (6, n) output matching Jacobian, weighted like ``e``; when ``n > m`` the columns off
            the chain are zero. Every entry is written (``J`` may come from ``np.empty``): a
            prismatic column's rotation rows are 0.
        R: (3, 3) output tip rotation; p: (3,) output tip position [m].
        ws: workspace from :func:`workspace` (m).

    Returns:
        ``(E, |p_d - p|, |Log(R_d R^T)|)`` with ``E = e^T e / 2`` (the weighted cost); the two
        norms are unweighted [m, rad].
    """
    m = index.shape[0]
    origins = ws[0:m]
    axes_w = ws[m : 2 * m]
    Rerr = ws[2 * m : 2 * m + 3]
    Jl = ws[2 * m + 3 : 2 * m + 6]
    w = ws[2 * m + 6]
    fk_chain(placement, axis, kind, tip, x, R, p, origins, axes_w, ws[2 * m + 7 : 2 * m + 14])
    for i in range(3):
        for j in range(3):
            Rerr[i, j] = R_d[i, 0] * R[j, 0] + R_d[i, 1] * R[j, 1] + R_d[i, 2] * R[j, 2]
    theta = log3(Rerr, w)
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
    if exact:
        jlog3(w, theta, Jl)
    else:
        for i in range(3):
            for j in range(3):
                Jl[i, j] = 1.0 if i == j else 0.0
    if J.shape[1] != m:
        J[:, :] = 0.0
    for k in range(m):
        c = index[k]
        a0, a1, a2 = axes_w[k, 0], axes_w[k, 1], axes_w[k, 2]
        if kind[k] == PRISMATIC:  # a translation: no rotation rows (written: J may be empty)
            J[0, c] = sw[0] * a0
            J[1, c] = sw[0] * a1
            J[2, c] = sw[0] * a2
            for i in range(3):
                J[3 + i, c] = 0.0
        else:
            d0 = p[0] - origins[k, 0]
            d1 = p[1] - origins[k, 1]
            d2 = p[2] - origins[k, 2]
            J[0, c] = sw[0] * (a1 * d2 - a2 * d1)
            J[1, c] = sw[0] * (a2 * d0 - a0 * d2)
            J[2, c] = sw[0] * (a0 * d1 - a1 * d0)
            for i in range(3):
                J[3 + i, c] = sw[1] * (Jl[i, 0] * a0 + Jl[i, 1] * a1 + Jl[i, 2] * a2)
    return E, pos_err, theta
