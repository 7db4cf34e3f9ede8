"""Numerical IK: pose errors and matching Jacobians, DLS/LM steps, joint limits, seeds, restarts.

Use :class:`IKSolver` (one per model)::

    solver = IKSolver(registry.get("panda"))
    result = solver.solve(make_pose([0.4, 0.1, 0.5], [1, 0, 0, 0]), options=SolveOptions())
"""

from ik_service.solver.solver import IKSolver, SeedDatabase
from ik_service.solver.tasks import AxisBounds, FrameTask, Posture, TaskResidual
from ik_service.solver.types import (
    IterationRecord,
    SolveOptions,
    SolveResult,
    Status,
    make_pose,
    pose_to_lists,
)

__all__ = [
    "AxisBounds",
    "FrameTask",
    "IKSolver",
    "IterationRecord",
    "Posture",
    "SeedDatabase",
    "SolveOptions",
    "SolveResult",
    "Status",
    "TaskResidual",
    "make_pose",
    "pose_to_lists",
]
