"""The zenoh service: queryables per model, edge validation, dispatch to the worker pool.

Keys (DESIGN.md, wire contract v1):

- ``ik/v1/<model>/svc/{info,fk,solve}``: one queryable each per model, declared ``complete`` so a
  query with the default target (BEST_MATCHING) reaches exactly one instance when several serve
  the model;
- ``ik/v1/<model>/svc/session/{open,close}``: routed to ``ik_service.wire.sessions.SessionManager``
  when that module exists (see :class:`IKService`);
- ``ik/v1/*/svc/**`` (not complete): answers registrations and unknown models; silent for models it
  serves and for wildcard queries, so it never doubles an answer;
- ``ik/v1/alive/service/<zid>``: liveliness token.

Info and fk are answered in the zenoh callback (microseconds). A batch is split into chunks across
the worker processes and reassembled in request order.

Before anything is queued a solve is checked against every limit, its work (targets x
``timeout_ms``) against ``max_work_ms`` included, and given a deadline (``handlers.deadline_ms``).
The pool (:class:`~ik_service.wire.worker.WorkerPool`) serves requests round-robin per client,
where the client is the querier's zenoh id from the query's ``source_info`` (else the request
alone); the service subscribes to the clients' liveliness tokens ``ik/v1/alive/client/<zid>`` and
cancels the waiting work of a client whose token vanishes.

Single-target solves take a fast path first (``ServiceConfig.fast_path``, on by default): the
service process holds its own warmed ``IKSolver`` per model (a :class:`~ik_service.wire.worker.
SolverState` sharing the service's registry, so registered models are there too) and solves in the
zenoh callback with a *bounded first pass*: the request's options with ``max_restarts`` at most
:data:`FAST_RESTARTS` (the seed attempt, then the seed database's neighbours, no random restarts)
and a time budget of at most :data:`FAST_BUDGET_MS`. A solved target (most of them) is answered at
once, with no cross-process hop. Otherwise the request goes to the worker pool as before with what
is left of its ``timeout_ms`` (none left: the first pass's best approximation, ``TIMED_OUT``), so
the full random-restart search runs off the service process; a first pass that already was the
whole search (``max_restarts <= 6``, not cut short) is answered as it is. Only one query at a time
uses the in-process solvers (a non-blocking lock; a busy one sends the query to the workers), so
concurrent clients still spread over the workers and batches never touch it. ``mode: "distance"``
and ``max_iterations`` above :data:`FAST_MAX_ITERATIONS` always go to the workers. Replies have the
same content either way (``handlers.result_fields``); the tracer sees both paths.

GIL budget: the first pass is one compiled call that holds the GIL; :data:`FAST_BUDGET_MS` stops
new attempts after 0.4 ms and one attempt is at most :data:`FAST_MAX_ITERATIONS` iterations, so the
pass holds it for about 0.5 ms at most on panda (unreachable target: 0.44 ms p50, 0.46 ms p99, 0.54
ms max over two runs; ``bench/RESULTS.md``). Session tick threads in this process (``sessions.py``)
wait at most that long for it, once per solve query. With a tracer the pass records its trace (0.79
ms p50 in all, the extra being interruptible Python). A registration warms the new model's solver
here before its queryables are declared (``IKSolver.warm_up``: 0.09-0.14 s for a 6-7 joint arm, in
compiled and library calls of up to ~10 ms each), so a tick can be ~10 ms late while a model is
registered.
"""

from __future__ import annotations

import dataclasses
import importlib
import logging
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

import msgpack
import numpy as np
import pinocchio as pin
import zenoh

from ik_service.errors import Busy, IKError, MalformedRequest, ModelExists, ModelNotFound, TooLarge
from ik_service.models import Registry, RobotModel, check_model_id
from ik_service.models.urdf import check_urdf_text
from ik_service.solver.types import (
    IterationRecord,
    SolveOptions,
    SolveResult,
    Status,
    make_pose,
)
from ik_service.wire import builder, codec, codes, handlers
from ik_service.wire.batch import BatchTask
from ik_service.wire.codes import Code
from ik_service.wire.config import ServiceConfig
from ik_service.wire.fairq import SingleTask, anonymous_client, parse_pool_answer
from ik_service.wire.registrar import Registrar
from ik_service.wire.worker import SolverState, WorkerPool, trace_of

