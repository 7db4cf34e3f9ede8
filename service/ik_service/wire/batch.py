"""A batch solve request as a pool task: chunks handed out one at a time, one reply in order.

The targets are cut into ranges of at most ``chunk_targets``. Each range goes to a worker as one
:class:`~ik_service.wire.jobs.ChunkJob` with a time slice: the worker stops starting targets once
the slice has passed (it always solves at least one) and answers for the targets it did; the rest
of the range goes back to the front of the task and the task back into the pool's queue. So a
chunk holds a worker for at most about ``slice + timeout_ms``, whatever the batch's size, and
other clients get a worker between the chunks.

No target gets more than the time left before the deadline (the slice ends early enough for a
target to end by it, and the last one gets what is left). When the task is dropped (its deadline
passed, its client is gone, the service stops) no further chunk starts; chunks already running
finish. The reply is sent once, when nothing is running any more: the results in request order,
each target that was never started (or whose worker failed) carrying the reason as its own error
(``TIMED_OUT`` without a solution, or ``FAILURE``).
"""

from __future__ import annotations

import threading
from collections import deque
from collections.abc import Callable
from typing import Any

from ik_contract.codes import Code

from ik_service.wire import codec, jobs
from ik_service.wire.fairq import Job, Task


class BatchTask(Task):
    """The pool task of one batch request (see the module docstring).

    Args:
        client, deadline, budget_ms, long: see :class:`~ik_service.wire.fairq.Task`
            (``budget_ms``: the targets' ``timeout_ms``).
        model: model id.
        trace: record per-iteration traces.
        request: the checked request without ``targets``.
        targets: the targets (pose maps, checked by the workers).
        chunk_targets: most targets per chunk message.
        chunk_ms: time slice of a chunk [ms].
        reply: sends the encoded reply (called exactly once).
        emit: takes the traces of a traced chunk.
        requeue: puts the task back into the pool's queue (a chunk gave targets back).
    """

    def __init__(
        self,
        *,
        client: str,
        deadline: float,
        budget_ms: float,
        long: bool,
        model: str,
        trace: bool,
        request: dict[str, Any],
        targets: list[Any],
        chunk_targets: int,
        chunk_ms: float,
        reply: Callable[[bytes], None],
        emit: Callable[[list[Any]], None],
        requeue: Callable[[Task], None],
    ) -> None:
        super().__init__(client, deadline, budget_ms, long)
        self.model = model
        self.trace = trace
        self.request = request
        self.targets = targets
        self.n = len(targets)
        self.chunk_ms = chunk_ms
        self._reply = reply
        self._emit = emit
        self._requeue = requeue
        self._lock = threading.Lock()
        k = max(1, int(chunk_targets))
        self._ranges: deque[tuple[int, int]] = deque(
            (a, min(a + k, self.n)) for a in range(0, self.n, k)
        )
        self._parts: list[tuple[int, int, bytes]] = []  # (start, count, packed results)
        self._failed: list[tuple[int, int, int, str]] = []  # (start, count, code, message)
        self._solved = 0
        self._running = 0
        self._stop: tuple[int, str] | None = None
        self._finished = False

    # -- Task ------------------------------------------------------------------------------------

    def waiting(self) -> int:
        """Targets not yet handed out."""
        with self._lock:
            return sum(b - a for a, b in self._ranges)

    def next_job(self, now: float) -> Job | None:
        """The next chunk: the first range left, with its time slice."""
        with self._lock:
            if self._stop is not None or not self._ranges:
                return None
            a, b = self._ranges.popleft()
            self._running += 1
        sub = dict(self.request, targets=self.targets[a:b])
        left_ms = (self.deadline - now) * 1e3
        if left_ms < self.budget_ms:  # one target, with the time left
            sub["timeout_ms"] = left_ms
            slice_ms, budget = 0.0, left_ms
        else:  # targets started within the slice end by the deadline
            slice_ms = min(self.chunk_ms, left_ms - self.budget_ms)
            budget = slice_ms + self.budget_ms
        job = jobs.ChunkJob(self.model, self.trace, codec.encode(sub), a, slice_ms)
        return Job(
            jobs.encode(job),
            lambda answer: self._done(a, b, answer),
            budget_ms=budget,
            client=self.client,
            long=self.long,
        )

    def drop(self, code: int, message: str) -> None:
        """Start no more chunks; targets not started get ``code``; reply once nothing runs."""
        with self._lock:
            if self._stop is None:
                self._stop = (code, message)
            for a, b in self._ranges:
                self._failed.append((a, b - a, code, message))
            self._ranges.clear()
            last = self._last()
        if last:
            self._finish()

    # -- answers ---------------------------------------------------------------------------------

    def _last(self) -> bool:
        # With the lock held: nothing runs and nothing is left to start -> reply (once).
        if self._finished or self._running or self._ranges:
            return False
        self._finished = True
        return True

    def _done(self, a: int, b: int, answer: jobs.Answer) -> None:
        part: tuple[int, int, bytes] | None = None
        failed: tuple[int, int, int, str] | None = None
        count, solved = 0, 0
        if isinstance(answer, jobs.ChunkAnswer):
            if answer.traces:
                self._emit(answer.traces)
            count, solved = answer.answered, answer.solved
            if 1 <= count <= b - a:
                part = (a, count, answer.results)
            else:
                failed = (a, b - a, int(Code.FAILURE), f"worker answered {count} of {b - a}")
                count = 0
        elif isinstance(answer, jobs.Failed):
            failed = (a, b - a, answer.code, answer.message)
        else:
            failed = (a, b - a, int(Code.FAILURE), f"worker answered {type(answer).__name__}")
        requeue = False
        with self._lock:
            self._running -= 1
            if part is not None:
                self._parts.append(part)
                self._solved += solved
            if failed is not None:
                self._failed.append(failed)
            elif a + count < b:  # the slice ended: the rest goes back to the front
                if self._stop is not None:
                    self._failed.append((a + count, b - a - count, *self._stop))
                else:
                    self._ranges.appendleft((a + count, b))
                    requeue = True
            last = self._last()
        if requeue:
            self._requeue(self)
        if last:
            self._finish()

    def _finish(self) -> None:
        segments: list[tuple[int, int, bytes]] = list(self._parts)
        not_started = 0
        for start, count, code, message in self._failed:
            item = codec.result_item(codec.body(None, Code(code), message))
            segments.append((start, count, codec.encode(item) * count))
            if code == Code.TIMED_OUT:
                not_started += count
        segments.sort(key=lambda s: s[0])
        rid = self.request.get("request_id")
        at = 0
        for start, count, _ in segments:
            if start != at:
                break
            at += count
        if at != self.n:  # cannot happen: every target is in exactly one segment
            err = codec.body(rid, Code.FAILURE, f"batch results out of step at target {at}")
            self._reply(codec.encode(err))
            return
        message = (
            f"{not_started} of {self.n} targets not started (TIMED_OUT): the request's deadline "
            "passed or its client went away"
            if not_started
            else ""
        )
        head = codec.body(rid, Code.SUCCESS, message, solved=self._solved)
        self._reply(codec.batch_reply(head, self.n, [packed for _, _, packed in segments]))


__all__ = ["BatchTask"]
