"""What a trace holds for one streaming session and for the solves of one model.

Entity layout of a recording (``<sid>`` a session id, ``<model>`` a model id; the robot's own
entities are listed in :mod:`ik_service.trace.robot`)::

    /sessions/<sid>/robot/..., tf_static, joint_tf, locked_tf/...   the robot
    /sessions/<sid>/target, achieved   axes of the target pose and of the tip pose
    /sessions/<sid>/target/label, achieved/label   a labelled dot ("target", "tip") at each
    /sessions/<sid>/trail/target, trail/achieved   their paths over the last TRAIL_S seconds
    /sessions/<sid>/error/position     [mm]   /error/rotation [deg]
    /sessions/<sid>/timing/lateness    [s]    /timing/target_age [s]
    /sessions/<sid>/cond               condition number of the Jacobian
    /sessions/<sid>/joints/q, /dq      reference joints [rad|m], velocities [rad/s|m/s]
    /sessions/<sid>/state              a text line at every state change
    /solves/<model>/convergence/...    per iteration: position_error [m], rotation_error [rad],
                                       damping, attempt
    /solves/<model>/result/...         per request: solve_time_ms, iterations, restarts, residuals
                                       [m, rad], status (0 solved, 1 no_solution, 2 timed_out), log
    /solves/<model>/robot, target, achieved   the robot at the solution, target and tip axes

Timelines: sessions use ``tick`` (sequence), ``session_time`` (duration) and ``time`` (the tick's
wall-clock stamp); solves use ``request`` (sequence), and per iteration ``iteration`` (index
within the request) and ``solver_iteration`` (running count over all requests, so the
convergence traces of successive requests plot side by side).
"""

from __future__ import annotations

import collections
from pathlib import Path
from typing import Any

import numpy as np
import pinocchio as pin
import rerun as rr

from ik_service.models.robot import RobotModel
from ik_service.solver.types import SolveResult, pose_to_lists
from ik_service.trace.batches import (
    Index,
    send_scalars,
    send_strips,
    send_texts,
    send_transforms,
)
from ik_service.trace.columns import SessionColumns
from ik_service.trace.robot import NoRobot, RobotView, robot_reach

AXIS_LENGTH = 0.12
"""Length of the target and tip axes [m]."""

TRAIL_S = 4.0
"""Length of the target and tip trails drawn in 3D [s] (one figure eight of the demo)."""

STATUS_CODE = {"solved": 0, "no_solution": 1, "timed_out": 2}
"""Scalar code of a solve status in ``/solves/<model>/result/status``."""

TRAIL_COLORS = {"target": (255, 90, 60), "achieved": (60, 160, 255)}
"""Target orange-red, tip blue: the trails, the labelled dots and the 3D view's title agree."""

LABELS = {"target": "target", "achieved": "tip"}

JOINT_COLORS = (
    (31, 119, 180), (255, 127, 14), (44, 160, 44), (214, 39, 40), (148, 103, 189),
    (140, 86, 75), (227, 119, 194), (127, 127, 127), (188, 189, 34), (23, 190, 207),
)  # fmt: skip
"""One colour per joint (Tableau 10, cycled): neighbours in the list are far apart in hue."""

STEADY_SAMPLES = 20_000
"""Error samples kept per session for the steady-state scale (the most recent ones)."""


def joint_colors(n: int) -> list[tuple[int, int, int]]:
    """``n`` joint colours (:data:`JOINT_COLORS`, cycled)."""
    return [JOINT_COLORS[i % len(JOINT_COLORS)] for i in range(n)]


def _log_label(rec: rr.RecordingStream, entity: str, frame: str, name: str) -> None:
    """Static: a dot labelled with ``LABELS[name]`` in its colour at the frame ``frame``."""
    rec.log(
        entity,
        rr.CoordinateFrame(frame),
        rr.Points3D([[0.0, 0.0, 0.0]], labels=[LABELS[name]], colors=[TRAIL_COLORS[name]],
                    radii=[0.012], show_labels=True),
        static=True,
    )  # fmt: skip


def _log_axes(rec: rr.RecordingStream, entity: str, frame: str) -> None:
    """Static: ``entity`` is drawn as red-green-blue axes at the named frame ``frame``."""
    rec.log(entity, rr.CoordinateFrame(frame), rr.TransformAxes3D(AXIS_LENGTH), static=True)


