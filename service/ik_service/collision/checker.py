"""Distances between a robot and itself and between it and its scene, at given joint values.

A :class:`CollisionChecker` joins a :class:`~ik_service.collision.geometry.RobotGeometry` (the
robot's convex collision objects and self pairs) and a
:class:`~ik_service.collision.scene.Scene` (obstacles fixed in the world) into one Pinocchio
``GeometryModel`` whose *active pairs* are the robot's self pairs plus (moving robot geometry,
obstacle) for every obstacle. It owns its Pinocchio ``Data`` and ``GeometryData``: one checker
serves one caller at a time (like :class:`~ik_service.solver.IKSolver`).

Distances are coal's: the signed distance between two convex shapes [m] (negative when they
overlap: minus the penetration depth) and the witness points ``p_a``, ``p_b`` (world frame) with
the unit normal ``n`` from ``a`` towards ``b``.

Distance rate, for the velocity damper of the sessions (:meth:`CollisionChecker.close_pairs`):
with ``J_a(p)`` the (3, n) world-aligned translational Jacobian of the point ``p`` moving with
geometry ``a``'s joint, ``d_dot = n^T (J_b(p_b) - J_a(p_a)) dq`` [m/s].
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import NamedTuple

import coal
import numpy as np
import pinocchio as pin

from ik_service.collision.geometry import RobotGeometry
from ik_service.collision.scene import Obstacle, Scene

SCENE_PREFIX = "scene:"
"""Prefix of obstacle geometry names (``scene:<obstacle>``): pairs name what they hit."""


class Proximity(NamedTuple):
    """The closest active pair at some joint values.

    Attributes:
        distance: its signed distance [m] (``inf`` when there is no active pair).
        pair: the two geometry names (obstacles as ``scene:<name>``), or ``("", "")``.
    """

    distance: float
    pair: tuple[str, str]

    def describe(self) -> str:
        """``'a' and 'b' at 0.0123 m`` (for messages)."""
        if not math.isfinite(self.distance):
            return "no active collision pair"
        return f"'{self.pair[0]}' and '{self.pair[1]}' at {self.distance:.4g} m"


NO_PAIR = Proximity(math.inf, ("", ""))


class ClosePair(NamedTuple):
    """One pair within the activation distance, with what its distance rate needs.

    Attributes:
        distance: signed distance [m].
        gradient: (n,) ``d d / d q``: ``n^T (J_b(p_b) - J_a(p_a))`` [m/rad or m/m].
        pair: the two geometry names.
    """

    distance: float
    gradient: np.ndarray
    pair: tuple[str, str]


def obstacle_shape(o: Obstacle) -> coal.CollisionGeometry:
    """The coal shape of an obstacle (in its own frame; see :mod:`.scene` for the sizes)."""
    s = o.size
    if o.shape == "box":
        return coal.Box(s[0], s[1], s[2])
    if o.shape == "sphere":
        return coal.Sphere(s[0])
    if o.shape == "cylinder":
        return coal.Cylinder(s[0], s[1])
    if o.shape == "capsule":
        return coal.Capsule(s[0], s[1])
    return coal.Halfspace(np.array([0.0, 0.0, 1.0]), 0.0)


def obstacle_placement(o: Obstacle) -> pin.SE3:
    """The world pose of an obstacle."""
    return pin.XYZQUATToSE3([*o.position, *o.orientation])


@dataclass
class CollisionChecker:
    """Distances of one robot to itself and to one scene (not thread-safe: one per caller).

    Args:
        robot_geometry: the robot's collision geometry.
        scene: the obstacles (the empty scene: self-collision only).
    """

    robot_geometry: RobotGeometry
    scene: Scene

    def __post_init__(self) -> None:
        rg = self.robot_geometry
        robot = rg.robot
        geom = rg.geometry.copy()
        n_robot = geom.ngeoms
        for o in self.scene.obstacles:
            obj = pin.GeometryObject(
                SCENE_PREFIX + o.name, 0, 0, obstacle_placement(o), obstacle_shape(o)
            )
            gid = geom.addGeometryObject(obj)
            for i in range(n_robot):
                if rg.moving[i]:
                    geom.addCollisionPair(pin.CollisionPair(i, gid))
        self.geometry = geom
        self.gdata = pin.GeometryData(geom)
        self.model = robot.model
        self.data = robot.model.createData()
        self._names = [g.name for g in geom.geometryObjects]
        self._pairs = [(cp.first, cp.second) for cp in geom.collisionPairs]
        self._joints = [g.parentJoint for g in geom.geometryObjects]
        self._to_q = robot.to_q
        self._continuous = any(j.type == "continuous" for j in robot.joints)

    @property
    def n_pairs(self) -> int:
        """Active pairs (self and scene)."""
        return len(self._pairs)

    def _q(self, values: np.ndarray) -> np.ndarray:
        return self._to_q(values) if self._continuous else np.asarray(values, dtype=float)

    def proximity(self, values: np.ndarray) -> Proximity:
        """The closest active pair at ``values`` (joint values, model order)."""
        if not self._pairs:
            return NO_PAIR
        k = int(pin.computeDistances(self.model, self.data, self.geometry, self.gdata,
                                     self._q(values)))  # fmt: skip
        a, b = self._pairs[k]
        d = float(self.gdata.distanceResults[k].min_distance)
        return Proximity(d, (self._names[a], self._names[b]))

    def clear_of(self, values: np.ndarray, margin: float) -> bool:
        """True when every active pair is at least ``margin`` [m] apart at ``values``."""
        return self.proximity(values).distance >= margin

    def close_pairs(self, values: np.ndarray, activation: float) -> list[ClosePair]:
        """Pairs nearer than ``activation`` [m] at ``values``, with their distance gradients.

        See the module docstring for the gradient; the Jacobians are Pinocchio's
        (``computeJointJacobians``, ``LOCAL_WORLD_ALIGNED`` at the joint origin, shifted to the
        witness point: ``J_p = J_v - [p - o_j]_x J_w``).
        """
        if not self._pairs:
            return []
        q = self._q(values)
        pin.computeDistances(self.model, self.data, self.geometry, self.gdata, q)
        results = self.gdata.distanceResults
        close = [k for k, r in enumerate(results) if r.min_distance < activation]
        if not close:
            return []
        pin.computeJointJacobians(self.model, self.data, q)
        out = []
        for k in close:
            r = results[k]
            a, b = self._pairs[k]
            pa, pb = np.asarray(r.getNearestPoint1()), np.asarray(r.getNearestPoint2())
            normal = np.asarray(r.normal, dtype=float)
            grad = normal @ (self._point_jacobian(b, pb) - self._point_jacobian(a, pa))
            pair = (self._names[a], self._names[b])
            out.append(ClosePair(float(r.min_distance), grad, pair))
        return out

    def _point_jacobian(self, geometry_id: int, point: np.ndarray) -> np.ndarray:
        """(3, n) world-aligned translational Jacobian of a point moving with a geometry."""
        joint = self._joints[geometry_id]
        n = self.model.nv
        if joint == 0:
            return np.zeros((3, n))
        J = pin.getJointJacobian(self.model, self.data, joint, pin.LOCAL_WORLD_ALIGNED)
        r = point - self.data.oMi[joint].translation
        Jv, Jw = J[:3], J[3:]
        return Jv - np.cross(r, Jw.T).T  # v_p = v_o + w x r = v_o - r x w


__all__ = ["NO_PAIR", "SCENE_PREFIX", "ClosePair", "CollisionChecker", "Proximity"]
