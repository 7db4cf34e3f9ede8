"""A robot's collision geometry and its self-collision pairs, on the reduced model.

Built once per model (file reading only here: the URDF, its collision meshes and the SRDF):

1. the URDF's ``<collision>`` elements on the *full* Pinocchio model
   (``pinocchio.buildGeomFromUrdf``);
2. every pair of geometries, minus the SRDF's ``disable_collisions`` pairs
   (``pinocchio.removeCollisionPairs``) where the model has an SRDF, else minus the pairs of
   adjacent links (one geometry's joint is the other's parent joint, or both hang on one joint);
3. the reduction that :mod:`ik_service.models.reduce` applies (the same locked joints at the same
   reference values, ``pinocchio.buildReducedModel`` with the geometry), so geometry joint ids
   are the :class:`~ik_service.models.RobotModel`'s;
4. pairs whose two geometries hang on one joint of the reduced model are dropped (their distance
   never changes: a locked gripper's fingers, two parts of one link);
5. meshes are replaced by their convex hulls (``coal`` ``buildConvexRepresentation``): a hull
   contains its mesh, so a distance to a hull is never larger than the distance to the mesh (a
   margin kept on hulls is kept on the meshes), and a hull query costs a GJK run instead of a
   bounding-volume traversal.

Models registered from URDF text never have their meshes read (see :mod:`ik_service.models.urdf`):
their ``box``, ``cylinder`` and ``sphere`` collision elements are used and ``mesh`` elements are
skipped (:attr:`RobotGeometry.skipped` counts them).
"""

from __future__ import annotations

import xml.etree.ElementTree as ET
from collections.abc import Iterable
from dataclasses import dataclass
from pathlib import Path

import coal
import numpy as np
import pinocchio as pin

from ik_service.errors import InvalidModel
from ik_service.models.catalogue import robots_dir, urdf_path
from ik_service.models.presets import PRESETS
from ik_service.models.reduce import _rename_colliding_joints
from ik_service.models.robot import RobotModel

PRESET_SRDF: dict[str, str] = {
    "panda": "panda_description/srdf/panda.srdf",
    "ur5": "ur_description/srdf/ur5.srdf",
    "xarm7": "xarm_description/srdf/xarm7.srdf",
    "z1": "z1_description/srdf/z1.srdf",
    "baxter": "baxter_description/srdf/baxter_manipulation.srdf",
}
"""The SRDF (relative to example-robot-data's ``robots`` folder) of the presets that have one."""


@dataclass(frozen=True, eq=False)
class RobotGeometry:
    """A robot's collision geometry on its reduced model (shared, never written after build).

    Attributes:
        robot: the model it belongs to.
        geometry: the collision objects (convex) with the active self-collision pairs.
        moving: per geometry, True when it hangs on a movable joint (scene pairs are made for
            these only: a geometry fixed to the world, such as a base on its table, keeps its
            distance to every obstacle).
        pairs_source: where the disabled pairs came from (``srdf:<path>`` or ``adjacent links``).
        skipped: mesh collision elements skipped (registered models only).
    """

    robot: RobotModel
    geometry: pin.GeometryModel
    moving: tuple[bool, ...]
    pairs_source: str
    skipped: int = 0

    @property
    def names(self) -> list[str]:
        """Geometry names, in geometry id order."""
        return [g.name for g in self.geometry.geometryObjects]

    @property
    def n_pairs(self) -> int:
        """Active self-collision pairs."""
        return len(self.geometry.collisionPairs)


def for_preset(robot: RobotModel, name: str | None = None) -> RobotGeometry:
    """The collision geometry of a preset model (meshes from example-robot-data).

    Raises:
        InvalidModel: not a preset, or its URDF's geometry cannot be built.
    """
    name = robot.id if name is None else name
    preset = PRESETS.get(name)
    if preset is None:
        raise InvalidModel(f"'{name}' is not a preset; available: {sorted(PRESETS)}")
    path = urdf_path(preset.urdf)
    full = pin.buildModelFromUrdf(str(path))
    share = str(robots_dir().parent.parent)  # package://example-robot-data/robots/...
    try:
        geom = pin.buildGeomFromUrdf(
            full, str(path), pin.GeometryType.COLLISION, package_dirs=[share]
        )
    except Exception as exc:  # Pinocchio raises plain RuntimeError from C++
        raise InvalidModel(f"collision geometry of '{name}' cannot be built: {exc}") from exc
    srdf = PRESET_SRDF.get(name)
    srdf_path = None if srdf is None else robots_dir() / srdf
    return _finish(robot, full, geom, srdf_path)


