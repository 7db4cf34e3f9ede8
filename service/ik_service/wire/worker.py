"""Solver worker processes and the pool that feeds them.

Each worker process holds its own :class:`~ik_service.models.Registry` and one ``IKSolver`` per
model; it talks to the service over one persistent pipe carrying msgpack bytes (no pickling of
objects). Messages are ``op byte + msgpack``:

- ``S [model, trace, raw request, timeout_ms or None, first_start]``: one solve (``timeout_ms``,
  if given, replaces the request's budget: what is left after the service's in-process first
  pass; ``first_start``: the starts that pass tried, skipped here); answer ``R`` + the encoded
  reply (``T`` + ``[reply, trace]`` when tracing).
- ``B [model, trace, sub request]``: a chunk of a batch; answer ``C`` + ``[n, n solved,
  concatenated encoded results]`` (``T``-wrapped when tracing).
- ``M [id, urdf, tip, lock, tips, description]``: register a model; answer ``R`` or ``E [text]``.

The pool keeps a FIFO of jobs bounded by ``queue_size`` (``Busy`` past it, never a silent drop).
A job is written straight to an idle worker from the submitting thread (the zenoh callback), and one
reader thread per worker takes the answers and starts the next job. Registrations are kept in a log
replayed to every worker before its next job, so a model registered while a worker was busy (or
before a crashed worker was restarted) is there when it is needed.
"""

from __future__ import annotations

import dataclasses
import logging
import multiprocessing as mp
import threading
import time
import traceback
from collections import deque
from collections.abc import Callable
from dataclasses import dataclass, field
from multiprocessing.connection import Connection
from typing import Any

import ik_schemas
import msgpack

from ik_service.errors import Busy, IKError, InvalidModel, MalformedRequest
from ik_service.wire import handlers
from ik_service.wire.codec import VERSION, encode, error_body
from ik_service.wire.config import Limits

log = logging.getLogger("ik_service.wire.worker")


# ----------------------------------------------------------------------------------------------
# worker process side
# ----------------------------------------------------------------------------------------------


def trace_of(
    model: str,
    request: dict[str, Any],
    index: int,
    target: dict[str, Any],
    seed: Any,
    result: Any,
) -> dict[str, Any]:
    """The plain-data trace of one solve (the fields of ``service.SolveTrace``)."""
    return {
        "model": model,
        "request_id": request.get("request_id"),
        "index": index,
        "target": target,
        "seed": None if seed is None else [float(x) for x in seed],
        "result": result.to_dict(),
        "trace": [[r.attempt, r.position_error, r.rotation_error, r.damping] for r in result.trace],
    }


