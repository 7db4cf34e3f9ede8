"""One service instance: its life cycle, its queryables and the routing of every query.

Keys (:mod:`ik_contract.keys`):

- ``<prefix>/<model>/svc/{info,fk,solve}``: one queryable each per model, declared ``complete`` so a
  query with the default target (BEST_MATCHING) reaches exactly one instance when several serve
  the model; ``svc/session/{open,close,update}`` likewise, handled by the session manager
  (:mod:`ik_service.wire.sessions`);
- ``<prefix>/<model>/svc/{fk,solve}/@<zid>``: the same handlers under this instance's own id
  (complete too), so a client can address one instance and spread a batch over several
  (``ik_client.sharding``); the verbatim ``@<zid>`` chunk keeps every wildcard query off them;
- ``<prefix>/*/svc/**`` (not complete): answers registrations, unregistrations, definitions
  (:mod:`ik_service.wire.registrations`), unknown models and unknown endpoints; silent for the
  keys the per-model queryables serve and for other wildcard queries, so it never doubles an
  answer;
- ``<prefix>/alive/service/<zid>``: the instance's liveliness token, declared last at start (a
  token carries no data: an info reply names the instance, ``service``, and its ``workers``);
- the clients' tokens ``<prefix>/alive/client/<zid>`` are watched: when one vanishes, that
  client's waiting work is cancelled.

Info and fk are answered in the zenoh callback; solves by :mod:`ik_service.wire.solves`.
``ARCHITECTURE.md`` follows a query through these modules.

``<prefix>`` is :data:`ik_contract.keys.PREFIX`; :mod:`ik_contract.keys` builds every key.
"""

from __future__ import annotations

import contextlib
import logging
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

import zenoh
from ik_contract import keys

from ik_service.diffik.tick import warmup
from ik_service.errors import IKError, MalformedRequest, ModelNotFound, TooLarge
from ik_service.models import Registry, RobotModel
from ik_service.wire import codec, handlers, jobs, queries
from ik_service.wire.config import ServiceConfig
from ik_service.wire.pool import WorkerPool
from ik_service.wire.registrations import Registrations
from ik_service.wire.scenes import Scenes
from ik_service.wire.sessions import RowFactory, SessionManager
from ik_service.wire.solves import Solves, SolveTrace
from ik_service.wire.store import Store
from ik_service.wire.worker import SolverState

log = logging.getLogger("ik_service.wire.service")


@dataclass
class Hooks:
    """What a tracer attaches to a service (``ik_service.trace``), all optional.

    Attributes:
        solve: called with every :class:`~ik_service.wire.solves.SolveTrace` (solves then record
            their per-iteration trace).
        row_factory: ``(model, sid) -> hook or None``: the per-tick hook of each new session.
        on_session_closed: called with a session id once it closed.
    """

    solve: Callable[[SolveTrace], None] | None = None
    row_factory: RowFactory | None = None
    on_session_closed: Callable[[str], None] | None = None