def from_urdf_text(robot: RobotModel, urdf: str) -> RobotGeometry:
    """The collision geometry of a model registered from URDF text (primitives only).

    ``mesh`` collision elements and every ``visual`` element are dropped before Pinocchio reads
    the text, so no file is opened; adjacent links are the disabled pairs.

    Raises:
        InvalidModel: the text's geometry cannot be built.
    """
    text, skipped = primitive_collisions(urdf)
    try:
        full = pin.buildModelFromXML(text)
        geom = pin.buildGeomFromUrdfString(full, text, pin.GeometryType.COLLISION)
    except Exception as exc:
        raise InvalidModel(f"collision geometry of '{robot.id}' cannot be built: {exc}") from exc
    out = _finish(robot, full, geom, None)
    return RobotGeometry(out.robot, out.geometry, out.moving, out.pairs_source, skipped)


def primitive_collisions(urdf: str) -> tuple[str, int]:
    """URDF text without ``visual`` elements and without ``mesh`` collisions; and how many.

    The text was checked when its model was registered (no DOCTYPE, no entities).
    """
    root = ET.fromstring(urdf)
    skipped = 0
    for link in root.iter("link"):
        for visual in link.findall("visual"):
            link.remove(visual)
        for col in link.findall("collision"):
            geometry = col.find("geometry")
            if geometry is None or geometry.find("mesh") is not None or len(geometry) == 0:
                link.remove(col)
                skipped += 1
    return ET.tostring(root, encoding="unicode"), skipped


def _finish(
    robot: RobotModel, full: pin.Model, geom: pin.GeometryModel, srdf: Path | None
) -> RobotGeometry:
    """Pairs, reduction, rigid pairs dropped, hulls (steps 2-5 of the module docstring)."""
    geom.addAllCollisionPairs()
    if srdf is not None and srdf.is_file():
        pin.removeCollisionPairs(full, geom, str(srdf))
        source = f"srdf:{srdf.name}"
    else:
        _remove_adjacent(full, geom)
        source = "adjacent links"
    movable = set(robot.joint_names)
    lock_ids = [j for j in range(1, full.njoints) if full.names[j] not in movable]
    q_ref = np.clip(pin.neutral(full), full.lowerPositionLimit, full.upperPositionLimit)
    full = _rename_colliding_joints(full, lock_ids)  # as reduce_model does
    if lock_ids:
        reduced, rgeom = pin.buildReducedModel(full, geom, lock_ids, q_ref)
    else:
        reduced, rgeom = full, geom
    if list(reduced.names) != list(robot.model.names):
        raise InvalidModel(f"collision geometry of '{robot.id}' does not match its joints")
    objs = rgeom.geometryObjects
    rigid = [
        pin.CollisionPair(cp.first, cp.second)
        for cp in rgeom.collisionPairs
        if objs[cp.first].parentJoint == objs[cp.second].parentJoint
    ]
    for cp in rigid:
        rgeom.removeCollisionPair(cp)
    for g in rgeom.geometryObjects:
        _convexify(g)
    moving = tuple(g.parentJoint != 0 for g in rgeom.geometryObjects)
    return RobotGeometry(robot, rgeom, moving, source)


def _remove_adjacent(full: pin.Model, geom: pin.GeometryModel) -> None:
    """Drop the pairs of geometries on one joint, or on a joint and its parent joint."""
    parents = full.parents
    objs = geom.geometryObjects
    drop = []
    for cp in geom.collisionPairs:  # copies: the items refer into the vector being edited
        a, b = objs[cp.first].parentJoint, objs[cp.second].parentJoint
        if a == b or parents[a] == b or parents[b] == a:
            drop.append(pin.CollisionPair(cp.first, cp.second))
    for cp in drop:
        geom.removeCollisionPair(cp)


def _convexify(obj: pin.GeometryObject) -> None:
    """Replace a mesh by its convex hull (primitives are kept)."""
    shape = obj.geometry
    if isinstance(shape, coal.BVHModelBase):
        shape.buildConvexHull(True, "Qt")  # qhull: the hull's vertices and triangles
        obj.geometry = shape.convex


def geometry_for(robot: RobotModel, urdf: str | None = None) -> RobotGeometry:
    """A preset's geometry (``urdf`` None) or a registered model's (from its URDF text)."""
    return for_preset(robot) if urdf is None else from_urdf_text(robot, urdf)


def pair_names(geometry: pin.GeometryModel, pairs: Iterable[int]) -> list[tuple[str, str]]:
    """The geometry names of collision pairs by index."""
    objs = geometry.geometryObjects
    out = []
    for k in pairs:
        cp = geometry.collisionPairs[k]
        out.append((objs[cp.first].name, objs[cp.second].name))
    return out


__all__ = [
    "PRESET_SRDF",
    "RobotGeometry",
    "for_preset",
    "from_urdf_text",
    "geometry_for",
    "pair_names",
    "primitive_collisions",
]