def _log_series(
    rec: rr.RecordingStream, entity: str, names: str | list[str], colors: Any = None
) -> None:
    rec.log(entity, rr.SeriesLines(names=names, colors=colors), static=True)


def _pose_arrays(pose: pin.SE3) -> tuple[np.ndarray, np.ndarray]:
    """Position (3,) [m] and quaternion x, y, z, w (4,) of a pose."""
    pos, quat = pose_to_lists(pose)
    return np.asarray(pos), np.asarray(quat)


class SessionView:
    """Everything logged for one streaming session.

    Args:
        rec: the recording.
        session: session id.
        robot: the model the session runs on (None: poses and plots, no robot).
        urdf: its URDF file (None for uploaded models: a skeleton is drawn).
        joint_names: joint names of the records.
        robot_rate_hz: rate of the 3D updates [Hz] (plots get every tick).

    Attributes:
        reach: the arm's reach [m] for framing the 3D view (None until known).
        path_lo, path_hi: corners (3,) [m] of the box holding every target and tip position so
            far (None before the first), for framing the 3D view on the path.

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
        self.root = root = f"sessions/{session}"
        self.reach: float | None = robot_reach(robot) if robot is not None else None
        self.robot: RobotView | NoRobot = (
            RobotView(rec, root, f"{session}/", robot, urdf)
            if robot is not None
            else NoRobot(f"{session}/world")
        )
        self._frames = {"target": f"{session}/ik_target", "achieved": f"{session}/ik_achieved"}
        self.path_lo: np.ndarray | None = None
        self.path_hi: np.ndarray | None = None
        self._steady: dict[str, collections.deque[float]] = {
            k: collections.deque(maxlen=STEADY_SAMPLES) for k in ("position", "rotation")
        }
        trail_len = max(2, int(TRAIL_S * robot_rate_hz))
        self._trails: dict[str, collections.deque[np.ndarray]] = {}
        for name, frame in self._frames.items():
            _log_axes(rec, f"{root}/{name}", frame)
            _log_label(rec, f"{root}/{name}/label", frame, name)
            self._trails[name] = collections.deque(maxlen=trail_len)
            rec.log(
                f"{root}/trail/{name}",
                rr.CoordinateFrame(self.robot.root_frame),
                rr.LineStrips3D.from_fields(colors=[TRAIL_COLORS[name]], radii=[0.002]),
                static=True,
            )
        kinds = {j.name: j.type for j in robot.joints} if robot is not None else {}
        names = [f"{n} [{'m' if kinds.get(n) == 'prismatic' else 'rad'}]" for n in joint_names]
        colors = joint_colors(len(names))
        _log_series(rec, f"{root}/joints/q", names, colors)
        _log_series(rec, f"{root}/joints/dq", [f"{n}/s" for n in names], colors)
        _log_series(rec, f"{root}/error/position", "position error [mm]", [TRAIL_COLORS["target"]])
        _log_series(rec, f"{root}/error/rotation", "rotation error [deg]", [(148, 103, 189)])
        _log_series(rec, f"{root}/timing/lateness", "tick lateness [s]")
        _log_series(rec, f"{root}/timing/target_age", "target age [s]")
        _log_series(rec, f"{root}/cond", "Jacobian condition number")
        _log_series(rec, f"{root}/collision/min_distance", "closest collision pair [m]")

    def rows_3d(self, t: np.ndarray) -> np.ndarray:
        """Indices of the rows drawn in 3D: the first row of each ``1 / robot_rate_hz`` slot.

        Args:
            t: (N,) session time of the rows [s], increasing; the slots continue across calls.

        """
        slot = np.floor(t * self._robot_rate).astype(np.int64)
        prev = np.concatenate([[self._last_slot], slot[:-1]])
        if slot.size:
            self._last_slot = int(slot[-1])
        return np.flatnonzero(slot != prev)

    def send(self, cols: SessionColumns) -> None:
        """Send one flush of a session's records (plots: every row; 3D: at ``robot_rate_hz``)."""
        rec, root = self._rec, self.root
        index = Index.of(
            sequences={"tick": cols.tick},
            durations_ns={"session_time": np.round(cols.t * 1e9)},
            timestamps_ns={"time": cols.stamp_ns},
        )
        pos_mm, rot_deg = 1e3 * cols.pos_err, np.degrees(cols.rot_err)
        send_scalars(rec, f"{root}/error/position", index, pos_mm)
        send_scalars(rec, f"{root}/error/rotation", index, rot_deg)
        for name, values in (("position", pos_mm), ("rotation", rot_deg)):
            self._steady[name].extend(values[np.isfinite(values)].tolist())
        send_scalars(rec, f"{root}/timing/lateness", index, cols.lateness_s)
        send_scalars(rec, f"{root}/cond", index, cols.cond)
        send_scalars(rec, f"{root}/joints/q", index, cols.q)
        send_scalars(rec, f"{root}/joints/dq", index, cols.dq)
        if np.isfinite(cols.min_distance).any():
            send_scalars(rec, f"{root}/collision/min_distance", index, cols.min_distance)
        if cols.age_rows.size:
            send_scalars(
                rec, f"{root}/timing/target_age", index.at(cols.age_rows), cols.target_age_s
            )
        if self.reach is None and len(cols):
            self.reach = float(np.linalg.norm(cols.achieved_pos[0]))
        self._grow_path(cols.achieved_pos, cols.target_pos)
        rows = self.rows_3d(cols.t)
        if rows.size:
            self._send_3d(cols, index, rows)
        if cols.state_rows:
            at = np.asarray(cols.state_rows, dtype=np.int64)
            texts = [f"tick {int(cols.tick[i])}: {s}" for i, s in zip(at, cols.states, strict=True)]
            send_texts(rec, f"{root}/state", index.at(at), texts, ["INFO"] * len(texts))

    def _grow_path(self, *points: np.ndarray) -> None:
        pts = np.concatenate([p.reshape(-1, 3) for p in points])
        pts = pts[np.all(np.isfinite(pts), axis=1)]
        if not pts.size:
            return
        lo, hi = pts.min(axis=0), pts.max(axis=0)
        self.path_lo = lo if self.path_lo is None else np.minimum(self.path_lo, lo)
        self.path_hi = hi if self.path_hi is None else np.maximum(self.path_hi, hi)

    def steady_range(self, name: str) -> tuple[float, float] | None:
        """The y range of the steady-state view of ``error/<name>`` (mm or deg), or None.

        ``[0, 4 * median]`` of the errors so far: the start and halt transients (a few hundred
        ticks out of thousands) do not move the median, so the steady error fills the view.
        """
        values = self._steady[name]
        if len(values) < 10:
            return None
        median = float(np.median(np.fromiter(values, dtype=np.float64)))
        return (0.0, max(4.0 * median, 1e-6))

    def _send_3d(self, cols: SessionColumns, index: Index, rows: np.ndarray) -> None:
        """Tip and target axes, their trails and the robot at the given rows."""
        rec, root, base = self._rec, self.root, self.robot.root_frame
        at = index.at(rows)
        send_transforms(
            rec,
            f"{root}/achieved",
            at,
            cols.achieved_pos[rows],
            cols.achieved_quat[rows],
            base,
            self._frames["achieved"],
        )
        keep = np.isin(cols.target_rows, rows)
        if keep.any():
            send_transforms(
                rec,
                f"{root}/target",
                index.at(cols.target_rows[keep]),
                cols.target_pos[keep],
                cols.target_quat[keep],
                base,
                self._frames["target"],
            )
        target_at = dict(zip(cols.target_rows.tolist(), cols.target_pos, strict=True))
        strips: dict[str, list[np.ndarray]] = {name: [] for name in self._trails}
        for r in rows.tolist():
            self._trails["achieved"].append(cols.achieved_pos[r])
            if r in target_at:
                self._trails["target"].append(target_at[r])
            for name, trail in self._trails.items():
                strips[name].append(np.asarray(trail).reshape(-1, 3))
        for name, points in strips.items():
            send_strips(rec, f"{root}/trail/{name}", at, points)
        self.robot.send(cols.q[rows], at)


