"""The robot in 3D: its URDF loaded by the SDK and moved by joint transforms, or a skeleton.

With a URDF file, the SDK's URDF loader (``rerun.urdf.UrdfTree``) logs the geometry (meshes
where the package has them) and the URDF's fixed transforms between named frames
``<frame_prefix><link>``; every update then sends the transforms of the moving joints, computed
by the SDK's URDF joint model, on one entity ``<root>/joint_tf`` (one row per joint per time
point). Joints of the URDF that the model does not move (a reduced chain: gripper fingers, ...)
are logged once, static, at their neutral value. A model built from URDF text is drawn from that
text (:func:`urdf_file_of`); without a URDF a skeleton through the joint origins, computed with
Pinocchio's forward kinematics, is drawn instead.

Entities under ``<root>`` (``sessions/<sid>`` or ``solves/<model>``)::

    robot/<robot name>/visual_geometries/...   the URDF's meshes and shapes (static)
    tf_static                                  the URDF's fixed transforms (static)
    locked_tf/<joint>                          a joint the model does not move (static)
    joint_tf                                   Transform3D rows of the moving joints
    robot/skeleton                             LineStrips3D, for a model without a URDF
"""

from __future__ import annotations

import hashlib
import logging
import os
import tempfile
from pathlib import Path

import numpy as np
import pinocchio as pin
import rerun as rr
import rerun.urdf as rru

from ik_service.errors import IKError
from ik_service.models.catalogue import urdf_path
from ik_service.models.robot import RobotModel
from ik_service.trace.batches import Index, send_joint_transforms, send_strips

log = logging.getLogger(__name__)

_PRESET_SOURCE = "example-robot-data:"


def urdf_file_of(robot: RobotModel) -> Path | None:
    """Return the URDF file to draw a model from, or None (a skeleton is drawn).

    A preset's file ships with example-robot-data. A model built from URDF text (registered, or
    from a file at start) with a ``<visual>`` is written once to a file named by the text's hash
    in the temporary folder; its mesh names were made absolute when its file was read
    (``ik_contract.robotfile``), and ``package://`` names left are resolved by the SDK through
    ``ROS_PACKAGE_PATH``.
    """
    if robot.source.startswith(_PRESET_SOURCE):
        try:
            return urdf_path(robot.source[len(_PRESET_SOURCE) :])
        except IKError:
            return None
    if "<visual" not in robot.urdf:  # nothing to draw: the skeleton shows more
        return None
    digest = hashlib.sha256(robot.urdf.encode("utf-8")).hexdigest()[:32]
    path = Path(tempfile.gettempdir()) / "ik-trace-urdf" / f"{digest}.urdf"
    try:
        if not path.is_file():
            path.parent.mkdir(parents=True, exist_ok=True)
            partial = path.with_suffix(f".{os.getpid()}.tmp")
            partial.write_text(robot.urdf, encoding="utf-8")
            partial.replace(path)
    except OSError as exc:
        log.warning("tracing: cannot write the URDF of %s (%s); drawing a skeleton", robot.id, exc)
        return None
    return path


def robot_reach(robot: RobotModel) -> float:
    """Upper bound of the arm's reach [m]: the summed lengths of the joint placements to the tip."""
    model = robot.model
    frame = model.frames[robot.frame_id(robot.default_tip)]
    total = float(np.linalg.norm(frame.placement.translation))
    j = frame.parentJoint
    while j > 0:
        total += float(np.linalg.norm(model.jointPlacements[j].translation))
        j = model.parents[j]
    return total


class NoRobot:
    """Stand-in when the model is unknown to the tracer: poses are drawn, no robot.

    Args:
        root_frame: the named frame the poses are expressed in.

    """

    def __init__(self, root_frame: str) -> None:
        self.root_frame = root_frame
        self.hidden: list[str] = []

    def send(self, q: np.ndarray, index: Index) -> None:
        """Draw nothing."""


