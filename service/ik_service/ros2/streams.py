"""A streaming session's ROS 2 side: controller sinks, measured joints, target poses.

References go to a ros2_control controller, measured joints come from
``sensor_msgs/JointState``, optionally target poses from ``geometry_msgs/PoseStamped``.

A session opened with ``"ros2": {"controller": NAME, ...}`` (``schemas/session_open_request.json``)
gets, from :meth:`Streams.attach`, before the open reply is sent:

- a subscriber on the session's own ``ref`` stream (in process, the same zenoh session): every
  ``decimation``-th reference is published on the controller's topic, as
  ``std_msgs/Float64MultiArray`` (``kind = "forward"``: ``data`` = positions in the controller's
  joint order, ``layout`` empty) or as a one-point ``trajectory_msgs/JointTrajectory``
  (``kind = "jtc"``: ``header.stamp`` zero = start now, ``joint_names``, one point with
  ``positions`` and ``time_from_start`` = ``decimation / rate_hz``, no velocities: a JTC refuses
  a non-zero end velocity by default). Each put carries a well-formed 33-byte attachment with this
  publisher's sequence number (1, 2, ...); an ``MP`` token announces the publisher. A reference
  with a non-finite value is never published (the session withholds those already);
- ``joint_states`` (default true): a subscriber on ``[ros2] joint_states`` (``MS`` token) whose
  messages, reduced to the model's joints by name, go to the session's ``state`` stream with the
  session token: the session re-synchronises from them while idle, as from any driver. A message
  lacking a model joint, or with a non-finite value, is skipped;
- ``pose_topic``: a subscriber (``MS`` token) whose ``PoseStamped`` messages, in the model's
  base frame, go to the session's ``target`` stream (the way MoveIt Servo takes pose commands).

Everything declared here is undeclared with the session's own entities.
"""

from __future__ import annotations

import hashlib
import itertools
import logging
import math
import threading
from typing import Any

import numpy as np
import zenoh

from ik_service.errors import InvalidOptions
from ik_service.ros2 import idl, moveit, rmw
from ik_service.ros2.config import Controller
from ik_service.wire import codec as wire_codec

log = logging.getLogger("ik_service.ros2.streams")

FLOAT64_MULTI_ARRAY = "std_msgs/msg/Float64MultiArray"
JOINT_TRAJECTORY = "trajectory_msgs/msg/JointTrajectory"
JOINT_STATE = "sensor_msgs/msg/JointState"
POSE_STAMPED = "geometry_msgs/msg/PoseStamped"
SINK_TYPES = {"forward": FLOAT64_MULTI_ARRAY, "jtc": JOINT_TRAJECTORY}


class Publisher:
    """A ROS publisher: its data key, its ``MP`` token and a per-publisher sequence number."""

    def __init__(self, adapter: Any, topic: str, ros_type: str) -> None:
        z = adapter.service.session
        cfg = adapter.config
        self.ros_type = ros_type
        self.key = rmw.data_key(
            cfg.domain_id, topic, idl.dds_type_name(ros_type), idl.type_hash(ros_type)
        )
        token = adapter.entity_token("MP", topic, ros_type, rmw.TOPIC_QOS)
        self.gid = hashlib.sha256(token.encode()).digest()[:16]
        self._seq = itertools.count(1)
        self._lock = threading.Lock()
        self.publisher = z.declare_publisher(self.key)
        self.token = z.liveliness().declare_token(token)
        self.codec = adapter.codec

    def put(self, msg: Any) -> int:
        """Encode and publish one message; its sequence number."""
        data = self.codec.encode(self.ros_type, msg)
        with self._lock:
            seq = next(self._seq)
            self.publisher.put(data, attachment=rmw.encode_attachment(seq, self.gid))
        return seq

    def entities(self) -> list[Any]:
        """What to undeclare with the session."""
        return [self.token, self.publisher]


