"""Solver worker processes and the pool that feeds them.

Each worker process holds its own :class:`~ik_service.models.Registry` and one ``IKSolver`` per
model; it talks to the service over one persistent pipe carrying msgpack bytes (no pickling of
objects). Messages are ``op byte + msgpack``:

- ``S [model, trace, raw request, timeout_ms or None, first_start]``: one solve (``timeout_ms``,
  if given, replaces the request's budget: what is left after the service's in-process first
  pass; ``first_start``: the starts that pass tried, skipped here); answer ``R`` + the encoded
  reply (``T`` + ``[reply, trace]`` when tracing).
- ``B [model, trace, sub request, offset, slice_ms]``: a chunk of a batch (``offset``: index of
  its first target in the batch); no target starts once ``slice_ms`` has passed (the first always
  runs); answer ``C`` + ``[n done, n solved, concatenated encoded results of the first n]``
  (``T``-wrapped when tracing).
- ``M [id, urdf, tip, lock, tips, description]``: register a model; answer ``R`` or ``E [text]``.
- ``U [id]``: unregister a model (nothing when it is not there); answer ``R``.

The pool (:class:`WorkerPool`, service side) shares the workers fairly between clients (per-client
queues served round-robin, deadlines, a watchdog; see its docstring and
:mod:`ik_service.wire.fairq`). Besides the worker's answers, a job's ``done`` callback may get a
pool-made ``X`` + ``[code, message]`` answer: never started, or its worker died or stopped
responding.
"""

from __future__ import annotations

import dataclasses
import logging
import multiprocessing as mp
import threading
import time
import traceback
from collections import Counter, OrderedDict, deque
from collections.abc import Callable
from dataclasses import dataclass, field
from multiprocessing.connection import Connection
from typing import Any

import ik_schemas
import msgpack

from ik_service.errors import Busy, IKError, InvalidModel, MalformedRequest
from ik_service.wire import handlers
from ik_service.wire.codec import VERSION, encode, error_body
from ik_service.wire.codes import Code
from ik_service.wire.config import Limits
from ik_service.wire.fairq import FairQueue, Job, Task, pool_answer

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
        slice_ms: float | None = None,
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
            slice_ms: no target is started once this long [ms] has passed since the first one
                (which always runs); the results then cover the first targets only. None: all.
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
        t0 = time.perf_counter()
        for i, t in enumerate(targets):
            if slice_ms is not None and i > 0 and (time.perf_counter() - t0) * 1e3 >= slice_ms:
                break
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
            model, trace, raw, offset = args[:4]
            slice_ms = args[4] if len(args) > 4 else None
            request = msgpack.unpackb(raw, raw=False)
            try:
                results, traces = self.solve_request(
                    model, request, trace, offset, slice_ms=slice_ms
                )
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
        if op == b"U":
            (model_id,) = args
            if model_id in self.registry:
                self.registry.remove(model_id)
            self.solvers.pop(model_id, None)
            self.failed.pop(model_id, None)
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

REGISTER_BUDGET_MS = 120_000.0
"""Watchdog budget of a registration replayed to a worker (model build and warm-up) [ms]."""
WATCH_PERIOD_S = 0.05
"""How often the pool looks for expired requests and unresponsive workers [s]."""
NOT_STARTED = (
    "not started: the request's deadline passed while it waited for a worker (ask for less "
    "work, give a longer deadline_ms, or retry later)"
)
_NO_OP = b"P" + msgpack.packb([])
"""A no-op message: what a registration undone by an unregistration becomes in the log."""


@dataclass
class _Worker:
    index: int
    process: Any = None
    conn: Connection | None = None
    inflight: deque[Job] = field(default_factory=deque)
    synced: int = 0
    reader: threading.Thread | None = None
    restarts: int = 0
    ready: bool = False  # started and warmed: jobs may be sent to it
    stalled: bool = False  # killed by the watchdog: answers are ignored until its pipe ends


