"""Registrations run one at a time on their own thread, never on a zenoh callback thread.

Building a model parses text, may recurse once per level of the kinematic tree (Pinocchio's
builder) and warms a solver: work that must neither block the zenoh callback threads (every other
query would wait) nor run on their small stacks. :class:`Registrar` runs such jobs in order on one
thread with a large stack, from a bounded queue: past its bound, :meth:`Registrar.submit` refuses
and the caller answers BUSY.
"""

from __future__ import annotations

import logging
import queue
import threading
from collections.abc import Callable

log = logging.getLogger(__name__)

STACK_BYTES = 64 << 20
"""Stack of the registration thread [bytes] (Python threads default to the OS's, often 8 MiB)."""


class Registrar:
    """One thread with a large stack running registration jobs in order (see module docstring).

    Args:
        pending: most jobs waiting (beyond the running one) before :meth:`submit` refuses.
    """

    def __init__(self, pending: int = 8) -> None:
        self._jobs: queue.Queue[tuple[Callable[[], None], Callable[[], None]] | None] = queue.Queue(
            maxsize=pending
        )
        self._thread: threading.Thread | None = None

    def start(self) -> None:
        """Start the thread (with :data:`STACK_BYTES` of stack)."""
        previous = threading.stack_size(STACK_BYTES)
        try:
            self._thread = threading.Thread(target=self._run, name="ik-registrar", daemon=True)
            self._thread.start()
        finally:
            threading.stack_size(previous)

    def submit(self, job: Callable[[], None], cancel: Callable[[], None]) -> bool:
        """Queue a job; False when the queue is full.

        Args:
            job: the work; it answers its own query.
            cancel: called instead of ``job`` if the registrar stops first (it answers the query).
        """
        try:
            self._jobs.put_nowait((job, cancel))
        except queue.Full:
            return False
        return True

    def stop(self, timeout_s: float = 5.0) -> None:
        """Stop after the running job; queued jobs are cancelled (their ``cancel`` is called)."""
        if self._thread is None:
            return
        while True:
            try:
                item = self._jobs.get_nowait()
            except queue.Empty:
                break
            if item is not None:
                _call(item[1])
        self._jobs.put(None)
        self._thread.join(timeout_s)
        self._thread = None

    def _run(self) -> None:
        while True:
            item = self._jobs.get()
            if item is None:
                return
            _call(item[0])


def _call(fn: Callable[[], None]) -> None:
    try:
        fn()
    except Exception:  # a job answers its own errors; this is a bug
        log.exception("registration job failed")