log = logging.getLogger("ik_service.wire.service")

PREFIX = "ik/v1"
ALIVE_PREFIX = f"{PREFIX}/alive/service"
CLIENT_ALIVE_PREFIX = f"{PREFIX}/alive/client"
ENDPOINTS = ("info", "fk", "solve")
SESSION_KINDS = ("open", "close", "update")
_ENCODING = zenoh.Encoding(codec.ENCODING)

FAST_RESTARTS = 6
"""Most attempts after the seed in the in-process first pass (the seed database gives 6)."""
FAST_BUDGET_MS = 0.4
"""Time budget of the first pass [ms]: no attempt starts after it (the running one finishes)."""
FAST_MAX_ITERATIONS = 100
"""Requests with a larger ``max_iterations`` (per attempt) skip the first pass."""
MAX_CHUNK_TARGETS = 64
"""Most targets in one batch chunk message (the chunk's time slice usually ends it first)."""


@dataclass
class SolveTrace:
    """One solve with its per-iteration trace, handed to :attr:`IKService.tracer`.

    Attributes:
        model: model id.
        request_id: the request's id (None if it had none).
        index: index of the target in its request (0 for a single target).
        target: the target pose map (``position`` [m], ``orientation`` [qx, qy, qz, qw]).
        seed: seed joint values [rad or m] or None.
        result: ``SolveResult.to_dict()`` of the solve.
        trace: one ``[attempt, position_error [m], rotation_error [rad], damping]`` per iteration.
    """

    model: str
    request_id: Any
    index: int
    target: dict[str, Any]
    seed: list[float] | None
    result: dict[str, Any]
    trace: list[list[float]]

    def to_result(self) -> SolveResult:
        """The :class:`SolveResult` (with its trace) rebuilt from the worker's plain data."""
        r = self.result
        return SolveResult(
            joint_names=list(r["joint_names"]),
            values=np.asarray(r["values"], dtype=float),
            status=Status(r["status"]),
            position_residual=float(r["position_residual"]),
            rotation_residual=float(r["rotation_residual"]),
            iterations=int(r["iterations"]),
            restarts=int(r["restarts"]),
            elapsed_s=float(r["elapsed_s"]),
            tip=str(r["tip"]),
            trace=[
                IterationRecord(int(a), float(p), float(o), float(d)) for a, p, o, d in self.trace
            ],
        )

    def target_pose(self) -> pin.SE3:
        """The target as a ``pin.SE3``."""
        return make_pose(self.target["position"], self.target["orientation"])


Reply = Callable[[zenoh.Query, dict[str, Any]], None]


