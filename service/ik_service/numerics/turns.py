"""The 2 pi rules of joints that turn, in numba (callable on arrays from Python too).

Two kinds of joint can be shifted by whole turns without moving the robot:

- a revolute joint whose limits span a full turn (``RobotModel.full_turn``, UR and xArm joints):
  its value is brought back into ``[lower, upper]`` by multiples of 2 pi (:func:`limit_values`),
  and a solution is moved by whole turns, within limits, to the equivalent nearest a seed
  (:func:`nearest_turns`);
- a continuous joint (no limits): its value is one angle in ``(-pi, pi]`` (:func:`wrap_angle`).
"""

from __future__ import annotations

import math

import numpy as np
from numba import njit

TWO_PI = math.tau


@njit(cache=True)
def wrap_angle(v: float) -> float:  # pragma: no cover - compiled
    """``v`` [rad] wrapped into ``(-pi, pi]``."""
    w = v - TWO_PI * math.floor((v + math.pi) / TWO_PI)
    if w <= -math.pi:
        w += TWO_PI
    return w


@njit(cache=True)
def wrap_angles(q: np.ndarray, mask: np.ndarray) -> None:  # pragma: no cover - compiled
    """:func:`wrap_angle` in place on ``q[mask]``."""
    for k in range(q.shape[0]):
        if mask[k]:
            q[k] = wrap_angle(q[k])


@njit(cache=True)
def limit_values(
    v: np.ndarray, lower: np.ndarray, upper: np.ndarray, full_turn: np.ndarray, blocked: np.ndarray
) -> int:  # pragma: no cover - compiled
    """Bring joint values within limits in place; mark (and count) the joints clamped.

    A full-turn joint outside its range is shifted by whole turns into it (never clamped, never
    blocked); any other joint is clamped to its bound and marked in ``blocked``.
    """
    count = 0
    for k in range(v.shape[0]):
        x = v[k]
        blocked[k] = False
        if full_turn[k]:
            if x > upper[k] or x < lower[k]:
                x = x - TWO_PI * math.floor((x - lower[k]) / TWO_PI)
            if x > upper[k]:
                x = upper[k]
        elif x > upper[k]:
            x = upper[k]
            blocked[k] = True
            count += 1
        elif x < lower[k]:
            x = lower[k]
            blocked[k] = True
            count += 1
        v[k] = x
    return count


@njit(cache=True)
def nearest_turns(
    x: np.ndarray, seed: np.ndarray, lower: np.ndarray, upper: np.ndarray, full_turn: np.ndarray
) -> None:  # pragma: no cover - compiled
    """Shift each full-turn joint of ``x`` in place by whole turns, within limits, toward ``seed``.

    Of ``x + k 2 pi`` for the ``k`` nearest ``(seed - x) / 2 pi`` and its two neighbours, the one
    within limits nearest the seed is kept (``x`` itself when none is nearer).
    """
    for j in range(x.shape[0]):
        if not full_turn[j]:
            continue
        k0 = round((seed[j] - x[j]) / TWO_PI)
        best = x[j]
        for k in (k0, k0 - 1, k0 + 1):
            cand = x[j] + k * TWO_PI
            if lower[j] <= cand <= upper[j] and abs(cand - seed[j]) < abs(best - seed[j]):
                best = cand
        x[j] = best