class SolverState:
    """A registry with one warmed ``IKSolver`` per model, and the solve handling around it.

    Used by every worker process, and by the service process for its in-process fast path (see
    :mod:`ik_service.wire.service`), so both produce replies of the same content.

    Args:
        presets: preset models to load when ``registry`` is None (None: every preset).
        limits: the service's limits (option ranges).
        registry: an existing registry to share (the service process passes its own).
        warm: build and warm a solver per model now (see :meth:`warm`).
    """

    def __init__(
        self,
        presets: list[str] | None,
        limits: Limits,
        registry: Any = None,
        warm: bool = True,
    ) -> None:
        from ik_service.models import Registry

        self.registry = Registry.with_presets(presets) if registry is None else registry
        self.limits = limits
        self.solvers: dict[str, Any] = {}
        self.failed: dict[str, str] = {}
        """Models whose registration failed in this process, with the reason."""
        if warm:
            for robot in list(self.registry):
                self.warm(robot.id)

    def warm(self, model: str) -> Any:
        """Build the model's solver and warm it (every tip's seed database, every kernel path).

        ``IKSolver.warm_up`` builds the seed databases and runs quick solves (reachable and
        unreachable, with and without recording), so no request pays a compile or a build.

        Returns:
            The solver.
        """
        from ik_service.solver import IKSolver

        solver = self.solvers.get(model)
        if solver is None:
            solver = IKSolver(self.registry.get(model))
        solver.warm_up()
        self.solvers[model] = solver  # published only once warm (the fast path looks it up)
        return solver

    def solver(self, model: str) -> Any:
        """The model's solver (built and warmed on first use)."""
        s = self.solvers.get(model)
        if s is None:
            s = self.warm(model)
        return s

    def solve_request(
        self,
        model: str,
        request: dict[str, Any],
        trace: bool,
        offset: int | None = None,
        timeout_ms: float | None = None,
        first_start: int = 0,
    ) -> tuple[list[Any], list[Any]]:
        """Solve every target of a request; per-target results and (optional) traces.

        Args:
            model: model id.
            request: the (checked) solve request, or a batch chunk.
            trace: record per-iteration traces.
            offset: for a batch chunk, index of its first target in the whole batch; each target
                of a chunk is checked against the pose schema here (the service process checked
                the rest of the request), a bad one gives a MALFORMED_REQUEST result.
            timeout_ms: time budget [ms] replacing the request's (what is left of it after the
                service's in-process first pass), or None.
            first_start: start configurations the first pass already tried; the search resumes
                after them (``SolveOptions.first_start``).
        """
        if model in self.failed:
            raise InvalidModel(
                f"model '{model}' could not be loaded by this worker: {self.failed[model]}"
            )
        robot = self.registry.get(model)
        solver = self.solver(model)
        opts = handlers.options(request, self.limits, record=trace)
        if timeout_ms is not None or first_start:
            opts = dataclasses.replace(
                opts,
                timeout_ms=opts.timeout_ms if timeout_ms is None else timeout_ms,
                first_start=first_start,
            )
        seed = handlers.seed(robot, request)
        tip = robot.check_tip(request.get("tip"))
        targets = request["targets"] if "targets" in request else [request["target"]]
        results: list[Any] = []
        traces: list[Any] = []
        check_pose = ik_schemas.definition_validator("pose") if offset is not None else None
        for i, t in enumerate(targets):
            try:
                where = "target" if offset is None else f"targets[{offset + i}]"
                if check_pose is not None:
                    try:
                        check_pose(t)
                    except ik_schemas.JsonSchemaValueException as exc:
                        path = ["targets", offset + i, *ik_schemas.error_path(exc)]  # type: ignore[operator]
                        raise MalformedRequest(f"{where}: {exc.message}", path) from None
                pose = handlers.target_pose(t, where)
                res = solver.solve(pose, seed, opts, tip)
            except IKError as exc:
                err = error_body(None, exc)
                del err["v"], err["request_id"]
                results.append(err)
                traces.append(None)
                continue
            results.append(handlers.result_fields(res))
            if trace:
                traces.append(trace_of(model, request, (offset or 0) + i, t, seed, res))
        return results, traces

    def handle(self, msg: bytes) -> bytes:
        """Answer one pool message (see the module docstring for the ops)."""
        op = msg[:1]
        args = msgpack.unpackb(msg[1:], raw=False)
        if op == b"S":
            model, trace, raw = args[:3]
            timeout_ms = args[3] if len(args) > 3 else None
            first_start = args[4] if len(args) > 4 else 0
            request = msgpack.unpackb(raw, raw=False)
            rid = request.get("request_id")
            try:
                results, traces = self.solve_request(
                    model, request, trace, None, timeout_ms, first_start
                )
                reply = encode({"v": VERSION, "request_id": rid, **results[0]})
            except Exception as exc:  # every failure becomes a reply, never a crash
                if not isinstance(exc, IKError):
                    log.error("solve failed: %s", traceback.format_exc())
                return b"R" + encode(error_body(rid, exc))
            if trace and traces[0] is not None:
                return b"T" + msgpack.packb([reply, traces], use_bin_type=True)
            return b"R" + reply
        if op == b"B":
            model, trace, raw, offset = args
            request = msgpack.unpackb(raw, raw=False)
            try:
                results, traces = self.solve_request(model, request, trace, offset)
            except Exception as exc:
                if not isinstance(exc, IKError):
                    log.error("batch failed: %s", traceback.format_exc())
                err = error_body(None, exc)
                del err["v"], err["request_id"]
                results = [err] * len(request["targets"])
                traces = []
            packed = b"".join(msgpack.packb(r, use_bin_type=True) for r in results)
            solved = sum(1 for r in results if r["error_code"] == 1)
            out = msgpack.packb([len(results), solved, packed], use_bin_type=True)
            if trace:
                return b"T" + msgpack.packb([out, [t for t in traces if t is not None]])
            return b"C" + out
        if op == b"M":
            model_id, urdf, tip, lock, tips, description = args
            try:
                handlers.register(
                    self.registry,
                    model_id,
                    {
                        "urdf": urdf,
                        "tip": tip,
                        "lock": lock,
                        "tips": tips,
                        "description": description,
                    },
                    self.limits,
                )
                self.warm(model_id)
            except Exception as exc:  # recorded: its solves get a clear error, not a traceback
                reason = exc.message if isinstance(exc, IKError) else f"{type(exc).__name__}: {exc}"
                self.failed[model_id] = reason
                return b"E" + msgpack.packb([reason])
            return b"R"
        if op == b"P":
            return b"R"
        return b"E" + msgpack.packb([f"unknown op {op!r}"])


