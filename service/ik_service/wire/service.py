"""The zenoh service: queryables per model, edge validation, dispatch to the worker pool.

Keys (DESIGN.md, wire contract v1):

- ``ik/v1/<model>/svc/{info,fk,solve}``: one queryable each per model, declared ``complete`` so a
  query with the default target (BEST_MATCHING) reaches exactly one instance when several serve
  the model;
- ``ik/v1/<model>/svc/session/{open,close}``: routed to ``ik_service.wire.sessions.SessionManager``
  when that module exists (see :class:`IKService`);
- ``ik/v1/*/svc/**`` (not complete): answers registrations, unregistrations, definitions
  (``ik_service.wire.definitions``) and unknown models; silent for models it serves and for other
  wildcard queries, so it never doubles an answer;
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

import contextlib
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

from ik_service.errors import (
    Busy,
    IKError,
    MalformedRequest,
    ModelExists,
    ModelNotFound,
    ModelReadOnly,
    TooLarge,
)
from ik_service.models import Registry, RobotModel, check_model_id
from ik_service.models.urdf import check_urdf_text
from ik_service.solver.solver import approximation_score
from ik_service.solver.types import (
    IterationRecord,
    SolveOptions,
    SolveResult,
    Status,
    make_pose,
)
from ik_service.wire import builder, codec, codes, definitions, handlers
from ik_service.wire.batch import BatchTask
from ik_service.wire.codes import Code
from ik_service.wire.config import ServiceConfig
from ik_service.wire.fairq import SingleTask, anonymous_client, parse_pool_answer
from ik_service.wire.registrar import Registrar
from ik_service.wire.store import BuildCaps, Record, Registration, Store, StoreError, newest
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
        self.store = Store(config.data_dir, max_bytes=8 * config.limits.max_urdf_bytes + (1 << 20))
        self._presets = frozenset(self.registry.ids())
        self._model_queryables: dict[str, list[Any]] = {}
        self._loaded: list[tuple[str, Registration]] = []
        self._serving = False  # True once the models' queryables are declared at start

    # -- life cycle ------------------------------------------------------------------------------

    def start(self) -> None:
        """Start up; the liveliness token comes last, once every model is served.

        The data directory is read, the workers start, and meanwhile the stored models are built
        (:meth:`_load_stored`) and the fast path's solvers warmed; then zenoh opens, the fallback
        queryable is declared (registrations wait on the registrar until the end of the start),
        the models of the instances already running are taken (:meth:`_sync_from_peers`), every
        model's queryables are declared, the registrar starts, and the token is declared.

        Raises:
            StoreError: the data directory cannot be used (e.g. another instance holds it).
        """
        stored = self.store.open()
        self.pool.start(while_waiting=lambda: self._load_stored(stored))
        for model, reg in self._loaded:
            self.pool.register(self._registration_message(model, reg))
        self.session = zenoh.open(self.zconf)
        self.zid = str(self.session.zid())
        self.sessions = self._session_manager()
        self._queryables.append(
            self.session.declare_queryable(f"{PREFIX}/*/svc/**", self._on_fallback, complete=False)
        )
        self._client_tokens = self.session.liveliness().declare_subscriber(
            f"{CLIENT_ALIVE_PREFIX}/*", self._on_client_token
        )
        self._sync_from_peers()
        for robot in list(self.registry):
            self._declare_model(robot)
        self._serving = True
        self.registrar.start()
        self._token = self.session.liveliness().declare_token(f"{ALIVE_PREFIX}/{self.zid}")
        log.info(
            "service up",
            extra={
                "zid": self.zid,
                "models": self.registry.ids(),
                "workers": self.pool.size,
                "worker_pids": self.pool.pids(),
                "data_dir": None if self.store.directory is None else str(self.store.directory),
            },
        )

    def _warm_local(self) -> None:
        """Build and warm the in-process solvers."""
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
        self.store.close()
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
        declared = self._model_queryables.setdefault(m, [])
        for ep in ENDPOINTS:
            key = zenoh.KeyExpr(f"{PREFIX}/{m}/svc/{ep}")
            self._keys[f"{m}/{ep}"] = key
            self._served.add(str(key))
            cb = getattr(self, f"_on_{ep}")
            declared.append(
                self.session.declare_queryable(key, self._guard(cb, m, key), complete=True)
            )
        if self.sessions is not None:
            for ep in SESSION_KINDS:
                key = zenoh.KeyExpr(f"{PREFIX}/{m}/svc/session/{ep}")
                self._served.add(str(key))
                declared.append(
                    self.session.declare_queryable(
                        key, self._guard(self._on_session, m, key, ep), complete=True
                    )
                )
        self._queryables.extend(declared)

    def _undeclare_model(self, model: str) -> None:
        """Withdraw a model's queryables (its queries then reach the fallback: unknown model)."""
        prefix = f"{PREFIX}/{model}/svc/"
        self._served = {k for k in self._served if not k.startswith(prefix)}
        for q in self._model_queryables.pop(model, []):
            try:
                q.undeclare()
            except Exception:
                log.debug("undeclare failed", exc_info=True)
            with contextlib.suppress(ValueError):
                self._queryables.remove(q)
        for ep in ENDPOINTS:
            self._keys.pop(f"{model}/{ep}", None)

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
        first_pass: SolveResult | None = None,
    ) -> None:
        """Send one solve to the worker pool.

        Args:
            query, key, model, rid, raw, trace: the query and its decoded parts.
            timeout_ms: the budget left, or None for the request's own.
            client: the fairness key (:meth:`_client_of`).
            deadline: ``time.monotonic()`` after which the solve may not end.
            opts: the request's options.
            first_start: starts the first pass already tried (the worker resumes after them).
            first_pass: the first pass's result: when the worker's search ends without a
                solution, the better approximation of the two is the answer (the whole search's,
                as if one process had run it).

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
                lambda answer: self._solved(query, key, rid, answer, first_pass, opts),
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
                    res,
                )
                return True
            res = dataclasses.replace(res, status=Status.TIMED_OUT)
        fields = handlers.result_fields(res)
        data = codec.encode({"v": codec.VERSION, "request_id": rid, **fields})
        self._reply_bytes(query, key, data)
        if trace:
            self._emit([trace_of(model, request, 0, request["target"], seed, res)])
        return True

    def _solved(
        self,
        query: zenoh.Query,
        key: Any,
        rid: Any,
        answer: bytes,
        first_pass: SolveResult | None = None,
        opts: SolveOptions | None = None,
    ) -> None:
        kind = answer[:1]
        if kind == b"R":
            self._reply_bytes(query, key, _best_of(answer[1:], first_pass, opts))
            return
        if kind == b"T":
            reply, traces = msgpack.unpackb(answer[1:], raw=False)
            self._reply_bytes(query, key, _best_of(reply, first_pass, opts))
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
        if len(parts) == 5 and parts[3] == "svc" and parts[4] == "definition":
            self._on_definition(query, key)
            return
        if any("*" in p or "$" in p for p in parts):
            query.drop()  # wildcard queries are answered by the per-model queryables
            return
        model = parts[2] if len(parts) > 2 else ""
        endpoint = "/".join(parts[4:])
        if endpoint == "register":
            self._on_register(query, model)
            return
        if endpoint == "unregister":
            self._on_unregister(query, model)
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
        valid = [*ENDPOINTS, "register", "unregister", "definition"] + (
            [f"session/{k}" for k in SESSION_KINDS] if self.sessions else []
        )
        self.reply(
            query,
            codec.error_body(
                rid, MalformedRequest(f"unknown endpoint '{endpoint}'; valid: {valid}")
            ),
        )

    # -- registered models -----------------------------------------------------------------------

    def _on_register(self, query: zenoh.Query, model: str) -> None:
        """Check the request here; build the model on the registrar's thread (see ``_register``)."""
        request = self._request(query, "register_request")
        if request is not None:
            self._submit(query, request, lambda: self._register(query, model, request))

    def _on_unregister(self, query: zenoh.Query, model: str) -> None:
        """Check the request here; remove the model on the registrar's thread, in order."""
        request = self._request(query, "unregister_request")
        if request is not None:
            self._submit(query, request, lambda: self._unregister(query, model, request))

    def _submit(self, query: zenoh.Query, request: dict[str, Any], job: Callable[[], None]) -> None:
        rid = request.get("request_id")

        def refuse(why: str) -> None:
            self.reply(query, codec.error_body(rid, Busy(why)))

        if not self.registrar.submit(
            job, lambda: refuse("the service is shutting down; retry on another instance")
        ):
            refuse("registrations are queued up; retry in a few seconds")

    def _register(self, query: zenoh.Query, model: str, request: dict[str, Any]) -> None:
        """Register a model (registrar thread); identical content again is answered as before.

        A new id or ``replace: true`` with other content: :meth:`_install`. The same content
        (the hash of :class:`Registration`) again: the same info reply, nothing changes.
        """
        rid = request.get("request_id")
        try:
            reg = Registration.of(request)
            check_model_id(model)
            replace = bool(request.get("replace", False))
            if model in self._presets:
                if replace:
                    raise ModelReadOnly(model, "replaced")
                raise ModelExists(model, "it is a preset of this instance; choose another id")
            held = self.store.get(model)
            if model in self.registry and held is not None and held.sha256 == reg.sha256:
                log.info("model registered again, same content", extra={"model": model})
                self.reply(query, handlers.info(self.registry.get(model), rid, self.zid))
                return
            if model in self.registry and not replace:
                raise ModelExists(
                    model,
                    "with other content; send replace: true to replace it (its sessions are "
                    "closed), or unregister it first",
                )
            replacing = model in self.registry
            robot = self._install(model, reg)
            log.info(
                "model replaced" if replacing else "model registered",
                extra={"model": model, "joints": robot.n, "sha256": reg.sha256},
            )
            self.reply(query, handlers.info(robot, rid, self.zid))
        except IKError as exc:
            self.reply(query, codec.error_body(rid, exc))
        except StoreError as exc:
            log.error("model not registered", extra={"model": model, "reason": str(exc)})
            self.reply(query, codec.body(rid, Code.FAILURE, f"{exc}; the model is not registered"))

    def _unregister(self, query: zenoh.Query, model: str, request: dict[str, Any]) -> None:
        """Unregister a model (registrar thread): see :meth:`_uninstall`."""
        rid = request.get("request_id")
        try:
            if model in self._presets:
                raise ModelReadOnly(model, "unregistered")
            if model not in self.registry:
                raise ModelNotFound(
                    model, [m for m in self.registry.ids() if m not in self._presets]
                )
            closed = self._uninstall(model)
            log.info("model unregistered", extra={"model": model, "sessions_closed": closed})
            self.reply(
                query,
                codec.body(
                    rid, Code.SUCCESS, "", model=model, sessions_closed=closed, service=self.zid
                ),
            )
        except IKError as exc:
            self.reply(query, codec.error_body(rid, exc))
        except StoreError as exc:
            log.error("model not unregistered", extra={"model": model, "reason": str(exc)})
            self.reply(
                query, codec.body(rid, Code.FAILURE, f"{exc}; the model is still registered")
            )

    def _build(self, model: str, reg: Registration, probe: bool) -> RobotModel:
        """Validate a registration and build its model; nothing is changed (any thread but zenoh's).

        The checks of a register request, whatever the registration came from (a request, the
        data directory, another instance): the schema, the id, the URDF's structure, the model
        count, then (``probe``) a build in the capped child process (:func:`builder.probe`), and
        the in-process build with its kinematics checks.

        Raises:
            IKError: InvalidModel, TooLarge, MalformedRequest, JointNotFound, FrameNotFound, ...
        """
        self._precheck(model, reg)
        if model not in self.registry and len(self.registry) >= self.limits.max_models:
            raise TooLarge("model count", len(self.registry) + 1, self.limits.max_models)
        if probe:
            builder.probe(model, reg.request(), self.limits)
        return handlers.register(Registry(), model, reg.request(), self.limits)

    def _precheck(self, model: str, reg: Registration) -> None:
        """The in-process checks before any build: the schema, the id, the URDF's structure."""
        check_model_id(model)
        codec.check({"v": codec.VERSION, **reg.request()}, "register_request")
        check_urdf_text(reg.urdf, self.limits.urdf(), reg.lock)

    def _probe_all(self, items: list[tuple[str, Registration]]) -> dict[str, IKError | None]:
        """Run :meth:`_precheck` and the capped child build for many models (one child for all).

        Returns:
            Per model id: the error that refuses it, or None when it passed.
        """
        out: dict[str, IKError | None] = {}
        passed: list[tuple[str, dict[str, Any]]] = []
        for model, reg in items:
            try:
                self._precheck(model, reg)
            except IKError as exc:
                out[model] = exc
                continue
            passed.append((model, reg.request()))
        for (model, _), res in zip(passed, builder.probe_many(passed, self.limits), strict=True):
            out[model] = res if isinstance(res, IKError) else None
        return out

    def _install(
        self, model: str, reg: Registration, stamp_ns: int | None = None, probe: bool = True
    ) -> RobotModel:
        """Build (with the capped child first), store, then serve a model, or replace one.

        ``probe`` False: the caller ran the capped child build already (:meth:`_probe_all`).

        The record is written (atomically) before anything serves the model, so a registration
        that was answered SUCCESS survives a crash. Replacing: the workers and the fast path drop
        the old model and its sessions are closed (``model_replaced``).

        Raises:
            IKError: from :meth:`_build`.
            StoreError: the record could not be written (nothing changed).
        """
        robot = self._build(model, reg, probe)
        replacing = model in self.registry
        stamp = time.time_ns() if stamp_ns is None else stamp_ns
        self.store.put(Record(model, stamp, reg, BuildCaps.of(self.limits)))
        if replacing:
            self._retire(model, "model_replaced")
        self.registry.add(robot, replace=True)
        self.pool.register(self._registration_message(model, reg))
        if self.local is not None:
            try:
                self.local.warm(model)  # before the queryables: fast from the first query
            except Exception:
                log.exception("fast path: cannot warm %s; its solves go to the workers", model)
        if self._serving and not replacing:
            self._declare_model(robot)
        return robot

    def _uninstall(self, model: str, stamp_ns: int | None = None) -> int:
        """Store that a model was unregistered, then stop serving it; the sessions closed.

        Raises:
            StoreError: the record could not be written (nothing changed).
        """
        stamp = time.time_ns() if stamp_ns is None else stamp_ns
        self.store.put(Record(model, stamp))
        self._undeclare_model(model)
        self.registry.remove(model)
        return self._retire(model, "model_unregistered")

    def _retire(self, model: str, reason: str) -> int:
        """Drop a model from the workers and the fast path, close its sessions; how many."""
        self._described.pop(model, None)
        self.pool.unregister(model)
        if self.local is not None:
            self.local.solvers.pop(model, None)
            self.local.failed.pop(model, None)
        return self.sessions.close_model(model, reason) if self.sessions is not None else 0

    @staticmethod
    def _registration_message(model: str, reg: Registration) -> bytes:
        """The pool's ``M`` message of a registration (``ik_service.wire.worker``)."""
        fields = [model, reg.urdf, reg.tip, list(reg.lock), list(reg.tips), reg.description]
        return b"M" + msgpack.packb(fields, use_bin_type=True)

    def _load_stored(self, stored: list[Record]) -> None:
        """Build the data directory's models (while the workers start), then warm the fast path.

        A record that proves the model passed the capped child build on this instance, under caps
        no looser than today's, skips the child (the hash shows the content is what was built);
        every other check of :meth:`_build` runs. Records without that proof, and a model that a
        previous run was building when it died (``Store.suspect``), pass the child build first
        (one child for all of them). A model that fails is logged and not served.
        """
        t0 = time.perf_counter()
        todo: list[tuple[str, Registration]] = []
        unproven: list[tuple[str, Registration]] = []
        for rec in stored:
            if rec.registration is None:
                continue
            if rec.model in self._presets:
                log.error("stored model skipped: its id is a preset", extra={"model": rec.model})
                continue
            todo.append((rec.model, rec.registration))
            caps = rec.checked
            if caps is None or not caps.within(self.limits) or rec.model == self.store.suspect:
                unproven.append((rec.model, rec.registration))
        refused = self._probe_all(unproven) if unproven else {}
        for model, reg in todo:
            self.store.mark_loading(model)
            try:
                error = refused.get(model)
                if error is not None:
                    raise error
                robot = self._build(model, reg, probe=False)
            except IKError as exc:
                log.error(
                    "stored model skipped, not served",
                    extra={"model": model, "reason": exc.message},
                )
                continue
            finally:
                self.store.mark_loading(None)
            self.registry.add(robot)
            self._loaded.append((model, reg))
            log.info("stored model loaded", extra={"model": model, "child_build": model in refused})
        if stored:
            log.info(
                "data dir read",
                extra={
                    "records": len(stored),
                    "loaded": [m for m, _ in self._loaded],
                    "seconds": round(time.perf_counter() - t0, 3),
                },
            )
        self._warm_local()

    def _sync_from_peers(self) -> None:
        """Take the models of the instances already running (start-up; before the token).

        Per model id the newest record among this instance's and theirs wins. Every registration
        taken from them passes the capped child build (one child process builds them all, see
        :func:`builder.probe_many`) and then :meth:`_install` (every other check, the record
        stored here); an unregistration is applied and stored too.
        """
        assert self.session is not None
        t0 = time.perf_counter()
        seen, remote = definitions.fetch(self.session, self.limits.max_payload_bytes)
        if not seen:
            return
        mine = {r.model: r for r in self.store.records()}
        changes = []
        for model, rec in sorted(newest([*mine.values(), *remote]).items()):
            held = mine.get(model)
            if held is rec or (held is not None and held.sha256 == rec.sha256):
                continue
            if model in self._presets:
                log.warning(
                    "model of another instance skipped: a preset here", extra={"model": model}
                )
                continue
            changes.append(rec)
        refused = self._probe_all(
            [(r.model, r.registration) for r in changes if r.registration is not None]
        )
        taken = []
        for rec in changes:
            model = rec.model
            try:
                if rec.registration is not None:
                    error = refused.get(model)
                    if error is not None:
                        raise error
                    self._install(model, rec.registration, rec.stamp_ns, probe=False)
                elif model in self.registry:
                    self._uninstall(model, rec.stamp_ns)
                else:
                    self.store.put(rec)
            except (IKError, StoreError) as exc:
                log.error(
                    "model of another instance skipped",
                    extra={"model": model, "reason": getattr(exc, "message", str(exc))},
                )
                continue
            taken.append(model)
        log.info(
            "models taken from other instances",
            extra={
                "services": seen,
                "changed": taken,
                "seconds": round(time.perf_counter() - t0, 3),
            },
        )

    def _on_definition(self, query: zenoh.Query, key: str) -> None:
        """Answer ``ik/v1/<model or *>/svc/definition``: one reply per matching record."""
        request = self._request(query, "definition_request", allow_empty=True)
        if request is None:
            return
        rid = request.get("request_id")
        wanted = zenoh.KeyExpr(key)
        sent = 0
        try:
            for rec in self.store.records():
                if rec.registered and (
                    rec.model not in self.registry or rec.model in self._presets
                ):
                    continue  # not served here (it failed to load)
                rkey = zenoh.KeyExpr(f"{PREFIX}/{rec.model}/svc/definition")
                if wanted.intersects(rkey):
                    body = codec.body(rid, Code.SUCCESS, "", **rec.to_wire(), service=self.zid)
                    query.reply(rkey, codec.encode(body), encoding=_ENCODING)
                    sent += 1
            if not sent and "*" not in key and "$" not in key:
                model = key.split("/")[2]
                exc: IKError = (
                    ModelReadOnly(model, "sent as a definition")
                    if model in self._presets
                    else ModelNotFound(
                        model, [m for m in self.registry.ids() if m not in self._presets]
                    )
                )
                query.reply(
                    query.key_expr, codec.encode(codec.error_body(rid, exc)), encoding=_ENCODING
                )
        finally:
            query.drop()


def _best_of(reply: bytes, first_pass: SolveResult | None, opts: SolveOptions | None) -> bytes:
    """A resumed search's reply, with the first pass's approximation where that was better."""
    if first_pass is None or opts is None:
        return reply
    out = msgpack.unpackb(reply, raw=False)
    if out.get("status") not in ("no_solution", "timed_out"):
        return reply
    mine = approximation_score(first_pass.position_residual, first_pass.rotation_residual, opts)
    res = out["residual"]
    if mine >= approximation_score(res["position"], res["rotation"], opts):
        return reply
    fields = handlers.result_fields(first_pass)
    out["solution"], out["residual"] = fields["solution"], fields["residual"]
    return codec.encode(out)


__all__ = ["ALIVE_PREFIX", "PREFIX", "IKService", "SolveTrace"]
