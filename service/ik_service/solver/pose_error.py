"""Pose errors and their matching Jacobians (seed conventions).

Both errors are *desired minus current* and ordered ``[e_p; e_R]``; each Jacobian ``J`` satisfies
``J dq ~= e(q) - e(q + dq)`` to first order, i.e. ``J = -de/dq``, so that ``J dq = e`` is the
correction equation. With ``J_world = [J_p; J_omega]`` (Pinocchio ``LOCAL_WORLD_ALIGNED``):

- world-aligned split error ``e = [p_d - p; Log(R_d R^T)]`` pairs with
  ``[J_p; Jlog3(R_d R^T) J_omega]`` (``J_omega`` alone near convergence);
- body-frame error ``e_b = Log(T^-1 T_d)`` pairs with ``Jlog6(M) Ad(M^-1) J_body`` where
  ``M = T^-1 T_d`` and ``J_body`` is Pinocchio's ``LOCAL`` Jacobian.
"""

from __future__ import annotations

from typing import NamedTuple

import numpy as np
import pinocchio as pin

from ik_service.models.robot import RobotModel

_WORLD = pin.ReferenceFrame.LOCAL_WORLD_ALIGNED
_LOCAL = pin.ReferenceFrame.LOCAL


class Linearization(NamedTuple):
    """Tip pose, pose error and matching Jacobian at one configuration."""

    pose: pin.SE3
    e: np.ndarray
    J: np.ndarray


def world_error(pose: pin.SE3, target: pin.SE3) -> np.ndarray:
    """World-aligned split error ``[p_d - p; Log(R_d R^T)]`` (6,)."""
    e = np.empty(6)
    e[:3] = target.translation - pose.translation
    e[3:] = pin.log3(target.rotation @ pose.rotation.T)
    return e


def body_error(pose: pin.SE3, target: pin.SE3) -> np.ndarray:
    """Body-frame error ``Log(T^-1 T_d)`` (6,), linear part first."""
    return np.asarray(pin.log6(pose.actInv(target)).vector)


def tip_jacobians(
    robot: RobotModel, values: np.ndarray, frame_id: int, frames: tuple[pin.ReferenceFrame, ...]
) -> tuple[pin.SE3, list[np.ndarray]]:
    """Tip pose and its Jacobians (6, n) with respect to the joint values, one per reference frame.

    Uses ``computeJointJacobians`` + ``updateFramePlacement`` + ``getFrameJacobian`` (Pinocchio's
    ``computeFrameJacobian`` does not update ``data.oMf``) on the calling thread's ``pin.Data``
    (:meth:`RobotModel.thread_data`); the pose and the Jacobians returned are copies.
    """
    model, data = robot.model, robot.thread_data()
    q = robot.to_q(values)
    pin.computeJointJacobians(model, data, q)
    pose = pin.updateFramePlacement(model, data, frame_id).copy()
    return pose, [pin.getFrameJacobian(model, data, frame_id, f) for f in frames]


def linearize_world(
    robot: RobotModel, values: np.ndarray, frame_id: int, target: pin.SE3, exact: bool = True
) -> Linearization:
    """World-aligned split error and its matching Jacobian.

    Args:
        robot: the model.
        values: joint values.
        frame_id: Pinocchio id of the tip frame.
        target: desired tip pose.
        exact: include ``Jlog3`` in the rotation rows (exact derivative); False gives the
            common ``J_omega`` approximation, equal at zero error.

    """
    pose, (J,) = tip_jacobians(robot, values, frame_id, (_WORLD,))
    R_err = target.rotation @ pose.rotation.T
    e = np.empty(6)
    e[:3] = target.translation - pose.translation
    e[3:] = pin.log3(R_err)
    J = np.array(J)
    if exact:
        J[3:] = pin.Jlog3(R_err) @ J[3:]
    return Linearization(pose, e, J)


def linearize_body(
    robot: RobotModel, values: np.ndarray, frame_id: int, target: pin.SE3
) -> Linearization:
    """Body-frame error ``Log(T^-1 T_d)`` and its matching Jacobian."""
    pose, (J_body,) = tip_jacobians(robot, values, frame_id, (_LOCAL,))
    M = pose.actInv(target)
    e = np.asarray(pin.log6(M).vector)
    J = pin.Jlog6(M) @ M.inverse().action @ J_body
    return Linearization(pose, e, J)
