"""Preset arms: which URDF, which joints form the chain, which frames are tips.

Joints not listed in ``chain`` are locked at their neutral value (clamped into limits) through a
Pinocchio reduced model.
"""

from __future__ import annotations

from dataclasses import dataclass


@dataclass(frozen=True)
class Preset:
    """A preset robot model.

    Attributes:
        urdf: path relative to example-robot-data's ``robots`` folder.
        chain: joints that the solver moves; every other joint is locked.
        tips: frames that may be targeted; the first is the default tip.
        description: one line for listings.
        acceleration: per chain joint, the manufacturer's acceleration limit [rad/s^2] (URDFs
            carry none), or None when not published.

    """

    urdf: str
    chain: tuple[str, ...]
    tips: tuple[str, ...]
    description: str
    acceleration: tuple[float, ...] | None = None


_UR = (
    "shoulder_pan_joint",
    "shoulder_lift_joint",
    "elbow_joint",
    *tuple(f"wrist_{i}_joint" for i in (1, 2, 3)),
)
_SO = ("shoulder_pan", "shoulder_lift", "elbow_flex", "wrist_flex", "wrist_roll")
_BAXTER_ARM = ("s0", "s1", "e0", "e1", "w0", "w1", "w2")

PRESETS: dict[str, Preset] = {
    "panda": Preset(
        "panda_description/urdf/panda.urdf",
        tuple(f"panda_joint{i}" for i in range(1, 8)),
        ("panda_hand_tcp", "panda_hand", "panda_link8"),
        "Franka Emika Panda, 7 DoF",
        (15.0, 7.5, 10.0, 12.5, 15.0, 20.0, 20.0),  # Franka's joint-space limits
    ),
    "ur3": Preset("ur_description/urdf/ur3_robot.urdf", _UR, ("tool0", "ee_link"), "UR3, 6 DoF"),
    "ur5": Preset("ur_description/urdf/ur5_robot.urdf", _UR, ("tool0", "ee_link"), "UR5, 6 DoF"),
    "ur10": Preset("ur_description/urdf/ur10_robot.urdf", _UR, ("tool0", "ee_link"), "UR10, 6 DoF"),
    "ur10_limited": Preset(
        "ur_description/urdf/ur10_joint_limited_robot.urdf",
        _UR,
        ("tool0", "ee_link"),
        "UR10 with joint limits of +-pi, 6 DoF",
    ),
    "xarm7": Preset(
        "xarm_description/urdf/xarm7.urdf",
        tuple(f"joint{i}" for i in range(1, 8)),
        ("link_eef", "link7"),
        "UFactory xArm 7, 7 DoF",
    ),
    "z1": Preset(
        "z1_description/urdf/z1.urdf",
        tuple(f"joint{i}" for i in range(1, 7)),
        ("gripperStator", "link06"),
        "Unitree Z1, 6 DoF (gripper locked)",
    ),
    "so100": Preset(
        "so_arm_description/urdf/so100.urdf",
        _SO,
        ("gripper", "wrist"),
        "SO-ARM100, 5 DoF (gripper locked)",
    ),
    "so101": Preset(
        "so_arm_description/urdf/so101.urdf",
        _SO,
        ("gripper_frame_link", "gripper_link"),
        "SO-101, 5 DoF (gripper locked)",
    ),
    "baxter": Preset(
        "baxter_description/urdf/baxter.urdf",
        tuple(f"left_{j}" for j in _BAXTER_ARM) + tuple(f"right_{j}" for j in _BAXTER_ARM),
        ("left_gripper", "right_gripper"),
        "Rethink Baxter, two 7-DoF arms (two tips)",
    ),
}