class IKService:
    """One service instance (see the module docstring).

    The constructor only builds (models, the pool object, the components); :meth:`start` starts
    the worker processes, opens zenoh and declares; :meth:`close` undoes it.

    Args:
        config: the service's configuration.
        zconf: its zenoh configuration.
    """

    def __init__(self, config: ServiceConfig, zconf: zenoh.Config) -> None:
        self.config = config.validate()
        self.limits = config.limits
        self.zconf = zconf
        self.registry = Registry.with_presets(config.models, config.limits.measured_tolerance)
        level = logging.getLogger().getEffectiveLevel()
        self.pool = WorkerPool(config.workers, config.models, config.limits, level)
        self.local: SolverState | None = (
            SolverState(None, config.limits, registry=self.registry, warm=False)
            if config.fast_path
            else None
        )
        self.store = Store(config.data_dir, max_bytes=8 * config.limits.max_urdf_bytes + (1 << 20))
        self.scenes = Scenes(self.registry, config.data_dir, self._urdf_of)
        self.solves = Solves(self.registry, self.pool, self.local, self.limits)
        self.solves.scenes = self.scenes
        self.models = Registrations(
            self.registry, self.store, self.pool, self.local, self.limits, self
        )
        self.sessions = SessionManager(self.registry, config.sessions, self.limits)
        self.sessions.checkers = self.scenes.checker
        self.session: zenoh.Session | None = None
        self.zid = ""
        self.serving = False
        self._queryables: list[Any] = []
        self._model_queryables: dict[str, list[Any]] = {}
        self._served: set[str] = set()  # keys of the per-model queryables
        self._token: Any = None
        self._client_tokens: Any = None
        self._described: dict[str, dict[str, Any]] = {}

    def _urdf_of(self, model: str) -> str | None:
        """A registered model's URDF text (None for a preset): its collision geometry."""
        record = self.store.get(model)
        return None if record is None or record.registration is None else record.registration.urdf

    def attach(self, hooks: Hooks) -> None:
        """Connect a tracer (before :meth:`start`)."""
        if self.session is not None:
            raise RuntimeError("attach hooks before start()")
        self.solves.tracer = hooks.solve
        self.sessions.row_factory = hooks.row_factory
        self.sessions.on_session_closed = hooks.on_session_closed

    # -- life cycle ------------------------------------------------------------------------------

    def start(self) -> None:
        """Start up; the liveliness token comes last, once every model is served.

        The data directory is read, the workers start (forked warm from the fork server; each
        takes jobs once ready), and meanwhile the stored models are built and the fast path's
        solvers warmed; then zenoh opens, the fallback queryable is declared
        (registrations wait on the registrar until the end of the start), the models of the
        instances already running are taken, the models from files (``--urdf``, ``[[models]]``)
        registered, every model's queryables are declared, the
        registrar and the session ticks start, and the token is declared.

        Raises:
            StoreError: the data directory cannot be used (e.g. another instance holds it).
        """
        stored = self.store.open()
        self.scenes.open()
        self.pool.start(while_waiting=lambda: self._prepare(stored))
        for model, reg in self.models.loaded:
            self.pool.register(jobs.RegisterJob.of(model, reg))
        self.session = zenoh.open(self.zconf)
        self.zid = str(self.session.zid())
        self._queryables.append(
            self.session.declare_queryable(keys.any_svc(), self._on_fallback, complete=False)
        )
        self._client_tokens = self.session.liveliness().declare_subscriber(
            keys.client_alive(), self._on_client_token
        )
        self.models.sync_from_peers(self.session)
        self.models.install_files(self.config.model_files)
        self.sessions.start(self.session)
        for robot in list(self.registry):
            self.declare_model(robot)
        self.serving = True
        self.models.registrar.start()
        self._token = self.session.liveliness().declare_token(keys.service_alive(self.zid))
        log.info("service up", extra={
            "zid": self.zid, "models": self.registry.ids(), "workers": self.pool.size,
            "worker_pids": self.pool.pids(),
            "data_dir": None if self.store.directory is None else str(self.store.directory),
        })  # fmt: skip

    def _prepare(self, stored: list[Any]) -> None:
        """While the fork server loads: build the stored models, warm the in-process solvers."""
        self.models.load_stored(stored)
        warmup()  # the session kernels (SessionManager.start would load them later)
        if self.local is not None:
            for robot in list(self.registry):
                self.local.warm(robot.id)

    def close(self) -> None:
        """Stop sessions, undeclare (by closing zenoh), stop the workers."""
        try:
            self.sessions.shutdown()
        except Exception:
            log.exception("session manager shutdown failed")
        # Closing the session withdraws the token and every queryable at once. Undeclaring the
        # queryables one by one first is avoided on purpose: with zenoh 1.x, peers behind a router
        # then kept a stale route to this instance and their queries to the surviving instance
        # timed out (tests/integration/test_service_topology.py covers the failover).
        self._queryables.clear()
        self._token = self._client_tokens = None
        self.models.registrar.stop()
        if self.session is not None:
            self.session.close()
            self.session = None
        self.pool.close()
        self.store.close()
        log.info("service stopped", extra={"zid": self.zid})

    # -- a model's queryables (also the registrations' host) -------------------------------------

    def declare_model(self, robot: RobotModel) -> None:
        """Declare a model's queryables: its queries, then its session queries."""
        assert self.session is not None
        m = robot.id
        declared = self._model_queryables.setdefault(m, [])
        routes: list[tuple[str, Callable[..., None], tuple[Any, ...]]] = [
            (keys.svc(m, "info"), self._on_info, ()),
            (keys.svc(m, "fk"), self._on_fk, ()),
            (keys.svc(m, "solve"), self.solves.on_solve, ()),
            (keys.svc(m, keys.SCENE), self.scenes.on_scene, ()),
        ]
        routes += [(keys.session_query(m, kind), self._on_session, (kind,))
                   for kind in keys.SESSION_QUERIES]  # fmt: skip
        routes += [(keys.instance_svc(m, "fk", self.zid), self._on_fk, ()),
                   (keys.instance_svc(m, "solve", self.zid), self.solves.on_solve, ())]  # fmt: skip
        for name, handler, extra in routes:
            key = zenoh.KeyExpr(name)
            self._served.add(name)
            cb = queries.guard(handler, m, key, *extra)
            declared.append(self.session.declare_queryable(key, cb, complete=True))
        self._queryables.extend(declared)

    def undeclare_model(self, model: str) -> None:
        """Withdraw a model's queryables (its queries then reach the fallback: unknown model)."""
        prefix = keys.svc(model, "")
        self._served = {k for k in self._served if not k.startswith(prefix)}
        for q in self._model_queryables.pop(model, []):
            with contextlib.suppress(Exception):
                q.undeclare()
            with contextlib.suppress(ValueError):
                self._queryables.remove(q)

    def retire_model(self, model: str, reason: str) -> int:
        """Forget a model's cached info and close its sessions; how many were closed."""
        self._described.pop(model, None)
        return self.sessions.close_model(model, reason)

    # -- queries ---------------------------------------------------------------------------------

    def _on_info(self, query: zenoh.Query, model: str, key: Any) -> None:
        request = queries.request(
            query, "info_request", self.limits.max_payload_bytes, allow_empty=True
        )
        if request is not None:
            described = self._described.get(model)
            if described is None:
                described = self._described[model] = self.registry.get(model).describe()
            rid = request.get("request_id")
            body = handlers.info_body(described, rid, self.zid, workers=self.pool.size)
            queries.reply(query, body, key)

    def _on_fk(self, query: zenoh.Query, model: str, key: Any) -> None:
        request = queries.request(query, "fk_request", self.limits.max_payload_bytes)
        if request is None:
            return
        try:
            out = handlers.fk(self.registry.get(model), request)
        except IKError as exc:
            out = codec.error_body(request.get("request_id"), exc)
        queries.reply(query, out, key)

    def _on_session(self, query: zenoh.Query, model: str, key: Any, kind: str) -> None:
        message = queries.decode(query, self.limits.max_payload_bytes)
        if message is not queries.ANSWERED:
            queries.reply(query, self.sessions.handle(kind, model, message), key)

    def _on_client_token(self, sample: zenoh.Sample) -> None:
        """A client's liveliness token vanished: cancel its waiting work."""
        try:
            if sample.kind == zenoh.SampleKind.DELETE:
                self.pool.cancel_client(str(sample.key_expr).rsplit("/", 1)[-1])
        except Exception:
            log.exception("client token handler failed")

    def _on_fallback(self, query: zenoh.Query) -> None:
        # zenoh hands this queryable every query of the per-model keys too: drop those first
        # thing, with one set lookup.
        if str(query.key_expr) in self._served:
            query.drop()
            return
        queries.arrived(query)
        try:
            self._fallback(query)
        except Exception as exc:
            if not isinstance(exc, IKError):
                log.exception("fallback handler failed")
            queries.reply(query, codec.error_body(None, exc))

    def _fallback(self, query: zenoh.Query) -> None:
        key = str(query.key_expr)
        if key.count("/") == 4 and key.startswith(keys.PREFIX) and key.endswith("/svc/definition"):
            self.models.on_definition(query, key)  # a wildcard model too: one reply per record
            return
        parsed = keys.parse_svc(key)
        if parsed is None:
            query.drop()  # wildcard queries are answered by the per-model queryables
            return
        model, endpoint = parsed
        if endpoint == "register":
            self.models.on_register(query, model)
            return
        if endpoint == "unregister":
            self.models.on_unregister(query, model)
            return
        valid = [*keys.QUERIES, keys.SCENE, *keys.MODEL_QUERIES,
                 *(f"session/{k}" for k in keys.SESSION_QUERIES)]  # fmt: skip
        if model in self.registry and endpoint in valid:
            query.drop()  # served by the model's own queryable
            return
        rid = None
        with contextlib.suppress(codec.Undecodable, TooLarge):  # the error below is the answer
            rid = codec.request_id_of(
                codec.decode(queries.payload_of(query), self.limits.max_payload_bytes)
            )
        if model not in self.registry:
            queries.reply(query, codec.error_body(rid, ModelNotFound(model, self.registry.ids())))
            return
        unknown = MalformedRequest(f"unknown endpoint '{endpoint}'; valid: {valid}")
        queries.reply(query, codec.error_body(rid, unknown))


__all__ = ["Hooks", "IKService"]
