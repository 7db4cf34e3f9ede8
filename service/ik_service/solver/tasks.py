"""Typed extras of a solve: several tip targets, a posture, per-axis tolerance bounds.

A plain solve is one tip, one target, the norm tolerances of
:class:`~ik_service.solver.types.SolveOptions`. A *task solve*
(:meth:`ik_service.solver.IKSolver.solve_tasks`, searched by :mod:`ik_service.solver.task_search`)
may add any of:

- :class:`FrameTask` targets for several tips at once (for example both grippers of a bimanual
  arm), each with a weight ``w_i`` multiplying its rows in the cost; success is every tip within
  the tolerances;
- a :class:`Posture` (joint values and a weight): among the configurations that meet the targets
  the search prefers those near it (it breaks the ties of a redundant arm);
- :class:`AxisBounds`: TRAC-IK-style bounds per axis of the pose error, ``[x, y, z, rx, ry, rz]``,
  in the *target* (tool) frame (``frame="tip"``, the default) or the world-aligned base frame
  (``frame="base"``). An axis whose error is within its bound counts as met; ``inf`` frees it
  (``rz = inf`` in the tip frame: any rotation about the tool's z axis).

Per-axis errors. With the world-aligned split error ``e = [p_d - p; Log(R_d R^T)]`` of a tip and
``B = diag(R_d^T, R_d^T)`` (tip frame) or ``B = I`` (base frame), the axis errors are ``e_a = B e``
(``R_d^T Log(R_d R^T) = Log(R^T R_d)``: the rotation error about the target's own axes). The
residual is the part beyond the bounds, ``r_k = e_a,k - clip(e_a,k, -b_k, b_k)``; success is
``|r_p| <= position_tolerance`` and ``|r_R| <= rotation_tolerance`` for every tip, so each axis
error is within its bound plus the usual tolerance.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass, field
from typing import Literal

import numpy as np
import pinocchio as pin

from ik_service.errors import InvalidOptions, InvalidTarget

AXES = ("x", "y", "z", "rx", "ry", "rz")
"""The axes of a pose error, in order: position [m] then rotation [rad]."""

BoundsFrame = Literal["tip", "base"]


@dataclass(frozen=True)
class FrameTask:
    """One tip's target in a task solve.

    Attributes:
        tip: tip frame name (one of the model's tips).
        target: desired tip pose (world frame).
        weight: ``w_i > 0``, multiplies the tip's rows of the cost ``sum_i w_i e_i^T W e_i / 2``.
    """

    tip: str
    target: pin.SE3
    weight: float = 1.0

    def __post_init__(self) -> None:
        if not (math.isfinite(self.weight) and 0 < self.weight <= 1e6):
            raise InvalidTarget(
                f"tip '{self.tip}': weight must be a finite number in (0, 1e6], got {self.weight!r}"
            )


@dataclass(frozen=True)
class Posture:
    """A preferred configuration.

    Attributes:
        values: (n,) joint values [rad or m] in model order, within limits.
        weight: ``w_q >= 0``: the pull toward it, ``w_q |q_post - q|^2 / 2`` next to the task cost
            (the solve first minimises both, then meets the targets from there; 0 ignores it).
    """

    values: np.ndarray
    weight: float = 1e-2

    def __post_init__(self) -> None:
        if not (math.isfinite(self.weight) and 0 <= self.weight <= 1e3):
            raise InvalidOptions(
                f"posture weight must be a finite number in [0, 1000], got {self.weight!r}"
            )


@dataclass(frozen=True)
class AxisBounds:
    """Per-axis bounds of the pose error (see the module docstring).

    Attributes:
        bounds: (6,) ``[x, y, z]`` [m] and ``[rx, ry, rz]`` [rad], each ``>= 0``; ``inf`` frees an
            axis.
        frame: ``tip`` (the target's axes) or ``base`` (world-aligned axes).
    """

    bounds: np.ndarray
    frame: BoundsFrame = "tip"
    free: tuple[str, ...] = field(init=False, repr=False, compare=False)

    def __post_init__(self) -> None:
        b = np.array(self.bounds, dtype=float).reshape(-1)
        if b.size != 6 or np.isnan(b).any() or (b < 0).any():
            raise InvalidOptions(
                f"axis bounds must be 6 numbers >= 0 (or inf) for {list(AXES)}, got {self.bounds!r}"
            )
        if self.frame not in ("tip", "base"):
            raise InvalidOptions(f"axis bounds frame must be 'tip' or 'base', got {self.frame!r}")
        b.setflags(write=False)
        object.__setattr__(self, "bounds", b)
        object.__setattr__(
            self, "free", tuple(a for a, v in zip(AXES, b, strict=True) if v == math.inf)
        )

    @classmethod
    def of(
        cls,
        bounds: dict[str, float] | None = None,
        free: Sequence[str] = (),
        frame: BoundsFrame = "tip",
    ) -> AxisBounds:
        """Bounds from a ``{axis: bound}`` map and a list of free axes (unnamed axes: 0).

        Raises:
            InvalidOptions: an unknown axis name or a negative bound.
        """
        b = np.zeros(6)
        for name in (*(bounds or {}), *free):
            if name not in AXES:
                raise InvalidOptions(f"unknown axis '{name}'; the axes are {list(AXES)}")
        for name, value in (bounds or {}).items():
            b[AXES.index(name)] = float(value)
        for name in free:
            b[AXES.index(name)] = math.inf
        return cls(b, frame)


@dataclass
class TaskResidual:
    """How far one tip ended from its target (beyond the axis bounds, when given).

    Attributes:
        tip: tip frame.
        position: position residual norm [m].
        rotation: rotation residual norm [rad].
    """

    tip: str
    position: float
    rotation: float
