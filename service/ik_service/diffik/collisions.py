"""Collision avoidance of a session's reference (pure: a checker, numpy; no I/O).

A :class:`CollisionGuard` holds a :class:`~ik_service.collision.CollisionChecker` (the robot, its
self pairs and the model's scene as the session was opened or updated) and the session's margin
``d_m`` [m]. With the safety distance ``d_s = d_m + SAFETY`` and the activation distance
``d_i = d_s + BAND``, every pair nearer than ``d_i`` gets a *velocity damper* (as pink's and
mink's collision limits, Kanoun's formulation), on the joint velocity ``dq``:

    d_dot = g^T dq >= -xi (d - d_s) / (d_i - d_s)      (g = d d / d q, xi = XI [m/s])

so a pair may approach at ``xi`` at the activation distance and not at all at ``d_s``: the distance
decays at most exponentially towards ``d_s`` and never crosses it to first order; ``xi dt`` is far
below ``BAND`` at every session rate, so one tick cannot jump the band.

- QP mode: one inequality row per close pair, ``-g^T dq <= xi (d - d_s) / (d_i - d_s)``, beside
  the velocity, acceleration and position bounds: the step is the best feasible one, so the
  reference slides along the obstacle (:meth:`CollisionGuard.rows`).
- DLS mode: the step is scaled down as a whole (direction kept, as for the velocity limits) until
  every damper holds (:meth:`CollisionGuard.scale`); when it had to be scaled within the last
  quarter of the band (``d < d_s + BAND / 4``) the session halts (``collision_halt``), so it stops
  in front of the obstacle instead of sliding.
- Both: a reference nearer than ``d_m`` is never published (:meth:`CollisionGuard.clear`: the
  step is undone, fault ``collision_margin``).
"""

from __future__ import annotations

import math
from typing import NamedTuple

import numpy as np

from ik_service.collision import CollisionChecker, Proximity

SAFETY = 0.001
"""``d_s - d_m`` [m]: what the linearisation of one tick may lose, and more."""
BAND = 0.05
"""``d_i - d_s`` [m]: pairs nearer than ``d_s + BAND`` are constrained."""
XI = 0.5
"""Approach speed allowed at the activation distance [m/s]."""
HALT_BAND = 0.25
"""DLS: a scaled step within this fraction of the band halts the session."""


class Dampers(NamedTuple):
    """The velocity dampers of the close pairs at one configuration.

    Attributes:
        G: (m, n) rows ``-g^T``.
        h: (m,) bounds ``xi (d - d_s) / (d_i - d_s)`` [m/s] (``G dq <= h``).
        nearest: the smallest distance among them [m] (``inf`` when there is none).
    """

    G: np.ndarray
    h: np.ndarray
    nearest: float


class CollisionGuard:
    """The collision constraints of one session (see the module docstring).

    Args:
        checker: distances of the session's robot to itself and to the scene (owned).
        margin: the distance every pair keeps [m].
    """

    def __init__(self, checker: CollisionChecker, margin: float) -> None:
        self.checker = checker
        self.margin = float(margin)
        self.d_s = self.margin + SAFETY
        self.d_i = self.d_s + BAND
        self.last: Proximity | None = None
        """The closest pair at the last reference checked by :meth:`clear`."""
        self._n = checker.robot_geometry.robot.n
        self._cached: tuple[bytes, Dampers] | None = None

    def dampers(self, q: np.ndarray) -> Dampers:
        """The dampers of the pairs nearer than the activation distance at ``q``.

        The last answer is kept: asking again at the same ``q`` (the QP's rows, then the scale
        of its step) costs no second distance computation.
        """
        key = q.tobytes()
        if self._cached is not None and self._cached[0] == key:
            return self._cached[1]
        close = self.checker.close_pairs(q, self.d_i)
        if not close:
            out = Dampers(np.zeros((0, self._n)), np.zeros(0), math.inf)
        else:
            G = -np.array([c.gradient for c in close])
            d = np.array([c.distance for c in close])
            h = XI * np.maximum(d - self.d_s, 0.0) / (self.d_i - self.d_s)
            out = Dampers(np.ascontiguousarray(G), h, float(d.min()))
        self._cached = (key, out)
        return out

    def qp_bounds(
        self, q: np.ndarray, empty: np.ndarray, lb: np.ndarray, ub: np.ndarray
    ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """``(A, upper, lower)`` for daqp at ``q``: the bounds on ``dq``, then the damper rows.

        ``lb``, ``ub`` are the box bounds; one row per close pair follows (``empty``, an (0, n)
        matrix, when there is none).
        """
        dm = self.dampers(q)
        if dm.h.size == 0:
            return empty, ub, lb
        upper = np.concatenate([ub, dm.h])
        lower = np.concatenate([lb, np.full(dm.h.size, -1e30)])
        return dm.G, upper, lower

    def scale_in_place(self, q: np.ndarray, dq: np.ndarray) -> tuple[float, bool]:
        """Scale ``dq`` (at ``q``) by :meth:`scale`; the scale and whether the session halts."""
        s, halt = self.scale(q, dq)
        if s < 1.0:
            dq *= s
        return s, halt

    @property
    def distance(self) -> float | None:
        """The closest pair's distance at the last reference checked [m] (None before any)."""
        return None if self.last is None else self.last.distance

    def proximity(self) -> tuple[float | None, tuple[str, ...]]:
        """The closest pair at the last reference checked (``(None, ())`` before any)."""
        if self.last is None:
            return None, ()
        return self.last.distance, self.last.pair

    def scale(self, q: np.ndarray, dq: np.ndarray) -> tuple[float, bool]:
        """The largest ``s`` in [0, 1] with ``G (s dq) <= h``; and whether the session halts.

        It halts when the step had to be scaled while the nearest pair is within
        :data:`HALT_BAND` of the band above ``d_s``.
        """
        dm = self.dampers(q)
        if dm.h.size == 0:
            return 1.0, False
        rate = dm.G @ dq
        s = 1.0
        for r, h in zip(rate, dm.h, strict=True):
            if r > h:
                s = min(s, max(h / r, 0.0))
        halt = s < 1.0 and dm.nearest < self.d_s + HALT_BAND * BAND
        return s, halt

    def clear(self, q: np.ndarray) -> bool:
        """True when every pair keeps the margin at ``q`` (the closest is kept in :attr:`last`)."""
        self.last = self.checker.proximity(q)
        return self.last.distance >= self.margin


__all__ = ["BAND", "HALT_BAND", "SAFETY", "XI", "CollisionGuard", "Dampers"]
