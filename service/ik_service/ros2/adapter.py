"""The adapter's zenoh side: a ROS 2 node with ``compute_ik`` and ``compute_fk`` servers.

:meth:`Ros2Adapter.start` (after :meth:`IKService.start`, on the service's zenoh session):

1. the node token ``@ros2_lv/<D>/<zid>/0/0/NN/%/<ns>/<node>``;
2. per service, a *complete* queryable on ``<D>/<name>/<dds type>/<RIHS01>`` (rmw_zenoh clients
   query with target ALL_COMPLETE: a non-complete queryable is never reached), then its ``SS``
   token (13 components, QoS ``::,10:,:,:,,``), so ``ros2 service list`` shows the server only
   once it answers.

Every query gets exactly one reply, on the data key, with the request's attachment echoed (same
sequence number and client GID, a new timestamp, the form received) -- except a query whose
attachment is missing or malformed, which is dropped unanswered as rmw_zenoh's own server does
(without a sequence number a ROS client cannot match a reply). A payload that does not decode is
answered ``FAILURE``.

``compute_ik`` goes through the service's own solve path (:class:`~ik_service.wire.solves.Solves`:
its limits, the in-process first pass, the worker pool and its round-robin queue, with the ROS
client's GID as the fairness key) by handing it a :class:`LocalQuery`; ``compute_fk`` is answered
in the callback, as the service's own ``fk`` is.
"""

from __future__ import annotations

import contextlib
import logging
import threading
from collections.abc import Callable
from types import SimpleNamespace
from typing import Any

import zenoh
from ik_contract import keys

from ik_service.ros2 import idl, moveit, rmw
from ik_service.ros2.cdr import Codec
from ik_service.ros2.config import Ros2Config
from ik_service.ros2.streams import Streams
from ik_service.wire import codec as wire_codec

log = logging.getLogger("ik_service.ros2")

IK = "moveit_msgs/srv/GetPositionIK"
FK = "moveit_msgs/srv/GetPositionFK"
STREAM_TYPES = (
    "std_msgs/msg/Float64MultiArray",
    "trajectory_msgs/msg/JointTrajectory",
    "sensor_msgs/msg/JointState",
    "geometry_msgs/msg/PoseStamped",
)


class LocalQuery:
    """What :class:`~ik_service.wire.solves.Solves` uses of a ``zenoh.Query``, made in process.

    ``done(payload)`` is called exactly once: with the first reply's bytes, or with None when
    the query is dropped unanswered.
    """

    def __init__(self, payload: bytes, client: str, done: Callable[[bytes | None], None]) -> None:
        self.payload = zenoh.ZBytes(payload)
        self.key_expr = zenoh.KeyExpr(keys.svc("ros2", "solve"))
        self.source_info = SimpleNamespace(source_id=SimpleNamespace(zid=client))
        self._done: Callable[[bytes | None], None] | None = done
        self._lock = threading.Lock()

    def _finish(self, payload: bytes | None) -> None:
        with self._lock:
            done, self._done = self._done, None
        if done is not None:
            done(payload)

    def reply(self, _key: Any, payload: Any, **_kw: Any) -> None:
        """The one reply (later ones are ignored)."""
        self._finish(bytes(payload))

    def reply_err(self, payload: Any, **_kw: Any) -> None:
        """An error reply: answered like a reply (the envelope carries the code)."""
        self._finish(bytes(payload))

    def drop(self) -> None:
        """Finalise: unanswered so far means ``done(None)``."""
        self._finish(None)


