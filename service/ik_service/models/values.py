"""Joint values given to a model (seeds, FK inputs, measured states): checked, then clamped.

A value is accepted when it lies within its joint's limits widened by the model's
``measured_tolerance`` ``tau`` (an encoder at a limit reads a little past it), and then clamped
onto the limits: for ``lower - tau <= x <= upper + tau`` the value used is
``min(max(x, lower), upper)``. Beyond, the vector is refused (:class:`InvalidSeed`, naming the
joint, the value, the limits and the tolerance). So everything computed from given values starts
within the limits, and solutions stay strictly within them.
"""

from __future__ import annotations

from typing import TYPE_CHECKING, Any

import numpy as np

from ik_service.errors import InvalidSeed

if TYPE_CHECKING:
    from ik_service.models.robot import RobotModel

DEFAULT_MEASURED_TOLERANCE = 1e-4
"""Default tolerance of given joint values outside a limit [rad] or [m]."""

MAX_UNBOUNDED_VALUE = 1e6
"""Largest magnitude accepted for the value of a joint without limits (a continuous joint) [rad]
or [m]: multi-turn encoder readings fit, and nothing near overflow reaches the math."""


def check_values(robot: RobotModel, values: Any, what: str = "seed") -> np.ndarray:
    """Validate a joint-value vector (model order) and return it as floats within the limits.

    Raises:
        InvalidSeed: wrong size, not finite, or farther outside a limit than the tolerance.
    """
    try:
        arr = np.array(values, dtype=float).reshape(-1)
    except (TypeError, ValueError) as exc:
        raise InvalidSeed(f"{what} must be a list of {robot.n} numbers") from exc
    if arr.shape != (robot.n,):
        raise InvalidSeed(
            f"{what} has {arr.size} values; model '{robot.id}' has {robot.n} joints: "
            f"{robot.joint_names}"
        )
    # One vectorised test for the common case (comparisons with NaN are False).
    if bool(np.all((arr >= robot.accept_lower) & (arr <= robot.accept_upper))):
        if bool(np.all((arr >= robot.lower) & (arr <= robot.upper))):
            return arr
        return np.clip(arr, robot.lower, robot.upper)
    if not np.all(np.isfinite(arr)):
        bad = [robot.joint_names[i] for i in np.flatnonzero(~np.isfinite(arr))]
        raise InvalidSeed(f"{what} is not finite for joints {bad}")
    huge = np.flatnonzero(np.abs(arr) > MAX_UNBOUNDED_VALUE)
    if huge.size:
        j = robot.joints[int(huge[0])]
        raise InvalidSeed(
            f"{what} value {arr[huge[0]]:.6g} of joint '{j.name}' is out of range; "
            f"values of joints without limits must be within +-{MAX_UNBOUNDED_VALUE:g}"
        )
    i = int(np.flatnonzero((arr < robot.accept_lower) | (arr > robot.accept_upper))[0])
    j = robot.joints[i]
    raise InvalidSeed(
        f"{what} value {arr[i]:.9g} of joint '{j.name}' is outside its limits "
        f"[{j.lower:.9g}, {j.upper:.9g}] by more than the tolerance {robot.measured_tolerance:g} "
        "(limits.measured_tolerance)"
    )


def values_from_named(
    robot: RobotModel, names: list[str], positions: list[float], what: str
) -> np.ndarray:
    """Joint values from a JointState-like (names, positions) pair, in model order.

    Every movable joint must be named exactly once; names of locked joints are rejected. The
    values are then checked as by :func:`check_values`.

    Raises:
        InvalidSeed: on a size mismatch, a duplicate, a missing joint or a bad value.
        JointNotFound: on a name that is not a movable joint of the model.
    """
    index_of = robot.index_of
    if len(names) != len(positions):
        raise InvalidSeed(f"{what}: {len(names)} names but {len(positions)} positions")
    if len(names) != robot.n or set(names) != index_of.keys():
        if len(set(names)) != len(names):
            raise InvalidSeed(f"{what}: duplicate joint names in {names}")
        for name in names:
            robot.joint_index(name)
        missing = [n for n in robot.joint_names if n not in set(names)]
        raise InvalidSeed(f"{what}: missing joints {missing}")
    values = np.empty(robot.n)
    try:
        for name, pos in zip(names, positions, strict=True):
            values[index_of[name]] = pos
    except (TypeError, ValueError) as exc:
        raise InvalidSeed(f"{what}: positions must be numbers") from exc
    return check_values(robot, values, what)