def worker_main(
    conn: Connection, presets: list[str] | None, limits: dict[str, Any], level: int
) -> None:
    """Entry point of a worker process: serve messages on ``conn`` until it closes."""
    import signal

    signal.signal(signal.SIGINT, signal.SIG_IGN)  # the service stops its workers itself
    from ik_service.wire.logs import setup_logging

    setup_logging(logging.getLevelName(level))
    state = SolverState(presets, Limits(**limits))
    conn.send_bytes(b"R")
    while True:
        try:
            msg = conn.recv_bytes()
        except (EOFError, OSError):
            return
        try:
            out = state.handle(msg)
        except Exception as exc:  # a bug in handle must not kill the worker
            log.error("worker error: %s", traceback.format_exc())
            out = b"E" + msgpack.packb([f"internal error: {exc}"])
        conn.send_bytes(out)


# ----------------------------------------------------------------------------------------------
# service side
# ----------------------------------------------------------------------------------------------


@dataclass
class Job:
    """One message for a worker and what to do with its answer.

    Attributes:
        message: op byte + msgpack (see the module docstring).
        done: called with the worker's answer bytes, or None when the worker died.
        internal: a registration replay (not counted against the queue bound).
    """

    message: bytes
    done: Callable[[bytes | None], None]
    internal: bool = False


@dataclass
class _Worker:
    index: int
    process: Any = None
    conn: Connection | None = None
    inflight: deque[Job] = field(default_factory=deque)
    synced: int = 0
    reader: threading.Thread | None = None
    restarts: int = 0


