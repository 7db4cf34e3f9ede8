"""Robot models: the example-robot-data catalogue, presets, URDF registration, reduced chains."""

from ik_service.models.catalogue import robots_dir, shipped_urdfs
from ik_service.models.chain import Chain
from ik_service.models.presets import PRESETS, Preset
from ik_service.models.reduce import JointInfo
from ik_service.models.registry import Registry, check_model_id, load_preset, model_from_urdf
from ik_service.models.robot import RobotModel

__all__ = [
    "PRESETS",
    "Chain",
    "JointInfo",
    "Preset",
    "Registry",
    "RobotModel",
    "check_model_id",
    "load_preset",
    "model_from_urdf",
    "robots_dir",
    "shipped_urdfs",
]
