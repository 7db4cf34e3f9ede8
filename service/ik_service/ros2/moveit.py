"""MoveIt's ``GetPositionIK`` / ``GetPositionFK`` mapped onto the service's requests and replies.

No zenoh: decoded message objects (:mod:`ik_service.ros2.cdr`) in, a checked solve request or an
FK answer out, and the reply mapped back to a response message.

``compute_ik`` (``moveit_msgs/srv/GetPositionIK``):

- ``ik_request.group_name`` -> model (+ default tip) through ``[ros2.groups]`` (a model id is a
  group too); unknown: ``INVALID_GROUP_NAME`` (-15);
- ``ik_link_name``, else ``ik_link_names[0]``, else the group's tip; a frame the model lacks, or
  more than one link / pose (the service solves one tip): ``INVALID_LINK_NAME`` (-18);
- ``pose_stamped`` (or the one pose of ``pose_stamped_vector``) -> ``target`` (``[qx, qy, qz,
  qw]`` is already ROS order); a ``frame_id`` other than ``""``, the model's root frame or the
  group's ``base_frame`` (frames fixed at the world origin count as the root):
  ``FRAME_TRANSFORM_FAILURE`` (-21);
- ``robot_state.joint_state`` (name, position) -> ``seed`` by name: unknown names are ignored,
  missing joints take their mid-range value, values are clamped into the limits; non-finite
  values or names/positions of different lengths: ``INVALID_ROBOT_STATE`` (-17);
- ``timeout`` (sec + nanosec) -> ``timeout_ms``, cut to the service's ``max_timeout_ms`` (zero:
  :data:`DEFAULT_TIMEOUT_MS`);
- ``constraints`` with any entry: ``INVALID_GOAL_CONSTRAINTS`` (-16); ``avoid_collisions``:
  ``COLLISION_CHECKING_UNAVAILABLE`` (-22) (the service has no collision model).

Reply: ``solution.joint_state`` (model joint names and positions, the best approximation when
unsolved, as move_group does), ``error_code.val`` (``SUCCESS`` 1; an unsolved or timed-out search
is ``NO_IK_SOLUTION`` -31 as MoveIt's kinematics plugins report it; the service's own codes
below -1000 become ``FAILURE`` 99999, except a bad joint name: ``INVALID_ROBOT_STATE``),
``message`` and ``source = "ik_service"``.

``compute_fk`` (``moveit_msgs/srv/GetPositionFK``) has no group: the model is the first one
(configured groups' models first) whose every joint ``robot_state.joint_state`` names and that has
every ``fk_link_names`` frame. Reply: one ``pose_stamped`` per link, in the root frame.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any

import numpy as np
from ik_contract.codes import Code

from ik_service.errors import IKError
from ik_service.models import Registry, RobotModel
from ik_service.ros2.config import Group, Ros2Config
from ik_service.wire import handlers
from ik_service.wire.codes import code_of
from ik_service.wire.config import Limits

SOURCE = "ik_service"
DEFAULT_TIMEOUT_MS = 50.0
"""Budget of a request whose ``timeout`` is zero [ms] (MoveIt's default is its plugin's own)."""


class MoveItCode:
    """The ``moveit_msgs/msg/MoveItErrorCodes`` values this adapter answers with.

    Those the wire contract shares are :class:`ik_contract.codes.Code`'s; the two frame and
    collision codes are MoveIt's only (the service itself never answers them).
    """

    SUCCESS = int(Code.SUCCESS)
    FAILURE = int(Code.FAILURE)
    TIMED_OUT = int(Code.TIMED_OUT)
    INVALID_GROUP_NAME = int(Code.INVALID_GROUP_NAME)
    INVALID_GOAL_CONSTRAINTS = int(Code.INVALID_GOAL_CONSTRAINTS)
    INVALID_ROBOT_STATE = int(Code.INVALID_ROBOT_STATE)
    INVALID_LINK_NAME = int(Code.INVALID_LINK_NAME)
    NO_IK_SOLUTION = int(Code.NO_IK_SOLUTION)
    FRAME_TRANSFORM_FAILURE = -21
    COLLISION_CHECKING_UNAVAILABLE = -22


class Refusal(Exception):
    """A request the service cannot honour: the MoveIt code and a message naming why."""

    def __init__(self, code: int, message: str) -> None:
        super().__init__(message)
        self.code, self.message = code, message


def moveit_code(service_code: int) -> int:
    """A service error code as MoveIt's: equal in MoveIt's range, else FAILURE / robot state."""
    if service_code > -1000:
        return MoveItCode.NO_IK_SOLUTION if service_code == MoveItCode.TIMED_OUT else service_code
    if service_code == Code.INVALID_JOINT_NAME:
        return MoveItCode.INVALID_ROBOT_STATE
    return MoveItCode.FAILURE


@dataclass(frozen=True)
class IkCall:
    """A mapped ``compute_ik`` request: the model and the solve request to run."""

    model: str
    tip: str
    request: dict[str, Any]


def base_frames(robot: RobotModel, group: Group | None) -> set[str]:
    """Frames a request may name as its ``frame_id``: ``""``, the root and frames fixed on it."""
    out = {"", "universe"}
    if group is not None and group.base_frame:
        out.add(group.base_frame)
    for frame in robot.model.frames:
        if frame.parentJoint == 0 and frame.placement.isIdentity():
            out.add(frame.name)
    return out


def ik_call(req: Any, cfg: Ros2Config, registry: Registry, limits: Limits) -> IkCall:
    """Map a decoded ``GetPositionIK_Request`` (raises :class:`Refusal`)."""
    r = req.ik_request
    group = cfg.group(r.group_name, registry.ids())
    if group is None or group.model not in registry:
        valid = sorted({*cfg.groups, *registry.ids()})
        raise Refusal(
            MoveItCode.INVALID_GROUP_NAME, f"unknown group '{r.group_name}'; valid: {valid}"
        )
    robot = registry.get(group.model)
    if len(r.pose_stamped_vector) > 1 or len(r.ik_link_names) > 1:
        raise Refusal(
            MoveItCode.INVALID_LINK_NAME,
            "one tip per request: the service solves a single link and pose",
        )
    link = r.ik_link_name or (r.ik_link_names[0] if len(r.ik_link_names) else "") or group.tip
    try:
        tip = robot.check_tip(link or None)
    except IKError as exc:
        raise Refusal(MoveItCode.INVALID_LINK_NAME, exc.message) from exc
    ps = r.pose_stamped_vector[0] if len(r.pose_stamped_vector) else r.pose_stamped
    frames = base_frames(robot, group)
    if ps.header.frame_id not in frames:
        raise Refusal(
            MoveItCode.FRAME_TRANSFORM_FAILURE,
            f"frame_id '{ps.header.frame_id}' is not the base of '{robot.id}'; valid: "
            f"{sorted(frames - {''})} (the service does not transform poses)",
        )
    c = r.constraints
    if any(
        len(x)
        for x in (
            c.joint_constraints,
            c.position_constraints,
            c.orientation_constraints,
            c.visibility_constraints,
        )
    ):
        raise Refusal(
            MoveItCode.INVALID_GOAL_CONSTRAINTS,
            "constraints are not supported; send an empty Constraints",
        )
    if r.avoid_collisions:
        raise Refusal(
            MoveItCode.COLLISION_CHECKING_UNAVAILABLE,
            "the service has no collision model; set avoid_collisions to false",
        )
    p, q = ps.pose.position, ps.pose.orientation
    request: dict[str, Any] = {
        "v": 1,
        "target": {"position": [p.x, p.y, p.z], "orientation": [q.x, q.y, q.z, q.w]},
        "tip": tip,
        "timeout_ms": timeout_ms(r.timeout, limits),
    }
    seed = seed_of(robot, r.robot_state.joint_state)
    if seed is not None:
        request["seed"] = {"name": robot.joint_names, "position": seed.tolist()}
    return IkCall(robot.id, tip, request)


def timeout_ms(duration: Any, limits: Limits) -> float:
    """A ``builtin_interfaces/Duration`` as a solve budget [ms], within ``(0, max_timeout_ms]``."""
    ms = float(duration.sec) * 1e3 + float(duration.nanosec) * 1e-6
    if not ms > 0:
        ms = DEFAULT_TIMEOUT_MS
    return min(ms, limits.max_timeout_ms)


def seed_of(robot: RobotModel, joint_state: Any) -> np.ndarray | None:
    """Seed values (model order) from a JointState, by name; None if it names no model joint."""
    names, positions = list(joint_state.name), list(joint_state.position)
    if len(names) != len(positions):
        raise Refusal(
            MoveItCode.INVALID_ROBOT_STATE,
            f"robot_state: {len(names)} joint names but {len(positions)} positions",
        )
    given = {n: float(x) for n, x in zip(names, positions, strict=True)}
    if not any(n in given for n in robot.joint_names):
        return None
    values = robot.mid_values().astype(float)
    for i, n in enumerate(robot.joint_names):
        if n in given:
            if not math.isfinite(given[n]):
                raise Refusal(
                    MoveItCode.INVALID_ROBOT_STATE, f"robot_state: joint '{n}' is {given[n]}"
                )
            values[i] = given[n]
    return np.clip(values, robot.lower, robot.upper)


def ik_response(
    codec: Any,
    name: str,
    reply: dict[str, Any] | None,
    refusal: Refusal | None,
    robot: RobotModel | None,
) -> Any:
    """The ``GetPositionIK_Response`` for a solve reply map, or for a refusal."""
    resp = codec.new(name)
    js = resp.solution.joint_state
    if refusal is not None or reply is None:
        code = MoveItCode.FAILURE if refusal is None else refusal.code
        message = "no reply" if refusal is None else refusal.message
    else:
        code = moveit_code(int(reply.get("error_code", MoveItCode.FAILURE)))
        message = str(reply.get("message", ""))
        solution = reply.get("solution")
        if solution is not None:
            js.name = list(solution["name"])
            js.position = np.asarray(solution["position"], dtype=np.float64)
    if robot is not None and not len(js.name):
        js.name = list(robot.joint_names)
        js.position = robot.mid_values().astype(np.float64)
    resp.error_code.val, resp.error_code.message, resp.error_code.source = code, message, SOURCE
    return resp


def fk_response(codec: Any, name: str, req: Any, cfg: Ros2Config, registry: Registry) -> Any:
    """Answer a decoded ``GetPositionFK_Request`` with a ``GetPositionFK_Response``."""
    resp = codec.new(name)
    resp.fk_link_names = list(req.fk_link_names)
    try:
        robot, tips = fk_model(req, cfg, registry)
        js = req.robot_state.joint_state
        given = dict(zip(js.name, (float(x) for x in js.position), strict=False))
        joints = {"name": robot.joint_names, "position": [given[n] for n in robot.joint_names]}
        frame = req.header.frame_id or robot.model.frames[1].name
        for tip in tips:
            out = handlers.fk(robot, {"joints": joints, "tip": tip})
            ps = codec.new("geometry_msgs/msg/PoseStamped")
            ps.header.frame_id = frame
            (ps.pose.position.x, ps.pose.position.y, ps.pose.position.z) = out["pose"]["position"]
            o = ps.pose.orientation
            o.x, o.y, o.z, o.w = out["pose"]["orientation"]
            resp.pose_stamped.append(ps)
        resp.error_code.val = MoveItCode.SUCCESS
    except Refusal as exc:
        resp.pose_stamped = []
        resp.error_code.val, resp.error_code.message = exc.code, exc.message
    except IKError as exc:
        resp.pose_stamped = []
        resp.error_code.val, resp.error_code.message = moveit_code(int(code_of(exc))), exc.message
    resp.error_code.source = SOURCE
    return resp


def fk_model(req: Any, cfg: Ros2Config, registry: Registry) -> tuple[RobotModel, list[str]]:
    """The model an FK request is about and its links (raises :class:`Refusal`)."""
    js = req.robot_state.joint_state
    if len(js.name) != len(js.position):
        raise Refusal(
            MoveItCode.INVALID_ROBOT_STATE,
            f"robot_state: {len(js.name)} joint names but {len(js.position)} positions",
        )
    names = set(js.name)
    links = list(req.fk_link_names)
    if not links:
        raise Refusal(MoveItCode.INVALID_LINK_NAME, "fk_link_names is empty")
    order = [g.model for g in cfg.groups.values()] + registry.ids()
    covered = []
    for model in dict.fromkeys(order):
        if model not in registry:
            continue
        robot = registry.get(model)
        if set(robot.joint_names) <= names:
            covered.append(model)
            if all(link in robot.frames for link in links):
                frame = req.header.frame_id
                if frame not in base_frames(robot, None) and frame not in {
                    g.base_frame for g in cfg.groups.values() if g.model == model
                }:
                    raise Refusal(
                        MoveItCode.FRAME_TRANSFORM_FAILURE,
                        f"frame_id '{frame}' is not the base of '{model}'",
                    )
                return robot, links
    if covered:
        raise Refusal(
            MoveItCode.INVALID_LINK_NAME, f"links {links} are not all frames of {covered}"
        )
    raise Refusal(
        MoveItCode.INVALID_ROBOT_STATE,
        "robot_state.joint_state does not name every joint of any model",
    )


__all__ = [
    "DEFAULT_TIMEOUT_MS",
    "IkCall",
    "MoveItCode",
    "Refusal",
    "fk_model",
    "fk_response",
    "ik_call",
    "ik_response",
    "moveit_code",
    "seed_of",
    "timeout_ms",
]