class WorkerPool:
    """A fixed number of solver processes fed from one bounded FIFO (see module docstring)."""

    def __init__(
        self, workers: int, presets: list[str] | None, limits: Limits, log_level: int
    ) -> None:
        self.size = workers
        self.presets = presets
        self.limits = limits
        self.log_level = log_level
        self._ctx = mp.get_context("spawn")
        self._lock = threading.Lock()
        self._pending: deque[Job] = deque()
        self._workers = [_Worker(i) for i in range(workers)]
        self._registrations: list[bytes] = []
        self._closed = False

    # -- life cycle ------------------------------------------------------------------------------

    def start(
        self, timeout_s: float = 120.0, while_waiting: Callable[[], None] | None = None
    ) -> None:
        """Start every worker and wait until each has loaded and warmed its models.

        Args:
            timeout_s: how long to wait for the workers [s].
            while_waiting: run in this thread after the workers are spawned, before waiting for
                them (the service warms its own solvers meanwhile).

        Raises:
            RuntimeError: if a worker is not ready within ``timeout_s``.
        """
        for w in self._workers:
            self._spawn(w)
        if while_waiting is not None:
            while_waiting()
        deadline = time.monotonic() + timeout_s
        for w in self._workers:
            assert w.conn is not None
            if not w.conn.poll(max(0.0, deadline - time.monotonic())):
                raise RuntimeError(f"worker {w.index} not ready within {timeout_s:g} s")
            w.conn.recv_bytes()
        for w in self._workers:
            w.reader = threading.Thread(
                target=self._read, args=(w,), name=f"ik-worker-{w.index}", daemon=True
            )
            w.reader.start()

    def _spawn(self, w: _Worker) -> None:
        parent, child = self._ctx.Pipe(duplex=True)
        limits = {k: getattr(self.limits, k) for k in self.limits.__dataclass_fields__}
        p = self._ctx.Process(
            target=worker_main,
            args=(child, self.presets, limits, self.log_level),
            name=f"ik-worker-{w.index}",
            daemon=True,
        )
        p.start()
        child.close()
        w.process, w.conn, w.synced = p, parent, 0

    def close(self, timeout_s: float = 5.0) -> None:
        """Stop the workers (pending jobs are answered as if their worker died)."""
        with self._lock:
            self._closed = True
            pending = list(self._pending)
            self._pending.clear()
        for job in pending:
            job.done(None)
        for w in self._workers:
            if w.conn is not None:
                w.conn.close()
        # A worker exits on EOF of its pipe, but forked siblings inherit copies of the parent's
        # pipe ends, so EOF may never come: give each a moment, then terminate it.
        for w in self._workers:
            if w.process is not None:
                w.process.join(min(timeout_s, 0.5))
                if w.process.is_alive():
                    w.process.terminate()
                    w.process.join(timeout_s)

    # -- jobs ------------------------------------------------------------------------------------

    @property
    def pending(self) -> int:
        """Jobs waiting for a worker."""
        return len(self._pending)

    def submit(self, jobs: list[Job]) -> None:
        """Queue jobs (all or none).

        Raises:
            Busy: if the queue cannot take them all.
        """
        with self._lock:
            if self._closed:
                raise Busy("the service is shutting down")
            if len(self._pending) + len(jobs) > self.limits.queue_size + self._idle_count():
                raise Busy(
                    f"request queue is full ({len(self._pending)} jobs waiting, limit "
                    f"{self.limits.queue_size}); retry later or use another instance"
                )
            self._pending.extend(jobs)
            for w in self._workers:
                if not self._pending:
                    break
                if not w.inflight and w.conn is not None:
                    self._start_next(w)

    def register(self, message: bytes) -> None:
        """Log a registration (``M`` message); every worker gets it before its next job."""
        with self._lock:
            self._registrations.append(message)
            for w in self._workers:
                if not w.inflight and w.conn is not None:
                    self._sync(w)

    def _idle_count(self) -> int:
        return sum(1 for w in self._workers if not w.inflight)

    def _sync(self, w: _Worker) -> None:
        # Called with the lock held: replay registrations the worker has not seen.
        assert w.conn is not None
        while w.synced < len(self._registrations):
            msg = self._registrations[w.synced]
            w.synced += 1
            job = Job(msg, self._registration_done, internal=True)
            w.inflight.append(job)
            w.conn.send_bytes(msg)

    def _start_next(self, w: _Worker) -> None:
        # Called with the lock held and w idle.
        self._sync(w)
        if not self._pending:
            return
        job = self._pending.popleft()
        w.inflight.append(job)
        assert w.conn is not None
        try:
            w.conn.send_bytes(job.message)
        except OSError:
            pass  # the reader sees the dead pipe and fails the job

    @staticmethod
    def _registration_done(answer: bytes | None) -> None:
        if answer is not None and answer[:1] == b"E":
            log.error("a worker failed to register a model: %s", msgpack.unpackb(answer[1:]))

    def _read(self, w: _Worker) -> None:
        while True:
            conn = w.conn
            assert conn is not None
            try:
                answer: bytes | None = conn.recv_bytes()
            except (EOFError, OSError):
                answer = None
            if answer is None:
                with self._lock:
                    failed = list(w.inflight)
                    w.inflight.clear()
                    closed = self._closed
                for job in failed:
                    job.done(None)
                if closed:
                    return
                log.error(
                    "worker %d died (exit code %s); restarting it", w.index, w.process.exitcode
                )
                self._restart(w)
                continue
            with self._lock:
                job = w.inflight.popleft()
                if not w.inflight and not self._closed:
                    self._start_next(w)
            try:
                job.done(answer)
            except Exception:
                log.error("job completion failed: %s", traceback.format_exc())

    def _restart(self, w: _Worker) -> None:
        w.restarts += 1
        if w.process is not None:
            w.process.join(1.0)
        self._spawn(w)
        assert w.conn is not None
        if not w.conn.poll(120.0):
            log.error("restarted worker %d is not ready", w.index)
        else:
            w.conn.recv_bytes()
        with self._lock:
            if self._pending and not w.inflight:
                self._start_next(w)
            elif not w.inflight:
                self._sync(w)

    def pids(self) -> list[int]:
        """Process ids of the workers (for tests and logs)."""
        return [int(w.process.pid) for w in self._workers if w.process is not None]


_WorkerState = SolverState  # the former name

__all__ = ["Job", "SolverState", "WorkerPool", "trace_of", "worker_main"]
