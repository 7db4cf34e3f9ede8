"""What a session's reference and its inputs are bounded by (pure).

- Acceleration limits of the reference (:func:`acceleration_limits`): per joint, the session's
  ``max_acceleration`` where given, else ``v_max / halt_time``; never above the model's own.
- Input bounds (:func:`input_bounds`): the largest target distance and feed-forward speeds a
  session accepts, from the arm's reach and velocity limits.
"""

from __future__ import annotations

import numpy as np

from ik_service.diffik.params import SessionParams
from ik_service.models.chain import PRISMATIC
from ik_service.models.robot import RobotModel

DEFAULT_VELOCITY = 1.0
"""Velocity limit [rad/s] or [m/s] used for a joint whose URDF gives none (0 or not finite)."""


def velocity_limits(robot: RobotModel) -> np.ndarray:
    """The model's velocity limits (n,), :data:`DEFAULT_VELOCITY` where the URDF gives none."""
    v = robot.velocity
    return np.where((v > 0) & np.isfinite(v), v, DEFAULT_VELOCITY)


def acceleration_limits(robot: RobotModel, params: SessionParams, vmax: np.ndarray) -> np.ndarray:
    """Per-joint acceleration limits of the reference (n,) [rad/s^2 or m/s^2].

    ``params.max_acceleration`` (one number for every joint, or ``{joint: value}`` for some;
    the others keep their default) where given, else the default ``vmax_i / halt_time`` (the
    deceleration that halts from the velocity limits in ``halt_time``); never above the model's
    own acceleration limits (:attr:`RobotModel.acceleration`, where known).
    """
    a = vmax / params.halt_time
    given = params.max_acceleration
    if isinstance(given, dict):
        a = a.copy()
        for name, value in given.items():
            a[robot.joint_index(name)] = float(value)
    elif given is not None:
        a = np.full(robot.n, float(given))
    model = robot.acceleration
    return np.where(np.isfinite(model) & (model > 0), np.minimum(a, model), a)


def input_bounds(robot: RobotModel, tip: str) -> tuple[float, float, float]:
    """Largest target distance [m] and feed-forward speeds [m/s, rad/s] a session accepts.

    With ``r`` the reach of the tip (:meth:`RobotModel.reach`), ``w`` the sum of the chain's
    revolute velocity limits and ``u`` the sum of its prismatic ones, the tip can move no faster
    than ``w r + u`` [m/s] and turn no faster than ``w`` [rad/s]. A session accepts targets within
    ``2 r + 1`` m of the world origin and twists up to twice those speeds plus one (unit per
    second): generous for teleoperation, and far from anything that overflows the math.
    """
    chain = robot.chain(tip)
    v = velocity_limits(robot)[chain.index]
    prismatic = chain.kind == PRISMATIC
    reach = robot.reach(tip)
    w = float(v[~prismatic].sum())
    u = float(v[prismatic].sum())
    return 2.0 * reach + 1.0, 2.0 * (w * reach + u) + 1.0, 2.0 * w + 1.0
