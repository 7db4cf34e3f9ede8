"""A model's scene: named obstacles (boxes, spheres, cylinders, capsules, planes) with poses.

Pure data and checks; :mod:`ik_service.collision.checker` turns obstacles into coal shapes.

Shapes and their ``size`` (all [m]):

- ``box``: ``[x, y, z]``, the full edge lengths along the obstacle frame's axes, centred;
- ``sphere``: ``[radius]``;
- ``cylinder``: ``[radius, length]``, the axis along the obstacle frame's z, centred;
- ``capsule``: ``[radius, length]``, a cylinder of that length with hemispherical ends (the
  length excludes the ends), axis along z, centred;
- ``plane``: ``[]``, the plane ``z = 0`` of the obstacle frame; the half-space ``z < 0`` below it
  is solid (a floor or a table top of unbounded extent).

A pose is ``position`` [m] and ``orientation`` ``[qx, qy, qz, qw]`` in the world frame.
Every number is checked finite and bounded (:data:`MAX_SIZE`, :data:`MAX_POSITION`) and a scene
holds at most :data:`MAX_OBSTACLES` obstacles, so no obstacle can overflow the distance math.
"""

from __future__ import annotations

import math
import re
from collections.abc import Iterable, Mapping
from dataclasses import dataclass
from typing import Any

from ik_service.errors import InvalidOptions, InvalidTarget, TooLarge
from ik_service.solver.types import parse_pose

SHAPES: dict[str, int] = {"box": 3, "sphere": 1, "cylinder": 2, "capsule": 2, "plane": 0}
"""Shape name -> number of ``size`` values."""

MAX_OBSTACLES = 64
"""Most obstacles in one model's scene."""
MIN_SIZE = 1e-4
"""Smallest size value [m]."""
MAX_SIZE = 100.0
"""Largest size value [m]."""
MAX_POSITION = 1000.0
"""Largest coordinate of an obstacle's position [m]."""
NAME = re.compile(r"^[A-Za-z0-9_.-]{1,64}$")
"""Valid obstacle names."""


@dataclass(frozen=True)
class Obstacle:
    """One obstacle of a scene.

    Attributes:
        name: unique within its scene (``[A-Za-z0-9_.-]{1,64}``).
        shape: one of :data:`SHAPES`.
        size: the shape's dimensions [m] (see the module docstring).
        position: ``(x, y, z)`` [m], world frame.
        orientation: unit quaternion ``(qx, qy, qz, qw)``, world frame.
    """

    name: str
    shape: str
    size: tuple[float, ...]
    position: tuple[float, float, float]
    orientation: tuple[float, float, float, float] = (0.0, 0.0, 0.0, 1.0)

    def to_wire(self) -> dict[str, Any]:
        """The obstacle as its wire map (``scene_request.json``'s ``obstacle``)."""
        return {
            "name": self.name,
            "shape": self.shape,
            "size": list(self.size),
            "pose": {"position": list(self.position), "orientation": list(self.orientation)},
        }


def obstacle_of(data: Mapping[str, Any], what: str = "obstacle") -> Obstacle:
    """Check an obstacle map (``name``, ``shape``, ``size``, ``pose``) and build the obstacle.

    Raises:
        InvalidOptions: naming the field that is wrong and what is valid.
    """
    if not isinstance(data, Mapping):
        raise InvalidOptions(f"{what} must be a map with name, shape, size and pose")
    name = data.get("name")
    if not isinstance(name, str) or not NAME.match(name):
        raise InvalidOptions(f"{what}: name {name!r} must match {NAME.pattern}")
    where = f"{what} '{name}'"
    shape = data.get("shape")
    if shape not in SHAPES:
        raise InvalidOptions(f"{where}: shape {shape!r} must be one of {list(SHAPES)}")
    raw = data.get("size", [])
    if isinstance(raw, str | bytes) or not isinstance(raw, Iterable):
        raise InvalidOptions(f"{where}: size must be a list of {SHAPES[shape]} numbers [m]")
    try:
        size = tuple(float(v) for v in raw)
    except (TypeError, ValueError):
        raise InvalidOptions(f"{where}: size must be a list of numbers [m]") from None
    if len(size) != SHAPES[shape]:
        raise InvalidOptions(
            f"{where}: a {shape} takes {SHAPES[shape]} size values ({_SIZE_HELP[shape]}), "
            f"got {len(size)}"
        )
    for v in size:
        if not (math.isfinite(v) and MIN_SIZE <= v <= MAX_SIZE):
            raise InvalidOptions(
                f"{where}: size value {v!r} must be finite and within [{MIN_SIZE:g}, "
                f"{MAX_SIZE:g}] m"
            )
    pose = data.get("pose") or {}
    if not isinstance(pose, Mapping):
        raise InvalidOptions(f"{where}: pose must be a map with position and orientation")
    try:
        _, p = parse_pose(
            pose.get("position", (0.0, 0.0, 0.0)), pose.get("orientation", (0, 0, 0, 1)), where
        )
    except InvalidTarget as exc:
        raise InvalidOptions(exc.message) from None
    if not all(abs(float(c)) <= MAX_POSITION for c in p):
        raise InvalidOptions(
            f"{where}: position {p.tolist()} must be within +-{MAX_POSITION:g} m per axis"
        )
    quat = [float(v) for v in pose.get("orientation", (0, 0, 0, 1))]
    norm = math.sqrt(sum(v * v for v in quat))
    x, y, z, w = (v / norm for v in quat)
    px, py, pz = (float(c) for c in p)
    return Obstacle(name, str(shape), size, (px, py, pz), (x, y, z, w))


