"""Zenoh glue of streaming differential-IK sessions (issue 4).

The service routes ``ik/v1/<model>/svc/session/{open,close,update}`` queries here (see
:meth:`SessionManager.handle` for decoded requests, :meth:`SessionManager.handle_query` for raw
zenoh queries, or :meth:`SessionManager.declare_queryables` to let this module declare them).
Opening a session declares, *before* the reply is sent:

- publishers ``ik/v1/<model>/sess/<sid>/ref`` and ``.../status`` (congestion control DROP, express),
- subscribers ``.../target`` and ``.../state`` (callbacks that only fill latest-value slots),
- a liveliness subscriber on ``.../alive``: the opening client declares that token after the reply;
  when it vanishes (the client closed its zenoh session or was killed) the session halts and closes.
  A client that never declares it within ``liveliness_grace`` loses the session too.

Ticks run in :class:`~ik_service.diffik.Scheduler` threads (one by default, serving every session of
the process); :mod:`ik_service.diffik` has the math and the state machine and never sees zenoh.

Run standalone (sessions only, for tests and benchmarks when the full service is not wanted)::

    python -m ik_service.wire.sessions --listen tcp/127.0.0.1:7447 --models panda
"""

from __future__ import annotations

import argparse
import gc
import hashlib
import itertools
import logging
import queue
import secrets
import signal
import sys
import threading
from collections.abc import Callable, Mapping
from dataclasses import dataclass, field
from typing import Any

import ik_schemas
import msgpack
import zenoh

from ik_service import errors
from ik_service.diffik import Scheduler, Session, SessionParams
from ik_service.diffik.tick import warmup
from ik_service.models.registry import Registry
from ik_service.solver.types import pose_to_lists
from ik_service.wire import codec
from ik_service.wire.codec import request_id_of
from ik_service.wire.codes import Code, code_of

log = logging.getLogger(__name__)

ENCODING = zenoh.Encoding("application/msgpack")
KINDS = ("open", "close", "update")
"""Session queries: ``ik/v1/<model>/svc/session/<kind>``."""

OPEN_PARAM_FIELDS = (
    "tip",
    "rate_hz",
    "tau",
    "damping",
    "velocity_scale",
    "limit_margin",
    "stale_timeout",
    "halt_time",
    "max_acceleration",
    "idle_timeout",
    "liveliness_grace",
    "solver",
    "exact_jacobian",
)
"""Top-level fields of an open request that are session parameters (see ``SessionParams``)."""

DEFAULT_REALTIME_PRIORITY = 10
"""``SCHED_FIFO`` priority of the tick threads unless configured (0 = normal policy)."""

RowSink = Callable[[tuple[Any, ...]], None]
RowFactory = Callable[[str, str], RowSink | None]
"""``factory(model, sid) -> hook`` or None: how a tracer attaches to new sessions; the hook takes
one tick record per tick (``Session(on_tick=hook)``, ``ik_service.trace.columns.TICK_FIELDS``)."""


def session_prefix(model: str, sid: str) -> str:
    """Key prefix of one session's streams."""
    return f"ik/v1/{model}/sess/{sid}"


def session_keys(model: str, sid: str, token: str) -> dict[str, str]:
    """Return the stream keys of one session (target, state, ref, status, alive).

    The liveliness key ends in a digest of the session token (:func:`alive_suffix`): only who
    holds the token, or can see liveliness declarations under ``sess/``, can name it.
    """
    p = session_prefix(model, sid)
    keys = {k: f"{p}/{k}" for k in ("target", "state", "ref", "status")}
    keys["alive"] = f"{p}/alive/{alive_suffix(token)}"
    return keys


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
    scheduler: Scheduler | None = None