class Ros2Adapter:
    """The ROS 2 node of one service instance (see the module docstring).

    Args:
        config: the ``[ros2]`` settings.
        service: the started :class:`~ik_service.wire.service.IKService`.
    """

    def __init__(self, config: Ros2Config, service: Any) -> None:
        self.config = config
        self.service = service
        self.codec = Codec(
            [f"{IK}_Request", f"{IK}_Response", f"{FK}_Request", f"{FK}_Response", *STREAM_TYPES]
        )
        self.zid = ""
        self.tokens: list[str] = []  # the node's and the servers' (sessions' go with them)
        self._entities: list[Any] = []
        self._next_entity = 1
        self._lock = threading.Lock()
        self.streams: Any = None

    # -- life cycle ------------------------------------------------------------------------------

    def start(self) -> None:
        """Declare the node token, then each server's queryable and its token."""
        z = self.service.session
        if z is None:
            raise RuntimeError("start the service before the ROS 2 adapter")
        self.zid = str(z.zid())
        cfg = self.config
        self._token(rmw.node_token(cfg.domain_id, self.zid, 0, cfg.namespace, cfg.node_name))
        for which, srv, handler in (
            ("compute_ik", IK, self._on_ik),
            ("compute_fk", FK, self._on_fk),
        ):
            name = cfg.service_name(which)
            dds, h = idl.dds_type_name(srv), idl.type_hash(srv)
            key = rmw.data_key(cfg.domain_id, name, dds, h)
            self._entities.append(
                z.declare_queryable(key, self._guard(handler, zenoh.KeyExpr(key)), complete=True)
            )
            self._token(self.entity_token("SS", name, srv, rmw.SERVICE_QOS))
            log.info("ros2 service up", extra={"service": name, "type": srv, "key": key})
        self.streams = Streams(self)
        self.service.sessions.ros2 = self.streams

    def close(self) -> None:
        """Stop taking sessions; the tokens and queryables go when the service closes zenoh.

        As in ``IKService.close``: closing the session withdraws everything at once, where
        undeclaring queryables one by one left peers behind a router with a stale route.
        """
        if self.streams is not None:
            self.service.sessions.ros2 = None
            self.streams.close()
        self._entities.clear()

    def entity_token(self, kind: str, name: str, ros_type: str, qos: str) -> str:
        """A new entity's token string (a fresh entity id of this node)."""
        with self._lock:
            eid, self._next_entity = self._next_entity, self._next_entity + 1
        cfg = self.config
        return rmw.entity_token(
            cfg.domain_id,
            self.zid,
            0,
            eid,
            kind,
            cfg.namespace,
            cfg.node_name,
            name,
            idl.dds_type_name(ros_type),
            idl.type_hash(ros_type),
            qos,
        )

    def _token(self, key: str) -> Any:
        self.tokens.append(key)
        token = self.service.session.liveliness().declare_token(key)
        self._entities.append(token)
        return token

    # -- queries ---------------------------------------------------------------------------------

    def _guard(self, handler: Callable[..., None], key: Any) -> Callable[[zenoh.Query], None]:
        def callback(query: zenoh.Query) -> None:
            try:
                att = rmw.decode_attachment(
                    None if query.attachment is None else query.attachment.to_bytes()
                )
            except ValueError as exc:
                log.warning("ros2 query without a valid attachment dropped: %s", exc)
                query.drop()
                return
            try:
                handler(query, key, att)
            except Exception:
                log.exception("ros2 handler failed for %s", key)
                self._reply_failure(query, key, att)

        return callback

    def _reply(
        self, query: zenoh.Query, key: Any, att: rmw.Attachment, name: str, msg: Any
    ) -> None:
        try:
            query.reply(
                key,
                self.codec.encode(name, msg),
                attachment=rmw.encode_attachment(att.seq, att.gid, form=att.form),
            )
        finally:
            query.drop()

    def _reply_failure(self, query: zenoh.Query, key: Any, att: rmw.Attachment) -> None:
        srv = FK if "GetPositionFK" in str(key) else IK
        resp = self.codec.new(f"{srv}_Response")
        resp.error_code.val = moveit.MoveItCode.FAILURE
        resp.error_code.message = "the request could not be decoded or handled"
        resp.error_code.source = moveit.SOURCE
        with contextlib.suppress(Exception):
            self._reply(query, key, att, f"{srv}_Response", resp)

    def _decode(self, query: zenoh.Query, name: str) -> Any:
        raw = b"" if query.payload is None else query.payload.to_bytes()
        if len(raw) > self.service.limits.max_payload_bytes:
            raise ValueError(f"payload of {len(raw)} bytes")
        return self.codec.decode(name, raw)

    def _on_fk(self, query: zenoh.Query, key: Any, att: rmw.Attachment) -> None:
        req = self._decode(query, f"{FK}_Request")
        resp = moveit.fk_response(
            self.codec, f"{FK}_Response", req, self.config, self.service.registry
        )
        self._reply(query, key, att, f"{FK}_Response", resp)

    def _on_ik(self, query: zenoh.Query, key: Any, att: rmw.Attachment) -> None:
        req = self._decode(query, f"{IK}_Request")
        svc = self.service
        name = f"{IK}_Response"
        try:
            call = moveit.ik_call(req, self.config, svc.registry, svc.limits)
        except moveit.Refusal as exc:
            self._reply(
                query, key, att, name, moveit.ik_response(self.codec, name, None, exc, None)
            )
            return
        robot = svc.registry.get(call.model)

        def done(payload: bytes | None) -> None:
            reply = None
            if payload is not None:
                try:
                    reply = wire_codec.decode(payload, len(payload))
                except Exception:
                    log.exception("undecodable solve reply")
            try:
                self._reply(
                    query, key, att, name, moveit.ik_response(self.codec, name, reply, None, robot)
                )
            except Exception:
                log.exception("ros2 compute_ik reply failed")

        local = LocalQuery(wire_codec.encode(call.request), att.gid.hex(), done)
        svc.solves.on_solve(local, call.model, None)


__all__ = ["FK", "IK", "LocalQuery", "Ros2Adapter"]
