"""Zenoh glue of streaming differential-IK sessions: open, update, close, and the streams.

The service routes ``svc/session/{open,close,update}`` queries here (:meth:`SessionManager.handle`
takes a decoded request and returns the reply map). Opening a session declares, *before* the
reply is sent:

- publishers of its ``ref`` and ``status`` streams (congestion control DROP, express);
- subscribers of its ``target`` and ``state`` streams (callbacks that parse through the codec and
  fill the session's latest-value slots);
- a liveliness subscriber on its client's token ``.../alive/<digest>``: the opening client
  declares it after the reply; when it vanishes (the client closed its zenoh session, was killed,
  or is out of reach) the session halts and closes. A client that never declares it within
  ``liveliness_grace`` loses the session too.

Ticks run in :class:`~ik_service.diffik.Scheduler` threads (``[sessions] threads``, one by
default, serving every session of the process); :mod:`ik_service.diffik` has the math and the
state machine and never sees zenoh. The constructor only stores; :meth:`SessionManager.start`
starts the threads and makes the process-wide settings (switch interval, ``gc.freeze``).
"""

from __future__ import annotations

import gc
import hashlib
import itertools
import logging
import queue
import secrets
import sys
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any

import zenoh
from ik_contract import keys
from ik_contract.codes import Code

from ik_service import errors
from ik_service.collision import CollisionChecker
from ik_service.diffik import Scheduler, Session, SessionParams
from ik_service.diffik.collisions import CollisionGuard
from ik_service.diffik.records import TickRecord
from ik_service.diffik.tick import warmup
from ik_service.models.registry import Registry
from ik_service.solver.types import pose_to_lists
from ik_service.wire import codec
from ik_service.wire.config import Limits, SessionsConfig
from ik_service.wire.oplog import sessions_log

log = logging.getLogger(__name__)

ENCODING = zenoh.Encoding(codec.ENCODING)

OPEN_PARAM_FIELDS = (
    "tip", "rate_hz", "tau", "damping", "velocity_scale", "limit_margin", "stale_timeout",
    "halt_time", "max_acceleration", "idle_timeout", "liveliness_grace", "solver",
    "exact_jacobian", "avoid_collisions", "collision_margin",
)  # fmt: skip
"""Top-level fields of an open request that are session parameters (see ``SessionParams``)."""

RowSink = Callable[[TickRecord], None]
RowFactory = Callable[[str, str], RowSink | None]
"""``factory(model, sid) -> hook`` or None: how a tracer attaches to new sessions; the hook takes
one tick record per tick (``Session(on_tick=hook)``)."""

TickHook = Callable[[Any, int, int], None]
"""The schedulers' ``on_tick(session, lateness_ns, compute_ns)`` (for timing benchmarks)."""


def session_keys(model: str, sid: str, token: str) -> dict[str, str]:
    """The stream keys of one session, and its client's liveliness key (``alive``).

    The liveliness key ends in a digest of the session token (:func:`alive_suffix`): only who
    holds the token, or may see liveliness declarations under ``sess/``, can name it.
    """
    out = {name: keys.stream(model, sid, name) for name in keys.STREAMS}
    out["alive"] = keys.session_alive(model, sid, alive_suffix(token))
    return out


def alive_suffix(token: str) -> str:
    """The last chunk of a session's liveliness key: 32 hex digits of ``sha256(token)``."""
    return hashlib.sha256(token.encode()).hexdigest()[:32]


def new_token() -> str:
    """A session ownership secret: 192 random bits, URL-safe base64 (32 characters)."""
    return secrets.token_urlsafe(24)


@dataclass
class _Live:
    """A session and the zenoh entities declared for it."""

    session: Session
    model: str
    token: str
    entities: list[Any] = field(default_factory=list)