class SolveView:
    """Everything logged for the solves of one model.

    Args:
        rec: the recording.
        robot: the model.
        urdf: its URDF file, or None (a skeleton is drawn).

    Attributes:
        reach: the arm's reach [m] for framing the 3D view.

    """

    def __init__(self, rec: rr.RecordingStream, robot: RobotModel, urdf: Path | None) -> None:
        self._rec = rec
        self._model = robot
        self._data = robot.model.createData()
        self.model = robot.id
        self.root = root = f"solves/{robot.id}"
        self.reach: float | None = robot_reach(robot)
        self.robot = RobotView(rec, root, f"{root}/", robot, urdf)
        self._frames = {"target": f"{root}/ik_target", "achieved": f"{root}/ik_achieved"}
        for name, frame in self._frames.items():
            _log_axes(rec, f"{root}/{name}", frame)
        conv = f"{root}/convergence"
        _log_series(rec, f"{conv}/position_error", "position error [m]")
        _log_series(rec, f"{conv}/rotation_error", "rotation error [rad]")
        _log_series(rec, f"{conv}/damping", "damping")
        _log_series(rec, f"{conv}/attempt", "attempt (restart index)")
        res = f"{root}/result"
        for entity, name in (
            ("solve_time_ms", "solve time [ms]"),
            ("status", "status (0 solved, 1 no solution, 2 timed out)"),
            ("restarts", "restarts"),
            ("iterations", "iterations"),
            ("position_residual", "position residual [m]"),
            ("rotation_residual", "rotation residual [rad]"),
        ):
            rec.log(f"{res}/{entity}", rr.SeriesPoints(names=name), static=True)

    def send(
        self, request: int, first_step: int, result: SolveResult, target: pin.SE3 | None
    ) -> int:
        """Send one solve.

        Args:
            request: its index on the ``request`` timeline.
            first_step: ``solver_iteration`` of its first iteration.
            result: the result; its ``trace`` (one record per iteration, when solved with
                ``record=True``) gives the convergence plots.
            target: the target pose (drawn as axes), or None.

        Returns:
            The number of ``solver_iteration`` steps it took (at least 1).

        """
        rec, root = self._rec, self.root
        trace = np.array(
            [(r.attempt, r.position_error, r.rotation_error, r.damping) for r in result.trace],
            dtype=np.float64,
        ).reshape(-1, 4)
        k = trace.shape[0]
        steps = max(k, 1)
        # The per-request data sits on `request` and, at the request's last iteration, on
        # `solver_iteration`: the 3D view and the summaries follow the convergence plots.
        req = Index.of(
            sequences={"request": [request], "solver_iteration": [first_step + steps - 1]}
        )
        if k:
            it = Index.of(
                sequences={
                    "request": np.full(k, request),
                    "iteration": np.arange(k),
                    "solver_iteration": first_step + np.arange(k),
                }
            )
            for col, name in enumerate(("attempt", "position_error", "rotation_error", "damping")):
                send_scalars(rec, f"{root}/convergence/{name}", it, trace[:, col])
        res = f"{root}/result"
        status = result.status.value
        ms = 1e3 * result.elapsed_s
        for name, value in (
            ("solve_time_ms", ms),
            ("status", float(STATUS_CODE.get(status, -1))),
            ("restarts", float(result.restarts)),
            ("iterations", float(result.iterations)),
            ("position_residual", result.position_residual),
            ("rotation_residual", result.rotation_residual),
        ):
            send_scalars(rec, f"{res}/{name}", req, np.array([value]))
        text = (
            f"request {request}: {status} in {ms:.3f} ms, {result.iterations} iterations, "
            f"{result.restarts} restarts, residual {result.position_residual:.3g} m / "
            f"{result.rotation_residual:.3g} rad (tip {result.tip})"
        )
        send_texts(rec, f"{res}/log", req, [text], ["INFO" if status == "solved" else "WARN"])
        values = np.asarray(result.values, dtype=np.float64)
        self.robot.send(values.reshape(1, -1), req)
        robot, data = self._model, self._data
        pin.forwardKinematics(robot.model, data, robot.to_q(values))
        tip = pin.updateFramePlacement(robot.model, data, robot.frame_id(result.tip))
        poses = {"achieved": tip} if target is None else {"achieved": tip, "target": target}
        for name, pose in poses.items():
            pos, quat = _pose_arrays(pose)
            send_transforms(
                rec, f"{root}/{name}", req, pos, quat, self.robot.root_frame, self._frames[name]
            )
        return steps
