"""The thin adapter over rerun-sdk 0.41: the ONLY module of the service that imports rerun.

Everything that depends on Rerun's API (sinks, archetypes, the URDF loader, columns, blueprints)
is here, so a change of the SDK (its API changed a lot between 0.2x and 0.4x) touches one file.
It is called from the tracer's logger thread only; a :class:`Recording` is not shared between
threads.

Entity layout of a recording (``<sid>`` a session id, ``<model>`` a model id)::

    /sessions/<sid>/robot/...          the URDF (visual + collision geometry), or a skeleton
    /sessions/<sid>/tf_static          the URDF's fixed transforms (named frames ``<sid>/<link>``)
    /sessions/<sid>/joint_tf/<joint>   one Transform3D per tick per moving joint
    /sessions/<sid>/target, achieved   axes of the target pose and of the tip pose
    /sessions/<sid>/error/position     [m]    /error/rotation [rad]
    /sessions/<sid>/timing/lateness    [s]    /timing/target_age [s]
    /sessions/<sid>/cond               condition number of the Jacobian
    /sessions/<sid>/joints/q, /dq      reference joints [rad|m], velocities [rad/s|m/s]
    /sessions/<sid>/state              a text line at every state change
    /solves/<model>/convergence/...    per iteration: position_error, rotation_error, damping,
                                       attempt
    /solves/<model>/result/...         per request: solve_time_ms, iterations, restarts, residuals,
                                       status (0 solved, 1 no_solution, 2 timed_out), log
    /solves/<model>/robot, target, achieved   the robot at the solution, target and tip axes

Timelines: sessions use ``tick`` (sequence), ``session_time`` (duration [s]) and ``time`` (the
tick's wall-clock stamp); solves use ``request`` (sequence), and per iteration ``iteration``
(index within the request) and ``solver_iteration`` (running count over all requests, so the
convergence traces of successive requests plot side by side).
"""

from __future__ import annotations

import logging
import math
import os
import socket
import subprocess
import time
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import pinocchio as pin
import pyarrow as pa
import rerun as rr
import rerun.blueprint as rrb
import rerun.urdf as rru

from ik_service.models.robot import RobotModel
from ik_service.trace.columns import SessionColumns

log = logging.getLogger(__name__)

AXIS_LENGTH = 0.12
"""Length of the target and tip axes [m]."""

STATUS_CODE = {"solved": 0, "no_solution": 1, "timed_out": 2}
"""Scalar code of a solve status in ``/solves/<model>/result/status``."""

_TARGET_COLOR = (255, 80, 80)


def yield_gil() -> None:
    """Let a waiting thread (a tick) take the interpreter now rather than at the switch interval.

    The logger thread calls this between the steps of a flush, so a tick that wakes up while a
    flush runs waits for one step (a fraction of a millisecond), not for the whole flush.
    """
    time.sleep(0)


def ensure_package_path(share_dir: Path) -> None:
    """Let the URDF loader resolve ``package://`` mesh URIs under ``share_dir``.

    example-robot-data's URDFs name meshes ``package://example-robot-data/robots/...``; Rerun's
    loader resolves packages through ``ROS_PACKAGE_PATH``. Call before the logger thread starts.
    """
    current = os.environ.get("ROS_PACKAGE_PATH", "")
    parts = [p for p in current.split(os.pathsep) if p]
    if str(share_dir) not in parts:
        os.environ["ROS_PACKAGE_PATH"] = os.pathsep.join([str(share_dir), *parts])