class SessionManager:
    """Opens, updates and closes sessions; owns their zenoh entities and the tick schedulers.

    Args:
        registry: the service's models.
        config: the ``[sessions]`` settings.
        limits: the service's limits (``max_payload_bytes``).

    Attributes:
        row_factory: a tracer's per-session hook factory (set before :meth:`start`), or None.
        on_session_closed: called with a session id once it closed, or None.
        tick_hook: the schedulers' timing hook, or None.
    """

    def __init__(self, registry: Registry, config: SessionsConfig, limits: Limits) -> None:
        self.registry = registry
        self.config = config
        self.limits = limits
        self.row_factory: RowFactory | None = None
        self.on_session_closed: Callable[[str], None] | None = None
        self.tick_hook: TickHook | None = None
        self.checkers: Callable[[str], CollisionChecker] | None = None
        """``checkers(model)``: a new collision checker of the model and its scene."""
        self.ros2: Any = None  # ik_service.ros2.streams.Streams when the ROS 2 adapter runs
        self.zsession: zenoh.Session | None = None
        self._schedulers: list[Scheduler] = []
        self._rr = itertools.cycle(range(config.threads))
        self._live: dict[str, _Live] = {}
        self._lock = threading.Lock()
        self._reaper_q: queue.Queue[_Live | None] = queue.Queue()
        self._reaper: threading.Thread | None = None

    def start(self, session: zenoh.Session) -> None:
        """Start the tick threads and the reaper; set the process-wide switch interval.

        Also warms the tick kernels and freezes the objects alive now out of the garbage
        collector's scans (models, zenoh, numba), so ticks pay for neither.
        """
        self.zsession = session
        sys.setswitchinterval(self.config.switch_interval)
        warmup()
        gc.freeze()
        rt = self.config.realtime_priority or None
        self._schedulers = [
            Scheduler(name=f"diffik-ticks-{i}", realtime_priority=rt, on_tick=self.tick_hook)
            for i in range(self.config.threads)
        ]
        for s in self._schedulers:
            s.start()
        self._reaper = threading.Thread(target=self._reap, name="session-reaper", daemon=True)
        self._reaper.start()

    @property
    def session_ids(self) -> list[str]:
        """Ids of the open sessions."""
        with self._lock:
            return list(self._live)

    def handle(self, kind: str, model: str, request: Any) -> dict[str, Any]:
        """Handle one decoded session request; always returns a reply map (never raises).

        Args:
            kind: ``open``, ``close`` or ``update``.
            model: the ``<model>`` of the query's key.
            request: the decoded request.
        """
        rid = codec.request_id_of(request)
        try:
            if kind not in keys.SESSION_QUERIES:
                valid = list(keys.SESSION_QUERIES)
                raise errors.MalformedRequest(f"unknown session query '{kind}'; valid: {valid}")
            checked = codec.check(request, f"session_{kind}_request")
            body = getattr(self, f"_{kind}")(model, checked)
            return codec.body(rid, Code.SUCCESS, "", **body)
        except errors.IKError as exc:
            return codec.error_body(rid, exc)
        except Exception as exc:  # never crash the service on a request
            log.exception("session %s request failed", kind)
            return codec.error_body(rid, exc)

    def shutdown(self, timeout: float = 2.0) -> None:
        """Close every session (halting them), stop the schedulers and undeclare everything."""
        for live in list(self._live.values()):
            live.session.request_close("service_shutdown")
        end = threading.Event()
        for _ in range(int(timeout / 0.02)):
            if not self._live:
                break
            end.wait(0.02)
        for s in self._schedulers:
            s.stop()
        for live in list(self._live.values()):
            self._undeclare(live)
        self._live.clear()
        if self._reaper is not None:
            self._reaper_q.put(None)

    def close_model(self, model: str, reason: str) -> int:
        """Close every open session of one model (each halts smoothly first); how many.

        Args:
            model: the model id (unregistered or replaced).
            reason: the ``reason`` their final status reports, e.g. ``model_unregistered``.
        """
        with self._lock:
            lives = [lv for lv in self._live.values() if lv.model == model]
        for lv in lives:
            lv.session.request_close(reason)
        return len(lives)

    # -- request handlers ------------------------------------------------------------------------

    def _open(self, model: str, req: dict[str, Any]) -> dict[str, Any]:
        z = self.zsession
        if z is None:
            raise errors.Busy("the service is starting; retry")
        robot = self.registry.get(model)
        params = SessionParams.from_dict({k: req[k] for k in OPEN_PARAM_FIELDS if k in req})
        params = SessionParams.from_dict({"tip": robot.check_tip(params.tip)}, base=params)
        initial = None
        if "initial" in req:
            joints = req["initial"]
            initial = robot.values_from_named(joints["name"], joints["position"], "initial")
        tasks = codec.session_tasks(robot, req)
        if "ros2" in req and self.ros2 is None:
            raise errors.InvalidOptions("'ros2' streams need the service started with --ros2")
        with self._lock:
            if len(self._live) >= self.config.max_sessions:
                raise errors.SessionLimit(self.config.max_sessions)
            sid = secrets.token_hex(6)
            while sid in self._live:
                sid = secrets.token_hex(6)
        token = new_token()
        skeys = session_keys(model, sid, token)
        entities: list[Any] = []
        try:
            live = self._declare(z, model, sid, token, skeys, robot, params, initial, entities)
            if tasks is not None:  # before the first tick
                live.session.core.set_tasks(tasks)
            if "ros2" in req:  # the adapter's streams ride on this session's state/ref keys
                entities += self.ros2.attach(token, skeys, robot, params.rate_hz, req["ros2"])
        except BaseException:
            for e in entities:
                _undeclare_quietly(e)
            raise
        sess = live.session
        if params.avoid_collisions:
            try:
                sess.core.collisions = self._collision_guard(model, params, sess.core.q)
            except BaseException:
                for e in entities:
                    _undeclare_quietly(e)
                raise
        reply = {  # read before the first tick: the tick thread owns the reference from then on
            "session": sid,
            "token": token,
            "model": model,
            "keys": skeys,
            "params": sess.params.to_dict(),
            "limits": {
                "lower": codec.finite_or_none(sess.core.lo),
                "upper": codec.finite_or_none(sess.core.hi),
                "velocity": sess.core.vmax.tolist(),
                "acceleration": sess.core.amax.tolist(),
            },
            "state": sess.state.value,
        }
        if initial is not None:  # else no reference exists until the robot's measured joints
            position, orientation = pose_to_lists(sess.core.pose())
            reply["joints"] = {"name": robot.joint_names, "position": sess.core.q.tolist()}
            reply["pose"] = {"position": position, "orientation": orientation}
        with self._lock:
            self._live[sid] = live
        self._schedulers[next(self._rr)].add(sess)
        p = sess.params
        sessions_log.info(f"session {sid} opened on {model} ({sess.state.value})", extra={
            "session": sid, "model": model, "tip": p.tip, "rate_hz": p.rate_hz,
            "solver": p.solver, "state": sess.state.value, "initial": initial is not None,
        })  # fmt: skip
        return reply

    def _declare(
        self,
        z: zenoh.Session,
        model: str,
        sid: str,
        token: str,
        skeys: dict[str, str],
        robot: Any,
        params: SessionParams,
        initial: Any,
        entities: list[Any],
    ) -> _Live:
        """The session and its zenoh entities (appended to ``entities`` as they are declared)."""
        drop = zenoh.CongestionControl.DROP
        pub_ref = z.declare_publisher(skeys["ref"], encoding=ENCODING, congestion_control=drop,
                                      priority=zenoh.Priority.REAL_TIME, express=True)  # fmt: skip
        entities.append(pub_ref)
        pub_status = z.declare_publisher(skeys["status"], encoding=ENCODING,
                                         congestion_control=drop,
                                         priority=zenoh.Priority.INTERACTIVE_HIGH,
                                         express=True)  # fmt: skip
        entities.append(pub_status)
        on_tick = self.row_factory(model, sid) if self.row_factory is not None else None
        box: list[_Live] = []
        sess = Session(
            sid, model, robot, params, initial,
            publish_ref=lambda ref: pub_ref.put(codec.encode(codec.ref_message(ref))),
            publish_status=lambda st: pub_status.put(codec.encode(codec.status_message(st))),
            on_tick=on_tick, on_closed=lambda s: self._closed(box[0]), require_liveliness=True,
        )  # fmt: skip
        live = _Live(sess, model, token, entities)
        box.append(live)

        def on_target(sample: zenoh.Sample) -> None:
            try:
                cmd = codec.target_command(codec.stream(sample.payload.to_bytes(), "target", token))
                if cmd.others:  # the further tips' targets, bounded like the tip's own
                    if sess.core.tasks is None:
                        raise errors.InvalidTarget("this session steers no further tips")
                    sess.core.tasks.check(cmd.others)
            except (codec.Rejected, errors.IKError) as exc:
                sess.reject(str(exc))
            else:
                sess.offer_target(cmd)

        def on_state(sample: zenoh.Sample) -> None:
            try:
                msg = codec.stream(sample.payload.to_bytes(), "state", token)
                seq, values = codec.state_values(robot, msg)
            except (codec.Rejected, errors.IKError) as exc:
                sess.reject(str(exc))
            else:
                sess.offer_state(seq, values)

        def on_alive(sample: zenoh.Sample) -> None:
            sess.client_alive(sample.kind == zenoh.SampleKind.PUT)

        entities.append(z.declare_subscriber(skeys["target"], on_target))
        entities.append(z.declare_subscriber(skeys["state"], on_state))
        entities.append(z.liveliness().declare_subscriber(skeys["alive"], on_alive, history=True))
        return live

    def _close(self, model: str, req: dict[str, Any]) -> dict[str, Any]:
        sess = self._find(model, req["session"], req)
        sess.request_close("closed_by_client")
        return {"session": sess.sid, "state": "closing"}

    def _collision_guard(self, model: str, params: SessionParams, q: Any) -> CollisionGuard:
        """The collision guard of a new session (its scene as it is now).

        Raises:
            InvalidOptions: the service has no scenes.
            InvalidSeed: the initial joints do not keep the margin (the pair is named).
        """
        if self.checkers is None:
            raise errors.InvalidOptions("avoid_collisions: this service has no collision models")
        guard = CollisionGuard(self.checkers(model), params.collision_margin)
        if not guard.clear(q):
            assert guard.last is not None
            raise errors.InvalidSeed(
                f"the initial joints bring {guard.last.describe()}, within the collision margin "
                f"{params.collision_margin:g} m: start the session from a collision-free pose"
            )
        return guard

    def _update(self, model: str, req: dict[str, Any]) -> dict[str, Any]:
        fixed = sorted({"avoid_collisions", "collision_margin"} & set(req.get("params") or {}))
        if fixed:
            raise errors.InvalidOptions(f"{fixed} can only be set when the session opens")
        sess = self._find(model, req["session"], req)
        params = sess.update(req.get("params") or {})
        action = req.get("action")
        if action == "pause":
            sess.pause()
        elif action == "resume":
            sess.resume()
        return {"session": sess.sid, "params": params.to_dict(), "action": action}

    def _find(self, model: str, sid: str, request: dict[str, Any]) -> Session:
        """The open session ``sid`` of ``model``, if ``request`` carries its token.

        Raises:
            UnknownSession: no such session.
            SessionTokenMismatch: the request's token is missing or wrong (nothing changes).
        """
        live = self._live.get(sid)
        if live is None or live.model != model:
            with self._lock:
                mine = [s for s, lv in self._live.items() if lv.model == model]
            raise errors.UnknownSession(sid, mine)
        if not codec.token_matches(request, live.token):
            live.session.reject(f"a session request without the session's token (for {sid})")
            raise errors.SessionTokenMismatch(sid)
        return live.session

    # -- closing ---------------------------------------------------------------------------------

    def _closed(self, live: _Live) -> None:
        """Session closed (scheduler thread): forget it; undeclare in the reaper thread."""
        with self._lock:
            self._live.pop(live.session.sid, None)
        self._reaper_q.put(live)
        s, c = live.session, live.session.count
        duration = (time.monotonic_ns() - s.opened_ns) / 1e9
        sessions_log.info(f"session {s.sid} closed ({s.reason}) after {duration:.1f} s", extra={
            "session": s.sid, "model": live.model, "reason": s.reason,
            "duration_s": round(duration, 3), "ticks": c.ticks, "overruns": c.overruns,
            "targets": c.targets, "states": c.states, "rejected": c.rejected, "halts": c.halts,
            "faults": c.faults, "max_lateness_ms": round(c.max_lateness_ns / 1e6, 3),
        })  # fmt: skip

    def _reap(self) -> None:
        grace = threading.Event()
        while True:
            live = self._reaper_q.get()
            if live is None:
                return
            grace.wait(0.05)  # let the final status leave before its publisher goes
            self._undeclare(live)
            if self.on_session_closed is not None:
                try:
                    self.on_session_closed(live.session.sid)
                except Exception:
                    log.exception("on_session_closed hook failed")

    @staticmethod
    def _undeclare(live: _Live) -> None:
        for e in live.entities:
            _undeclare_quietly(e)
        live.entities.clear()


def _undeclare_quietly(entity: Any) -> None:
    try:
        entity.undeclare()
    except Exception:  # already undeclared, or the zenoh session is closed
        log.debug("undeclare failed", exc_info=True)


__all__ = ["RowFactory", "SessionManager", "alive_suffix", "new_token", "session_keys"]
