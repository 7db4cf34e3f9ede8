"""Solve queries: the limits, the in-process first pass, the worker pool, batches.

Before anything is queued a solve is checked against every limit, its work (targets x
``timeout_ms``) against ``max_work_ms`` included, and given a deadline (``handlers.deadline_ms``).
The pool (:class:`~ik_service.wire.pool.WorkerPool`) serves requests round-robin per client,
where the client is the querier's zenoh id from the query's ``source_info`` (else the request
alone).

Single-target solves take a fast path first (``ServiceConfig.fast_path``, on by default): the
service process holds its own warmed ``IKSolver`` per model (a
:class:`~ik_service.wire.worker.SolverState` sharing the service's registry, so registered models
are there too) and solves in the zenoh callback with a *bounded first pass*: the request's
options with ``max_restarts`` at most :data:`FAST_RESTARTS` (the seed attempt, then the seed
database's neighbours, no random restarts) and a time budget of at most :data:`FAST_BUDGET_MS`.
A solved target is answered at once, with no cross-process hop. Otherwise the request goes to
the worker pool with what is left of its ``timeout_ms`` (none left: the first pass's best
approximation, ``TIMED_OUT``), the worker resuming after the starts the first pass tried; when
the whole search ends without a solution the better approximation of the two is the answer. A
first pass that already was the whole search (``max_restarts <= FAST_RESTARTS``, not cut short) is
answered as it is. Only one query at a time uses the in-process solvers (a non-blocking lock; a
busy one sends the query to the workers), so concurrent clients still spread over the workers.
``mode: "distance"``, ``max_iterations`` above :data:`FAST_MAX_ITERATIONS`, ``avoid_collisions``
(with the model's scene attached, :mod:`ik_service.wire.scenes`) and batches always go to the
workers. Replies have the same content either way (``handlers.result_fields``).

The first pass is one compiled call that holds the GIL: :data:`FAST_BUDGET_MS` stops new
attempts and :data:`FAST_MAX_ITERATIONS` bounds one attempt, so the session tick threads of this
process wait at most about that long for it (``bench/RESULTS.md`` has the measured holds).

``<prefix>`` is :data:`ik_contract.keys.PREFIX`; :mod:`ik_contract.keys` builds every key.
"""

from __future__ import annotations

import dataclasses
import logging
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

import numpy as np
import pinocchio as pin
import zenoh
from ik_contract.codes import Code

from ik_service.collision import Scene
from ik_service.errors import IKError, TooLarge
from ik_service.models import Registry
from ik_service.solver.solver import approximation_score
from ik_service.solver.types import IterationRecord, SolveOptions, SolveResult, Status, make_pose
from ik_service.wire import codec, handlers, jobs, queries
from ik_service.wire.batch import BatchTask
from ik_service.wire.config import Limits
from ik_service.wire.fairq import SingleTask, anonymous_client
from ik_service.wire.pool import WorkerPool
from ik_service.wire.scenes import Scenes, attach
from ik_service.wire.worker import SolverState, trace_of

log = logging.getLogger("ik_service.wire.solves")

FAST_RESTARTS = 6
"""Most attempts after the seed in the in-process first pass (the seed database gives 6)."""
FAST_BUDGET_MS = 0.4
"""Time budget of the first pass [ms]: no attempt starts after it (the running one finishes)."""
FAST_MAX_ITERATIONS = 100
"""Requests with a larger ``max_iterations`` (per attempt) skip the first pass."""
MAX_CHUNK_TARGETS = 64
"""Most targets in one batch chunk (the chunk's time slice usually ends it first)."""


