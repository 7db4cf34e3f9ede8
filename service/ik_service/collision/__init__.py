"""Collision models (pure core): robot geometry and self pairs, scenes, distance queries."""

from ik_service.collision.checker import NO_PAIR, ClosePair, CollisionChecker, Proximity
from ik_service.collision.geometry import RobotGeometry, for_preset, from_urdf_text, geometry_for
from ik_service.collision.scene import MAX_OBSTACLES, SHAPES, Obstacle, Scene, obstacle_of

__all__ = [
    "MAX_OBSTACLES",
    "NO_PAIR",
    "SHAPES",
    "ClosePair",
    "CollisionChecker",
    "Obstacle",
    "Proximity",
    "RobotGeometry",
    "Scene",
    "for_preset",
    "from_urdf_text",
    "geometry_for",
    "obstacle_of",
]
