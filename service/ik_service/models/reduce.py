"""Reduce a full Pinocchio model to its movable joints: lock the others, check what remains.

Locked joints are fixed at their neutral value (clipped into their limits) through
``pinocchio.buildReducedModel``; every joint left must be revolute, continuous or prismatic
(1-DoF). The result is described joint by joint (:class:`JointInfo`).

Which joints move (:func:`movable_joints`): by default those on the root-to-tip chains of the
model's tips (the joints that support a tip frame, ``model.supports``); ``unlock`` adds more and
``lock`` takes some away. A branching robot (a mobile manipulator with a head and wheels) thus
keeps only its arm's degrees of freedom.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np
import pinocchio as pin

from ik_service.errors import FrameNotFound, InvalidModel, JointNotFound

_UNBOUNDED = 1e10
"""Pinocchio's limits at or beyond this magnitude mean "no limit"."""


@dataclass(frozen=True)
class JointInfo:
    """One movable joint of a model.

    Attributes:
        name: joint name as in the URDF.
        type: ``revolute``, ``continuous`` or ``prismatic``.
        lower: lower position limit [rad] or [m]; ``-inf`` for a continuous joint.
        upper: upper position limit [rad] or [m]; ``+inf`` for a continuous joint.
        velocity: velocity limit [rad/s] or [m/s].
        index: position of the joint's value in the joint-value vector (``idx_v``).
        idx_q: first index of the joint in Pinocchio's configuration vector.
        pin_id: Pinocchio joint id.
        acceleration: acceleration limit [rad/s^2] or [m/s^2]; NaN when the model does not know
            it (URDF has no such field).

    """

    name: str
    type: str
    lower: float
    upper: float
    velocity: float
    index: int
    idx_q: int
    pin_id: int
    acceleration: float = math.nan


def _joint_type(jmodel: Any) -> str:
    short = jmodel.shortname()
    if jmodel.nv != 1:
        return short
    if jmodel.nq == 2:
        return "continuous"
    if "Prismatic" in short or short.startswith("JointModelP"):
        return "prismatic"
    if "Revolute" in short or short.startswith("JointModelR"):
        return "revolute"
    return short


def _rename_colliding_joints(full: pin.Model, joint_ids: list[int]) -> pin.Model:
    """Rename locked joints whose name is also a body frame's (e.g. so100's ``gripper``).

    Reduction turns a locked joint into a fixed frame of the same name, which would make the body
    frame's name ambiguous. The locked joint (never visible through the API) gets a suffix.
    """
    body_names = {f.name for f in full.frames if f.type != pin.FrameType.JOINT}
    colliding = [j for j in joint_ids if full.names[j] in body_names]
    if not colliding:
        return full
    full = full.copy()
    for jid in colliding:
        old = full.names[jid]
        for i, frame in enumerate(full.frames):
            if frame.name == old and frame.type == pin.FrameType.JOINT:
                frame.name = f"{old}__locked"
                full.frames[i] = frame
        full.names[jid] = f"{old}__locked"
    return full


_TIP_TYPES = (
    pin.FrameType.BODY,
    pin.FrameType.OP_FRAME,
    pin.FrameType.FIXED_JOINT,
    pin.FrameType.JOINT,
)
"""Frame types a tip may name in a full model, in order of preference."""


def chain_joints(full: pin.Model, tips: Sequence[str]) -> list[str]:
    """Names of the joints on the root-to-tip chains of ``tips``, in model order.

    Raises:
        FrameNotFound: if a tip is not a frame of the model.

    """
    on_chain: set[int] = set()
    for tip in tips:
        found = (
            i for t in _TIP_TYPES for i, f in enumerate(full.frames) if (f.type, f.name) == (t, tip)
        )
        fid = next(found, None)
        if fid is None:
            names = sorted({f.name for f in full.frames if f.type in _TIP_TYPES[:3]})
            raise FrameNotFound(str(tip), names, "tip frame")
        on_chain.update(j for j in full.supports[full.frames[fid].parentJoint] if j > 0)
    return [full.names[j] for j in sorted(on_chain)]


def movable_joints(
    full: pin.Model, tips: Sequence[str], lock: Sequence[str] = (), unlock: Sequence[str] = ()
) -> list[str]:
    """The joints left movable: the tips' chains, plus ``unlock``, minus ``lock`` (model order).

    Raises:
        FrameNotFound: if a tip is not a frame of the model.
        JointNotFound: if ``lock`` or ``unlock`` names a joint the model does not have.

    """
    names = [full.names[j] for j in range(1, full.njoints)]
    for name in [*lock, *unlock]:
        if name not in names:
            raise JointNotFound(name, names)
    keep = set(chain_joints(full, tips)) | set(unlock)
    return [n for n in names if n in keep and n not in set(lock)]


def reduce_model(
    full: pin.Model,
    *,
    keep: Sequence[str] | None = None,
    lock: Sequence[str] | None = None,
    acceleration: dict[str, float] | None = None,
) -> tuple[pin.Model, tuple[JointInfo, ...]]:
    """The reduced model and its movable joints, in value order.

    Args:
        full: the model built from the URDF (not modified).
        keep: joints to keep movable (every other joint is locked); exclusive with ``lock``.
        lock: joints to lock (every other joint stays movable).
        acceleration: acceleration limits by joint name [rad/s^2] or [m/s^2].

    Raises:
        JointNotFound: if ``keep`` or ``lock`` names a joint the model does not have.
        InvalidModel: if a remaining joint is not 1-DoF, its limits are inverted, or none is left.

    """
    names = [full.names[j] for j in range(1, full.njoints)]
    for name in list(keep or ()) + list(lock or ()):
        if name not in names:
            raise JointNotFound(name, names)
    if keep is not None:
        locked = [n for n in names if n not in keep]
    else:
        locked = list(lock or ())
    q_ref = pin.neutral(full)
    q_ref = np.clip(q_ref, full.lowerPositionLimit, full.upperPositionLimit)
    lock_ids = [full.getJointId(n) for n in locked]
    full = _rename_colliding_joints(full, lock_ids)
    model = pin.buildReducedModel(full, lock_ids, q_ref) if lock_ids else full.copy()
    joints = []
    for j in range(1, model.njoints):
        jm = model.joints[j]
        kind = _joint_type(jm)
        if kind not in ("revolute", "continuous", "prismatic"):
            raise InvalidModel(
                f"joint '{model.names[j]}' is of type {kind}; only revolute, continuous and "
                "prismatic joints can be solved: lock it"
            )
        lo = float(model.lowerPositionLimit[jm.idx_q])
        hi = float(model.upperPositionLimit[jm.idx_q])
        if kind == "continuous" or lo <= -_UNBOUNDED:
            lo = -math.inf
        if kind == "continuous" or hi >= _UNBOUNDED:
            hi = math.inf
        if lo > hi:
            raise InvalidModel(f"joint '{model.names[j]}' has lower limit {lo} > upper {hi}")
        vel = float(model.velocityLimit[jm.idx_v])
        acc = float((acceleration or {}).get(model.names[j], math.nan))
        joints.append(
            JointInfo(model.names[j], kind, lo, hi, vel, jm.idx_v, jm.idx_q, j, acc),
        )
    if not joints:
        raise InvalidModel("no movable joint is left after locking")
    return model, tuple(joints)