_SIZE_HELP = {
    "box": "[x, y, z] edge lengths",
    "sphere": "[radius]",
    "cylinder": "[radius, length]",
    "capsule": "[radius, length]",
    "plane": "none: the plane is z = 0 of its pose",
}


@dataclass(frozen=True)
class Scene:
    """The obstacles of one model, immutable; edits return a new scene with a new version.

    Attributes:
        obstacles: by name, in insertion order.
        version: raised by one on every change (0: the empty scene never edited).
    """

    obstacles: tuple[Obstacle, ...] = ()
    version: int = 0

    def names(self) -> list[str]:
        """Obstacle names, in insertion order."""
        return [o.name for o in self.obstacles]

    def add(self, obstacles: Iterable[Obstacle], max_obstacles: int = MAX_OBSTACLES) -> Scene:
        """This scene with ``obstacles`` added (an obstacle of an existing name replaces it).

        Raises:
            InvalidOptions: two of the new obstacles share a name.
            TooLarge: the scene would hold more than ``max_obstacles``.
        """
        new = list(obstacles)
        names = [o.name for o in new]
        if len(set(names)) != len(names):
            dup = sorted({n for n in names if names.count(n) > 1})
            raise InvalidOptions(f"obstacle names must be unique; repeated: {dup}")
        kept = [o for o in self.obstacles if o.name not in set(names)]
        if len(kept) + len(new) > max_obstacles:
            raise TooLarge("scene (obstacles)", len(kept) + len(new), max_obstacles)
        return Scene((*kept, *new), self.version + 1)

    def remove(self, names: Iterable[str]) -> Scene:
        """This scene without the named obstacles.

        Raises:
            InvalidOptions: a name that is not in the scene (the message lists the names).
        """
        gone = list(names)
        missing = [n for n in gone if n not in self.names()]
        if missing:
            raise InvalidOptions(f"no obstacles named {missing}; the scene holds {self.names()}")
        return Scene(tuple(o for o in self.obstacles if o.name not in set(gone)), self.version + 1)

    def clear(self) -> Scene:
        """The empty scene (a new version)."""
        return Scene((), self.version + 1)

    def to_wire(self) -> list[dict[str, Any]]:
        """The obstacles as wire maps."""
        return [o.to_wire() for o in self.obstacles]

    @classmethod
    def from_wire(cls, items: Iterable[Mapping[str, Any]], version: int = 0) -> Scene:
        """A scene of checked obstacle maps (see :func:`obstacle_of`).

        Raises:
            InvalidOptions, TooLarge: see :func:`obstacle_of` and :meth:`add`.
        """
        obstacles = [obstacle_of(item, f"obstacles[{i}]") for i, item in enumerate(items)]
        return cls().add(obstacles).with_version(version)

    def with_version(self, version: int) -> Scene:
        """The same obstacles under another version number."""
        return Scene(self.obstacles, version)


__all__ = ["MAX_OBSTACLES", "SHAPES", "Obstacle", "Scene", "obstacle_of"]
