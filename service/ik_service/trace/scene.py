"""A model's scene drawn in Rerun: its obstacles as static shapes in a session's world frame.

Obstacles come as the wire maps of :meth:`ik_service.collision.Scene.to_wire` (``name``,
``shape``, ``size`` [m], ``pose``); see :mod:`ik_service.collision.scene` for the sizes. A
capsule's and a cylinder's axis is the pose's z; a plane is drawn as a 4 m square, 1 mm thick.
"""

from __future__ import annotations

from collections.abc import Iterable, Mapping
from typing import Any

import numpy as np
import pinocchio as pin
import rerun as rr

SCENE_COLOR = (170, 170, 190, 140)
PLANE_HALF = 2.0
"""Half the side of a drawn plane [m]."""


def _archetype(o: Mapping[str, Any]) -> Any:
    s = [float(v) for v in o["size"]]
    p = np.asarray(o["pose"]["position"], dtype=float)
    quat = [float(v) for v in o["pose"]["orientation"]]
    q = [rr.Quaternion(xyzw=quat)]
    color = [SCENE_COLOR]
    shape = o["shape"]
    if shape == "box":
        return rr.Boxes3D(half_sizes=[[v / 2 for v in s]], centers=[p], quaternions=q, colors=color)
    if shape == "sphere":
        return rr.Ellipsoids3D(half_sizes=[[s[0]] * 3], centers=[p], quaternions=q, colors=color)
    if shape == "cylinder":
        return rr.Cylinders3D(lengths=[s[1]], radii=[s[0]], centers=[p], quaternions=q,
                              colors=color)  # fmt: skip
    if shape == "capsule":  # Rerun's capsule starts at its translation and runs along +z
        R = pin.Quaternion(np.array(quat)).toRotationMatrix()
        start = p - R @ np.array([0.0, 0.0, s[1] / 2])
        return rr.Capsules3D(lengths=[s[1]], radii=[s[0]], translations=[start], quaternions=q,
                             colors=color)  # fmt: skip
    R = pin.Quaternion(np.array(quat)).toRotationMatrix()  # plane: z = 0 of its pose
    return rr.Boxes3D(half_sizes=[[PLANE_HALF, PLANE_HALF, 0.0005]],
                      centers=[p - R @ np.array([0.0, 0.0, 0.0005])], quaternions=q,
                      colors=color)  # fmt: skip


def log_scene(
    rec: rr.RecordingStream, root: str, frame: str, obstacles: Iterable[Mapping[str, Any]]
) -> int:
    """Log each obstacle statically at ``<root>/scene/<name>`` in ``frame``; how many."""
    n = 0
    for o in obstacles:
        rec.log(f"{root}/scene/{o['name']}", rr.CoordinateFrame(frame), _archetype(o), static=True)
        n += 1
    return n


__all__ = ["log_scene"]