class Streams:
    """Attaches the ROS 2 streams of sessions (the session manager's ``ros2`` hook)."""

    def __init__(self, adapter: Any) -> None:
        self.adapter = adapter

    def close(self) -> None:
        """Nothing of its own: each session's entities go with the session."""

    def attach(
        self, token: str, skeys: dict[str, str], robot: Any, rate_hz: float, opts: dict[str, Any]
    ) -> list[Any]:
        """Declare one session's ROS streams; the entities to undeclare with it.

        Raises:
            InvalidOptions: an unknown controller or a controller joint the model lacks.
        """
        cfg = self.adapter.config
        z = self.adapter.service.session
        name = opts.get("controller")
        entities: list[Any] = []
        try:
            if name is not None:
                ctrl = cfg.controllers.get(name)
                if ctrl is None:
                    raise InvalidOptions(
                        f"unknown ros2 controller '{name}'; configured: {sorted(cfg.controllers)}"
                    )
                decimation = int(opts.get("decimation", 1))
                entities += self._sink(z, skeys, robot, ctrl, rate_hz, decimation)
            if opts.get("joint_states", True):
                entities += self._state_source(z, token, skeys, robot)
            if opts.get("pose_topic"):
                entities += self._pose_source(z, token, skeys, robot, str(opts["pose_topic"]))
        except BaseException:
            for e in entities:
                _undeclare(e)
            raise
        return entities

    def _sink(
        self,
        z: zenoh.Session,
        skeys: dict[str, str],
        robot: Any,
        ctrl: Controller,
        rate_hz: float,
        decimation: int,
    ) -> list[Any]:
        joints = list(ctrl.joints or robot.joint_names)
        missing = [j for j in joints if j not in robot.joint_names]
        if missing:
            raise InvalidOptions(
                f"controller '{ctrl.name}' joints {missing} are not joints of '{robot.id}'; "
                f"valid: {robot.joint_names}"
            )
        order = np.array([robot.joint_names.index(j) for j in joints])
        pub = Publisher(self.adapter, ctrl.topic, SINK_TYPES[ctrl.kind])
        codec = self.adapter.codec
        period = decimation / rate_hz
        dt = codec.new(
            "builtin_interfaces/msg/Duration", sec=int(period), nanosec=round((period % 1) * 1e9)
        )
        count = itertools.count()

        def on_ref(sample: zenoh.Sample) -> None:
            try:
                if next(count) % decimation:
                    return
                ref = wire_codec.decode(sample.payload.to_bytes(), 1 << 20)
                q = np.asarray(ref["position"], dtype=np.float64)[order]
                if q.shape != (len(joints),) or not np.all(np.isfinite(q)):
                    return
                if ctrl.kind == "forward":
                    msg = codec.new(FLOAT64_MULTI_ARRAY, data=q)
                else:
                    point = codec.new(
                        "trajectory_msgs/msg/JointTrajectoryPoint", positions=q, time_from_start=dt
                    )
                    msg = codec.new(JOINT_TRAJECTORY, joint_names=joints, points=[point])
                pub.put(msg)
            except Exception:
                log.exception("ros2 sink %s failed", ctrl.name)

        return [z.declare_subscriber(skeys["ref"], on_ref), *pub.entities()]

    def _subscribe(self, z: zenoh.Session, topic: str, ros_type: str, handle: Any) -> list[Any]:
        cfg = self.adapter.config
        key = rmw.data_key(
            cfg.domain_id, topic, idl.dds_type_name(ros_type), idl.type_hash(ros_type)
        )
        token_key = self.adapter.entity_token("MS", topic, ros_type, rmw.TOPIC_QOS)
        codec = self.adapter.codec

        def on_sample(sample: zenoh.Sample) -> None:
            try:
                handle(codec.decode(ros_type, sample.payload.to_bytes()))
            except Exception as exc:  # a malformed message is skipped, never raised into zenoh
                log.debug("ros2 %s message skipped: %s", topic, exc)

        return [z.declare_subscriber(key, on_sample), z.liveliness().declare_token(token_key)]

    def _state_source(
        self, z: zenoh.Session, token: str, skeys: dict[str, str], robot: Any
    ) -> list[Any]:
        state_pub = z.declare_publisher(skeys["state"])
        seq = itertools.count(1)
        wanted = robot.joint_names

        def handle(js: Any) -> None:
            given = dict(zip(js.name, js.position, strict=False))
            if not all(n in given and math.isfinite(given[n]) for n in wanted):
                return
            msg = {
                "v": 1,
                "seq": next(seq),
                "token": token,
                "joints": {"name": wanted, "position": [float(given[n]) for n in wanted]},
            }
            state_pub.put(wire_codec.encode(msg))

        topic = self.adapter.config.joint_states
        return [*self._subscribe(z, topic, JOINT_STATE, handle), state_pub]

    def _pose_source(
        self, z: zenoh.Session, token: str, skeys: dict[str, str], robot: Any, topic: str
    ) -> list[Any]:
        cfg = self.adapter.config
        try:
            topic = rmw.resolve(topic, cfg.namespace, cfg.node_name)
        except ValueError as exc:
            raise InvalidOptions(f"ros2.pose_topic: {exc}") from exc
        target_pub = z.declare_publisher(skeys["target"])
        frames = moveit.base_frames(robot, None)
        seq = itertools.count(1)

        def handle(ps: Any) -> None:
            if ps.header.frame_id not in frames:
                return
            p, o = ps.pose.position, ps.pose.orientation
            msg = {
                "v": 1,
                "seq": next(seq),
                "token": token,
                "pose": {"position": [p.x, p.y, p.z], "orientation": [o.x, o.y, o.z, o.w]},
            }
            target_pub.put(wire_codec.encode(msg))

        return [*self._subscribe(z, topic, POSE_STAMPED, handle), target_pub]


def _undeclare(entity: Any) -> None:
    try:
        entity.undeclare()
    except Exception:
        log.debug("undeclare failed", exc_info=True)


__all__ = ["SINK_TYPES", "Publisher", "Streams"]
