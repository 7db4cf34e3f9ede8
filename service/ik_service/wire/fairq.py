"""Fair sharing of the solver workers: per-client queues served round-robin, with deadlines.

Pure bookkeeping (no processes, no zenoh, no locks: :class:`~ik_service.wire.worker.WorkerPool`
holds its lock around every call). The words:

- A **job** is one message for one worker process: a single solve, or a *chunk* of a batch.
- A **task** is the work of one request: one job (a single solve), or a batch that hands out its
  chunks one at a time (:class:`Task`); a batch chunk stops starting targets after a time slice
  and gives the rest back, so every job's worst-case time is bounded by about its targets'
  ``timeout_ms`` plus the slice.
- A **client** is the fairness key of a task: the zenoh id of the querier when the query carries
  it (``source_info``), else a key of the request's own.

:meth:`FairQueue.take` serves clients in round-robin order (least recently served first) and,
within a client, its tasks in round-robin order; a *long* job (its targets' budget over the
slice) is started only while its client holds fewer than ``long_cap`` workers with long jobs, so
one client's long searches never take every worker. Every target gets at most the time left
before its request's deadline (a job started late has its budget cut); a task with no time left is
never started: :meth:`FairQueue.expire` and :meth:`FairQueue.take` hand it back to be answered
TIMED_OUT.
"""

from __future__ import annotations

import itertools
from collections import OrderedDict, deque
from collections.abc import Callable, Iterator
from dataclasses import dataclass, field

from ik_service.wire import jobs

_ANON = itertools.count(1)


def anonymous_client() -> str:
    """A fairness key of its own, for a request whose querier is not known."""
    return f"request-{next(_ANON)}"


@dataclass(eq=False)
class Job:
    """One message for a worker and what to do with its answer.

    Attributes:
        message: the encoded job (:func:`ik_service.wire.jobs.encode`).
        done: called once with the worker's answer, or with a pool-made
            :class:`~ik_service.wire.jobs.Failed` when the job was never started or its worker
            died or stopped responding.
        internal: a registration replay (not counted against the queue bound).
        budget_ms: the job's time budget [ms]: the watchdog replaces a worker that has not
            answered within it plus ``limits.watchdog_margin_ms``.
        client: fairness key of the task the job belongs to.
        long: a long job (see the module docstring).
        started: ``time.monotonic()`` when the worker started on it (set by the pool).
    """

    message: bytes
    done: Callable[[jobs.Answer], None]
    internal: bool = False
    budget_ms: float = 60_000.0
    client: str = ""
    long: bool = False
    started: float = 0.0


class Task:
    """The work of one request, handed out to the workers job by job.

    Subclasses implement :meth:`next_job`, :meth:`waiting` and :meth:`drop`.

    Attributes:
        client: fairness key.
        deadline: ``time.monotonic()`` value after which no job of it may end.
        budget_ms: time budget of one target [ms] (a job needs at least this).
        long: its jobs are long (``budget_ms`` over the chunk slice).
    """

    def __init__(self, client: str, deadline: float, budget_ms: float, long: bool) -> None:
        self.client = client
        self.deadline = deadline
        self.budget_ms = budget_ms
        self.long = long
        self.queued = False  # set by FairQueue while the task is in a queue

    def next_job(self, now: float) -> Job | None:
        """The next job to start, or None when nothing is left to start now."""
        raise NotImplementedError

    def waiting(self) -> int:
        """Targets not yet handed out."""
        raise NotImplementedError

    def drop(self, code: int, message: str) -> None:
        """Answer every target not yet handed out with ``code`` and ``message``; hand out no more.

        Called at most once per reason, outside the pool's lock.
        """
        raise NotImplementedError

    def expired(self, now: float) -> bool:
        """True when no time is left before the deadline."""
        return now >= self.deadline