def _start_web_viewer(
    grpc_port: int, web_port: int, timeout_s: float = 20.0
) -> subprocess.Popen[bytes]:
    """Start the rerun CLI as a gRPC proxy plus web viewer on 127.0.0.1; wait until it listens.

    Raises:
        RuntimeError: if the CLI is missing, exits, or does not listen within ``timeout_s``.
    """
    import rerun_cli

    exe = Path(rerun_cli.__file__).with_name("rerun")
    if not exe.is_file():
        raise RuntimeError(f"the rerun CLI is not installed at {exe} (it ships with rerun-sdk)")
    for port in (grpc_port, web_port):
        with socket.socket() as probe:
            try:
                probe.bind(("127.0.0.1", port))
            except OSError as exc:
                raise RuntimeError(
                    f"cannot serve the web viewer: port {port} on 127.0.0.1 is not free ({exc}); "
                    "choose free ports with --rerun-grpc-port and --rerun-web-port"
                ) from exc
    cmd = [str(exe), "--serve-web", "--bind", "127.0.0.1", "--port", str(grpc_port),
           "--web-viewer-port", str(web_port), "--hide-welcome-screen"]  # fmt: skip
    proc = subprocess.Popen(cmd, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        if proc.poll() is not None:
            raise RuntimeError(
                f"the rerun web viewer exited with code {proc.returncode}; are ports "
                f"{grpc_port} and {web_port} free?"
            )
        try:
            with socket.create_connection(("127.0.0.1", grpc_port), timeout=0.2):
                return proc
        except OSError:
            time.sleep(0.05)
    proc.kill()
    proc.wait(timeout=5.0)
    raise RuntimeError(
        f"the rerun web viewer did not listen on 127.0.0.1:{grpc_port} in {timeout_s} s"
    )


class Recording:
    """One Rerun recording stream with its sinks.

    Args:
        application_id: Rerun application id.
        recording_id: id of the recording (also the run or session name).
        file: write the recording to this ``.rrd`` file.
        connect_url: stream to a viewer at this URL.
        serve_ports: ``(grpc_port, web_port)``: start a gRPC proxy and the web viewer on
            127.0.0.1 (the rerun CLI, stopped by :meth:`close`) and stream to it.

    """

    def __init__(
        self,
        application_id: str,
        recording_id: str,
        *,
        file: Path | None = None,
        connect_url: str | None = None,
        serve_ports: tuple[int, int] | None = None,
    ) -> None:
        self.rec = rr.RecordingStream(application_id, recording_id=recording_id)
        self.file = file
        self.serve_uri: str | None = None
        self.web_url: str | None = None
        sinks: list[Any] = []
        if file is not None:
            file.parent.mkdir(parents=True, exist_ok=True)
            sinks.append(rr.FileSink(file))
        if connect_url is not None:
            sinks.append(rr.GrpcSink(connect_url))
        self._viewer: subprocess.Popen[bytes] | None = None
        if serve_ports is not None:
            # The SDK's own web-viewer server binds every interface; the rerun CLI shipped with
            # the SDK binds where it is told: a gRPC proxy and the web viewer on 127.0.0.1.
            grpc_port, web_port = serve_ports
            self._viewer = _start_web_viewer(grpc_port, web_port)
            self.serve_uri = f"rerun+http://127.0.0.1:{grpc_port}/proxy"
            self.web_url = f"http://127.0.0.1:{web_port}/?url={self.serve_uri}"
            sinks.append(rr.GrpcSink(self.serve_uri))
        self.rec.set_sinks(*sinks)
        self.rec.send_recording_name(recording_id)

    def send_blueprint(self, blueprint: rrb.Blueprint) -> None:
        """Make ``blueprint`` the active and default layout."""
        self.rec.send_blueprint(blueprint, make_active=True, make_default=True)

    def close(self, timeout_s: float = 10.0) -> None:
        """Flush everything to the sinks and disconnect (the file gets its footer)."""
        try:
            self.rec.flush(timeout_sec=timeout_s)
        finally:
            self.rec.disconnect()
            if self._viewer is not None:
                self._viewer.terminate()
                try:
                    self._viewer.wait(timeout=5.0)
                except subprocess.TimeoutExpired:
                    self._viewer.kill()
                    self._viewer.wait(timeout=5.0)
                self._viewer = None


# -- robots ----------------------------------------------------------------------------------------


def _eye_for(reach: float) -> tuple[np.ndarray, np.ndarray]:
    """A camera (look target, eye position) that frames an arm of this reach [m] at the origin."""
    reach = max(reach, 0.2)
    look = np.array([0.2 * reach, 0.0, 0.3 * reach])
    return look, look + 1.3 * reach * np.array([0.75, -0.55, 0.37])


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


def _eye_controls(look: np.ndarray | None, eye: np.ndarray | None) -> rrb.EyeControls3D | None:
    if look is None or eye is None:
        return None
    return rrb.EyeControls3D(position=eye.tolist(), look_target=look.tolist())


class NoRobot:
    """Stand-in when the model is unknown to the tracer: poses are drawn, no robot."""

    def __init__(self, root_frame: str) -> None:
        self.root_frame = root_frame
        self.hidden: list[str] = []

    def send(self, q: np.ndarray, indexes: Sequence[Any]) -> None:
        """Draw nothing."""


class _Index:
    """A prebuilt index (time) column: what ``send_columns`` needs from a ``TimeColumn``."""

    def __init__(self, timeline: str, times: pa.Array) -> None:
        self.timeline = timeline
        self.times = times

    def timeline_name(self) -> str:
        return self.timeline

    def as_arrow_array(self) -> pa.Array:
        return self.times


def _repeat(index: Any, n: int) -> _Index:
    """Repeat every value of an index column ``n`` times (for n rows per time point)."""
    times = index.as_arrow_array()
    take = np.repeat(np.arange(len(times)), n)
    return _Index(index.timeline_name(), times.take(pa.array(take)))


def _subset(index: Any, rows: np.ndarray) -> _Index:
    times = index.as_arrow_array()
    return _Index(index.timeline_name(), times.take(pa.array(rows)))


def _descriptors(columns: Any) -> dict[str, tuple[Any, pa.DataType]]:
    """Component name -> (descriptor, arrow type) of an archetype's sample columns."""
    out = {}
    for col in columns:
        desc = col.component_descriptor()
        out[desc.component] = (desc, col.as_arrow_array().type)
    return out


_SCALAR = _descriptors(rr.Scalars.columns(scalars=[0.0]))["Scalars:scalars"]
_POSE = _descriptors(
    rr.Transform3D.columns(
        translation=np.zeros((1, 3)),
        quaternion=[[0.0, 0.0, 0.0, 1.0]],
        parent_frame=["a"],
        child_frame=["b"],
    )
)


_FIELDS: dict[tuple[str, str], pa.Field] = {}
"""Arrow fields by (entity, component): their metadata is the same at every flush."""


_STRIPS = _descriptors(rr.LineStrips3D.columns(strips=[np.zeros((2, 3))]))["LineStrips3D:strips"]

TRAIL_S = 4.0
"""Length of the target and tip trails drawn in 3D [s] (one figure eight of the demo)."""


class RowBatch:
    """Many entities' columns over ONE set of index columns, sent in one ``send_record_batch``.

    One ``send_columns`` call per entity costs about 0.1-0.2 ms of interpreter time (descriptor
    and array conversions), most of a flush; building the Arrow arrays directly from numpy and
    sending every per-tick entity at once divides that cost by the number of entities. The
    descriptors and Arrow types are taken from the SDK's own ``columns()`` output, so the data is
    exactly what ``send_columns`` would have produced. A row where an entity has no value (no
    target yet) is a null entry: nothing is logged for that entity at that row.

    Args:
        index: name -> Arrow array of each index column (``int64`` sequence, ``duration[ns]``,
            ``timestamp[ns]``), all of length N.

    """

    def __init__(self, index: dict[str, pa.Array]) -> None:
        self._fields = [pa.field(name, arr.type) for name, arr in index.items()]
        self._arrays = list(index.values())
        self._index = list(index)
        self.n = len(self._arrays[0])

    def add(
        self,
        entity: str,
        spec: tuple[Any, pa.DataType],
        values: pa.Array,
        offsets: np.ndarray,
        mask: np.ndarray | None = None,
    ) -> None:
        """Add one component column: row ``i`` holds ``values[offsets[i]:offsets[i + 1]]``."""
        desc, arrow_type = spec
        arr = pa.ListArray.from_arrays(
            pa.array(offsets.astype(np.int32)),
            values,
            type=arrow_type,
            mask=None if mask is None else pa.array(mask),
        )
        key = (entity, desc.component)
        field = _FIELDS.get(key)
        if field is None:
            meta = {
                "rerun:kind": "data",
                "rerun:entity_path": entity,
                "rerun:archetype": desc.archetype or "",
                "rerun:component": desc.component,
                "rerun:component_type": desc.component_type or "",
            }
            field = _FIELDS[key] = pa.field(f"{entity}:{desc.component}", arrow_type, metadata=meta)
        self._fields.append(field)
        yield_gil()
        self._arrays.append(arr)

    def vectors(
        self,
        entity: str,
        spec: tuple[Any, pa.DataType],
        values: np.ndarray,
        offsets: np.ndarray,
        mask: np.ndarray | None = None,
    ) -> None:
        """Add a column of fixed-size float vectors (translations, quaternions)."""
        inner_type = spec[1].value_type
        flat = pa.array(np.ascontiguousarray(values, dtype=np.float32).ravel())
        self.add(
            entity, spec, pa.FixedSizeListArray.from_arrays(flat, type=inner_type), offsets, mask
        )

    def scalars(self, entity: str, values: np.ndarray, mask: np.ndarray | None = None) -> None:
        """Add a Scalars column: ``values`` (N,) or (N, k); ``mask`` marks the absent rows."""
        vals = np.asarray(values, dtype=np.float64).reshape(self.n, -1)
        k = vals.shape[1]
        if mask is None:
            self.add(entity, _SCALAR, pa.array(vals.ravel()), np.arange(0, k * self.n + 1, k))
            return
        present = ~mask
        offsets = np.concatenate([[0], np.cumsum(present * k)])
        self.add(entity, _SCALAR, pa.array(vals[present].ravel()), offsets, mask)

    def poses(
        self,
        entity: str,
        parent: str,
        child: str,
        rows: np.ndarray,
        pos: np.ndarray,
        quat: np.ndarray,
    ) -> None:
        """Add Transform3D columns ``parent -> child`` at the given rows (others: nothing)."""
        present = np.zeros(self.n, dtype=bool)
        present[rows] = True
        mask = ~present
        offsets = np.concatenate([[0], np.cumsum(present)])
        k = int(present.sum())
        self.vectors(entity, _POSE["Transform3D:translation"], pos, offsets, mask)
        self.vectors(entity, _POSE["Transform3D:quaternion"], quat, offsets, mask)
        self.add(entity, _POSE["Transform3D:parent_frame"], pa.array([parent] * k), offsets, mask)
        self.add(entity, _POSE["Transform3D:child_frame"], pa.array([child] * k), offsets, mask)

    def strips(self, entity: str, rows: np.ndarray, strips: list[np.ndarray]) -> None:
        """Add a LineStrips3D column: one strip (k_i, 3) at each of the given rows."""
        _desc, arrow_type = _STRIPS
        strip_type = arrow_type.value_type
        points = (
            np.concatenate(strips).astype(np.float32) if strips else np.empty((0, 3), np.float32)
        )
        flat = pa.FixedSizeListArray.from_arrays(
            pa.array(points.ravel()), type=strip_type.value_type
        )
        inner_offsets = np.concatenate([[0], np.cumsum([len(x) for x in strips])]).astype(np.int32)
        inner = pa.ListArray.from_arrays(pa.array(inner_offsets), flat, type=strip_type)
        present = np.zeros(self.n, dtype=bool)
        present[rows] = True
        self.add(entity, _STRIPS, inner, np.concatenate([[0], np.cumsum(present)]), ~present)

    def send(self, rec: rr.RecordingStream) -> None:
        """Send every column added (one chunk per entity)."""
        if len(self._arrays) > len(self._index):
            batch = pa.RecordBatch.from_arrays(self._arrays, schema=pa.schema(self._fields))
            rr.send_record_batch(batch, recording=rec, index=self._index)


def _quat_mul(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Hamilton product of quaternions x, y, z, w (broadcasting over leading axes)."""
    ax, ay, az, aw = np.moveaxis(a, -1, 0)
    bx, by, bz, bw = np.moveaxis(b, -1, 0)
    return np.stack(
        [
            aw * bx + ax * bw + ay * bz - az * by,
            aw * by - ax * bz + ay * bw + az * bx,
            aw * bz + ax * by - ay * bx + az * bw,
            aw * bw - ax * bx - ay * by - az * bz,
        ],
        axis=-1,
    )


def _rotate(quat: np.ndarray, v: np.ndarray) -> np.ndarray:
    """Rotate vector ``v`` by the quaternion x, y, z, w."""
    rot = pin.Quaternion(float(quat[3]), float(quat[0]), float(quat[1]), float(quat[2]))
    return np.asarray(rot.toRotationMatrix() @ v)


def _rpy_quat(rpy: Sequence[float]) -> np.ndarray:
    """URDF ``rpy`` (fixed axes: ``R = Rz(yaw) Ry(pitch) Rx(roll)``) as a quaternion x, y, z, w."""
    r, p, y = (0.5 * float(v) for v in rpy)
    qx = np.array([math.sin(r), 0.0, 0.0, math.cos(r)])
    qy = np.array([0.0, math.sin(p), 0.0, math.cos(p)])
    qz = np.array([0.0, 0.0, math.sin(y), math.cos(y)])
    return _quat_mul(qz, _quat_mul(qy, qx))


@dataclass(frozen=True)
class JointSpec:
    """One moving URDF joint: ``T(value) = T_origin * motion(axis, value)``.

    Attributes:
        column: index of the joint in the joint-value vector.
        name: URDF joint name.
        parent_frame: named frame of the parent link.
        child_frame: named frame of the child link.
        xyz: origin translation [m].
        quat: origin rotation, quaternion x, y, z, w.
        axis: unit joint axis in the joint frame.
        prismatic: True for a prismatic joint (else revolute or continuous).
    """

    column: int
    name: str
    parent_frame: str
    child_frame: str
    xyz: np.ndarray
    quat: np.ndarray
    axis: np.ndarray
    prismatic: bool

    def transforms(self, values: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Return translations (N, 3) and quaternions (N, 4) of the joint at N values."""
        n = values.shape[0]
        if self.prismatic:
            rot = pin.Quaternion(self.quat[3], *self.quat[:3]).toRotationMatrix()
            trans = self.xyz[None, :] + values[:, None] * (rot @ self.axis)[None, :]
            return trans, np.broadcast_to(self.quat, (n, 4))
        half = 0.5 * values
        motion = np.concatenate(
            [np.sin(half)[:, None] * self.axis[None, :], np.cos(half)[:, None]], axis=1
        )
        return np.broadcast_to(self.xyz, (n, 3)), _quat_mul(self.quat[None, :], motion)


class RobotView:
    """The robot of one session (or of one model's solves) in 3D.

    With a URDF file, Rerun's URDF loader logs the geometry (meshes where the package has them)
    and the named frames ``<frame_prefix><link>``; the moving joints are then driven by
    Transform3Ds between those frames, all on one entity ``<root>/joint_tf`` (one row per joint
    per update, computed here with numpy from the URDF joint model, in one ``send_columns``).
    Without a URDF (an uploaded model), a skeleton through the joint origins, computed with
    Pinocchio from ``robot.model``, is logged instead.

    Args:
        rec: the recording.
        root: entity path of the robot's subtree (``sessions/<sid>`` or ``solves/<model>``).
        frame_prefix: prefix of the robot's named frames, unique per recording.
        robot: the model (joint names in value order, limits, Pinocchio model).
        urdf: the URDF file, or None.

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
        self.joint_names = robot.joint_names
        self.hidden: list[str] = []
        self._tree: rru.UrdfTree | None = None
        self.joints: list[JointSpec] = []
        self._robot = robot
        self._data = robot.model.createData() if urdf is None else None
        if urdf is not None:
            try:
                self._tree = rru.UrdfTree.from_file_path(urdf, frame_prefix=frame_prefix)
            except Exception as exc:  # the loader raises plain Exceptions from Rust
                log.warning("tracing: cannot load URDF %s (%s); drawing a skeleton", urdf, exc)
                self._tree = None
                self._data = robot.model.createData()
        if self._tree is not None:
            tree = self._tree
            self._log_geometry(tree, root)
            self.root_frame = f"{frame_prefix}{tree.root_link().name}"
            chain = {name: i for i, name in enumerate(self.joint_names)}
            locked = []
            for joint in tree.joints():
                if joint.joint_type == "fixed":
                    continue
                if joint.name not in chain:
                    locked.append(joint)
                    continue
                axis = np.asarray(joint.axis, dtype=np.float64)
                self.joints.append(
                    JointSpec(
                        column=chain[joint.name],
                        name=joint.name,
                        parent_frame=f"{frame_prefix}{joint.parent_link}",
                        child_frame=f"{frame_prefix}{joint.child_link}",
                        xyz=np.asarray(joint.origin_xyz, dtype=np.float64),
                        quat=_rpy_quat(joint.origin_rpy),
                        axis=axis / np.linalg.norm(axis),
                        prismatic=joint.joint_type == "prismatic",
                    )
                )
            self._parents = [j.parent_frame for j in self.joints]
            self._children = [j.child_frame for j in self.joints]
            self._columns = np.array([j.column for j in self.joints], dtype=np.int64)
            self._prismatic = np.array([j.prismatic for j in self.joints], dtype=bool)
            self._axes = np.array([j.axis for j in self.joints]).reshape(-1, 3)
            self._quats = np.array([j.quat for j in self.joints]).reshape(-1, 4)
            self._xyz = np.array([j.xyz for j in self.joints]).reshape(-1, 3)
            self._slide_dirs = np.array([_rotate(j.quat, j.axis) for j in self.joints]).reshape(
                -1, 3
            )
            for joint in locked:
                # A locked joint: the reduced model holds it at its neutral value within limits.
                lo, hi = joint.limit_lower, joint.limit_upper
                value = float(np.clip(0.0, lo, hi)) if lo <= hi else 0.0
                rec.log(
                    f"{root}/locked_tf/{joint.name}",
                    joint.compute_transform(value, clamp=False),
                    static=True,
                )
        else:
            self.root_frame = f"{frame_prefix}world"
            rec.log(f"{root}/robot/skeleton", rr.CoordinateFrame(self.root_frame), static=True)

    def _log_geometry(self, tree: rru.UrdfTree, root: str) -> None:
        """Log the loader's static chunks (visual geometry, fixed transforms) under ``root``.

        The loader's ``entity_path_prefix`` is taken as ONE path part (its slashes are escaped),
        so its chunks are re-rooted here instead: ``/<robot>/...`` goes to ``/<root>/robot/...``
        and ``/tf_static`` to ``/<root>/tf_static``. Collision geometry is left out (it would
        double the file size and is hidden in the viewer anyway).
        """
        chunks = []
        for chunk in tree.stream().to_chunks():
            path = chunk.entity_path
            if "/collision_geometries" in path:
                continue
            new = f"/{root}/tf_static" if path == "/tf_static" else f"/{root}/robot{path}"
            chunks.append(chunk.with_entity_path(new))
        self._rec.send_chunks(chunks)

    def joint_transforms(self, q: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Return the moving joints' transforms at N configurations, tick-major.

        Returns:
            translations (N * J, 3) and quaternions (N * J, 4); row ``k * J + j`` is joint ``j``
            (in :attr:`joints` order) at configuration ``k``.

        """
        n, n_j = q.shape[0], len(self.joints)
        values = q[:, self._columns]  # (N, J)
        half = 0.5 * np.where(self._prismatic, 0.0, values)
        motion = np.concatenate(
            [np.sin(half)[..., None] * self._axes[None], np.cos(half)[..., None]], axis=-1
        )
        quat = _quat_mul(np.broadcast_to(self._quats, (n, n_j, 4)), motion)
        slide = np.where(self._prismatic, values, 0.0)[..., None] * self._slide_dirs[None]
        trans = self._xyz[None] + slide
        return trans.reshape(n * n_j, 3), quat.reshape(n * n_j, 4)

    def send(self, q: np.ndarray, indexes: Sequence[Any]) -> None:
        """Move the robot to the joint values ``q`` (N, n) at the N index values."""
        if self._tree is not None:
            n, n_j = q.shape[0], len(self.joints)
            if not n_j:
                return
            trans, quat = self.joint_transforms(q)
            batch = RowBatch({ix.timeline_name(): _repeat(ix, n_j).times for ix in indexes})
            offsets = np.arange(n * n_j + 1)
            entity = f"/{self._root}/joint_tf"
            batch.vectors(entity, _POSE["Transform3D:translation"], trans, offsets)
            batch.vectors(entity, _POSE["Transform3D:quaternion"], quat, offsets)
            batch.add(
                entity, _POSE["Transform3D:parent_frame"], pa.array(self._parents * n), offsets
            )
            batch.add(
                entity, _POSE["Transform3D:child_frame"], pa.array(self._children * n), offsets
            )
            batch.send(self._rec)
            return
        strips = [self._skeleton(q_row) for q_row in q]
        self._rec.send_columns(
            f"{self._root}/robot/skeleton",
            indexes=indexes,
            columns=rr.LineStrips3D.columns(strips=strips).partition(
                np.ones(len(strips), dtype=np.int32)
            ),
        )

    def _skeleton(self, values: np.ndarray) -> np.ndarray:
        robot, data = self._robot, self._data
        assert data is not None
        pin.forwardKinematics(robot.model, data, robot.to_q(values))
        pts = [np.zeros(3)] + [
            np.asarray(data.oMi[j].translation) for j in range(1, robot.model.njoints)
        ]
        tip = pin.updateFramePlacement(robot.model, data, robot.frame_id(robot.default_tip))
        pts.append(np.asarray(tip.translation))
        return np.asarray(pts)


def _axes_static(
    rec: rr.RecordingStream, entity: str, frame: str, color: tuple[int, int, int] | None
) -> None:
    del color  # axes are drawn red-green-blue; the target is told apart by its label
    rec.log(entity, rr.CoordinateFrame(frame), rr.TransformAxes3D(AXIS_LENGTH), static=True)


def _send_pose(
    rec: rr.RecordingStream,
    entity: str,
    parent: str,
    child: str,
    pos: np.ndarray,
    quat: np.ndarray,
    indexes: Sequence[Any],
) -> None:
    n = pos.shape[0]
    rec.send_columns(
        entity,
        indexes=indexes,
        columns=rr.Transform3D.columns(
            translation=pos, quaternion=quat, parent_frame=[parent] * n, child_frame=[child] * n
        ),
    )


def _scalars(
    rec: rr.RecordingStream, entity: str, values: np.ndarray, indexes: Sequence[Any]
) -> None:
    rec.send_columns(entity, indexes=indexes, columns=rr.Scalars.columns(scalars=values))


# -- sessions --------------------------------------------------------------------------------------


def session_indexes(cols: SessionColumns) -> list[rr.TimeColumn]:
    """Return the ``tick``, ``session_time`` and ``time`` index columns of the rows."""
    tick, t, stamp = cols.tick, cols.t, cols.stamp_ns
    return [
        rr.TimeColumn("tick", sequence=tick),
        rr.TimeColumn("session_time", duration=t),
        rr.TimeColumn("time", timestamp=stamp.astype("datetime64[ns]")),
    ]


class SessionView:
    """Everything logged for one streaming session.

    Args:
        rec: the recording.
        session: session id.
        robot: the model the session runs on.
        urdf: its URDF file (None for uploaded models: a skeleton is drawn).
        joint_names: joint names of the rows.
        robot_rate_hz: rate of the 3D updates [Hz].

    """

    def __init__(
        self,
        rec: rr.RecordingStream,
        session: str,
        robot: RobotModel | None,
        urdf: Path | None,
        joint_names: list[str],
        robot_rate_hz: float = 50.0,
    ) -> None:
        self._rec = rec
        self._robot_rate = robot_rate_hz
        self._last_slot = -(2**62)
        self.session = session
        self.root = f"sessions/{session}"
        self._reach = robot_reach(robot) if robot is not None else 0.0
        self.robot: RobotView | NoRobot = (
            RobotView(rec, self.root, f"{session}/", robot, urdf)
            if robot is not None
            else NoRobot(f"{session}/world")
        )
        self._target_frame = f"{session}/ik_target"
        self._achieved_frame = f"{session}/ik_achieved"
        _axes_static(rec, f"{self.root}/target", self._target_frame, _TARGET_COLOR)
        _axes_static(rec, f"{self.root}/achieved", self._achieved_frame, None)
        self.look_target: np.ndarray | None = None
        self.eye: np.ndarray | None = None
        self._trail_len = max(2, int(TRAIL_S * robot_rate_hz))
        self._trails: dict[str, list[np.ndarray]] = {"target": [], "achieved": []}
        for name, color in (("target", (255, 90, 60)), ("achieved", (60, 160, 255))):
            rec.log(
                f"{self.root}/trail/{name}",
                rr.CoordinateFrame(self.robot.root_frame),
                rr.LineStrips3D.from_fields(colors=[color], radii=[0.002]),
                static=True,
            )
        kinds = {j.name: j.type for j in robot.joints} if robot is not None else {}
        names = [f"{n} [{'m' if kinds.get(n) == 'prismatic' else 'rad'}]" for n in joint_names]
        rec.log(f"{self.root}/joints/q", rr.SeriesLines(names=names), static=True)
        rec.log(
            f"{self.root}/joints/dq", rr.SeriesLines(names=[f"{n}/s" for n in names]), static=True
        )
        rec.log(
            f"{self.root}/error/position", rr.SeriesLines(names="position error [m]"), static=True
        )
        rec.log(
            f"{self.root}/error/rotation", rr.SeriesLines(names="rotation error [rad]"), static=True
        )
        rec.log(
            f"{self.root}/timing/lateness", rr.SeriesLines(names="tick lateness [s]"), static=True
        )
        rec.log(
            f"{self.root}/timing/target_age", rr.SeriesLines(names="target age [s]"), static=True
        )
        rec.log(f"{self.root}/cond", rr.SeriesLines(names="Jacobian condition number"), static=True)

    def _push(self, name: str, point: np.ndarray) -> None:
        trail = self._trails[name]
        trail.append(np.asarray(point, dtype=np.float64))
        if len(trail) > self._trail_len:
            del trail[0]

    def rows_3d(self, t: np.ndarray) -> np.ndarray:
        """Indices of the rows drawn in 3D: the first row of each ``1 / robot_rate_hz`` slot."""
        slot = np.floor(t * self._robot_rate).astype(np.int64)
        prev = np.concatenate([[self._last_slot], slot[:-1]])
        if slot.size:
            self._last_slot = int(slot[-1])
        return np.flatnonzero(slot != prev)

    def send(self, cols: SessionColumns) -> None:
        """Send one batch of rows (plots: every row; 3D: at ``robot_rate_hz``).

        Two Rerun calls per flush: one record batch with every per-tick entity, one
        ``send_columns`` with the joint transforms (several rows per tick); a third one when the
        state changed.
        """
        rec, root = self._rec, self.root
        n = len(cols)
        batch = RowBatch(
            {
                "tick": pa.array(cols.tick, pa.int64()),
                "session_time": pa.array(np.round(cols.t * 1e9).astype(np.int64)).cast(
                    pa.duration("ns")
                ),
                "time": pa.array(cols.stamp_ns, pa.int64()).cast(pa.timestamp("ns")),
            }
        )
        batch.scalars(f"/{root}/error/position", cols.pos_err)
        batch.scalars(f"/{root}/error/rotation", cols.rot_err)
        batch.scalars(f"/{root}/timing/lateness", cols.lateness_s)
        batch.scalars(f"/{root}/cond", cols.cond)
        batch.scalars(f"/{root}/joints/q", cols.q)
        batch.scalars(f"/{root}/joints/dq", cols.dq)
        if cols.age_rows.size:
            age = np.zeros(n)
            age[cols.age_rows] = cols.target_age_s
            absent = np.ones(n, dtype=bool)
            absent[cols.age_rows] = False
            batch.scalars(f"/{root}/timing/target_age", age, absent)
        rows3d = self.rows_3d(cols.t)
        frame = self.robot.root_frame
        if self.look_target is None and n:
            reach = self._reach or float(np.linalg.norm(cols.achieved_pos[0]))
            self.look_target, self.eye = _eye_for(reach)
        if rows3d.size:
            batch.poses(
                f"/{root}/achieved",
                frame,
                self._achieved_frame,
                rows3d,
                cols.achieved_pos[rows3d],
                cols.achieved_quat[rows3d],
            )
            keep = np.isin(cols.target_rows, rows3d)
            if keep.any():
                batch.poses(
                    f"/{root}/target",
                    frame,
                    self._target_frame,
                    cols.target_rows[keep],
                    cols.target_pos[keep],
                    cols.target_quat[keep],
                )
            target_at = dict(zip(cols.target_rows.tolist(), cols.target_pos, strict=True))
            trails: dict[str, list[np.ndarray]] = {"target": [], "achieved": []}
            for r in rows3d.tolist():
                self._push("achieved", cols.achieved_pos[r])
                if r in target_at:
                    self._push("target", target_at[r])
                for name in trails:
                    trails[name].append(np.asarray(self._trails[name]).reshape(-1, 3))
            for name, strips in trails.items():
                batch.strips(f"/{root}/trail/{name}", rows3d, strips)
        yield_gil()
        batch.send(rec)
        yield_gil()
        idx = session_indexes(cols)

        def sub(rows: np.ndarray) -> list[_Index]:
            return [_subset(ix, rows) for ix in idx]

        if rows3d.size:
            self.robot.send(cols.q[rows3d], sub(rows3d))
            yield_gil()
        if cols.state_rows:
            rows = np.asarray(cols.state_rows, dtype=np.int64)
            rec.send_columns(
                f"{root}/state",
                indexes=sub(rows),
                columns=rr.TextLog.columns(
                    text=[
                        f"tick {int(cols.tick[i])}: {s}"
                        for i, s in zip(rows, cols.states, strict=True)
                    ],
                    level=["INFO"] * len(cols.states),
                ),
            )

    def blueprint(self) -> rrb.Container:
        """Return the session's tab: the 3D view, the error and timing plots, the joints."""
        root = f"/{self.root}"
        contents = [f"+ {root}/**", *[f"- {p}" for p in self.robot.hidden]]
        return rrb.Horizontal(
            rrb.Spatial3DView(
                name=f"{self.session}: robot, target and tip (trails: last {TRAIL_S:g} s)",
                origin="/",
                contents=contents,
                eye_controls=_eye_controls(self.look_target, self.eye),
            ),
            rrb.Vertical(
                rrb.TimeSeriesView(name="position error [m]", origin=f"{root}/error/position"),
                rrb.TimeSeriesView(name="rotation error [rad]", origin=f"{root}/error/rotation"),
                rrb.TimeSeriesView(name="lateness, target age [s]", origin=f"{root}/timing"),
                rrb.TimeSeriesView(name="Jacobian condition number", origin=f"{root}/cond"),
            ),
            rrb.Vertical(
                rrb.TimeSeriesView(name="reference joints", origin=f"{root}/joints/q"),
                rrb.TimeSeriesView(name="joint velocities", origin=f"{root}/joints/dq"),
                rrb.TextLogView(name="state", origin=f"{root}/state"),
                row_shares=[2, 2, 1],
            ),
            column_shares=[2, 1.2, 1.2],
            name=f"session {self.session}",
        )


# -- solves ----------------------------------------------------------------------------------------


class SolveView:
    """Everything logged for the solves of one model.

    Args:
        rec: the recording.
        robot: the model.
        urdf: its URDF file, or None.

    """

    def __init__(self, rec: rr.RecordingStream, robot: RobotModel, urdf: Path | None) -> None:
        self._rec = rec
        self.model = robot.id
        self.root = f"solves/{robot.id}"
        self._reach = robot_reach(robot)
        self.robot = RobotView(rec, self.root, f"solves/{robot.id}/", robot, urdf)
        self._target_frame = f"solves/{robot.id}/ik_target"
        self._achieved_frame = f"solves/{robot.id}/ik_achieved"
        _axes_static(rec, f"{self.root}/target", self._target_frame, _TARGET_COLOR)
        _axes_static(rec, f"{self.root}/achieved", self._achieved_frame, None)
        conv = f"{self.root}/convergence"
        rec.log(f"{conv}/position_error", rr.SeriesLines(names="position error [m]"), static=True)
        rec.log(f"{conv}/rotation_error", rr.SeriesLines(names="rotation error [rad]"), static=True)
        rec.log(f"{conv}/damping", rr.SeriesLines(names="damping"), static=True)
        rec.log(f"{conv}/attempt", rr.SeriesLines(names="attempt (restart index)"), static=True)
        res = f"{self.root}/result"
        rec.log(f"{res}/solve_time_ms", rr.SeriesPoints(names="solve time [ms]"), static=True)
        rec.log(
            f"{res}/status",
            rr.SeriesPoints(names="status (0 solved, 1 no solution, 2 timed out)"),
            static=True,
        )
        rec.log(f"{res}/restarts", rr.SeriesPoints(names="restarts"), static=True)
        rec.log(f"{res}/iterations", rr.SeriesPoints(names="iterations"), static=True)
        for name, unit in (("position", "m"), ("rotation", "rad")):
            rec.log(
                f"{res}/{name}_residual",
                rr.SeriesPoints(names=f"{name} residual [{unit}]"),
                static=True,
            )
        self.look_target: np.ndarray | None = None
        self.eye: np.ndarray | None = None

    def send(
        self,
        request: int,
        first_step: int,
        summary: dict[str, Any],
        trace: np.ndarray,
        values: np.ndarray,
        target: tuple[np.ndarray, np.ndarray] | None,
        achieved: tuple[np.ndarray, np.ndarray],
    ) -> None:
        """Send one solve.

        Args:
            request: request index.
            first_step: ``solver_iteration`` of its first iteration.
            summary: status, elapsed_s, iterations, restarts, position_residual,
                rotation_residual, tip.
            trace: (k, 4) rows of attempt, position error [m], rotation error [rad], damping.
            values: joint values of the result.
            target: target position and quaternion x, y, z, w, or None.
            achieved: tip position and quaternion at the result.

        """
        rec, root = self._rec, self.root
        k = trace.shape[0]
        # The per-request data sits on `request` and, at the request's last iteration, on
        # `solver_iteration`: the 3D view and the summaries follow the convergence plots.
        req = [
            rr.TimeColumn("request", sequence=[request]),
            rr.TimeColumn("solver_iteration", sequence=[first_step + max(k, 1) - 1]),
        ]
        if k:
            it = [
                rr.TimeColumn("request", sequence=np.full(k, request)),
                rr.TimeColumn("iteration", sequence=np.arange(k)),
                rr.TimeColumn("solver_iteration", sequence=first_step + np.arange(k)),
            ]
            conv = f"{root}/convergence"
            _scalars(rec, f"{conv}/attempt", trace[:, 0], it)
            _scalars(rec, f"{conv}/position_error", trace[:, 1], it)
            _scalars(rec, f"{conv}/rotation_error", trace[:, 2], it)
            _scalars(rec, f"{conv}/damping", trace[:, 3], it)
        res = f"{root}/result"
        status = str(summary["status"])
        _scalars(rec, f"{res}/solve_time_ms", np.array([1e3 * summary["elapsed_s"]]), req)
        _scalars(rec, f"{res}/status", np.array([float(STATUS_CODE.get(status, -1))]), req)
        _scalars(rec, f"{res}/restarts", np.array([float(summary["restarts"])]), req)
        _scalars(rec, f"{res}/iterations", np.array([float(summary["iterations"])]), req)
        _scalars(rec, f"{res}/position_residual", np.array([summary["position_residual"]]), req)
        _scalars(rec, f"{res}/rotation_residual", np.array([summary["rotation_residual"]]), req)
        text = (
            f"request {request}: {status} in {1e3 * summary['elapsed_s']:.3f} ms, "
            f"{summary['iterations']} iterations, {summary['restarts']} restarts, residual "
            f"{summary['position_residual']:.3g} m / {summary['rotation_residual']:.3g} rad "
            f"(tip {summary['tip']})"
        )
        rec.send_columns(
            f"{res}/log",
            indexes=req,
            columns=rr.TextLog.columns(
                text=[text], level=["INFO" if status == "solved" else "WARN"]
            ),
        )
        if self.look_target is None:
            self.look_target, self.eye = _eye_for(self._reach)
        self.robot.send(values.reshape(1, -1), req)
        frame = self.robot.root_frame
        _send_pose(
            rec,
            f"{root}/achieved",
            frame,
            self._achieved_frame,
            achieved[0][None],
            achieved[1][None],
            req,
        )
        if target is not None:
            _send_pose(
                rec,
                f"{root}/target",
                frame,
                self._target_frame,
                target[0][None],
                target[1][None],
                req,
            )

    def blueprint(self) -> rrb.Container:
        """Return the solves tab: 3D at the solution, convergence traces, per-request results."""
        root = f"/{self.root}"
        contents = [
            f"+ {root}/robot/**",
            f"+ {root}/target",
            f"+ {root}/achieved",
            f"+ {root}/joint_tf/**",
            f"+ {root}/tf_static",
            *[f"- {p}" for p in self.robot.hidden],
        ]
        return rrb.Horizontal(
            rrb.Spatial3DView(
                name=f"{self.model}: solution, target and tip",
                origin="/",
                contents=contents,
                eye_controls=_eye_controls(self.look_target, self.eye),
            ),
            rrb.Vertical(
                rrb.TimeSeriesView(
                    name="convergence: position error [m]",
                    origin=f"{root}/convergence/position_error",
                ),
                rrb.TimeSeriesView(
                    name="convergence: rotation error [rad]",
                    origin=f"{root}/convergence/rotation_error",
                ),
                rrb.TimeSeriesView(
                    name="damping, attempt",
                    origin=f"{root}/convergence",
                    contents=[f"+ {root}/convergence/damping", f"+ {root}/convergence/attempt"],
                ),
            ),
            rrb.Vertical(
                rrb.TimeSeriesView(name="solve time [ms]", origin=f"{root}/result/solve_time_ms"),
                rrb.TimeSeriesView(
                    name="iterations, restarts, status",
                    origin=f"{root}/result",
                    contents=[
                        f"+ {root}/result/iterations",
                        f"+ {root}/result/restarts",
                        f"+ {root}/result/status",
                    ],
                ),
                rrb.TimeSeriesView(
                    name="residuals [m, rad]",
                    origin=f"{root}/result",
                    contents=[
                        f"+ {root}/result/position_residual",
                        f"+ {root}/result/rotation_residual",
                    ],
                ),
                rrb.TextLogView(name="results", origin=f"{root}/result/log"),
            ),
            column_shares=[2, 1.5, 1.2],
            name=f"solves {self.model}",
        )


def blueprint(tabs: Sequence[rrb.Container], timeline: str) -> rrb.Blueprint:
    """Return the default layout: a tab per session and per solved model; ``timeline`` shown."""
    return rrb.Blueprint(
        rrb.Tabs(*tabs) if len(tabs) != 1 else tabs[0],
        rrb.TimePanel(timeline=timeline),
        rrb.SelectionPanel(state="collapsed"),
        collapse_panels=False,
    )