class WorkerPool:
    """A fixed number of solver processes shared fairly between clients.

    Requests come in as tasks (:class:`~ik_service.wire.fairq.Task`) and wait in a
    :class:`~ik_service.wire.fairq.FairQueue` (round-robin over clients; one client's long jobs
    on at most ``workers - 1`` workers), bounded by ``limits.queue_size`` requests and
    ``limits.max_queued_targets`` targets (``Busy`` past either, never a silent drop). A job is
    written straight to an idle worker from the thread that frees or submits; one reader thread
    per worker takes the answers. A watch thread, every :data:`WATCH_PERIOD_S`:

    - answers the waiting requests whose deadline leaves no time for their next job (TIMED_OUT,
      not started);
    - kills a worker whose current job has run past its budget plus
      ``limits.watchdog_margin_ms`` (stopped, hung or lost), answers the job FAILURE, and lets
      the worker's reader start a replacement (as for a worker that died).

    Registrations are kept in a log replayed to every worker before its next job, so a model
    registered while a worker was busy (or before a crashed worker was restarted) is there when
    it is needed; an unregistration is logged the same way (after it, a replace logs the new
    registration), and the registrations it undoes become no-ops in the log (``P``), so replacing
    a model again and again does not grow the log.
    """

    def __init__(
        self, workers: int, presets: list[str] | None, limits: Limits, log_level: int
    ) -> None:
        self.size = workers
        self.presets = presets
        self.limits = limits
        self.log_level = log_level
        self._ctx = mp.get_context("spawn")
        self._lock = threading.Lock()
        self._queue = FairQueue(long_cap=max(1, workers - 1))
        self._long: Counter[str] = Counter()  # workers held with long jobs, per client
        self._gone: OrderedDict[str, None] = OrderedDict()  # clients known to be gone (recent)
        self._workers = [_Worker(i) for i in range(workers)]
        self._registrations: list[bytes] = []
        self._closed = False
        self._stop = threading.Event()
        self._watcher: threading.Thread | None = None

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
            w.ready = True
        for w in self._workers:
            w.reader = threading.Thread(
                target=self._read, args=(w,), name=f"ik-worker-{w.index}", daemon=True
            )
            w.reader.start()
        self._watcher = threading.Thread(target=self._watch, name="ik-pool-watch", daemon=True)
        self._watcher.start()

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
        """Stop the workers; every request not yet answered is answered FAILURE."""
        with self._lock:
            self._closed = True
            waiting = self._queue.clear()
        self._stop.set()
        self._drop(waiting, Code.FAILURE, "the service is shutting down; retry")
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

    # -- requests --------------------------------------------------------------------------------

    @property
    def pending(self) -> int:
        """Requests waiting for a worker."""
        return len(self._queue)

    def submit(self, task: Task) -> None:
        """Queue a request's task; its jobs start as workers become free (see class docstring).

        Raises:
            Busy: if the queue cannot take it (too many requests or targets waiting).
        """
        with self._lock:
            if self._closed:
                raise Busy("the service is shutting down")
            waiting = len(self._queue)
            if waiting + 1 > self.limits.queue_size + self._idle_count():
                raise Busy(
                    f"request queue is full ({waiting} requests waiting, limit "
                    f"{self.limits.queue_size}); retry later or use another instance"
                )
            targets = self._queue.waiting_targets()
            if targets and targets + task.waiting() > self.limits.max_queued_targets:
                raise Busy(
                    f"request queue is full ({targets} targets waiting, this request "
                    f"{task.waiting()}, limit {self.limits.max_queued_targets}); retry later, "
                    "send fewer targets or use another instance"
                )
            self._queue.add(task)
            expired = self._dispatch(time.monotonic())
        self._drop(expired, Code.TIMED_OUT, NOT_STARTED)

    def requeue(self, task: Task) -> None:
        """Put back a task that has more to start (a batch whose chunk gave targets back)."""
        now = time.monotonic()
        with self._lock:
            if self._closed:
                reason: tuple[int, str] | None = (Code.FAILURE, "the service is shutting down")
            elif task.client in self._gone:
                reason = (Code.TIMED_OUT, self._gone_message(task.client))
            elif task.expired(now):
                reason = (Code.TIMED_OUT, NOT_STARTED)
            else:
                reason = None
                self._queue.add(task)
                expired = self._dispatch(now)
        if reason is not None:
            self._drop([task], *reason)
        else:
            self._drop(expired, Code.TIMED_OUT, NOT_STARTED)

    def cancel_client(self, client: str) -> int:
        """Drop every waiting request of a client that is gone (none of its jobs starts again).

        Returns:
            The number of targets dropped.
        """
        with self._lock:
            self._gone[client] = None
            while len(self._gone) > 4096:
                self._gone.popitem(last=False)
            tasks = self._queue.remove_client(client)
            targets = sum(t.waiting() for t in tasks)
        self._drop(tasks, Code.TIMED_OUT, self._gone_message(client))
        if tasks:
            log.info(
                "client gone: its waiting work is cancelled",
                extra={"client": client, "requests": len(tasks), "targets": targets},
            )
        return targets

    @staticmethod
    def _gone_message(client: str) -> str:
        return f"cancelled: client {client} went away (its liveliness token vanished)"

    @staticmethod
    def _drop(tasks: list[Task], code: int, message: str) -> None:
        # Outside the lock: answers every target of each task that was not started.
        for t in tasks:
            try:
                t.drop(code, message)
            except Exception:
                log.error("dropping a request failed: %s", traceback.format_exc())

    def register(self, message: bytes) -> None:
        """Log a registration (``M`` message); every worker gets it before its next job."""
        with self._lock:
            self._registrations.append(message)
            for w in self._workers:
                if w.ready and not w.inflight and not w.stalled:
                    self._sync(w, time.monotonic())

    def unregister(self, model_id: str) -> None:
        """Log an unregistration (``U`` message) like :meth:`register` (see the class docstring)."""
        with self._lock:
            for i, msg in enumerate(self._registrations):
                if msg[:1] == b"M" and msgpack.unpackb(msg[1:], raw=False)[0] == model_id:
                    self._registrations[i] = _NO_OP
        self.register(b"U" + msgpack.packb([model_id], use_bin_type=True))

    # -- dispatch (with the lock held) -----------------------------------------------------------

    def _idle_count(self) -> int:
        return sum(1 for w in self._workers if w.ready and not w.stalled and not w.inflight)

    def _sync(self, w: _Worker, now: float) -> None:
        # Replay registrations the worker has not seen.
        while w.synced < len(self._registrations):
            msg = self._registrations[w.synced]
            w.synced += 1
            self._send(w, Job(msg, self._registration_done, True, REGISTER_BUDGET_MS), now)

    def _send(self, w: _Worker, job: Job, now: float) -> None:
        if not w.inflight:
            job.started = now
        w.inflight.append(job)
        if job.long:
            self._long[job.client] += 1
        assert w.conn is not None
        try:
            w.conn.send_bytes(job.message)
        except OSError:
            pass  # the reader sees the dead pipe and fails the job

    def _release(self, job: Job) -> None:
        if job.long:
            self._long[job.client] -= 1
            if self._long[job.client] <= 0:
                del self._long[job.client]

    def _dispatch(self, now: float) -> list[Task]:
        """Start jobs on the idle workers; returns the expired tasks met (to drop unlocked)."""
        expired: list[Task] = []
        if self._closed:
            return expired
        for w in self._workers:
            if not w.ready or w.stalled or w.inflight or w.conn is None:
                continue
            self._sync(w, now)
            taken = self._queue.take(now, self._long.__getitem__, expired)
            if taken is None:
                break
            self._send(w, taken[1], now)
        return expired

    @staticmethod
    def _registration_done(answer: bytes) -> None:
        if answer[:1] == b"E":
            log.error("a worker failed to register a model: %s", msgpack.unpackb(answer[1:]))

    # -- answers, watchdog, restarts -------------------------------------------------------------

    def _read(self, w: _Worker) -> None:
        while True:
            conn = w.conn
            assert conn is not None
            try:
                answer: bytes | None = conn.recv_bytes()
            except (EOFError, OSError, TypeError):  # TypeError: the pipe was closed under us
                answer = None
            if answer is None:
                if w.process is not None:
                    w.process.join(0.5)
                with self._lock:
                    failed = list(w.inflight)
                    w.inflight.clear()
                    for job in failed:
                        self._release(job)
                    w.ready = False
                    closed, stalled = self._closed, w.stalled
                code = None if w.process is None else w.process.exitcode
                reason = (
                    "the service is shutting down"
                    if closed
                    else f"worker process died (exit code {code}); retry"
                )
                for job in failed:
                    self._complete(job, pool_answer(Code.FAILURE, reason))
                if closed:
                    return
                if not stalled:
                    log.error("worker %d died (exit code %s); restarting it", w.index, code)
                self._restart(w)
                continue
            with self._lock:
                if w.stalled or not w.inflight:
                    continue  # answered by the watchdog already; the process is being killed
                job = w.inflight.popleft()
                self._release(job)
                now = time.monotonic()
                if w.inflight:
                    w.inflight[0].started = now
            self._complete(job, answer)
            with self._lock:
                expired = self._dispatch(time.monotonic())
            self._drop(expired, Code.TIMED_OUT, NOT_STARTED)

    @staticmethod
    def _complete(job: Job, answer: bytes) -> None:
        try:
            job.done(answer)
        except Exception:
            log.error("job completion failed: %s", traceback.format_exc())

    def _watch(self) -> None:
        margin_ms = self.limits.watchdog_margin_ms
        while not self._stop.wait(WATCH_PERIOD_S):
            now = time.monotonic()
            stalled: list[tuple[_Worker, Job, list[Job]]] = []
            with self._lock:
                if self._closed:
                    return
                expired = self._queue.expire(now)
                for w in self._workers:
                    if not w.ready or w.stalled or not w.inflight:
                        continue
                    head = w.inflight[0]
                    if now > head.started + (head.budget_ms + margin_ms) * 1e-3:
                        jobs = list(w.inflight)
                        w.inflight.clear()
                        for job in jobs:
                            self._release(job)
                        w.stalled, w.ready = True, False
                        stalled.append((w, head, jobs))
            self._drop(expired, Code.TIMED_OUT, NOT_STARTED)
            for w, head, jobs in stalled:
                pid = w.process.pid if w.process is not None else None
                log.error(
                    "worker %d (pid %s) stopped responding: no answer %.2f s after its job "
                    "started (budget %.0f ms + margin %.0f ms); killing and replacing it",
                    w.index,
                    pid,
                    now - head.started,
                    head.budget_ms,
                    margin_ms,
                )
                try:
                    w.process.kill()  # SIGKILL ends a stopped process too; the reader restarts it
                except Exception:
                    log.error("cannot kill worker %d: %s", w.index, traceback.format_exc())
                reason = (
                    f"worker process stopped responding (no answer within its budget of "
                    f"{head.budget_ms:.0f} ms + {margin_ms:.0f} ms) and was replaced; retry"
                )
                for job in jobs:
                    self._complete(job, pool_answer(Code.FAILURE, reason))

    def _restart(self, w: _Worker) -> None:
        if self._closed:
            return
        old = w.process.pid if w.process is not None else None
        w.restarts += 1
        if w.process is not None:
            w.process.join(1.0)
        self._spawn(w)
        assert w.conn is not None
        if not w.conn.poll(120.0):
            log.error("restarted worker %d is not ready; replacing it again", w.index)
            w.process.kill()  # its pipe ends: the reader comes back here
            return
        try:
            w.conn.recv_bytes()
        except (EOFError, OSError):
            return  # died while starting: the reader sees the pipe end
        with self._lock:
            w.stalled = False
            w.ready = not self._closed
            expired = self._dispatch(time.monotonic())
            if w.ready and not w.inflight:
                self._sync(w, time.monotonic())
        self._drop(expired, Code.TIMED_OUT, NOT_STARTED)
        log.info(
            "worker restarted",
            extra={
                "worker": w.index,
                "pid": w.process.pid,
                "old_pid": old,
                "restarts": w.restarts,
                "worker_pids": self.pids(),
            },
        )

    def pids(self) -> list[int]:
        """Process ids of the workers (for tests and logs)."""
        return [int(w.process.pid) for w in self._workers if w.process is not None]


_WorkerState = SolverState  # the former name

__all__ = [
    "NOT_STARTED",
    "Job",
    "SolverState",
    "Task",
    "WorkerPool",
    "pool_answer",
    "trace_of",
    "worker_main",
]
