"""The flat kinematic chain from the world to one tip frame, extracted from a Pinocchio model.

The compiled solver kernel and the differential-IK tick (``ik_service.numerics``) do not call
Pinocchio: they evaluate ``prod_k (M[k] @ exp(S[k] * x[k])) @ tip`` over these arrays. A
:class:`Chain` is immutable (its arrays are read-only) because a model caches one per tip and
hands the same object to every caller; a caller that passes the arrays to compiled kernels takes
its own writable :meth:`Chain.copy` once (numba compiles a separate version of a function for
read-only arrays and checks their type more slowly on every call).
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np
import pinocchio as pin

REVOLUTE, PRISMATIC = 0, 1
"""Joint kind codes of a :class:`Chain` (continuous joints are revolute without limits)."""


@dataclass(frozen=True)
class Chain:
    """The kinematic path from the world to one tip frame, as flat arrays for the fast solver.

    The tip pose is ``prod_k (M[k] @ exp(S[k] * x[k])) @ tip``, with ``x[k] = values[index[k]]``.

    Attributes:
        tip: tip frame name.
        placement: (n, 4, 4) joint placements relative to the parent joint.
        axis: (n, 3) unit joint axes in the joint frame.
        kind: (n,) :data:`REVOLUTE` or :data:`PRISMATIC`.
        index: (n,) index of each chain joint in the joint-value vector.
        tip_placement: (4, 4) tip frame relative to the last joint.
        lower, upper: (n,) limits of the chain joints (``+-inf`` when unbounded).
        wrap: (n,) True where a revolute joint's range spans a full turn, so a value may be shifted
            by 2 pi to re-enter the limits.

    """

    tip: str
    placement: np.ndarray
    axis: np.ndarray
    kind: np.ndarray
    index: np.ndarray
    tip_placement: np.ndarray
    lower: np.ndarray
    upper: np.ndarray
    wrap: np.ndarray

    def copy(self) -> Chain:
        """The same chain with writable arrays of its own (to hand to compiled kernels)."""
        return Chain(
            self.tip,
            *(
                np.array(a)
                for a in (
                    self.placement,
                    self.axis,
                    self.kind,
                    self.index,
                    self.tip_placement,
                    self.lower,
                    self.upper,
                    self.wrap,
                )
            ),
        )


def read_only(a: np.ndarray) -> np.ndarray:
    """``a``, marked read-only (returned for chaining)."""
    a.setflags(write=False)
    return a


def build_chain(
    model: pin.Model, joints: Sequence[Any], full_turn: np.ndarray, tip: str, frame_id: int
) -> Chain:
    """Extract the chain from the world to frame ``frame_id`` (named ``tip``) of ``model``.

    Args:
        model: the reduced Pinocchio model (every joint 1-DoF).
        joints: the model's :class:`~ik_service.models.reduce.JointInfo` records.
        full_turn: per joint value, True where a revolute range spans a full turn.
        tip: the frame's name.
        frame_id: the frame's Pinocchio id.

    """
    frame = model.frames[frame_id]
    path = [j for j in model.supports[frame.parentJoint] if j > 0]
    by_pin = {j.pin_id: j for j in joints}
    data = model.createData()  # its own: the motion subspaces are read at the neutral pose
    pin.forwardKinematics(model, data, pin.neutral(model))
    placement, axis, kind, index, lower, upper, wrap = [], [], [], [], [], [], []
    for jid in path:
        info = by_pin[jid]
        motion = np.asarray(data.joints[jid].S).reshape(6, -1)[:, 0]
        lin, ang = motion[:3], motion[3:]
        if info.type == "prismatic":
            kind.append(PRISMATIC)
            axis.append(lin / np.linalg.norm(lin))
        else:
            kind.append(REVOLUTE)
            axis.append(ang / np.linalg.norm(ang))
        placement.append(model.jointPlacements[jid].homogeneous)
        index.append(info.index)
        lower.append(info.lower)
        upper.append(info.upper)
        wrap.append(bool(full_turn[info.index]))
    return Chain(
        tip=tip,
        placement=read_only(np.ascontiguousarray(np.array(placement).reshape(-1, 4, 4))),
        axis=read_only(np.ascontiguousarray(np.array(axis).reshape(-1, 3))),
        kind=read_only(np.array(kind, dtype=np.int64)),
        index=read_only(np.array(index, dtype=np.int64)),
        tip_placement=read_only(np.array(frame.placement.homogeneous, order="C")),
        lower=read_only(np.array(lower, dtype=float)),
        upper=read_only(np.array(upper, dtype=float)),
        wrap=read_only(np.array(wrap, dtype=np.bool_)),
    )