class SessionManager:
    """Opens, updates and closes sessions; owns their zenoh entities and the tick schedulers."""

    def __init__(
        self,
        session: zenoh.Session,
        registry: Registry,
        config: Any = None,
        codes: Callable[[BaseException], Any] = code_of,
        *,
        max_sessions: int | None = None,
        scheduler_threads: int | None = None,
        row_factory: RowFactory | None = None,
        on_session_closed: Callable[[str], None] | None = None,
        switch_interval: float | None = None,
        realtime_priority: int | None = None,
    ) -> None:
        """Create the manager (no zenoh entity is declared until a session opens).

        Args:
            session: the service's zenoh session.
            registry: the model registry.
            config: the service configuration; read for the optional attributes
                ``max_sessions``, ``session_threads`` and ``switch_interval`` (the keyword
                arguments win).
            codes: exception -> wire code (``ik_service.wire.codes.code_of``).
            max_sessions: limit of open sessions in this process (default 64).
            scheduler_threads: tick threads; sessions are spread over them (default 1).
            row_factory: tracer hook factory, called for each new session
                (``Tracer.row_factory``).
            on_session_closed: called with the session id after a session closed
                (``Tracer.end_session``).
            switch_interval: ``sys.setswitchinterval`` for this process [s] (default 0.001;
                None in config and here keeps the default); shorter makes tick wake-ups less
                late when other Python threads compute.
            realtime_priority: ``SCHED_FIFO`` priority of the tick threads, 1-99; 0 keeps the
                normal policy; None reads ``config.session_realtime_priority`` and defaults to
                :data:`DEFAULT_REALTIME_PRIORITY`. Where the OS refuses (no root or
                ``CAP_SYS_NICE``) the threads log a warning and run normally. The tick threads
                sleep until each deadline, so this only makes their wake-ups punctual on a busy
                machine (bench/RESULTS.md: 1 kHz overruns 7 % -> 0.05 % with other load).

        """
        self.zsession = session
        self.registry = registry
        self.code_of = codes
        self.max_sessions = int(max_sessions or getattr(config, "max_sessions", None) or 64)
        threads = int(scheduler_threads or getattr(config, "session_threads", None) or 1)
        self.row_factory = row_factory
        self.on_session_closed = on_session_closed
        interval = switch_interval or getattr(config, "switch_interval", None) or 0.001
        sys.setswitchinterval(interval)
        warmup()
        gc.freeze()  # objects alive now (models, zenoh, numba) leave the collector's scans
        rt = realtime_priority
        if rt is None:
            rt = getattr(config, "session_realtime_priority", None)
        if rt is None:
            rt = DEFAULT_REALTIME_PRIORITY
        self.realtime_priority = int(rt) or None
        self._schedulers = [
            Scheduler(name=f"diffik-ticks-{i}", realtime_priority=self.realtime_priority)
            for i in range(threads)
        ]
        self._rr = itertools.cycle(range(threads))
        self._live: dict[str, _Live] = {}
        self._lock = threading.Lock()
        self._queryables: list[Any] = []
        self._reaper_q: queue.Queue[_Live | None] = queue.Queue()
        self._reaper = threading.Thread(target=self._reap, name="session-reaper", daemon=True)
        self._reaper.start()
        self._validators = {
            name: ik_schemas.validator(name)
            for name in (
                "session_open_request",
                "session_close_request",
                "session_update_request",
            )
        }
        for s in self._schedulers:
            s.start()

    # -- public API ------------------------------------------------------------------------------

    @property
    def session_ids(self) -> list[str]:
        """Ids of the open sessions."""
        with self._lock:
            return list(self._live)

    def get(self, sid: str) -> Session:
        """Return an open session by id.

        Raises:
            UnknownSession: if there is none.

        """
        live = self._live.get(sid)
        if live is None:
            raise errors.UnknownSession(sid, self.session_ids)
        return live.session

    def handle(self, kind: str, model: str, request: Mapping[str, Any]) -> dict[str, Any]:
        """Handle one decoded session request; always returns a reply dict (never raises).

        Args:
            kind: ``open``, ``close`` or ``update``.
            model: the ``<model>`` of the query's key.
            request: the decoded request (msgpack map).

        """
        request_id = request_id_of(dict(request)) if isinstance(request, Mapping) else None
        try:
            if kind not in KINDS:
                raise errors.MalformedRequest(
                    f"unknown session query '{kind}'; valid: {list(KINDS)}"
                )
            self._validate(f"session_{kind}_request", request)
            body = getattr(self, f"_{kind}")(model, request)
            return self._reply(request_id, Code.SUCCESS, "", body)
        except errors.IKError as exc:
            return self._reply(request_id, self.code_of(exc), exc.message, {})
        except Exception as exc:  # never crash the service on a request
            log.exception("session %s request failed", kind)
            return self._reply(request_id, Code.FAILURE, f"internal error: {exc}", {})

    def handle_query(self, kind: str, query: zenoh.Query) -> None:
        """Decode, handle and answer one raw session query (``reply_err`` for undecodable bytes)."""
        with query:
            model = str(query.key_expr).split("/")[2]
            try:
                payload = query.payload.to_bytes() if query.payload is not None else b""
                request = msgpack.unpackb(payload, raw=False) if payload else {}
            except Exception as exc:
                query.reply_err(msgpack.packb({"message": f"undecodable request: {exc}"}))
                return
            if not isinstance(request, dict):
                request = {"_not_a_map": request}
            reply = self.handle(kind, model, request)
            query.reply(query.key_expr, msgpack.packb(reply), encoding=ENCODING)

    def declare_queryables(self, kinds: tuple[str, ...] = KINDS) -> None:
        """Declare ``ik/v1/*/svc/session/<kind>`` queryables answered by :meth:`handle_query`.

        For a standalone run, or for kinds the service does not route itself.
        """
        for kind in kinds:

            def callback(query: zenoh.Query, kind: str = kind) -> None:
                self.handle_query(kind, query)

            self._queryables.append(
                self.zsession.declare_queryable(f"ik/v1/*/svc/session/{kind}", callback)
            )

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
        for q in self._queryables:
            q.undeclare()
        self._queryables.clear()
        self._reaper_q.put(None)

    # -- request handlers ------------------------------------------------------------------------

    def _open(self, model: str, req: Mapping[str, Any]) -> dict[str, Any]:
        robot = self.registry.get(model)
        params = SessionParams.from_dict({k: req[k] for k in OPEN_PARAM_FIELDS if k in req})
        params = SessionParams.from_dict({"tip": robot.check_tip(params.tip)}, base=params)
        initial = None
        if "initial" in req:
            joints = req["initial"]
            initial = robot.values_from_named(joints["name"], joints["position"], "initial")
        with self._lock:
            if len(self._live) >= self.max_sessions:
                raise errors.SessionLimit(self.max_sessions)
            sid = secrets.token_hex(6)
            while sid in self._live:
                sid = secrets.token_hex(6)
        token = new_token()
        keys = session_keys(model, sid, token)
        z = self.zsession
        pub_ref = z.declare_publisher(
            keys["ref"],
            encoding=ENCODING,
            congestion_control=zenoh.CongestionControl.DROP,
            priority=zenoh.Priority.REAL_TIME,
            express=True,
        )
        pub_status = z.declare_publisher(
            keys["status"],
            encoding=ENCODING,
            congestion_control=zenoh.CongestionControl.DROP,
            priority=zenoh.Priority.INTERACTIVE_HIGH,
            express=True,
        )
        entities: list[Any] = [pub_ref, pub_status]
        packb = msgpack.packb
        on_tick = self.row_factory(model, sid) if self.row_factory is not None else None
        live_box: list[_Live] = []
        try:
            sess = Session(
                sid,
                model,
                robot,
                params,
                initial,
                publish_ref=lambda ref: pub_ref.put(packb(codec.ref_message(ref))),
                publish_status=lambda st: pub_status.put(packb(codec.status_message(st))),
                on_tick=on_tick,
                on_closed=lambda s: self._closed(live_box[0]),
                require_liveliness=True,
            )
            live = _Live(sess, model, token, entities)
            live_box.append(live)

            def on_target(sample: zenoh.Sample) -> None:
                try:
                    cmd = codec.target_command(
                        codec.stream(sample.payload.to_bytes(), "target", token)
                    )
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

            entities.append(z.declare_subscriber(keys["target"], on_target))
            entities.append(z.declare_subscriber(keys["state"], on_state))
            entities.append(
                z.liveliness().declare_subscriber(keys["alive"], on_alive, history=True)
            )
        except BaseException:
            for e in entities:
                _undeclare_quietly(e)
            raise
        scheduler = self._schedulers[next(self._rr)]
        live.scheduler = scheduler
        with self._lock:
            self._live[sid] = live
        scheduler.add(sess)
        return {
            "session": sid,
            "token": token,
            "model": model,
            "keys": keys,
            "params": sess.params.to_dict(),
            "joints": {"name": robot.joint_names, "position": sess.core.q.tolist()},
            "pose": _pose_map(sess.core.pose()),
            "limits": {
                "lower": codec.finite_or_none(sess.core.lo),
                "upper": codec.finite_or_none(sess.core.hi),
                "velocity": sess.core.vmax.tolist(),
                "acceleration": sess.core.amax.tolist(),
            },
            "state": sess.state.value,
        }

    def _close(self, model: str, req: Mapping[str, Any]) -> dict[str, Any]:
        sess = self._find(model, req["session"], req)
        sess.request_close("closed_by_client")
        return {"session": sess.sid, "state": "closing"}

    def _update(self, model: str, req: Mapping[str, Any]) -> dict[str, Any]:
        sess = self._find(model, req["session"], req)
        params = sess.update(req.get("params") or {})
        action = req.get("action")
        if action == "pause":
            sess.pause()
        elif action == "resume":
            sess.resume()
        return {"session": sess.sid, "params": params.to_dict(), "action": action}

    # -- helpers ---------------------------------------------------------------------------------

    def _find(self, model: str, sid: str, request: Mapping[str, Any]) -> Session:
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

    def _validate(self, schema: str, request: Mapping[str, Any]) -> None:
        if "_not_a_map" in request:
            raise errors.MalformedRequest("request must be a msgpack map")
        if request.get("v", ik_schemas.VERSION) != ik_schemas.VERSION:
            raise errors.UnsupportedVersion(request.get("v"), [ik_schemas.VERSION])
        try:
            self._validators[schema](request)
        except ik_schemas.JsonSchemaValueException as exc:
            path = ik_schemas.error_path(exc)
            where = ".".join(str(p) for p in path) or "request"
            raise errors.MalformedRequest(f"{where}: {exc.message}", path) from exc

    @staticmethod
    def _reply(request_id: Any, code: Any, message: str, body: dict[str, Any]) -> dict[str, Any]:
        code = Code(int(code))
        return {
            "v": ik_schemas.VERSION,
            "request_id": request_id,
            "error_code": int(code),
            "error_name": code.name,
            "message": message,
            **body,
        }

    def _closed(self, live: _Live) -> None:
        """Session closed (scheduler thread): forget it; undeclare in the reaper thread."""
        with self._lock:
            self._live.pop(live.session.sid, None)
        self._reaper_q.put(live)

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


