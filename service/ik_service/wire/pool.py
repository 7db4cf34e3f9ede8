"""The pool of solver worker processes, shared fairly between clients (the service side).

Worker processes (:mod:`ik_service.wire.worker`), forked from a server that loaded and warmed the
models once (:mod:`ik_service.wire.forkserver`), each on one persistent pipe carrying the jobs
and answers of :mod:`ik_service.wire.jobs`; :class:`WorkerPool` has the bounds, the dispatch, the
watchdog and the restarts. A job's ``done`` callback gets the worker's answer or a pool-made
:class:`~ik_service.wire.jobs.Failed` (never started, or its worker died or stopped responding).
"""

from __future__ import annotations

import dataclasses
import logging
import threading
import time
import traceback
from collections import Counter, OrderedDict, deque
from collections.abc import Callable
from dataclasses import dataclass, field
from multiprocessing.connection import Connection
from typing import Any

from ik_contract.codes import Code

from ik_service.errors import Busy
from ik_service.wire import forkserver, jobs
from ik_service.wire.config import Limits
from ik_service.wire.fairq import FairQueue, Job, Task
from ik_service.wire.worker import READY, spawn

log = logging.getLogger("ik_service.wire.pool")


REGISTER_BUDGET_MS = 120_000.0
"""Watchdog budget of a registration replayed to a worker (model build and warm-up) [ms]."""
WATCH_PERIOD_S = 0.05
"""How often the pool looks for expired requests and unresponsive workers [s]."""
NOT_STARTED = (
    "not started: the request's deadline passed while it waited for a worker (ask for less "
    "work, give a longer deadline_ms, or retry later)"
)
GONE = "cancelled: client {} went away (its liveliness token vanished)"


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
    failed_starts: int = 0  # consecutive starts that never reported ready (back-off)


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
    registration), and the registrations it undoes become no-ops (None) in the log.
    """

    def __init__(
        self, workers: int, presets: list[str] | None, limits: Limits, log_level: int
    ) -> None:
        self.size = workers
        self.presets = presets
        self.limits = limits
        self.log_level = log_level
        self._ctx: Any = None  # at start: the fork server's context (forkserver.start)
        self._lock = threading.Lock()
        self._queue = FairQueue(long_cap=max(1, workers - 1))
        self._long: Counter[str] = Counter()  # workers held with long jobs, per client
        self._gone: OrderedDict[str, None] = OrderedDict()  # clients known to be gone (recent)
        self._workers = [_Worker(i) for i in range(workers)]
        self._registrations: list[jobs.RegisterJob | jobs.UnregisterJob | None] = []
        """The log replayed to every worker (None: a registration undone by an unregistration)."""
        self._closed = False
        self._stop = threading.Event()
        self._watcher: threading.Thread | None = None

    # -- life cycle ------------------------------------------------------------------------------

    def start(self, while_waiting: Callable[[], None] | None = None) -> None:
        """Start every worker; each takes jobs once it reports ready (not waited for here).

        Workers fork warm from :mod:`ik_service.wire.forkserver`; requests wait as for busy ones.

        Args:
            while_waiting: run in this thread while the workers are spawned.
        """
        self._ctx = forkserver.start(self.presets, dataclasses.asdict(self.limits), self.log_level)
        # A fork returns once the server has loaded the models: spawn on a thread meanwhile.
        spawner = threading.Thread(target=self._spawn_all, name="ik-pool-spawn")
        spawner.start()
        try:
            if while_waiting is not None:
                while_waiting()
        finally:
            spawner.join()
        for w in self._workers:
            w.reader = threading.Thread(
                target=self._read, args=(w,), name=f"ik-worker-{w.index}", daemon=True
            )
            w.reader.start()
        self._watcher = threading.Thread(target=self._watch, name="ik-pool-watch", daemon=True)
        self._watcher.start()

    def _spawn_all(self) -> None:
        for w in self._workers:
            self._spawn(w)

    def _spawn(self, w: _Worker) -> None:
        w.process, w.conn = spawn(self._ctx, w.index, self.presets, self.limits, self.log_level)
        w.synced = 0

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
                reason = (Code.TIMED_OUT, GONE.format(task.client))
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
        self._drop(tasks, Code.TIMED_OUT, GONE.format(client))
        if tasks:
            log.info(
                "client gone: its waiting work is cancelled",
                extra={"client": client, "requests": len(tasks), "targets": targets},
            )
        return targets

    @staticmethod
    def _drop(tasks: list[Task], code: int, message: str) -> None:
        # Outside the lock: answers every target of each task that was not started.
        for t in tasks:
            try:
                t.drop(code, message)
            except Exception:
                log.error("dropping a request failed: %s", traceback.format_exc())

    def register(self, job: jobs.RegisterJob | jobs.UnregisterJob) -> None:
        """Log a registration; every worker gets it before its next job."""
        with self._lock:
            self._registrations.append(job)
            for w in self._workers:
                if w.ready and not w.inflight and not w.stalled:
                    self._sync(w, time.monotonic())

    def unregister(self, model_id: str) -> None:
        """Log an unregistration like :meth:`register`; the model's registrations become no-ops."""
        with self._lock:
            for i, job in enumerate(self._registrations):
                if isinstance(job, jobs.RegisterJob) and job.model == model_id:
                    self._registrations[i] = None
        self.register(jobs.UnregisterJob(model_id))

    # -- dispatch (with the lock held) -----------------------------------------------------------

    def _idle_count(self) -> int:
        return sum(1 for w in self._workers if w.ready and not w.stalled and not w.inflight)

    def _sync(self, w: _Worker, now: float) -> None:
        # Replay registrations the worker has not seen.
        while w.synced < len(self._registrations):
            job = self._registrations[w.synced]
            w.synced += 1
            if job is not None:
                message = jobs.encode(job)
                self._send(w, Job(message, self._registration_done, True, REGISTER_BUDGET_MS), now)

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
    def _registration_done(answer: jobs.Answer) -> None:
        if isinstance(answer, jobs.Failed):
            log.error("a worker failed to register a model: %s", answer.message)

    # -- answers, watchdog, restarts -------------------------------------------------------------

    def _read(self, w: _Worker) -> None:
        self._come_up(w)  # a worker that dies first: its pipe ends, and the loop restarts it
        while True:
            conn = w.conn
            assert conn is not None
            try:
                data: bytes | None = conn.recv_bytes()
            except (EOFError, OSError, TypeError):  # TypeError: the pipe was closed under us
                data = None
            if data is None:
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
                    self._complete(job, jobs.Failed(int(Code.FAILURE), reason))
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
            self._complete(job, jobs.answer_of(data))
            with self._lock:
                expired = self._dispatch(time.monotonic())
            self._drop(expired, Code.TIMED_OUT, NOT_STARTED)

    @staticmethod
    def _complete(job: Job, answer: jobs.Answer) -> None:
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
                        lost = list(w.inflight)
                        w.inflight.clear()
                        for job in lost:
                            self._release(job)
                        w.stalled, w.ready = True, False
                        stalled.append((w, head, lost))
            self._drop(expired, Code.TIMED_OUT, NOT_STARTED)
            for w, head, lost in stalled:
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
                for job in lost:
                    self._complete(job, jobs.Failed(int(Code.FAILURE), reason))

    def _restart(self, w: _Worker) -> None:
        if self._closed:
            return
        old = w.process.pid if w.process is not None else None
        w.restarts += 1
        if w.process is not None:
            w.process.join(1.0)
        if w.failed_starts:  # a worker that dies while starting is not respawned in a tight loop
            self._stop.wait(min(5.0, 0.5 * w.failed_starts))
            if self._closed:
                return
        self._spawn(w)
        if self._come_up(w):
            log.info("worker restarted", extra={
                "worker": w.index, "pid": w.process.pid, "old_pid": old, "restarts": w.restarts,
                "worker_pids": self.pids(),
            })  # fmt: skip

    def _come_up(self, w: _Worker, timeout_s: float = 120.0) -> bool:
        """Wait for a spawned worker's ready message, then let it take jobs (False: it did not).

        A worker not ready within ``timeout_s`` is killed (its reader then replaces it).
        """
        assert w.conn is not None
        try:
            if not w.conn.poll(timeout_s):
                log.error("worker %d is not ready within %g s; replacing it", w.index, timeout_s)
                w.process.kill()  # its pipe ends: the reader comes back to _restart
                w.failed_starts += 1
                return False
            if w.conn.recv_bytes() != READY:
                log.error("worker %d sent something else than ready; replacing it", w.index)
                w.process.kill()
                w.failed_starts += 1
                return False
        except (EOFError, OSError, TypeError):  # TypeError: the pipe was closed under us
            w.failed_starts += 1
            return False  # died while starting (or shutting down): the reader sees the pipe end
        w.failed_starts = 0
        with self._lock:
            w.stalled = False
            w.ready = not self._closed
            expired = self._dispatch(time.monotonic())
            if w.ready and not w.inflight:
                self._sync(w, time.monotonic())
        self._drop(expired, Code.TIMED_OUT, NOT_STARTED)
        return True

    def pids(self) -> list[int]:
        """Process ids of the workers (for tests and logs)."""
        return [int(w.process.pid) for w in self._workers if w.process is not None]


__all__ = ["NOT_STARTED", "REGISTER_BUDGET_MS", "WorkerPool"]
