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
import os
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import numpy as np
import pinocchio as pin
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


def ensure_package_path(share_dir: Path) -> None:
    """Let the URDF loader resolve ``package://`` mesh URIs under ``share_dir``.

    example-robot-data's URDFs name meshes ``package://example-robot-data/robots/...``; Rerun's
    loader resolves packages through ``ROS_PACKAGE_PATH``. Call before the logger thread starts.
    """
    current = os.environ.get("ROS_PACKAGE_PATH", "")
    parts = [p for p in current.split(os.pathsep) if p]
    if str(share_dir) not in parts:
        os.environ["ROS_PACKAGE_PATH"] = os.pathsep.join([str(share_dir), *parts])


class Recording:
    """One Rerun recording stream with its sinks.

    Args:
        application_id: Rerun application id.
        recording_id: id of the recording (also the run or session name).
        file: write the recording to this ``.rrd`` file.
        connect_url: stream to a viewer at this URL.
        serve_ports: ``(grpc_port, web_port)`` to host a gRPC server and the web viewer on
            127.0.0.1.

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
        server = None
        if serve_ports is not None:
            server = rr.GrpcServerSink(bind_ip="127.0.0.1", port=serve_ports[0])
            sinks.append(server)
        self.rec.set_sinks(*sinks)
        if server is not None and serve_ports is not None:
            self.serve_uri = server.uri
            rr.serve_web_viewer(
                web_port=serve_ports[1], open_browser=False, connect_to=self.serve_uri
            )
            self.web_url = f"http://127.0.0.1:{serve_ports[1]}/?url={self.serve_uri}"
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


# -- robots ----------------------------------------------------------------------------------------


class NoRobot:
    """Stand-in when the model is unknown to the tracer: poses are drawn, no robot."""

    def __init__(self, root_frame: str) -> None:
        self.root_frame = root_frame
        self.hidden: list[str] = []

    def send(self, q: np.ndarray, indexes: Sequence[Any]) -> None:
        """Draw nothing."""


class RobotView:
    """The robot of one session (or of one model's solves) in 3D.

    With a URDF file, Rerun's URDF loader logs the geometry (meshes where the package has them)
    and the named frames ``<frame_prefix><link>``; the moving joints are then driven by one
    Transform3D per joint entity, computed by the loader's joint model from the joint values.
    Without one (an uploaded model), a skeleton through the joint origins, computed with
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
        self._joints: list[tuple[int, Any]] = []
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
            chain = set(self.joint_names)
            for i, name in enumerate(self.joint_names):
                joint = tree.get_joint_by_name(name)
                if joint is not None:
                    self._joints.append((i, joint))
            for joint in tree.joints():
                if joint.name in chain or joint.joint_type == "fixed":
                    continue
                # A locked joint: the reduced model holds it at its neutral value within limits.
                lo, hi = joint.limit_lower, joint.limit_upper
                value = float(np.clip(0.0, lo, hi)) if lo <= hi else 0.0
                rec.log(
                    f"{root}/joint_tf/{joint.name}",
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

    def send(self, q: np.ndarray, indexes: Sequence[Any]) -> None:
        """Move the robot to the joint values ``q`` (N, n) at the N index values."""
        if self._tree is not None:
            for i, joint in self._joints:
                cols = joint.compute_transform_columns(q[:, i], clamp=False)
                self._rec.send_columns(
                    f"{self._root}/joint_tf/{joint.name}", indexes=indexes, columns=cols
                )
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


def session_indexes(cols: SessionColumns, rows: np.ndarray | None = None) -> list[rr.TimeColumn]:
    """Return the ``tick``, ``session_time`` and ``time`` index columns of (some of) the rows."""
    tick, t, stamp = cols.tick, cols.t, cols.stamp_ns
    if rows is not None:
        tick, t, stamp = tick[rows], t[rows], stamp[rows]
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

    """

    def __init__(
        self,
        rec: rr.RecordingStream,
        session: str,
        robot: RobotModel | None,
        urdf: Path | None,
        joint_names: list[str],
    ) -> None:
        self._rec = rec
        self.session = session
        self.root = f"sessions/{session}"
        self.robot: RobotView | NoRobot = (
            RobotView(rec, self.root, f"{session}/", robot, urdf)
            if robot is not None
            else NoRobot(f"{session}/world")
        )
        self._target_frame = f"{session}/ik_target"
        self._achieved_frame = f"{session}/ik_achieved"
        _axes_static(rec, f"{self.root}/target", self._target_frame, _TARGET_COLOR)
        _axes_static(rec, f"{self.root}/achieved", self._achieved_frame, None)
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

    def send(self, cols: SessionColumns) -> None:
        """Send one batch of rows as columns."""
        rec, root = self._rec, self.root
        idx = session_indexes(cols)
        _scalars(rec, f"{root}/error/position", cols.pos_err, idx)
        _scalars(rec, f"{root}/error/rotation", cols.rot_err, idx)
        _scalars(rec, f"{root}/timing/lateness", cols.lateness_s, idx)
        _scalars(rec, f"{root}/cond", cols.cond, idx)
        _scalars(rec, f"{root}/joints/q", cols.q, idx)
        _scalars(rec, f"{root}/joints/dq", cols.dq, idx)
        if cols.age_rows.size:
            _scalars(
                rec,
                f"{root}/timing/target_age",
                cols.target_age_s,
                session_indexes(cols, cols.age_rows),
            )
        self.robot.send(cols.q, idx)
        frame = self.robot.root_frame
        _send_pose(
            rec,
            f"{root}/achieved",
            frame,
            self._achieved_frame,
            cols.achieved_pos,
            cols.achieved_quat,
            idx,
        )
        if cols.target_rows.size:
            _send_pose(
                rec,
                f"{root}/target",
                frame,
                self._target_frame,
                cols.target_pos,
                cols.target_quat,
                session_indexes(cols, cols.target_rows),
            )
        if cols.state_rows:
            rows = np.asarray(cols.state_rows, dtype=np.int64)
            rec.send_columns(
                f"{root}/state",
                indexes=session_indexes(cols, rows),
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
                name=f"{self.session}: robot, target and tip", origin="/", contents=contents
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
        req = [rr.TimeColumn("request", sequence=[request])]
        k = trace.shape[0]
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
                name=f"{self.model}: solution, target and tip", origin="/", contents=contents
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
                rrb.TimeSeriesView(name="per request", origin=f"{root}/result"),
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