class IKService:
    """One service instance (see module docstring).

    Extension points:

    - ``tracer``: a callable taking a :class:`SolveTrace`, or None (the default). When set before
      :meth:`start`, solves run with ``SolveOptions(record=True)`` and every solve result with its
      trace is handed to it (from a pool reader thread; it must not block for long).
    - sessions: if ``ik_service.wire.sessions`` defines ``SessionManager``, it is built as
      ``SessionManager(zenoh_session, registry, config, codes=ik_service.wire.codes.code_of,
      row_factory=self.row_factory, on_session_closed=self.on_session_closed)`` and every query on
      ``ik/v1/<model>/svc/session/{open,close,update}`` is decoded here (undecodable bytes get
      ``reply_err``; a payload that is not a map is passed as ``{"_not_a_map": value}``) and handed
      to ``manager.handle(kind, model, request)``, which returns the reply map (never raises); the
      service sends it. ``manager.shutdown()`` is called on stop. Models registered later get their
      session queryables at once.
    - ``row_factory`` / ``on_session_closed``: tracer hooks passed through to the manager.
    """

    def __init__(self, config: ServiceConfig, zconf: zenoh.Config) -> None:
        self.config = config.validate()
        self.limits = config.limits
        self.zconf = zconf
        self.tracer: Callable[[SolveTrace], None] | None = None
        self.row_factory: Callable[[str, str], Any] | None = None
        self.on_session_closed: Callable[[str], None] | None = None
        self.registry = Registry.with_presets(config.models)
        self.pool = WorkerPool(
            config.workers, config.models, config.limits, logging.getLogger().getEffectiveLevel()
        )
        self.local: SolverState | None = (
            SolverState(None, config.limits, registry=self.registry, warm=False)
            if config.fast_path
            else None
        )
        self._local_lock = threading.Lock()
        self._first_options: dict[SolveOptions, SolveOptions] = {}
        self.session: zenoh.Session | None = None
        self.sessions: Any = None
        self.zid = ""
        self._queryables: list[Any] = []
        self._served: set[str] = set()  # keys of the per-model queryables
        self._token: Any = None
        self._client_tokens: Any = None
        self.registrar = Registrar()
        self._keys: dict[str, zenoh.KeyExpr] = {}
        self._described: dict[str, dict[str, Any]] = {}

    # -- life cycle ------------------------------------------------------------------------------

    def start(self) -> None:
        """Start the workers, warm the fast path's solvers, open zenoh, declare, then the token."""
        self.pool.start(while_waiting=self._warm_local)
        self.registrar.start()
        self.session = zenoh.open(self.zconf)
        self.zid = str(self.session.zid())
        self.sessions = self._session_manager()
        for robot in list(self.registry):
            self._declare_model(robot)
        self._queryables.append(
            self.session.declare_queryable(f"{PREFIX}/*/svc/**", self._on_fallback, complete=False)
        )
        self._client_tokens = self.session.liveliness().declare_subscriber(
            f"{CLIENT_ALIVE_PREFIX}/*", self._on_client_token
        )
        self._token = self.session.liveliness().declare_token(f"{ALIVE_PREFIX}/{self.zid}")
        log.info(
            "service up",
            extra={
                "zid": self.zid,
                "models": self.registry.ids(),
                "workers": self.pool.size,
                "worker_pids": self.pool.pids(),
            },
        )

    def _warm_local(self) -> None:
        """Build and warm the in-process solvers (while the workers warm theirs)."""
        if self.local is None:
            return
        t0 = time.perf_counter()
        for robot in list(self.registry):
            self.local.warm(robot.id)
        log.debug("fast path warm", extra={"seconds": round(time.perf_counter() - t0, 3)})

    def close(self) -> None:
        """Undeclare, stop sessions and workers, close zenoh."""
        if self.sessions is not None and hasattr(self.sessions, "shutdown"):
            try:
                self.sessions.shutdown()
            except Exception:
                log.exception("session manager shutdown failed")
        # Closing the session withdraws the token and every queryable at once. Undeclaring the
        # queryables one by one first is avoided on purpose: with zenoh 1.x, peers behind a router
        # then kept a stale route to this instance and their queries to the surviving instance
        # timed out (tests/integration/test_service_topology.py covers the failover).
        self._queryables.clear()
        self._token = None
        self._client_tokens = None
        self.registrar.stop()
        if self.session is not None:
            self.session.close()
            self.session = None
        self.pool.close()
        log.info("service stopped", extra={"zid": self.zid})

    def _session_manager(self) -> Any:
        try:
            mod = importlib.import_module("ik_service.wire.sessions")
        except ModuleNotFoundError as exc:
            if exc.name != "ik_service.wire.sessions":
                raise
            return None
        cls = getattr(mod, "SessionManager", None)
        if cls is None:
            return None
        return cls(
            self.session,
            self.registry,
            self.config,
            codes=codes.code_of,
            row_factory=self.row_factory,
            on_session_closed=self.on_session_closed,
        )

    def _declare_model(self, robot: RobotModel) -> None:
        assert self.session is not None
        m = robot.id
        for ep in ENDPOINTS:
            key = zenoh.KeyExpr(f"{PREFIX}/{m}/svc/{ep}")
            self._keys[f"{m}/{ep}"] = key
            self._served.add(str(key))
            cb = getattr(self, f"_on_{ep}")
            self._queryables.append(
                self.session.declare_queryable(key, self._guard(cb, m, key), complete=True)
            )
        if self.sessions is not None:
            for ep in SESSION_KINDS:
                key = zenoh.KeyExpr(f"{PREFIX}/{m}/svc/session/{ep}")
                self._served.add(str(key))
                self._queryables.append(
                    self.session.declare_queryable(
                        key, self._guard(self._on_session, m, key, ep), complete=True
                    )
                )

    # -- replies ---------------------------------------------------------------------------------

    @staticmethod
    def reply(query: zenoh.Query, fields: dict[str, Any], key: Any = None) -> None:
        """Send one msgpack reply map and finalise the query."""
        try:
            query.reply(
                key if key is not None else query.key_expr,
                codec.encode(fields),
                encoding=_ENCODING,
                express=True,
            )
        finally:
            query.drop()

    @staticmethod
    def _reply_bytes(query: zenoh.Query, key: Any, payload: bytes) -> None:
        try:
            query.reply(key, payload, encoding=_ENCODING, express=True)
        finally:
            query.drop()

    def _guard(self, handler: Callable[..., None], *bound: Any) -> Callable[[zenoh.Query], None]:
        """Wrap a handler so that no exception escapes into zenoh and every query gets a reply."""

        def callback(query: zenoh.Query) -> None:
            try:
                handler(query, *bound)
            except Exception as exc:  # last line of defence: answer FAILURE, keep serving
                if not isinstance(exc, IKError):
                    log.exception("handler failed for %s", query.key_expr)
                try:
                    self.reply(query, codec.error_body(None, exc))
                except Exception:
                    log.exception("could not answer %s", query.key_expr)

        return callback

    def _request(
        self,
        query: zenoh.Query,
        schema: str,
        allow_empty: bool = False,
        raw: bytes | None = None,
        defer: str | None = None,
    ) -> dict[str, Any] | None:
        """Decode and check a query's payload; answer the query and return None when it fails."""
        if raw is None:
            payload = query.payload
            raw = b"" if payload is None else payload.to_bytes()
        if not raw and allow_empty:
            return {"v": codec.VERSION}
        try:
            message = codec.decode(raw, self.limits.max_payload_bytes)
        except codec.Undecodable as exc:
            try:
                query.reply_err(codec.encode(codec.body(None, Code.MALFORMED_REQUEST, str(exc))))
            finally:
                query.drop()
            return None
        except TooLarge as exc:
            self.reply(query, codec.error_body(None, exc))
            return None
        rid = codec.request_id_of(message)
        try:
            if defer is not None and isinstance(message, dict):
                items = message.get(defer)
                if isinstance(items, list) and len(items) > self.limits.max_batch:
                    raise TooLarge("batch", len(items), self.limits.max_batch)
            return codec.check(message, schema, defer)
        except IKError as exc:
            self.reply(query, codec.error_body(rid, exc))
            return None

    # -- handlers --------------------------------------------------------------------------------

    def _on_info(self, query: zenoh.Query, model: str, key: Any) -> None:
        request = self._request(query, "info_request", allow_empty=True)
        if request is not None:
            described = self._described.get(model)
            if described is None:
                described = self._described[model] = self.registry.get(model).describe()
            self.reply(
                query, codec.body(request.get("request_id"), **described, service=self.zid), key
            )

    def _on_fk(self, query: zenoh.Query, model: str, key: Any) -> None:
        request = self._request(query, "fk_request")
        if request is None:
            return
        try:
            out = handlers.fk(self.registry.get(model), request)
        except IKError as exc:
            out = codec.error_body(request.get("request_id"), exc)
        self.reply(query, out, key)

    def _on_solve(self, query: zenoh.Query, model: str, key: Any) -> None:
        t0 = time.perf_counter()
        received = time.monotonic()
        payload = query.payload
        raw = b"" if payload is None else payload.to_bytes()
        request = self._request(query, "solve_request", raw=raw, defer="targets")
        if request is None:
            return
        rid = request.get("request_id")
        trace = self.tracer is not None
        try:
            batch = "targets" in request
            n = len(request["targets"]) if batch else 1
            if n > self.limits.max_batch:
                raise TooLarge("batch", n, self.limits.max_batch)
            # Every limit is checked before anything is queued.
            opts = handlers.base_options(request, self.limits, record=trace)  # no rng_seed
            handlers.check_work(n, opts.timeout_ms, self.limits)
            deadline = (
                received + handlers.deadline_ms(request, n, opts.timeout_ms, self.limits) * 1e-3
            )
            client = self._client_of(query)
            if batch:
                self._solve_batch(query, key, model, request, trace, client, deadline, opts)
                return
            if self.local is not None and self._solve_fast(
                query, key, model, request, raw, trace, t0, opts, client, deadline
            ):
                return
            self._forward(query, key, model, rid, raw, trace, None, client, deadline, opts)
        except IKError as exc:
            self.reply(query, codec.error_body(rid, exc), key)

    @staticmethod
    def _client_of(query: zenoh.Query) -> str:
        """The fairness key of a query: its querier's zenoh id if the query carries it."""
        info = query.source_info
        if info is None:
            return anonymous_client()
        return str(info.source_id.zid)

    def _on_client_token(self, sample: zenoh.Sample) -> None:
        """A client's liveliness token vanished: cancel its waiting work."""
        try:
            if sample.kind == zenoh.SampleKind.DELETE:
                self.pool.cancel_client(str(sample.key_expr).rsplit("/", 1)[-1])
        except Exception:
            log.exception("client token handler failed")

    def _forward(
        self,
        query: zenoh.Query,
        key: Any,
        model: str,
        rid: Any,
        raw: bytes,
        trace: bool,
        timeout_ms: float | None,
        client: str,
        deadline: float,
        opts: SolveOptions,
        first_start: int = 0,
    ) -> None:
        """Send one solve to the worker pool.

        Args:
            query, key, model, rid, raw, trace: the query and its decoded parts.
            timeout_ms: the budget left, or None for the request's own.
            client: the fairness key (:meth:`_client_of`).
            deadline: ``time.monotonic()`` after which the solve may not end.
            opts: the request's options.
            first_start: starts the first pass already tried (the worker resumes after them).

        Raises:
            Busy: if the queue is full.
        """
        budget = opts.timeout_ms if timeout_ms is None else timeout_ms

        def message(cut_ms: float | None) -> bytes:  # cut_ms: the budget cut to the time left
            ms = timeout_ms if cut_ms is None else cut_ms
            return b"S" + msgpack.packb([model, trace, raw, ms, first_start], use_bin_type=True)

        self.pool.submit(
            SingleTask(
                client,
                deadline,
                budget,
                budget > self.limits.chunk_ms,
                message,
                lambda answer: self._solved(query, key, rid, answer),
            )
        )

    def _first_pass(self, opts: SolveOptions) -> SolveOptions:
        """The bounded first pass's options: ``opts`` with fewer restarts and a shorter budget.

        Cached per ``opts`` (the base options, without the request's ``rng_seed``).
        """
        first = self._first_options.get(opts)
        if first is None:
            first = dataclasses.replace(
                opts,
                max_restarts=min(opts.max_restarts, FAST_RESTARTS),
                timeout_ms=min(opts.timeout_ms, FAST_BUDGET_MS),
            )
            if len(self._first_options) > 1024:
                self._first_options.clear()
            self._first_options[opts] = first
        return first

    def _solve_fast(
        self,
        query: zenoh.Query,
        key: Any,
        model: str,
        request: dict[str, Any],
        raw: bytes,
        trace: bool,
        t0: float,
        opts: SolveOptions,
        client: str,
        deadline: float,
    ) -> bool:
        """The in-process first pass (see the module docstring).

        Returns:
            True if the query is handled (answered, or forwarded with the budget left); False if
            the fast path does not apply (distance mode, many iterations, no warm solver yet, or
            another query is using it): the caller forwards the query as it is.

        Raises:
            Busy: if the query is forwarded and the queue is full.
        """
        assert self.local is not None
        solver = self.local.solvers.get(model)
        if (
            solver is None
            or request.get("mode") == "distance"
            or request.get("max_iterations", 0) > FAST_MAX_ITERATIONS
            or not self._local_lock.acquire(blocking=False)
        ):
            return False
        rid = request.get("request_id")
        try:
            robot = self.registry.get(model)
            first = handlers.with_rng_seed(self._first_pass(opts), request.get("rng_seed"))
            seed = handlers.seed(robot, request)
            tip = robot.check_tip(request.get("tip"))
            res = solver.solve(handlers.target_pose(request["target"]), seed, first, tip)
        except IKError as exc:
            self.reply(query, codec.error_body(rid, exc), key)  # what a worker answers
            return True
        finally:
            self._local_lock.release()
        if res.status is not Status.SOLVED and not (
            res.status is Status.NO_SOLUTION and opts.max_restarts <= FAST_RESTARTS
        ):
            left_ms = opts.timeout_ms - (time.perf_counter() - t0) * 1e3
            if left_ms > 0:
                self._forward(
                    query,
                    key,
                    model,
                    rid,
                    raw,
                    trace,
                    left_ms,
                    client,
                    deadline,
                    opts,
                    res.restarts + 1,
                )
                return True
            res = dataclasses.replace(res, status=Status.TIMED_OUT)
        fields = handlers.result_fields(res)
        data = codec.encode({"v": codec.VERSION, "request_id": rid, **fields})
        self._reply_bytes(query, key, data)
        if trace:
            self._emit([trace_of(model, request, 0, request["target"], seed, res)])
        return True

    def _solved(self, query: zenoh.Query, key: Any, rid: Any, answer: bytes) -> None:
        kind = answer[:1]
        if kind == b"R":
            self._reply_bytes(query, key, answer[1:])
            return
        if kind == b"T":
            reply, traces = msgpack.unpackb(answer[1:], raw=False)
            self._reply_bytes(query, key, reply)
            self._emit(traces)
            return
        if kind == b"X":  # never started, or the worker died or stopped responding
            code, message = parse_pool_answer(answer)
            self.reply(query, codec.body(rid, Code(code), message), key)
            return
        self.reply(query, codec.body(rid, Code.FAILURE, f"worker error: {answer[1:]!r}"), key)

    def _solve_batch(
        self,
        query: zenoh.Query,
        key: Any,
        model: str,
        request: dict[str, Any],
        trace: bool,
        client: str,
        deadline: float,
        opts: SolveOptions,
    ) -> None:
        """Queue a batch as one task that hands out chunks and replies once, in request order.

        See :class:`~ik_service.wire.batch.BatchTask`.

        Raises:
            Busy: if the queue cannot take it.
        """
        targets = request["targets"]
        n = len(targets)
        per_chunk = min(MAX_CHUNK_TARGETS, max(1, -(-n // (self.pool.size * 4))))
        self.pool.submit(
            BatchTask(
                client=client,
                deadline=deadline,
                budget_ms=opts.timeout_ms,
                long=opts.timeout_ms > self.limits.chunk_ms,
                model=model,
                trace=trace,
                request={k: v for k, v in request.items() if k != "targets"},
                targets=targets,
                chunk_targets=per_chunk,
                chunk_ms=self.limits.chunk_ms,
                reply=lambda data: self._reply_bytes(query, key, data),
                emit=self._emit,
                requeue=self.pool.requeue,
            )
        )

    def _emit(self, traces: list[dict[str, Any]]) -> None:
        tracer = self.tracer
        if tracer is None:
            return
        for t in traces:
            if t is None:
                continue
            try:
                tracer(SolveTrace(**t))
            except Exception:
                log.exception("tracer failed")

    def _on_session(self, query: zenoh.Query, model: str, key: Any, kind: str) -> None:
        payload = query.payload
        raw = b"" if payload is None else payload.to_bytes()
        try:
            message = codec.decode(raw, self.limits.max_payload_bytes) if raw else {}
        except codec.Undecodable as exc:
            try:
                query.reply_err(codec.encode(codec.body(None, Code.MALFORMED_REQUEST, str(exc))))
            finally:
                query.drop()
            return
        if not isinstance(message, dict):
            message = {"_not_a_map": message}
        self.reply(query, self.sessions.handle(kind, model, message), key)

    def _on_fallback(self, query: zenoh.Query) -> None:
        # zenoh hands this queryable every query of the per-model keys too: drop those first
        # thing, with one set lookup (the full parse below cost ~25 us on each solve query).
        if str(query.key_expr) in self._served:
            query.drop()
            return
        try:
            self._fallback(query)
        except Exception as exc:
            if not isinstance(exc, IKError):
                log.exception("fallback handler failed")
            self.reply(query, codec.error_body(None, exc))

    def _fallback(self, query: zenoh.Query) -> None:
        key = str(query.key_expr)
        parts = key.split("/")
        if any("*" in p or "$" in p for p in parts):
            query.drop()  # wildcard queries are answered by the per-model queryables
            return
        model = parts[2] if len(parts) > 2 else ""
        endpoint = "/".join(parts[4:])
        if endpoint == "register":
            self._on_register(query, model)
            return
        if model in self.registry and endpoint in (
            *ENDPOINTS,
            *(f"session/{k}" for k in SESSION_KINDS),
        ):
            query.drop()  # served by the model's own queryable
            return
        rid = None
        payload = query.payload
        if payload is not None:
            try:
                rid = codec.request_id_of(
                    codec.decode(payload.to_bytes(), self.limits.max_payload_bytes)
                )
            except (codec.Undecodable, TooLarge):
                rid = None
        if model not in self.registry:
            self.reply(query, codec.error_body(rid, ModelNotFound(model, self.registry.ids())))
            return
        valid = [*ENDPOINTS, "register"] + (
            [f"session/{k}" for k in SESSION_KINDS] if self.sessions else []
        )
        self.reply(
            query,
            codec.error_body(
                rid, MalformedRequest(f"unknown endpoint '{endpoint}'; valid: {valid}")
            ),
        )

    def _on_register(self, query: zenoh.Query, model: str) -> None:
        """Check the request here; build the model on the registrar's thread (see ``_register``)."""
        request = self._request(query, "register_request")
        if request is None:
            return
        rid = request.get("request_id")

        def refuse(why: str) -> None:
            self.reply(query, codec.error_body(rid, Busy(why)))

        if not self.registrar.submit(
            lambda: self._register(query, model, request),
            lambda: refuse("the service is shutting down; retry on another instance"),
        ):
            refuse("registrations are queued up; retry in a few seconds")

    def _register(self, query: zenoh.Query, model: str, request: dict[str, Any]) -> None:
        """Register a model (registrar thread): checks, a capped child build, then in-process.

        The URDF's structure is checked first (cheap, in-process), then the model is built once
        in a child process with capped memory and time (:func:`builder.probe`), and only then
        here, so a URDF that would crash or exhaust the builder costs the child alone.
        """
        rid = request.get("request_id")
        try:
            if model in self.registry:
                raise ModelExists(model)
            check_model_id(model)
            check_urdf_text(request["urdf"], self.limits.urdf(), request.get("lock", ()))
            builder.probe(model, request, self.limits)
            robot = handlers.register(self.registry, model, request, self.limits, check_count=True)
            msg = b"M" + msgpack.packb(
                [
                    model,
                    request["urdf"],
                    request["tip"],
                    list(request.get("lock", [])),
                    list(request.get("tips", [])),
                    request.get("description", ""),
                ],
                use_bin_type=True,
            )
            self.pool.register(msg)
            if self.local is not None:
                try:
                    self.local.warm(model)  # before the queryables: fast from the first query
                except Exception:
                    log.exception("fast path: cannot warm %s; its solves go to the workers", model)
            self._declare_model(robot)
            log.info("model registered", extra={"model": model, "joints": robot.n})
            self.reply(query, handlers.info(robot, rid, self.zid))
        except IKError as exc:
            self.reply(query, codec.error_body(rid, exc))


__all__ = ["ALIVE_PREFIX", "PREFIX", "IKService", "SolveTrace"]