class RobotView:
    """The robot of one session (or of one model's solves) in 3D (see the module docstring).

    Args:
        rec: the recording.
        root: entity path of the robot's subtree (``sessions/<sid>`` or ``solves/<model>``).
        frame_prefix: prefix of the robot's named frames, unique per recording.
        robot: the model (joint names in value order, Pinocchio model).
        urdf: the URDF file, or None (a skeleton is drawn).

    Attributes:
        root_frame: the named frame of the URDF's root link (``<frame_prefix>world`` for a
            skeleton): the frame target and tip poses are expressed in.
        joint_names: the moving joints driven by :meth:`send`, a subset of the model's joints.
        hidden: entity paths to leave out of 3D views.

    """

    def __init__(
        self,
        rec: rr.RecordingStream,
        root: str,
        frame_prefix: str,
        robot: RobotModel,
        urdf: Path | None,
    ) -> None:
        self._rec = rec
        self._root = root
        self._robot = robot
        self.hidden: list[str] = []
        self.joint_names: list[str] = []
        self._columns = np.zeros(0, dtype=np.int64)
        self._tree: rru.UrdfTree | None = None
        self._data: pin.Data | None = None
        if urdf is not None:
            try:
                self._tree = rru.UrdfTree.from_file_path(urdf, frame_prefix=frame_prefix)
            except Exception as exc:  # the loader raises plain Exceptions from Rust
                log.warning("tracing: cannot load URDF %s (%s); drawing a skeleton", urdf, exc)
        if self._tree is None:
            self._data = robot.model.createData()
            self.root_frame = f"{frame_prefix}world"
            rec.log(f"{root}/robot/skeleton", rr.CoordinateFrame(self.root_frame), static=True)
            return
        tree = self._tree
        self._log_geometry(tree)
        self.root_frame = f"{frame_prefix}{tree.root_link().name}"
        column = {name: i for i, name in enumerate(robot.joint_names)}
        for joint in tree.joints():
            if joint.joint_type == "fixed":
                continue
            if joint.name in column:
                self.joint_names.append(joint.name)
                continue
            # A joint off the model's chain: the reduced model holds it at its neutral value.
            lo, hi = joint.limit_lower, joint.limit_upper
            value = float(np.clip(0.0, lo, hi)) if lo <= hi else 0.0
            rec.log(
                f"{root}/locked_tf/{joint.name}",
                joint.compute_transform(value, clamp=False),
                static=True,
            )
        self._columns = np.array([column[n] for n in self.joint_names], dtype=np.int64)

    def _log_geometry(self, tree: rru.UrdfTree) -> None:
        """Log the loader's static chunks (visual geometry, fixed transforms) under the root.

        The loader's ``entity_path_prefix`` is taken as ONE path part (its slashes are escaped),
        so its chunks are re-rooted here instead: ``/<robot>/...`` goes to ``/<root>/robot/...``
        and ``/tf_static`` to ``/<root>/tf_static``. Collision geometry is left out (it would
        double the file size and is hidden in the viewer anyway).
        """
        root = self._root
        chunks = []
        for chunk in tree.stream().to_chunks():
            path = chunk.entity_path
            if "/collision_geometries" in path:
                continue
            new = f"/{root}/tf_static" if path == "/tf_static" else f"/{root}/robot{path}"
            chunks.append(chunk.with_entity_path(new))
        self._rec.send_chunks(chunks)

    def send(self, q: np.ndarray, index: Index) -> None:
        """Move the robot to the joint values ``q`` (N, n) [rad | m] at the N time points."""
        if self._tree is not None:
            send_joint_transforms(
                self._rec,
                f"{self._root}/joint_tf",
                index,
                self._tree,
                self.joint_names,
                q[:, self._columns],
            )
            return
        strips = [self.skeleton(row) for row in q]
        send_strips(self._rec, f"{self._root}/robot/skeleton", index, strips)

    def skeleton(self, values: np.ndarray) -> np.ndarray:
        """Points (k, 3) [m] of the skeleton at joint values: base, every joint origin, the tip."""
        robot = self._robot
        data = self._data if self._data is not None else robot.model.createData()
        pin.forwardKinematics(robot.model, data, robot.to_q(values))
        pts = [np.zeros(3)] + [
            np.asarray(data.oMi[j].translation) for j in range(1, robot.model.njoints)
        ]
        tip = pin.updateFramePlacement(robot.model, data, robot.frame_id(robot.default_tip))
        pts.append(np.asarray(tip.translation))
        return np.asarray(pts)