@dataclass
class SolveTrace:
    """One solve with its per-iteration trace, handed to :attr:`Solves.tracer`.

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


@dataclass(frozen=True)
class _Solve:
    """One solve query on its way: the query and what was decoded from it."""

    query: zenoh.Query
    key: Any
    model: str
    request: dict[str, Any]
    raw: bytes
    opts: SolveOptions
    client: str
    deadline: float
    t0: float

    @property
    def rid(self) -> Any:
        return self.request.get("request_id")


class Solves:
    """Answers ``svc/solve`` queries (see the module docstring).

    Args:
        registry: the service's models.
        pool: the worker pool.
        local: the in-process solvers of the first pass, or None (no fast path).
        limits: the service's limits.

    Attributes:
        tracer: a callable taking a :class:`SolveTrace`, or None. When set, solves run with
            ``record=True`` and every solve with its trace is handed to it (from a zenoh or pool
            thread; it must not block for long).
    """

    def __init__(
        self, registry: Registry, pool: WorkerPool, local: SolverState | None, limits: Limits
    ) -> None:
        self.registry, self.pool, self.local, self.limits = registry, pool, local, limits
        self.tracer: Callable[[SolveTrace], None] | None = None
        self.scenes: Scenes | None = None
        """The models' scenes (collision-free solves carry theirs to the worker)."""
        self._local_lock = threading.Lock()
        self._first_options: dict[SolveOptions, SolveOptions] = {}

    def on_solve(self, query: zenoh.Query, model: str, key: Any) -> None:
        """Answer one solve query (the zenoh callback of ``<prefix>/<model>/svc/solve``)."""
        t0, received = time.perf_counter(), time.monotonic()
        raw = queries.payload_of(query)
        limits = self.limits
        request = queries.request(
            query,
            "solve_request",
            limits.max_payload_bytes,
            raw=raw,
            defer="targets",
            max_items=limits.max_batch,
        )
        if request is None:
            return
        try:
            batch = "targets" in request
            n = len(request["targets"]) if batch else 1
            if n > limits.max_batch:
                raise TooLarge("batch", n, limits.max_batch)
            # Every limit is checked before anything is queued.
            opts = handlers.base_options(request, limits, record=self.tracer is not None)
            handlers.check_work(n, opts.timeout_ms, limits)
            deadline = received + handlers.deadline_ms(request, n, opts.timeout_ms, limits) * 1e-3
            avoid = bool(request.get("avoid_collisions"))
            if avoid:  # the worker checks candidates against the scene as it is now
                request = attach(request, self.scenes.get(model) if self.scenes else Scene())
                raw = codec.encode(request)
            solve = _Solve(query, key, model, request, raw, opts, client_of(query), deadline, t0)
            if batch:
                self._batch(solve)
            elif self.local is None or avoid or not self._first_pass(solve):
                self._forward(solve)
        except IKError as exc:
            queries.reply(query, codec.error_body(request.get("request_id"), exc), key)

    # -- single targets --------------------------------------------------------------------------

    def _first_pass(self, s: _Solve) -> bool:
        """The in-process first pass; False when it does not apply (the caller forwards).

        Raises:
            Busy: if the query is forwarded and the queue is full.
        """
        assert self.local is not None
        solver = self.local.solvers.get(s.model)
        if (
            solver is None
            or s.request.get("mode") == "distance"
            or handlers.is_task_solve(s.request)  # several tips, bounds or posture: a worker's
            or s.request.get("max_iterations", 0) > FAST_MAX_ITERATIONS
            or not self._local_lock.acquire(blocking=False)
        ):
            return False
        try:
            robot = self.registry.get(s.model)
            first = self._first_options_of(s.opts).with_rng_seed(s.request.get("rng_seed"))
            seed = handlers.seed(robot, s.request)
            tip = robot.check_tip(s.request.get("tip"))
            res = solver.solve(handlers.target_pose(s.request["target"]), seed, first, tip)
        except IKError as exc:
            queries.reply(s.query, codec.error_body(s.rid, exc), s.key)  # what a worker answers
            return True
        finally:
            self._local_lock.release()
        whole = res.status is Status.NO_SOLUTION and s.opts.max_restarts <= FAST_RESTARTS
        if res.status is not Status.SOLVED and not whole:
            left_ms = s.opts.timeout_ms - (time.perf_counter() - s.t0) * 1e3
            if left_ms > 0:
                self._forward(s, left_ms, res)
                return True
            res = dataclasses.replace(res, status=Status.TIMED_OUT)
        fields = handlers.result_fields(res)
        queries.reply(s.query, {"v": codec.VERSION, "request_id": s.rid, **fields}, s.key)
        if self.tracer is not None:
            self._emit([trace_of(s.model, s.request, 0, s.request["target"], seed, res)])
        return True

    def _first_options_of(self, opts: SolveOptions) -> SolveOptions:
        """``opts`` with the first pass's restarts and budget (cached per base ``opts``)."""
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

    def _forward(
        self, s: _Solve, left_ms: float | None = None, first: SolveResult | None = None
    ) -> None:
        """Send one solve to the worker pool.

        Args:
            s: the solve.
            left_ms: the budget left after the first pass, or None for the request's own.
            first: the first pass's result (the worker resumes after its starts; when the
                search ends without a solution, the better approximation of the two answers).

        Raises:
            Busy: if the queue is full.
        """
        budget = s.opts.timeout_ms if left_ms is None else left_ms
        first_start = 0 if first is None else first.restarts + 1
        trace = self.tracer is not None

        def job(cut_ms: float | None) -> jobs.SolveJob:  # cut_ms: the budget cut to the time left
            return jobs.SolveJob(
                s.model, trace, s.raw, left_ms if cut_ms is None else cut_ms, first_start
            )

        self.pool.submit(
            SingleTask(
                s.client,
                s.deadline,
                budget,
                budget > self.limits.chunk_ms,
                job,
                lambda answer: self._answered(s, answer, first),
            )
        )

    def _answered(self, s: _Solve, answer: jobs.Answer, first: SolveResult | None) -> None:
        if isinstance(answer, jobs.SolveAnswer):
            reply, better = best_of(answer.reply, first, s.opts)
            queries.reply_bytes(s.query, s.key, reply)
            if answer.traces:  # the trace shows what was answered
                self._emit(
                    answer.traces
                    if better is None
                    else [answered(better, t) for t in answer.traces]
                )
        elif isinstance(answer, jobs.Failed):  # never started, or the worker died or hung
            queries.reply(s.query, codec.body(s.rid, Code(answer.code), answer.message), s.key)
        else:
            message = f"worker answered {type(answer).__name__}"
            queries.reply(s.query, codec.body(s.rid, Code.FAILURE, message), s.key)

    # -- batches ---------------------------------------------------------------------------------

    def _batch(self, s: _Solve) -> None:
        """Queue a batch as one task that hands out chunks and replies once, in request order.

        Raises:
            Busy: if the queue cannot take it.
        """
        targets = s.request["targets"]
        per_chunk = min(MAX_CHUNK_TARGETS, max(1, -(-len(targets) // (self.pool.size * 4))))
        self.pool.submit(
            BatchTask(
                client=s.client,
                deadline=s.deadline,
                budget_ms=s.opts.timeout_ms,
                long=s.opts.timeout_ms > self.limits.chunk_ms,
                model=s.model,
                trace=self.tracer is not None,
                request={k: v for k, v in s.request.items() if k != "targets"},
                targets=targets,
                chunk_targets=per_chunk,
                chunk_ms=self.limits.chunk_ms,
                reply=lambda data: queries.reply_bytes(s.query, s.key, data),
                emit=self._emit,
                requeue=self.pool.requeue,
            )
        )

    def _emit(self, traces: list[dict[str, Any] | None]) -> None:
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


def client_of(query: zenoh.Query) -> str:
    """The fairness key of a query: its querier's zenoh id if the query carries it."""
    info = query.source_info
    return anonymous_client() if info is None else str(info.source_id.zid)


def best_of(
    reply: bytes, first: SolveResult | None, opts: SolveOptions
) -> tuple[bytes, SolveResult | None]:
    """A resumed search's reply, with the first pass's approximation where that was better.

    Returns:
        The reply to send, and ``first`` when its solution and residuals replaced the worker's
        (else None).
    """
    if first is None:
        return reply, None
    out = codec.decode(reply, len(reply))
    if out.get("status") not in ("no_solution", "timed_out"):
        return reply, None
    mine = approximation_score(first.position_residual, first.rotation_residual, opts)
    res = out["residual"]
    if mine >= approximation_score(res["position"], res["rotation"], opts):
        return reply, None
    fields = handlers.result_fields(first)
    out["solution"], out["residual"] = fields["solution"], fields["residual"]
    return codec.encode(out), first


def answered(better: SolveResult, trace: dict[str, Any] | None) -> dict[str, Any] | None:
    """A worker's trace of a solve whose answer took ``better``'s solution and residuals."""
    if trace is None:
        return None
    result = dict(trace["result"])
    result["values"] = [float(x) for x in better.values]
    result["position_residual"] = better.position_residual
    result["rotation_residual"] = better.rotation_residual
    return {**trace, "result": result}


__all__ = ["FAST_BUDGET_MS", "FAST_MAX_ITERATIONS", "FAST_RESTARTS", "SolveTrace", "Solves"]