class SingleTask(Task):
    """A task of exactly one job (a single solve).

    The solve gets at most the time left before the deadline: started late, its budget is cut to
    what is left (the solver answers with what it found in that time).

    Args:
        client, deadline, budget_ms, long: see :class:`Task`.
        job: builds the job for a budget [ms], or for None (the full budget).
        done: its answer callback (see :class:`Job`).
    """

    def __init__(
        self,
        client: str,
        deadline: float,
        budget_ms: float,
        long: bool,
        job: Callable[[float | None], jobs.SolveJob],
        done: Callable[[jobs.Answer], None],
    ) -> None:
        super().__init__(client, deadline, budget_ms, long)
        self._job: Callable[[float | None], jobs.SolveJob] | None = job
        self._done = done

    def next_job(self, now: float) -> Job | None:
        """The one job (then None), its budget cut to the time left."""
        if self._job is None:
            return None
        left_ms = (self.deadline - now) * 1e3
        budget = min(self.budget_ms, left_ms)
        job = self._job(None if budget >= self.budget_ms else budget)
        self._job = None
        return Job(jobs.encode(job), self._done, False, budget, self.client, self.long)

    def waiting(self) -> int:
        """1 until the job is handed out, then 0."""
        return 0 if self._job is None else 1

    def drop(self, code: int, message: str) -> None:
        """Answer the job with ``code`` and ``message`` unless it was handed out."""
        if self._job is not None:
            self._job = None
            self._done(jobs.Failed(int(code), message))


@dataclass
class FairQueue:
    """Per-client FIFO-of-tasks queues served round-robin (see the module docstring).

    Attributes:
        long_cap: most workers one client may hold with long jobs.
    """

    long_cap: int = 1
    _clients: OrderedDict[str, deque[Task]] = field(default_factory=OrderedDict)
    _n: int = 0

    def __len__(self) -> int:
        """Tasks waiting."""
        return self._n

    def __iter__(self) -> Iterator[Task]:
        for tasks in self._clients.values():
            yield from tasks

    def waiting_targets(self) -> int:
        """Targets of the waiting tasks not yet handed out."""
        return sum(t.waiting() for t in self)

    def add(self, task: Task) -> None:
        """Queue a task (no-op if it is queued already) at the end of its client's queue."""
        if task.queued:
            return
        task.queued = True
        self._n += 1
        tasks = self._clients.get(task.client)
        if tasks is None:
            self._clients[task.client] = deque([task])  # a new client comes last in the ring
        else:
            tasks.append(task)

    def _remove(self, client: str, tasks: deque[Task], task: Task) -> None:
        tasks.remove(task)
        task.queued = False
        self._n -= 1
        if not tasks:
            del self._clients[client]

    def take(
        self, now: float, long_held: Callable[[str], int], expired: list[Task]
    ) -> tuple[Task, Job] | None:
        """The next job to start, round-robin over clients, then over a client's tasks.

        Args:
            now: ``time.monotonic()``.
            long_held: workers a client holds with long jobs right now.
            expired: tasks found expired are removed and appended here (to be dropped).

        Returns:
            ``(task, job)``, or None when no job may start.
        """
        for client in list(self._clients):
            tasks = self._clients[client]
            capped = long_held(client) >= self.long_cap
            for _ in range(len(tasks)):
                if not tasks:
                    break
                task = tasks[0]
                if task.expired(now):
                    self._remove(client, tasks, task)
                    expired.append(task)
                    continue
                if task.long and capped:
                    tasks.rotate(-1)
                    continue
                job = task.next_job(now)
                if task.waiting() == 0:
                    self._remove(client, tasks, task)
                else:
                    tasks.rotate(-1)  # the client's next request goes first next time
                if job is None:
                    continue
                if client in self._clients:
                    self._clients.move_to_end(client)  # served: to the end of the ring
                return task, job
        return None

    def expire(self, now: float) -> list[Task]:
        """Remove and return the tasks whose deadline leaves no time for a job."""
        out = [t for t in self if t.expired(now)]
        for t in out:
            self._remove(t.client, self._clients[t.client], t)
        return out

    def remove_client(self, client: str) -> list[Task]:
        """Remove and return every waiting task of a client."""
        tasks = self._clients.pop(client, None)
        if tasks is None:
            return []
        for t in tasks:
            t.queued = False
        self._n -= len(tasks)
        return list(tasks)

    def clear(self) -> list[Task]:
        """Remove and return every waiting task."""
        out = list(self)
        for t in out:
            t.queued = False
        self._clients.clear()
        self._n = 0
        return out


__all__ = [
    "FairQueue",
    "Job",
    "SingleTask",
    "Task",
    "anonymous_client",
]
