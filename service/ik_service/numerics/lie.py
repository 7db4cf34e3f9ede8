"""SO(3) helpers in numba: ``Log``, its right Jacobian inverse, Rodrigues, quaternions.

Conventions as Pinocchio's: ``log3(R)`` is the rotation vector ``w`` with ``exp3(w) = R``
(``|w| <= pi``); ``jlog3`` is Pinocchio's ``Jlog3`` (the inverse of the right Jacobian of SO(3),
so ``d Log(R exp(dw)) = Jlog3 dw``); quaternions are ``(x, y, z, w)`` as in ROS.
"""

from __future__ import annotations

import math

import numpy as np
from numba import njit


@njit(cache=True, fastmath=False)
def log3(R: np.ndarray, out: np.ndarray) -> float:  # pragma: no cover - compiled
    """Rotation vector of ``R`` (3, 3) written into ``out`` (3,); returns its norm (angle) [rad]."""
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
def jlog3(w: np.ndarray, theta: float, out: np.ndarray) -> None:  # pragma: no cover - compiled
    """Pinocchio's ``Jlog3`` (3, 3) at rotation vector ``w`` of norm ``theta``, into ``out``.

    ``Jlog3 = I + [w]x / 2 + c [w]x^2`` with ``c = 1 / theta^2 - 1 / (2 theta tan(theta / 2))``
    (``1/12`` near 0).
    """
    if theta < 1e-5:
        coef = 1.0 / 12.0
    else:
        coef = 1.0 / (theta * theta) - 1.0 / (2.0 * theta * math.tan(0.5 * theta))
    x, y, z = w[0], w[1], w[2]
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
def rotate_about(
    Rc: np.ndarray, a0: float, a1: float, a2: float, angle: float, out: np.ndarray
) -> None:  # pragma: no cover - compiled
    """``out = Rc @ exp3(angle a)`` for a unit axis ``a`` (Rodrigues' formula); (3, 3) each."""
    s = math.sin(angle)
    c = math.cos(angle)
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
        t0, t1, t2 = Rc[i, 0], Rc[i, 1], Rc[i, 2]
        out[i, 0] = t0 * r00 + t1 * r10 + t2 * r20
        out[i, 1] = t0 * r01 + t1 * r11 + t2 * r21
        out[i, 2] = t0 * r02 + t1 * r12 + t2 * r22


@njit(cache=True)
def quaternion(R: np.ndarray) -> tuple[float, float, float, float]:  # pragma: no cover
    """Unit quaternion ``(x, y, z, w)`` of a rotation matrix (3, 3), ``w >= 0``."""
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