def _pose_map(pose: Any) -> dict[str, list[float]]:
    position, orientation = pose_to_lists(pose)
    return {"position": position, "orientation": orientation}


def _undeclare_quietly(entity: Any) -> None:
    try:
        entity.undeclare()
    except Exception:  # already undeclared, or the zenoh session is closed
        log.debug("undeclare failed", exc_info=True)


# -- standalone runner ---------------------------------------------------------------------------


def zenoh_config(listen: list[str], connect: list[str], mode: str = "peer") -> zenoh.Config:
    """Build a zenoh config: the given endpoints, multicast scouting off."""
    import json

    conf = zenoh.Config()
    conf.insert_json5("mode", json.dumps(mode))
    conf.insert_json5("scouting/multicast/enabled", "false")
    if listen:
        conf.insert_json5("listen/endpoints", json.dumps(listen))
    if connect:
        conf.insert_json5("connect/endpoints", json.dumps(connect))
    return conf


def main(argv: list[str] | None = None) -> int:
    """Serve sessions only (no info/fk/solve) until SIGINT or SIGTERM."""
    ap = argparse.ArgumentParser(description=__doc__.split("\n", 1)[0])
    ap.add_argument("--listen", action="append", default=[], help="zenoh endpoint to listen on")
    ap.add_argument("--connect", action="append", default=[], help="zenoh endpoint to connect to")
    ap.add_argument("--models", default="panda", help="comma-separated preset names")
    ap.add_argument("--threads", type=int, default=1, help="tick scheduler threads")
    ap.add_argument("--max-sessions", type=int, default=64)
    ap.add_argument(
        "--realtime",
        type=int,
        default=None,
        metavar="PRIO",
        help=f"SCHED_FIFO tick threads at PRIO (default {DEFAULT_REALTIME_PRIORITY}; 0: off)",
    )
    args = ap.parse_args(argv)
    logging.basicConfig(level=logging.INFO, format="%(asctime)s %(name)s %(message)s")
    registry = Registry.with_presets(args.models.split(","))
    listen = args.listen or ([] if args.connect else ["tcp/127.0.0.1:7447"])
    stop = threading.Event()
    signal.signal(signal.SIGTERM, lambda *_: stop.set())
    signal.signal(signal.SIGINT, lambda *_: stop.set())
    with zenoh.open(zenoh_config(listen, args.connect)) as z:
        manager = SessionManager(
            z,
            registry,
            max_sessions=args.max_sessions,
            scheduler_threads=args.threads,
            realtime_priority=args.realtime,
        )
        manager.declare_queryables()
        token = z.liveliness().declare_token(f"ik/v1/alive/service/{z.zid()}")
        print(f"sessions ready on {listen or args.connect}", flush=True)
        while not stop.wait(0.5):
            pass
        manager.shutdown()
        token.undeclare()
    return 0


if __name__ == "__main__":
    sys.exit(main())
